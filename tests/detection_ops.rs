//! The detection ops' kernels (box decoding, the NMS mask, RoIAlign)
//! against their CPU references on random inputs with awkward sizes, on
//! outputs poisoned with NaN. NMS indices must be equal, not close.

mod common;

use common::{gpu, seed};
use dtp::ops::detect::boxes::{
    anchors, decode_boxes, decode_boxes_ref, AnchorSpec, BoxCoder, DeltaLayout,
};
use dtp::ops::detect::nms::{
    batched_nms, batched_nms_gpu, mask_words, nms, nms_gpu, nms_mask, nms_mask_ref, order_by_score,
};
use dtp::ops::detect::roi_align::{
    level_scales, multiscale_roi_align, multiscale_roi_align_ref, roi_align, roi_align_ref,
    LevelMapper, RoiAlign, RoiLayout,
};
use dtp::ops::nn::matmul::transpose;
use dtp::Tensor;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const TOL: f64 = 1e-4;

/// `common::assert_close`, printing the figures (`--nocapture` shows them).
fn assert_close(what: &str, actual: &[f32], reference: &[f32], tol: f64) {
    eprintln!("{what}: {}", dtp::tensor::compare(actual, reference));
    common::assert_close(what, actual, reference, tol);
}

/// `n` boxes with corners in `[lo, hi)` and sides of `min_side..max_side`.
fn random_boxes(rng: &mut ChaCha8Rng, n: usize, lo: f32, hi: f32, sides: (f32, f32)) -> Tensor {
    let mut data = Vec::with_capacity(n * 4);
    for _ in 0..n {
        let (x, y) = (rng.gen_range(lo..hi), rng.gen_range(lo..hi));
        let (w, h) = (
            rng.gen_range(sides.0..sides.1),
            rng.gen_range(sides.0..sides.1),
        );
        data.extend_from_slice(&[x, y, x + w, y + h]);
    }
    Tensor::new(vec![n, 4], data).unwrap()
}

#[test]
fn box_decode_rows_matches_reference() {
    let s = seed(1);
    let mut rng = ChaCha8Rng::seed_from_u64(s);
    // 203 boxes x 91 classes, as the RoI heads decode them; some dw, dh past
    // the clamp, boxes partly outside the 237 x 311 image.
    let (n, classes) = (203, 91);
    let boxes = random_boxes(&mut rng, n, -20.0, 300.0, (1.0, 150.0));
    let mut deltas = Tensor::random(&[n, 4 * classes], s ^ 7, -3.0, 3.0);
    for (i, v) in deltas.data_mut().iter_mut().enumerate() {
        if i % 4 >= 2 && i % 13 == 0 {
            *v = 30.0;
        }
    }
    let layout = DeltaLayout::Rows { classes };
    let g = gpu();
    for (coder, clip) in [
        (BoxCoder::roi_heads(), Some([237, 311])),
        (BoxCoder::rpn(), None),
    ] {
        let want = decode_boxes_ref(&deltas, &boxes, layout, &coder, clip).unwrap();
        let mut pass = g.pass();
        let (d, b) = (g.upload(&deltas).unwrap(), g.upload(&boxes).unwrap());
        let out = decode_boxes(&mut pass, &d, &b, layout, &coder, clip).unwrap();
        let got = pass.finish(&[&out]).unwrap().remove(0);
        assert_eq!(got.shape(), &[n, 4 * classes]);
        assert_close(
            &format!("decode {coder:?} clip {clip:?}"),
            got.data(),
            want.data(),
            TOL,
        );
        if clip.is_some() {
            assert!(got.data().iter().all(|v| (0.0..=311.0).contains(v)));
        }
    }
}

#[test]
fn box_decode_of_a_conv_head_matches_reference() {
    let s = seed(2);
    // An RPN head's bbox_pred [1, A * 4, H, W] against that level's anchors.
    let (a, h, w) = (3, 13, 17);
    let level = anchors(&AnchorSpec::fasterrcnn(), [104, 136], &[[h, w]; 5])
        .unwrap()
        .remove(0);
    assert_eq!(level.shape(), &[h * w * a, 4]);
    let deltas = Tensor::random(&[1, a * 4, h, w], s, -1.0, 1.0);
    let layout = DeltaLayout::ConvHead { anchors: a, h, w };
    let coder = BoxCoder::rpn();
    let want = decode_boxes_ref(&deltas, &level, layout, &coder, Some([100, 131])).unwrap();
    let g = gpu();
    let mut pass = g.pass();
    let (d, b) = (g.upload(&deltas).unwrap(), g.upload(&level).unwrap());
    let out = decode_boxes(&mut pass, &d, &b, layout, &coder, Some([100, 131])).unwrap();
    let got = pass.finish(&[&out]).unwrap().remove(0);
    assert_close("decode conv head", got.data(), want.data(), TOL);
}

