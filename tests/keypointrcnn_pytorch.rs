//! `dtp infer keypointrcnn` against torchvision's keypointrcnn_resnet50_fpn
//! with random weights, using the files written by `python3
//! tools/keypointrcnn_reference.py` (skipped with a note when absent), at
//! 240x320 and at the odd 237x311 (min_size 240, max_size 400): the keypoint
//! head on six given boxes (what `dtp pose` runs) and the whole model on
//! the detections both find; and the command's errors on bad input.

mod common;

use std::path::{Path, PathBuf};

use dtp::models::Weights;
use dtp::tensor::compare;
use safetensors::SafeTensors;

const CASES: [&str; 2] = ["240x320", "237x311"];
/// Heatmaps: relative L2; keypoints: pixels; keypoint scores: absolute.
const HEATMAP_REL_L2: f64 = 1e-3;
const KEYPOINT_PX: f32 = 1.0;
const SCORE_ABS: f32 = 1e-3;

fn reference_dir() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/out/keypointrcnn");
    if CASES
        .iter()
        .all(|c| dir.join(c).join("expected.safetensors").exists())
    {
        Some(dir)
    } else {
        common::missing_fixture(&format!(
            "no torchvision reference in {}; run `python3 tools/keypointrcnn_reference.py`",
            dir.display()
        ));
        None
    }
}

