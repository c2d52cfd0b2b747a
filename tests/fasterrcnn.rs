//! Faster R-CNN's device stages against their CPU references at an odd
//! input size (75 x 99, not padded to 32: the FPN's nearest upsampling then
//! goes 3 -> 5 -> 10 -> 19 rows), on the poisoned test adapter, with the
//! torchvision-named weights of tools/fasterrcnn_reference.py (skipped with a
//! note when absent); and the command's transform sizes.

mod common;

use std::path::Path;

use dtp::models::fasterrcnn::backbone::GpuBackbone;
use dtp::models::fasterrcnn::fpn::GpuFpn;
use dtp::models::fasterrcnn::rpn::GpuRpnHead;
use dtp::models::fasterrcnn::transform::Transform;
use dtp::models::fasterrcnn::FasterRcnn;
use dtp::Tensor;

fn weights() -> Option<FasterRcnn> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/out/fasterrcnn/weights.safetensors");
    if p.exists() {
        Some(FasterRcnn::load(&p).unwrap())
    } else {
        common::missing_fixture(&format!(
            "no Faster R-CNN weights at {}; run `python3 tools/fasterrcnn_reference.py`",
            p.display()
        ));
        None
    }
}

#[test]
fn backbone_fpn_and_rpn_head_match_the_cpu_reference_at_an_odd_size() {
    let Some(model) = weights() else { return };
    let gpu = common::gpu();
    let x = Tensor::random(&[1, 3, 75, 99], common::seed(13), -2.0, 2.0);

    let body = model.backbone.forward_cpu(&x).unwrap();
    let features = model.fpn.forward_cpu(&body).unwrap();
    let head = model.rpn.forward_cpu(&features).unwrap();
    let shapes: Vec<[usize; 2]> = features
        .iter()
        .map(|f| [f.shape()[2], f.shape()[3]])
        .collect();
    assert_eq!(shapes, [[19, 25], [10, 13], [5, 7], [3, 4], [2, 2]]);

    let (b, f, r) = (
        GpuBackbone::new(gpu, &model.backbone).unwrap(),
        GpuFpn::new(gpu, &model.fpn).unwrap(),
        GpuRpnHead::new(gpu, &model.rpn).unwrap(),
    );
    let gx = gpu.upload(&x).unwrap();
    let mut pass = gpu.pass();
    let gbody = b.record(&mut pass, &gx).unwrap();
    let gfeat = f.record(&mut pass, &gbody).unwrap();
    let ghead = r.record(&mut pass, &gfeat).unwrap();
    let mut wanted: Vec<&dtp::engine::GpuTensor> = gbody.iter().chain(&gfeat).collect();
    for (o, d) in &ghead {
        wanted.push(o);
        wanted.push(d);
    }
    let got = pass.finish(&wanted).unwrap();
    let mut reference: Vec<(String, &Tensor)> = Vec::new();
    for (i, t) in body.iter().enumerate() {
        reference.push((format!("layer{}", i + 1), t));
    }
    for (i, t) in features.iter().enumerate() {
        reference.push((format!("fpn {i}"), t));
    }
    for (i, (o, d)) in head.iter().enumerate() {
        reference.push((format!("objectness {i}"), o));
        reference.push((format!("deltas {i}"), d));
    }
    for ((name, want), got) in reference.iter().zip(&got) {
        assert_eq!(got.shape(), want.shape(), "{name}");
        common::assert_close(name, got.data(), want.data(), 1e-4);
    }
}

#[test]
fn resized_sizes_follow_torchvision() {
    // Sizes torchvision's _resize_image_and_masks gives (checked with 0.29):
    // scale = min(800 / short, 1333 / long) in f64, sides floored (in f32,
    // 480 x 640 would give 799 rows).
    let t = Transform::default();
    assert_eq!(t.resized_size(720, 1280), [749, 1333]);
    assert_eq!(t.resized_size(480, 640), [800, 1066]);
    assert_eq!(t.resized_size(800, 1333), [800, 1333]);
    let small = Transform {
        min_size: 240,
        max_size: 400,
    };
    assert_eq!(small.resized_size(237, 311), [240, 314]);
    assert_eq!(small.resized_size(100, 1000), [40, 400]);
    // Padding to a multiple of 32, normalised with the ImageNet statistics.
    let image = Tensor::from_fn(&[3, 237, 311], |i| (i % 7) as f32 / 7.0);
    let p = small.prepare(&image).unwrap();
    assert_eq!(p.tensor.shape(), &[1, 3, 256, 320]);
    assert_eq!((p.original, p.resized), ([237, 311], [240, 314]));
    let plane = 256 * 320;
    assert_eq!(p.tensor.data()[plane - 1], 0.0, "the padding is zero");
    assert!(
        p.tensor.data()[..plane].iter().any(|&v| v < -2.0),
        "(0 - 0.485) / 0.229"
    );
}