/// `n` boxes, half spread out, half jittered around 20 centres, so that
/// many pairs overlap above 0.7 and many below.
fn clustered_boxes(rng: &mut ChaCha8Rng, n: usize) -> Tensor {
    let spread = random_boxes(rng, n / 2, 0.0, 400.0, (5.0, 120.0));
    let centres: Vec<[f32; 4]> = (0..20)
        .map(|_| {
            let (x, y) = (rng.gen_range(0.0..400.0), rng.gen_range(0.0..400.0));
            [x, y, rng.gen_range(20.0..80.0), rng.gen_range(20.0..80.0)]
        })
        .collect();
    let mut data = spread.into_data();
    for _ in n / 2..n {
        let [x, y, w, h] = centres[rng.gen_range(0..centres.len())];
        let j = |rng: &mut ChaCha8Rng| rng.gen_range(-6.0..6.0);
        let (x1, y1) = (x + j(rng), y + j(rng));
        data.extend_from_slice(&[x1, y1, x1 + w + j(rng), y1 + h + j(rng)]);
    }
    Tensor::new(vec![n, 4], data).unwrap()
}

/// Scores with many ties: multiples of 1/16.
fn tied_scores(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.gen_range(0..16) as f32 / 16.0).collect()
}

#[test]
fn nms_mask_and_kept_indices_equal_the_reference() {
    let s = seed(3);
    let mut rng = ChaCha8Rng::seed_from_u64(s);
    let g = gpu();
    // Not multiples of 32 or 64; dense enough for many suppressions.
    for (n, thr) in [(1, 0.5), (45, 0.5), (777, 0.7), (1301, 0.5)] {
        let boxes = clustered_boxes(&mut rng, n);
        let scores = tied_scores(&mut rng, n);
        let order = order_by_score(&scores);
        let sorted: Vec<f32> = order
            .iter()
            .flat_map(|&i| boxes.data()[i * 4..i * 4 + 4].to_vec())
            .collect();
        let sorted = Tensor::new(vec![n, 4], sorted).unwrap();
        let mut pass = g.pass();
        let mask = nms_mask(&mut pass, &g.upload(&sorted).unwrap(), thr).unwrap();
        let mask = pass.finish(&[&mask]).unwrap().remove(0);
        assert_eq!(mask.shape(), &[n, mask_words(n)]);
        let bits: Vec<u32> = mask.data().iter().map(|v| v.to_bits()).collect();
        let want = nms_mask_ref(&sorted, thr);
        if let Some(i) = bits.iter().zip(&want).position(|(a, b)| a != b) {
            panic!(
                "n {n}: mask word {i} (row {}, word {}) is {:#x}, reference {:#x}",
                i / mask_words(n),
                i % mask_words(n),
                bits[i],
                want[i]
            );
        }
        let keep = nms(&boxes, &scores, thr).unwrap();
        assert_eq!(nms_gpu(g, &boxes, &scores, thr).unwrap(), keep, "n {n}");
        if n > 100 {
            assert!(
                keep.len() < n * 9 / 10,
                "n {n}: only {} suppressed",
                n - keep.len()
            );
        }
        let idxs: Vec<usize> = (0..n).map(|_| rng.gen_range(0..5)).collect();
        assert_eq!(
            batched_nms_gpu(g, &boxes, &scores, &idxs, thr).unwrap(),
            batched_nms(&boxes, &scores, &idxs, thr).unwrap(),
            "batched, n {n}"
        );
    }
}

