//! `dtp infer fasterrcnn` against torchvision's fasterrcnn_resnet50_fpn with
//! random weights, using the files written by `python3
//! tools/fasterrcnn_reference.py` (skipped with a note when absent), at
//! 240x320 and at the odd 237x311 (min_size 240, max_size 400); and the
//! command's errors on bad images and checkpoints; `dtp detect` and `dtp
//! annotate` with `--detector fasterrcnn:W` on a short clip.

mod common;

use std::path::{Path, PathBuf};

use dtp::models::Weights;
use dtp::tensor::compare;
use safetensors::SafeTensors;

const CASES: [&str; 2] = ["240x320", "237x311"];

/// A one-layer YOLO cfg: its checkpoint has Darknet names, as yolov3.cfg's.
const SMALL_YOLO: &str = "[net]
channels=3
width=32
height=32

[convolutional]
batch_normalize=1
filters=18
size=3
stride=1
pad=1
activation=leaky

[yolo]
mask = 0,1,2
anchors = 10,13,  16,30,  33,23
classes=1
num=3
";

fn reference_dir() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/out/fasterrcnn");
    if CASES
        .iter()
        .all(|c| dir.join(c).join("expected.safetensors").exists())
    {
        Some(dir)
    } else {
        common::missing_fixture(&format!(
            "no torchvision reference in {}; run `python3 tools/fasterrcnn_reference.py`",
            dir.display()
        ));
        None
    }
}