/// `dtp infer keypointrcnn` at min_size 240, max_size 400.
fn infer(weights: &Path, input: &Path, out: &Path, backend: &str) {
    let o = common::dtp_output(&[
        "infer",
        "keypointrcnn",
        "--backend",
        backend,
        "--min-size",
        "240",
        "--max-size",
        "400",
        "--weights",
        weights.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(
        o.status.success(),
        "dtp infer keypointrcnn failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn f32s(w: &Weights, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = w.tensor_any(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    (t.shape().to_vec(), t.into_data())
}

fn i64s(path: &Path, name: &str) -> Vec<i64> {
    let bytes = std::fs::read(path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor(name).unwrap();
    assert_eq!(t.dtype(), safetensors::Dtype::I64, "{name}");
    t.data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn iou(a: &[f32], b: &[f32]) -> f32 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// The rows `rows` of a tensor of `per` values a row.
fn rows(v: &[f32], per: usize, rows: &[usize]) -> Vec<f32> {
    rows.iter()
        .flat_map(|&r| v[r * per..(r + 1) * per].to_vec())
        .collect()
}

/// Heatmaps, keypoints and their scores of our rows `ours` against
/// torchvision's rows `theirs` (`prefix` names theirs in the expected file).
fn check_keypoints(
    what: &str,
    got: &Weights,
    want: &Weights,
    prefix: &str,
    ours: &[usize],
    theirs: &[usize],
) {
    let per_map = 17 * 56 * 56;
    let g = rows(&f32s(got, "heatmaps").1, per_map, ours);
    let w = rows(&f32s(want, &format!("{prefix}heatmaps")).1, per_map, theirs);
    let c = compare(&g, &w);
    let g = rows(&f32s(got, "keypoints").1, 17 * 3, ours);
    let w = rows(&f32s(want, &format!("{prefix}keypoints")).1, 17 * 3, theirs);
    let px = g
        .chunks(3)
        .zip(w.chunks(3))
        .map(|(a, b)| (a[0] - b[0]).abs().max((a[1] - b[1]).abs()))
        .fold(0.0f32, f32::max);
    let g = rows(&f32s(got, "keypoints_scores").1, 17, ours);
    let w = rows(
        &f32s(want, &format!("{prefix}keypoints_scores")).1,
        17,
        theirs,
    );
    let score = g
        .iter()
        .zip(&w)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    eprintln!(
        "{what}: {} boxes, heatmaps {c}, keypoints worst {px:.3} px, scores worst {score:.2e}",
        ours.len()
    );
    assert!(c.rel_l2 < HEATMAP_REL_L2, "{what} heatmaps: {c}");
    assert!(px <= KEYPOINT_PX, "{what}: a keypoint {px} px away");
    assert!(score <= SCORE_ABS, "{what}: a keypoint score {score} away");
}

fn check_given(dir: &Path, case: &str, out: &Path, boxes: usize) {
    let (got, want) = (
        Weights::open(out).unwrap(),
        Weights::open(dir.join(case).join("expected.safetensors")).unwrap(),
    );
    assert_eq!(f32s(&got, "heatmaps").0, [boxes, 17, 56, 56], "{case}");
    let all: Vec<usize> = (0..boxes).collect();
    check_keypoints(
        &format!("{case} given boxes"),
        &got,
        &want,
        "given.",
        &all,
        &all,
    );
}

#[test]
fn head_on_given_boxes_matches_torchvision_at_both_sizes() {
    let Some(dir) = reference_dir() else { return };
    let tmp = common::temp_dir("keypointrcnn-pytorch", "given");
    for case in CASES {
        let out = tmp.join(format!("{case}.safetensors"));
        let input = dir.join(case).join("input_boxes.safetensors");
        infer(&dir.join("weights.safetensors"), &input, &out, "gpu");
        check_given(&dir, case, &out, 6);
    }
}

#[test]
fn cpu_reference_on_given_boxes_matches_torchvision() {
    // Two of the six boxes at the odd size: the reference's 3.5 GMAC a box
    // in f64 would take minutes for all.
    let Some(dir) = reference_dir() else { return };
    let tmp = common::temp_dir("keypointrcnn-pytorch", "cpu");
    let case = CASES[1];
    let w = Weights::open(dir.join(case).join("input_boxes.safetensors")).unwrap();
    let image = w.tensor_any("image").unwrap();
    let boxes = w.tensor_any("boxes").unwrap();
    let two = dtp::Tensor::new(vec![2, 4], boxes.data()[..8].to_vec()).unwrap();
    let input = tmp.join("two_boxes.safetensors");
    dtp::models::weights::save(
        &input,
        &[("image".into(), &image), ("boxes".into(), &two)],
        dtp::models::weights::SaveDtype::F32,
    )
    .unwrap();
    let out = tmp.join("cpu.safetensors");
    infer(&dir.join("weights.safetensors"), &input, &out, "cpu");
    check_given(&dir, case, &out, 2);
}

#[test]
fn whole_model_matches_torchvision_at_both_sizes() {
    let Some(dir) = reference_dir() else { return };
    let tmp = common::temp_dir("keypointrcnn-pytorch", "whole");
    for case in CASES {
        let out = tmp.join(format!("{case}.safetensors"));
        let expected = dir.join(case).join("expected.safetensors");
        infer(
            &dir.join("weights.safetensors"),
            &dir.join(case).join("input.safetensors"),
            &out,
            "gpu",
        );
        let (got, want) = (
            Weights::open(&out).unwrap(),
            Weights::open(&expected).unwrap(),
        );
        let (gb, wb) = (f32s(&got, "boxes").1, f32s(&want, "boxes").1);
        let (gl, wl) = (i64s(&out, "labels"), i64s(&expected, "labels"));
        assert!(
            gl.iter().chain(&wl).all(|&l| l == 1),
            "{case}: labels {gl:?}"
        );
        // One-to-one greedy matching at IoU >= 0.98.
        let mut taken = vec![false; wb.len() / 4];
        let (mut ours, mut theirs) = (Vec::new(), Vec::new());
        for (i, a) in gb.chunks(4).enumerate() {
            let best = wb
                .chunks(4)
                .enumerate()
                .filter(|(j, _)| !taken[*j])
                .map(|(j, b)| (j, iou(a, b)))
                .filter(|&(_, v)| v >= 0.98)
                .max_by(|x, y| x.1.total_cmp(&y.1));
            if let Some((j, _)) = best {
                taken[j] = true;
                ours.push(i);
                theirs.push(j);
            }
        }
        let (n, m) = (gb.len() / 4, wb.len() / 4);
        eprintln!(
            "{case}: {} of {n} detections matched ({m} torchvision's)",
            ours.len()
        );
        assert!(
            n >= 5 && m >= 5,
            "{case}: too few detections ({n}, {m}) to test with"
        );
        assert!(
            ours.len() as f64 >= 0.98 * n.max(m) as f64,
            "{case}: {} matched of {n} ours, {m} torchvision's",
            ours.len()
        );
        let (gs, ws) = (f32s(&got, "scores").1, f32s(&want, "scores").1);
        let worst = ours
            .iter()
            .zip(&theirs)
            .map(|(&i, &j)| (gs[i] - ws[j]).abs())
            .fold(0.0f32, f32::max);
        eprintln!("{case}: detection scores worst {worst:.2e}");
        assert!(worst <= 1e-3, "{case}: a detection score {worst} away");
        check_keypoints(
            &format!("{case} detections"),
            &got,
            &want,
            "",
            &ours,
            &theirs,
        );
    }
}

/// `dtp infer keypointrcnn` that must fail: its stderr.
fn refused(weights: &Path, input: &Path) -> String {
    let out =
        std::env::temp_dir().join(format!("dtp-kprcnn-bad-{}.safetensors", std::process::id()));
    let o = common::dtp_output(&[
        "infer",
        "keypointrcnn",
        "--weights",
        weights.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success(),
        "dtp infer keypointrcnn accepted bad input"
    );
    assert!(!out.exists(), "an output was written for bad input");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn bad_boxes_and_detector_checkpoints_are_refused_naming_them() {
    let tmp = common::temp_dir("keypointrcnn-pytorch", "bad");
    let absent = tmp.join("absent.safetensors");
    let image = dtp::Tensor::random(&[3, 16, 16], 1, 0.0, 1.0);
    let save = |name: &str, boxes: dtp::Tensor| {
        let p = tmp.join(name);
        dtp::models::weights::save(
            &p,
            &[("image".into(), &image), ("boxes".into(), &boxes)],
            dtp::models::weights::SaveDtype::F32,
        )
        .unwrap();
        p
    };
    // The boxes are checked before the weights are read.
    let err = refused(
        &absent,
        &save("three.safetensors", dtp::Tensor::zeros(&[2, 3])),
    );
    assert!(err.contains("boxes") && err.contains("[2, 3]"), "{err}");
    let mut nan = dtp::Tensor::zeros(&[1, 4]);
    nan.data_mut()[2] = f32::NAN;
    let err = refused(&absent, &save("nan.safetensors", nan));
    assert!(err.contains("boxes") && err.contains("NaN"), "{err}");

    // A detector's checkpoint without a keypoint head (a Faster R-CNN's):
    // its first backbone tensor is enough to be recognised as one.
    let frcnn = tmp.join("detector.safetensors");
    dtp::models::weights::save(
        &frcnn,
        &[(
            "backbone.body.conv1.weight".into(),
            &dtp::Tensor::zeros(&[64, 3, 7, 7]),
        )],
        dtp::models::weights::SaveDtype::F32,
    )
    .unwrap();
    let input = tmp.join("image.safetensors");
    dtp::models::weights::save(
        &input,
        &[("image".into(), &image)],
        dtp::models::weights::SaveDtype::F32,
    )
    .unwrap();
    let err = refused(&frcnn, &input);
    assert!(
        err.contains("roi_heads.keypoint_head.0.weight") && err.contains("Keypoint R-CNN"),
        "{err}"
    );
}