#[test]
fn nms_at_the_threshold_and_with_ties() {
    // Integer boxes whose IoUs are exact: a 4x4 box with its left half
    // (IoU 8 / 16 = 0.5) and its left quarter (4 / 16 = 0.25), repeated
    // apart, with scores that tie across and within groups.
    let g = gpu();
    let mut rows = Vec::new();
    let mut scores = Vec::new();
    for k in 0..40 {
        let o = 10.0 * k as f32;
        rows.extend_from_slice(&[o, 0.0, o + 4.0, 4.0]);
        rows.extend_from_slice(&[o, 0.0, o + 2.0, 4.0]);
        rows.extend_from_slice(&[o, 0.0, o + 1.0, 4.0]);
        let t = (k % 3) as f32 / 4.0;
        scores.extend_from_slice(&[t, t, 1.0 - t]);
    }
    let boxes = Tensor::new(vec![rows.len() / 4, 4], rows).unwrap();
    for thr in [0.5, 0.25, 0.2499, 0.4999] {
        let want = nms(&boxes, &scores, thr).unwrap();
        assert_eq!(nms_gpu(g, &boxes, &scores, thr).unwrap(), want, "thr {thr}");
    }
    // At 0.5 the half stays beside the whole box; just below, it goes.
    let b = Tensor::new(vec![2, 4], vec![0.0, 0.0, 4.0, 4.0, 0.0, 0.0, 2.0, 4.0]).unwrap();
    assert_eq!(nms_gpu(g, &b, &[0.3, 0.3], 0.5).unwrap(), vec![0, 1]);
    assert_eq!(nms_gpu(g, &b, &[0.3, 0.3], 0.4999).unwrap(), vec![0]);
    assert_eq!(nms_gpu(g, &b, &[0.3, 0.4], 0.4999).unwrap(), vec![1]);
}

/// A feature map and boxes over an image `scale` times its size, some
/// partly or wholly outside it, some smaller than a map pixel.
fn roi_case(
    rng: &mut ChaCha8Rng,
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    scale: f32,
) -> (Tensor, Tensor) {
    let feature = Tensor::random(&[c, h, w], rng.gen(), -1.0, 1.0);
    let (ih, iw) = (h as f32 / scale, w as f32 / scale);
    let mut data = Vec::new();
    for i in 0..k {
        let side = if i % 5 == 0 {
            0.5 / scale
        } else {
            rng.gen_range(1.0..iw)
        };
        let x = rng.gen_range(-0.3 * iw..1.1 * iw);
        let y = rng.gen_range(-0.3 * ih..1.1 * ih);
        data.extend_from_slice(&[x, y, x + side, y + side * rng.gen_range(0.3..2.0)]);
    }
    (feature, Tensor::new(vec![k, 4], data).unwrap())
}

#[test]
fn roi_align_matches_reference() {
    let s = seed(4);
    let mut rng = ChaCha8Rng::seed_from_u64(s);
    let g = gpu();
    // 37 channels: two whole blocks of 16 and a partial one.
    let (feature, boxes) = roi_case(&mut rng, 37, 23, 29, 37, 0.25);
    for cfg in [
        RoiAlign::fasterrcnn(),
        RoiAlign::keypointrcnn(),
        RoiAlign {
            output: 5,
            sampling_ratio: 0,
            aligned: true,
        },
    ] {
        let want = roi_align_ref(&feature, &boxes, 0.25, &cfg).unwrap();
        let mut pass = g.pass();
        let f = g.upload(&feature).unwrap();
        let out = roi_align(&mut pass, &f, &boxes, 0.25, &cfg).unwrap();
        let got = pass.finish(&[&out]).unwrap().remove(0);
        assert_eq!(got.shape(), want.shape());
        assert_close(&format!("roi_align {cfg:?}"), got.data(), want.data(), TOL);
    }
}

