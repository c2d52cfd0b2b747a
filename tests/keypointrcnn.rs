//! Keypoint R-CNN's keypoint branch on the device against its CPU
//! reference, random weights and feature maps (no fixture needed): the
//! 14x14 MultiScaleRoIAlign, the eight 512-channel 3x3 convolutions, the
//! transposed convolution and the x2 upsampling, on the poisoned adapter;
//! and the decoding of the heatmaps both give.

mod common;

use common::{gpu, seed};
use dtp::models::fasterrcnn::Conv;
use dtp::models::keypointrcnn::head::{heatmaps_to_keypoints, GpuKeypointHead, KeypointHead};
use dtp::tensor::compare;
use dtp::Tensor;

/// Kaiming-scaled random weights (fan-in), so activations keep their size
/// through the eight layers; random biases.
fn random_head(s: u64) -> KeypointHead {
    let convs = (0..8)
        .map(|i| {
            let cin = if i == 0 { 256 } else { 512 };
            let a = (6.0 / (cin * 9) as f32).sqrt();
            Conv {
                weight: Tensor::random(&[512, cin, 3, 3], s + 2 * i, -a, a),
                bias: Tensor::random(&[512], s + 2 * i + 1, -0.1, 0.1),
                stride: 1,
                pad: 1,
            }
        })
        .collect();
    let a = (6.0f32 / (512.0 * 4.0)).sqrt();
    KeypointHead {
        convs,
        deconv_weight: Tensor::random(&[512, 17, 4, 4], s + 20, -a, a),
        deconv_bias: Tensor::random(&[17], s + 21, -0.1, 0.1),
    }
}

#[test]
fn device_heatmaps_and_keypoints_match_the_cpu_reference() {
    let s = seed(31);
    let head = random_head(s);
    // An image of 100 x 130 padded to 128 x 160: maps at 1/4 .. 1/32 (and
    // the pool level, which the branch does not read).
    let maps: Vec<Tensor> = [[32, 40], [16, 20], [8, 10], [4, 5], [2, 3]]
        .iter()
        .enumerate()
        .map(|(i, &[h, w])| Tensor::random(&[1, 256, h, w], s + 40 + i as u64, -1.0, 1.0))
        .collect();
    // Three boxes on levels 0, 1 and 2 (sides 30, 120, 250), one partly
    // outside the image; three is not a multiple of any workgroup.
    let boxes = Tensor::new(
        vec![3, 4],
        vec![
            10.3, 20.7, 40.3, 60.2, //
            -8.0, 5.5, 112.0, 125.5, //
            0.0, 0.0, 250.0, 251.0,
        ],
    )
    .unwrap();
    let want = head.forward_cpu(&maps, &boxes, [100, 130]).unwrap();
    let g = gpu();
    let dev = GpuKeypointHead::new(g, &head).unwrap();
    let features: Vec<_> = maps.iter().map(|m| g.upload(m).unwrap()).collect();
    let got = dev.heatmaps(g, &features, &boxes, [100, 130]).unwrap();
    assert_eq!(got.shape(), &[3, 17, 56, 56]);
    let c = compare(got.data(), want.data());
    eprintln!("heatmaps: {c}");
    assert!(c.rel_l2 < 1e-4, "heatmaps: {c}");

    let (a, b) = (
        heatmaps_to_keypoints(&got, &boxes).unwrap(),
        heatmaps_to_keypoints(&want, &boxes).unwrap(),
    );
    for (i, (pa, pb)) in a.iter().flatten().zip(b.iter().flatten()).enumerate() {
        // A peak may move to the next pixel on a near tie: one pixel of
        // the box, at most.
        assert!(
            (pa[0] - pb[0]).abs() <= 1.0 && (pa[1] - pb[1]).abs() <= 1.0,
            "keypoint {i}: {pa:?} against {pb:?}"
        );
        assert!(
            (pa[2] - pb[2]).abs() <= 1e-4 * pb[2].abs().max(1.0),
            "{pa:?} {pb:?}"
        );
    }
}
