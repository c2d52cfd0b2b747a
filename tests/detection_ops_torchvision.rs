//! The detection ops' CPU references (and kernels) against torchvision,
//! on the cases `python3 tools/detection_ops_reference.py` writes into
//! tools/out/detection_ops/ (`DTP_DETECTION_OPS_DIR` names another folder,
//! for a run with `--out`). Skipped with a note when absent.

mod common;

use std::path::PathBuf;

use common::gpu;
use dtp::models::Weights;
use dtp::ops::detect::boxes::{
    anchors, decode_boxes, decode_boxes_ref, remove_small_boxes, AnchorSpec, BoxCoder, DeltaLayout,
};
use dtp::ops::detect::nms::{batched_nms, batched_nms_gpu, batched_nms_per_category, nms, nms_gpu};
use dtp::ops::detect::roi_align::{
    multiscale_roi_align, multiscale_roi_align_ref, roi_align, roi_align_ref, RoiAlign, RoiLayout,
};
use dtp::Tensor;

/// `common::assert_close`, printing the figures (`--nocapture` shows them).
fn assert_close(what: &str, actual: &[f32], reference: &[f32], tol: f64) {
    eprintln!("{what}: {}", dtp::tensor::compare(actual, reference));
    common::assert_close(what, actual, reference, tol);
}

fn case(name: &str) -> Option<Weights> {
    let dir = std::env::var_os("DTP_DETECTION_OPS_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tools/out/detection_ops")
        });
    let path = dir.join(format!("{name}.safetensors"));
    if path.exists() {
        Some(Weights::open(&path).unwrap())
    } else {
        common::missing_fixture(&format!(
            "no torchvision reference {}; run `python3 tools/detection_ops_reference.py`",
            path.display()
        ));
        None
    }
}

fn get(w: &Weights, name: &str) -> Tensor {
    w.tensor_any(name).unwrap()
}

/// Indices stored as f32.
fn indices(t: &Tensor) -> Vec<usize> {
    t.data().iter().map(|&v| v as usize).collect()
}

fn hw(t: &Tensor) -> [usize; 2] {
    [t.data()[0] as usize, t.data()[1] as usize]
}

#[test]
fn anchors_equal_torchvisions() {
    let Some(w) = case("anchors") else { return };
    let fh = get(&w, "feature_hw");
    let sizes: Vec<[usize; 2]> = fh
        .data()
        .chunks(2)
        .map(|p| [p[0] as usize, p[1] as usize])
        .collect();
    let levels = anchors(&AnchorSpec::fasterrcnn(), hw(&get(&w, "image_hw")), &sizes).unwrap();
    let ours: Vec<f32> = levels.iter().flat_map(|l| l.data().to_vec()).collect();
    let want = get(&w, "anchors");
    assert_eq!(ours.len(), want.len());
    if let Some(i) = ours.iter().zip(want.data()).position(|(a, b)| a != b) {
        panic!(
            "anchor {} coordinate {}: {} against torchvision {}",
            i / 4,
            i % 4,
            ours[i],
            want.data()[i]
        );
    }
}

#[test]
fn decode_matches_torchvision_on_cpu_and_gpu() {
    let Some(w) = case("decode") else { return };
    let boxes = get(&w, "boxes");
    let clip = hw(&get(&w, "clip_hw"));
    let g = gpu();
    for (deltas, coder, name) in [
        ("deltas", BoxCoder::roi_heads(), "roi_heads"),
        ("rpn_deltas", BoxCoder::rpn(), "rpn"),
    ] {
        let d = get(&w, deltas);
        let layout = DeltaLayout::Rows {
            classes: d.shape()[1] / 4,
        };
        for (c, key) in [
            (None, name.to_string()),
            (Some(clip), format!("{name}_clipped")),
        ] {
            let want = get(&w, &key);
            let cpu = decode_boxes_ref(&d, &boxes, layout, &coder, c).unwrap();
            assert_close(&format!("{key} (CPU)"), cpu.data(), want.data(), 1e-6);
            let mut pass = g.pass();
            let (dd, bb) = (g.upload(&d).unwrap(), g.upload(&boxes).unwrap());
            let out = decode_boxes(&mut pass, &dd, &bb, layout, &coder, c).unwrap();
            let got = pass.finish(&[&out]).unwrap().remove(0);
            assert_close(&format!("{key} (GPU)"), got.data(), want.data(), 1e-5);
        }
    }
}

#[test]
fn conv_head_decode_is_the_rpns_flattening() {
    let Some(w) = case("decode") else { return };
    let head = get(&w, "head");
    let anchors = get(&w, "head_anchors");
    let want = get(&w, "head_decoded");
    let [_, c, h, wd] = head.shape() else {
        panic!("head {:?}", head.shape())
    };
    let layout = DeltaLayout::ConvHead {
        anchors: c / 4,
        h: *h,
        w: *wd,
    };
    let coder = BoxCoder::rpn();
    let cpu = decode_boxes_ref(&head, &anchors, layout, &coder, None).unwrap();
    assert_close("conv head (CPU)", cpu.data(), want.data(), 1e-6);
    let g = gpu();
    let mut pass = g.pass();
    let (d, b) = (g.upload(&head).unwrap(), g.upload(&anchors).unwrap());
    let out = decode_boxes(&mut pass, &d, &b, layout, &coder, None).unwrap();
    let got = pass.finish(&[&out]).unwrap().remove(0);
    assert_close("conv head (GPU)", got.data(), want.data(), 1e-5);
}