#[test]
fn multiscale_roi_align_matches_reference() {
    let s = seed(5);
    let mut rng = ChaCha8Rng::seed_from_u64(s);
    let g = gpu();
    // A 100 x 130 image padded to 128 x 160: maps at 1/4 .. 1/32.
    let c = 3;
    let maps: Vec<Tensor> = [[32, 40], [16, 20], [8, 10], [4, 5]]
        .iter()
        .map(|&[h, w]| Tensor::random(&[1, c, h, w], rng.gen(), -1.0, 1.0))
        .collect();
    let k = 61;
    let mut data = Vec::new();
    for i in 0..k {
        // Sides from 4 to 600 pixels, so that every level gets boxes.
        let side = 4.0 * 150f32.powf(i as f32 / (k - 1) as f32);
        let (x, y) = (rng.gen_range(-10.0..120.0), rng.gen_range(-10.0..90.0));
        data.extend_from_slice(&[x, y, x + side, y + side * rng.gen_range(0.7..1.4)]);
    }
    let boxes = Tensor::new(vec![k, 4], data).unwrap();
    let shapes: Vec<&[usize]> = maps.iter().map(|m| m.shape()).collect();
    let mapper = LevelMapper::from_scales(&level_scales(&shapes, [100, 130]).unwrap()).unwrap();
    let levels = mapper.levels(&boxes).unwrap();
    for l in 0..4 {
        assert!(levels.contains(&l), "no box on level {l}: {levels:?}");
    }
    let refs: Vec<&Tensor> = maps.iter().collect();
    let dev: Vec<_> = maps.iter().map(|m| g.upload(m).unwrap()).collect();
    let dev_refs: Vec<_> = dev.iter().collect();
    let hw = [100, 130];
    // Keypoint R-CNN's 14 x 14, box-major as its head takes it.
    let cfg = RoiAlign::keypointrcnn();
    let want = multiscale_roi_align_ref(&refs, &boxes, hw, &cfg).unwrap();
    let mut pass = g.pass();
    let out = multiscale_roi_align(&mut pass, &dev_refs, &boxes, hw, &cfg, RoiLayout::BoxMajor);
    let got = pass.finish(&[&out.unwrap()]).unwrap().remove(0);
    assert_eq!(got.shape(), &[k, c, 14, 14]);
    assert_close("multiscale_roi_align 14x14", got.data(), want.data(), TOL);

    let cfg = RoiAlign::fasterrcnn();
    let want = multiscale_roi_align_ref(&refs, &boxes, [100, 130], &cfg).unwrap();
    let mut pass = g.pass();
    let out = multiscale_roi_align(&mut pass, &dev_refs, &boxes, hw, &cfg, RoiLayout::BoxMajor);
    let columns = multiscale_roi_align(
        &mut pass,
        &dev_refs,
        &boxes,
        hw,
        &cfg,
        RoiLayout::ChannelMajor,
    );
    let got = pass.finish(&[&out.unwrap(), &columns.unwrap()]).unwrap();
    assert_eq!(got[0].shape(), &[k, c, 7, 7]);
    assert_close("multiscale_roi_align", got[0].data(), want.data(), TOL);
    // Channel-major: box i is column i of [C * 49, K], every entry written
    // over the NaN-poisoned output.
    assert_eq!(got[1].shape(), &[1, c * 49, k, 1]);
    let rows = transpose(&got[1].clone().reshape(&[c * 49, k]).unwrap()).unwrap();
    assert_close(
        "multiscale_roi_align, channel-major",
        rows.data(),
        want.data(),
        TOL,
    );
}

#[test]
fn no_boxes_give_empty_results() {
    let g = gpu();
    let none = Tensor::zeros(&[0, 4]);
    assert!(nms_gpu(g, &none, &[], 0.5).unwrap().is_empty());
    assert!(batched_nms_gpu(g, &none, &[], &[], 0.5).unwrap().is_empty());
    let f = g.upload(&Tensor::zeros(&[3, 4, 4])).unwrap();
    let mut pass = g.pass();
    let cfg = RoiAlign::fasterrcnn();
    let pooled =
        multiscale_roi_align(&mut pass, &[&f], &none, [16, 16], &cfg, RoiLayout::BoxMajor).unwrap();
    let d = g.upload(&Tensor::zeros(&[0, 8])).unwrap();
    let b = g.upload(&none).unwrap();
    let layout = DeltaLayout::Rows { classes: 2 };
    let decoded = decode_boxes(&mut pass, &d, &b, layout, &BoxCoder::roi_heads(), None).unwrap();
    let out = pass.finish(&[&pooled, &decoded]).unwrap();
    assert_eq!(out[0].shape(), &[0, 3, 7, 7]);
    assert_eq!(out[1].shape(), &[0, 8]);
}

#[test]
fn bad_shapes_are_errors() {
    let g = gpu();
    let mut pass = g.pass();
    let f = g.upload(&Tensor::zeros(&[2, 3, 4, 4])).unwrap();
    let b = Tensor::zeros(&[1, 4]);
    assert!(roi_align(&mut pass, &f, &b, 1.0, &RoiAlign::fasterrcnn()).is_err());
    let f = g.upload(&Tensor::zeros(&[3, 4, 4])).unwrap();
    let nan = Tensor::new(vec![1, 4], vec![0.0, f32::NAN, 1.0, 1.0]).unwrap();
    assert!(roi_align(&mut pass, &f, &nan, 1.0, &RoiAlign::fasterrcnn()).is_err());
    let d = g.upload(&Tensor::zeros(&[2, 8])).unwrap();
    let bx = g.upload(&Tensor::zeros(&[3, 4])).unwrap();
    let layout = DeltaLayout::Rows { classes: 2 };
    assert!(decode_boxes(&mut pass, &d, &bx, layout, &BoxCoder::rpn(), None).is_err());
}