/// `dtp infer fasterrcnn` at min_size 240, max_size 400: its output file.
fn infer(weights: &Path, input: &Path, out: &Path, backend: &str) {
    let o = common::dtp_output(&[
        "infer",
        "fasterrcnn",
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
        "dtp infer fasterrcnn failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn f32s(w: &Weights, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = w.tensor_any(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    (t.shape().to_vec(), t.into_data())
}

/// An int64 tensor (`labels`), which `Weights` does not convert.
fn i64s(path: &Path, name: &str) -> Vec<i64> {
    let bytes = std::fs::read(path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor(name).unwrap();
    assert_eq!(
        t.dtype(),
        safetensors::Dtype::I64,
        "{name} of {}",
        path.display()
    );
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

/// One-to-one greedy matching at IoU >= 0.98 (same label where given):
/// pairs `(ours, theirs)`.
fn match_boxes(
    ours: &[f32],
    theirs: &[f32],
    labels: Option<(&[i64], &[i64])>,
) -> Vec<(usize, usize)> {
    let mut taken = vec![false; theirs.len() / 4];
    let mut pairs = Vec::new();
    for (i, a) in ours.chunks(4).enumerate() {
        let best = theirs
            .chunks(4)
            .enumerate()
            .filter(|(j, _)| !taken[*j] && labels.is_none_or(|(la, lb)| la[i] == lb[*j]))
            .map(|(j, b)| (j, iou(a, b)))
            .filter(|&(_, v)| v >= 0.98)
            .max_by(|x, y| x.1.total_cmp(&y.1));
        if let Some((j, _)) = best {
            taken[j] = true;
            pairs.push((i, j));
        }
    }
    pairs
}

fn assert_matched(what: &str, pairs: usize, ours: usize, theirs: usize) {
    assert!(
        ours > 0 && theirs > 0,
        "{what}: no boxes (ours {ours}, torchvision {theirs})"
    );
    let (a, b) = (pairs as f64 / ours as f64, pairs as f64 / theirs as f64);
    eprintln!("{what}: {pairs} matched of {ours} ours, {theirs} torchvision's");
    assert!(
        a >= 0.98 && b >= 0.98,
        "{what}: {pairs} one-to-one matches at IoU >= 0.98 of {ours} ours and {theirs} torchvision's"
    );
}

fn check_case(dir: &Path, case: &str, out: &Path) {
    let expected_path = dir.join(case).join("expected.safetensors");
    let (got, want) = (
        Weights::open(out).unwrap(),
        Weights::open(&expected_path).unwrap(),
    );
    let mut names: Vec<String> = ["0", "1", "2", "3", "pool"]
        .iter()
        .map(|l| format!("features.{l}"))
        .collect();
    for l in 0..5 {
        names.push(format!("rpn.objectness.{l}"));
        names.push(format!("rpn.deltas.{l}"));
    }
    for n in &names {
        let ((gs, g), (ws, w)) = (f32s(&got, n), f32s(&want, n));
        assert_eq!(gs, ws, "{case} {n}: shape");
        let c = compare(&g, &w);
        eprintln!("{case} {n}: {c}");
        assert!(c.rel_l2 < 1e-3, "{case} {n}: {c}");
    }
    let (gp, wp) = (f32s(&got, "proposals").1, f32s(&want, "proposals").1);
    let pairs = match_boxes(&gp, &wp, None);
    assert_matched(
        &format!("{case} proposals"),
        pairs.len(),
        gp.len() / 4,
        wp.len() / 4,
    );

    let (gb, wb) = (f32s(&got, "boxes").1, f32s(&want, "boxes").1);
    let (gl, wl) = (i64s(out, "labels"), i64s(&expected_path, "labels"));
    let (gs, ws) = (f32s(&got, "scores").1, f32s(&want, "scores").1);
    assert_eq!(
        (gl.len(), gs.len()),
        (gb.len() / 4, gb.len() / 4),
        "{case}: D"
    );
    let pairs = match_boxes(&gb, &wb, Some((&gl, &wl)));
    assert_matched(
        &format!("{case} detections"),
        pairs.len(),
        gb.len() / 4,
        wb.len() / 4,
    );
    let worst = pairs
        .iter()
        .map(|&(i, j)| (gs[i] - ws[j]).abs())
        .fold(0.0f32, f32::max);
    eprintln!("{case} detections: worst score difference {worst:.2e}");
    assert!(
        worst <= 1e-3,
        "{case}: a matched detection's score differs by {worst}"
    );
}

#[test]
fn gpu_matches_torchvision_at_both_sizes() {
    let Some(dir) = reference_dir() else { return };
    let tmp = common::temp_dir("fasterrcnn-pytorch", "gpu");
    for case in CASES {
        let out = tmp.join(format!("{case}.safetensors"));
        let input = dir.join(case).join("input.safetensors");
        infer(&dir.join("weights.safetensors"), &input, &out, "gpu");
        check_case(&dir, case, &out);
    }
}

#[test]
fn cpu_reference_matches_torchvision() {
    let Some(dir) = reference_dir() else { return };
    let tmp = common::temp_dir("fasterrcnn-pytorch", "cpu");
    // One size: the CPU reference takes about as long as lavapipe.
    let case = CASES[1];
    let out = tmp.join(format!("{case}.safetensors"));
    let input = dir.join(case).join("input.safetensors");
    infer(&dir.join("weights.safetensors"), &input, &out, "cpu");
    check_case(&dir, case, &out);
}

/// `dtp infer fasterrcnn` that must fail: its stderr.
fn refused(weights: &Path, input: &Path) -> String {
    let out =
        std::env::temp_dir().join(format!("dtp-frcnn-bad-{}.safetensors", std::process::id()));
    let o = common::dtp_output(&[
        "infer",
        "fasterrcnn",
        "--weights",
        weights.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success(),
        "dtp infer fasterrcnn accepted bad input"
    );
    assert!(!out.exists(), "an output was written for bad input");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn write(path: &Path, tensors: &[(&str, dtp::Tensor)]) {
    let named: Vec<(String, &dtp::Tensor)> =
        tensors.iter().map(|(n, t)| (n.to_string(), t)).collect();
    dtp::models::weights::save(path, &named, dtp::models::weights::SaveDtype::F32).unwrap();
}

#[test]
fn bad_images_are_refused_naming_the_tensor() {
    let tmp = common::temp_dir("fasterrcnn-pytorch", "bad-images");
    // The image is checked before the weights are read: no checkpoint needed.
    let weights = tmp.join("absent.safetensors");
    // (file, tensor name, its shape, what the error says)
    let cases = [
        ("four-channels", "image", vec![4, 8, 8], "[4, 8, 8]"),
        ("no-pixels", "image", vec![3, 0, 8], "[3, 0, 8]"),
        ("batched", "image", vec![1, 3, 8, 8], "[1, 3, 8, 8]"),
        ("misnamed", "input", vec![3, 8, 8], "missing"),
    ];
    for (name, tensor, shape, says) in cases {
        let input = tmp.join(format!("{name}.safetensors"));
        write(&input, &[(tensor, dtp::Tensor::zeros(&shape))]);
        let err = refused(&weights, &input);
        assert!(err.contains("image") && err.contains(says), "{name}: {err}");
    }
    // NaN: the exchange reader refuses non-finite values, naming the tensor.
    let mut t = dtp::Tensor::zeros(&[3, 4, 5]);
    t.data_mut()[7] = f32::NAN;
    let input = tmp.join("nan.safetensors");
    write(&input, &[("image", t)]);
    let err = refused(&weights, &input);
    assert!(err.contains("image") && err.contains("NaN"), "nan: {err}");
}

#[test]
fn other_checkpoints_are_refused_naming_the_tensor() {
    let tmp = common::temp_dir("fasterrcnn-pytorch", "bad-weights");
    let input = tmp.join("image.safetensors");
    write(
        &input,
        &[("image", dtp::Tensor::random(&[3, 16, 16], 1, 0.0, 1.0))],
    );
    let resnet = tmp.join("resnet18.safetensors");
    dtp::models::ResNet18::random(3, 1)
        .save(&resnet, "", dtp::models::weights::SaveDtype::F32)
        .unwrap();
    let err = refused(&resnet, &input);
    assert!(
        err.contains("backbone.body.conv1.weight") && err.contains("Faster R-CNN"),
        "{err}"
    );
    let cfg = dtp::models::darknet::Cfg::parse(Path::new("small.cfg"), SMALL_YOLO).unwrap();
    let yolo = tmp.join("yolov3.safetensors");
    dtp::models::YoloV3::random(cfg, 1).save(&yolo).unwrap();
    let err = refused(&yolo, &input);
    assert!(
        err.contains("backbone.body.conv1.weight") && err.contains("Faster R-CNN"),
        "{err}"
    );

    // A torchvision file without one roi_heads tensor, and one with a tensor
    // of the wrong shape.
    let Some(dir) = reference_dir() else { return };
    let w = Weights::open(dir.join("weights.safetensors")).unwrap();
    let all: Vec<(String, dtp::Tensor)> = w
        .keys()
        .map(|k| (k.to_string(), w.tensor_any(k).unwrap()))
        .collect();
    let gone = "roi_heads.box_predictor.bbox_pred.weight";
    let kept: Vec<(&str, dtp::Tensor)> = all
        .iter()
        .filter(|(k, _)| k != gone)
        .map(|(k, t)| (k.as_str(), t.clone()))
        .collect();
    let missing = tmp.join("missing.safetensors");
    write(&missing, &kept);
    let err = refused(&missing, &input);
    assert!(err.contains(gone) && err.contains("missing"), "{err}");
    let bent = "rpn.head.cls_logits.weight";
    let mut reshaped: Vec<(&str, dtp::Tensor)> =
        all.iter().map(|(k, t)| (k.as_str(), t.clone())).collect();
    for (k, t) in reshaped.iter_mut() {
        if *k == bent {
            *t = dtp::Tensor::zeros(&[5, 256, 1, 1]);
        }
    }
    let shaped = tmp.join("shaped.safetensors");
    write(&shaped, &reshaped);
    let err = refused(&shaped, &input);
    assert!(
        err.contains(bent) && err.contains("[5, 256, 1, 1]"),
        "{err}"
    );
}

/// Five frames of the demo clip, cropped to 256x256 around pedestrians, as a
/// raw grey video.
fn crop_clip(dir: &Path) -> PathBuf {
    let clip = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo/vtest_clip.mp4");
    let mut reader = dtp::data::video::VideoReader::open(&clip).unwrap();
    let (side, x0, y0) = (256usize, 180u32, 120u32);
    let mut y4m = format!("YUV4MPEG2 W{side} H{side} F10:1 Ip A1:1 C420jpeg\n").into_bytes();
    for _ in 0..5 {
        let f = reader.next_frame().unwrap().unwrap().image;
        y4m.extend_from_slice(b"FRAME\n");
        for r in 0..side as u32 {
            for c in 0..side as u32 {
                let p = f.get_pixel(x0 + c, y0 + r).0;
                y4m.push((0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32) as u8);
            }
        }
        y4m.extend(std::iter::repeat_n(128u8, side * side / 2));
    }
    let video = dir.join("crop.y4m");
    std::fs::write(&video, y4m).unwrap();
    video
}

#[test]
fn annotate_with_fasterrcnn_writes_tracks_and_samples() {
    // The random-weight checkpoint: its person scores sit far below the
    // paper's 0.6, so --min-confidence lowers the detector's threshold.
    let Some(dir) = reference_dir() else { return };
    let weights = dir.join("weights.safetensors");
    let tmp = common::temp_dir("fasterrcnn-pytorch", "annotate");
    let video = crop_clip(&tmp);
    let spec = format!("fasterrcnn:{}", weights.display());
    let sizes = ["--min-size", "240", "--max-size", "400"];
    let run = |args: &[&str]| {
        let o = common::dtp_output(args);
        assert!(
            o.status.success(),
            "dtp {args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };
    let det = tmp.join("det.txt");
    let mut args = vec![
        "detect",
        "--video",
        video.to_str().unwrap(),
        "--detector",
        &spec,
    ];
    args.extend(sizes);
    args.extend(["--min-confidence", "0.05", "-o", det.to_str().unwrap()]);
    run(&args);
    let dets = std::fs::read_to_string(&det).unwrap();
    let frames: std::collections::BTreeSet<&str> =
        dets.lines().filter_map(|l| l.split(',').next()).collect();
    assert!(
        frames.len() >= 3,
        "too few frames with detections to test with:\n{dets}"
    );

    // annotate with the detector, and with its detections replayed: the
    // same tracks; the samples file is written beside them.
    let annotate = |detector: &str, out: &Path, samples: Option<&Path>| {
        let mut args = vec![
            "annotate",
            "--video",
            video.to_str().unwrap(),
            "--detector",
            detector,
            "--min-confidence",
            "0.05",
            "--min-steps",
            "1",
            "--n-init",
            "1",
            "-o",
            out.to_str().unwrap(),
        ];
        if detector.starts_with("fasterrcnn:") {
            args.extend(sizes);
        }
        if let Some(s) = samples {
            args.extend(["--samples", s.to_str().unwrap()]);
        }
        run(&args);
    };
    let (a, b, samples) = (
        tmp.join("fasterrcnn.txt"),
        tmp.join("replayed.txt"),
        tmp.join("samples.csv"),
    );
    annotate(&spec, &a, Some(&samples));
    annotate(&format!("file:{}", det.display()), &b, None);
    let tracks = std::fs::read_to_string(&a).unwrap();
    assert!(!tracks.is_empty(), "no tracks from\n{dets}");
    assert_eq!(tracks, std::fs::read_to_string(&b).unwrap());
    let csv = std::fs::read_to_string(&samples).unwrap();
    assert!(csv.lines().next().is_some_and(|h| h.contains(',')), "{csv}");

    // The resize options belong to Faster R-CNN.
    let mut args = vec!["annotate", "--video", video.to_str().unwrap(), "-o"];
    args.push(a.to_str().unwrap());
    args.extend(["--min-size", "240"]);
    let o = common::dtp_output(&args);
    let err = common::stderr_failed(&o);
    assert!(
        err.contains("--min-size") && err.contains("builtin"),
        "{err}"
    );
    std::fs::remove_dir_all(&tmp).ok();
}