#[test]
fn remove_small_boxes_equals_torchvisions() {
    let Some(w) = case("remove_small") else {
        return;
    };
    let keep = remove_small_boxes(&get(&w, "boxes"), 1e-2).unwrap();
    let want = indices(&get(&w, "keep"));
    assert!(!want.is_empty() && want.len() < 500);
    assert_eq!(keep, want);
}

#[test]
fn nms_keeps_torchvisions_indices() {
    let Some(w) = case("nms") else { return };
    let g = gpu();
    for name in ["nms_a", "nms_b"] {
        let boxes = get(&w, &format!("{name}.boxes"));
        let scores = get(&w, &format!("{name}.scores"));
        let thr = get(&w, &format!("{name}.iou")).data()[0];
        let want = indices(&get(&w, &format!("{name}.keep")));
        eprintln!(
            "{name}: {} boxes, {} kept at {thr}",
            boxes.shape()[0],
            want.len()
        );
        assert_eq!(
            nms(&boxes, scores.data(), thr).unwrap(),
            want,
            "{name} (CPU)"
        );
        assert_eq!(
            nms_gpu(g, &boxes, scores.data(), thr).unwrap(),
            want,
            "{name} (GPU)"
        );
    }
    for name in ["batched_small", "batched_large"] {
        let boxes = get(&w, &format!("{name}.boxes"));
        let scores = get(&w, &format!("{name}.scores"));
        let idxs = indices(&get(&w, &format!("{name}.idxs")));
        let want = indices(&get(&w, &format!("{name}.keep")));
        let s = scores.data();
        if name == "batched_small" {
            // torchvision took the coordinate trick here: equal indices.
            assert_eq!(
                batched_nms(&boxes, s, &idxs, 0.5).unwrap(),
                want,
                "{name} (CPU)"
            );
            assert_eq!(
                batched_nms_gpu(g, &boxes, s, &idxs, 0.5).unwrap(),
                want,
                "{name} (GPU)"
            );
        } else {
            // And its per-category loop here.
            assert_eq!(
                batched_nms_per_category(&boxes, s, &idxs, 0.5).unwrap(),
                want,
                "{name}"
            );
            // The trick keeps the same boxes up to the offset's rounding.
            let trick = batched_nms_gpu(g, &boxes, s, &idxs, 0.5).unwrap();
            let same = trick.iter().filter(|i| want.contains(i)).count();
            eprintln!(
                "{name}: torchvision keeps {}, the trick {} ({same} shared)",
                want.len(),
                trick.len()
            );
            assert!(
                same * 100 >= want.len() * 99,
                "{name}: trick keeps {same} of {}",
                want.len()
            );
        }
    }
}

#[test]
fn roi_align_matches_torchvision_on_cpu_and_gpu() {
    let Some(w) = case("roi_align") else { return };
    let feature = get(&w, "feature");
    let boxes = get(&w, "boxes");
    let g = gpu();
    for (cfg, key) in [
        (RoiAlign::fasterrcnn(), "out_7_2"),
        (
            RoiAlign {
                output: 5,
                sampling_ratio: 0,
                aligned: true,
            },
            "out_5_0_aligned",
        ),
    ] {
        let want = get(&w, key);
        let cpu = roi_align_ref(&feature, &boxes, 0.25, &cfg).unwrap();
        assert_eq!(cpu.shape(), want.shape());
        assert_close(&format!("{key} (CPU)"), cpu.data(), want.data(), 1e-6);
        let mut pass = g.pass();
        let f = g.upload(&feature).unwrap();
        let out = roi_align(&mut pass, &f, &boxes, 0.25, &cfg).unwrap();
        let got = pass.finish(&[&out]).unwrap().remove(0);
        assert_close(&format!("{key} (GPU)"), got.data(), want.data(), 1e-5);
    }
}

#[test]
fn multiscale_roi_align_matches_torchvision_on_cpu_and_gpu() {
    let Some(w) = case("multiscale") else { return };
    let maps: Vec<Tensor> = (0..4).map(|i| get(&w, &format!("features.{i}"))).collect();
    let boxes = get(&w, "boxes");
    let image = hw(&get(&w, "image_hw"));
    let want = get(&w, "out");
    let cfg = RoiAlign::fasterrcnn();
    let refs: Vec<&Tensor> = maps.iter().collect();
    let cpu = multiscale_roi_align_ref(&refs, &boxes, image, &cfg).unwrap();
    assert_eq!(cpu.shape(), want.shape());
    assert_close("multiscale (CPU)", cpu.data(), want.data(), 1e-6);
    let g = gpu();
    let dev: Vec<_> = maps.iter().map(|m| g.upload(m).unwrap()).collect();
    let dev: Vec<_> = dev.iter().collect();
    let mut pass = g.pass();
    let layout = RoiLayout::BoxMajor;
    let out = multiscale_roi_align(&mut pass, &dev, &boxes, image, &cfg, layout).unwrap();
    let got = pass.finish(&[&out]).unwrap().remove(0);
    assert_close("multiscale (GPU)", got.data(), want.data(), 1e-5);
}
