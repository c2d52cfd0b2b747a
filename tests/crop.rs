//! Flow crops into the device ring and stack assembly against the CPU reference.

mod common;

use common::{assert_close, gpu, seed};
use dtp::ops::image::crop::{crop_flow_ref, crop_region, stack_ref, CropJob, FlowRing, CLIP};
use dtp::Tensor;

#[test]
fn regions_follow_the_spec() {
    // floor/ceil, clamped to the image.
    assert_eq!(
        crop_region([10.2, 5.7, 20.1, 30.0], 100, 50),
        Some([10, 5, 21, 30])
    );
    assert_eq!(
        crop_region([-5.0, -3.5, 4.2, 60.0], 100, 50),
        Some([0, 0, 5, 50])
    );
    // Wholly outside, inverted, degenerate or NaN: no crop.
    assert_eq!(crop_region([120.0, 10.0, 130.0, 20.0], 100, 50), None);
    assert_eq!(crop_region([-30.0, 10.0, -1.0, 20.0], 100, 50), None);
    assert_eq!(crop_region([10.0, 10.0, 10.0, 20.0], 100, 50), None);
    assert_eq!(crop_region([20.0, 10.0, 10.0, 20.0], 100, 50), None);
    assert_eq!(crop_region([f32::NAN, 10.0, 20.0, 20.0], 100, 50), None);
    // A sub-pixel box still covers one pixel.
    assert_eq!(
        crop_region([3.2, 4.1, 3.4, 4.3], 100, 50),
        Some([3, 4, 4, 5])
    );
}

#[test]
fn crops_and_stacks_match_reference() {
    let gpu = gpu();
    let (h, w) = (37, 53);
    let size = 29; // not a multiple of the workgroup, smaller and larger than the boxes
    let slots = 4;
    let m = 3;
    let boxes = [
        [3.3, 2.5, 20.7, 30.1],
        [-4.0, 10.0, 12.0, 45.0], // partly outside
        [50.2, 35.5, 51.0, 36.2], // one pixel at the corner
        [0.0, 0.0, 53.0, 37.0],   // the whole image
        [10.0, 20.0, 52.5, 23.0], // wide and flat
    ];
    let ring = FlowRing::new(gpu, boxes.len(), slots, size).unwrap();
    // Five frames of flow: slots wrap around (frame f goes to slot f % 4).
    let mut crops_cpu: Vec<Vec<Tensor>> = vec![Vec::new(); boxes.len()];
    for frame in 0..5 {
        let flow = Tensor::random(&[2, h, w], seed(frame), -80.0, 80.0);
        let gflow = gpu.upload(&flow).unwrap();
        let jobs: Vec<CropJob> = boxes
            .iter()
            .enumerate()
            .map(|(row, b)| CropJob {
                row,
                slot: frame as usize % slots,
                region: crop_region(*b, w, h).unwrap(),
            })
            .collect();
        let mut pass = gpu.pass();
        ring.record_crops(&mut pass, &gflow, &jobs).unwrap();
        pass.submit().unwrap();
        for j in &jobs {
            crops_cpu[j.row].push(crop_flow_ref(&flow, j.region, size, CLIP).unwrap());
        }
    }
    // Stacks of the last 3 flows; newest in slot 4 % 4 = 0, so the stack wraps.
    let stacks: Vec<(usize, usize)> = (0..boxes.len()).map(|r| (r, 0)).collect();
    let mut pass = gpu.pass();
    let batch = ring.record_stacks(&mut pass, &stacks, m).unwrap();
    let got = pass.finish(&[&batch]).unwrap().remove(0);
    assert_eq!(got.shape(), [boxes.len(), 2 * m, size, size]);
    let per = 2 * m * size * size;
    for (row, crops) in crops_cpu.iter().enumerate() {
        let expect = stack_ref(&crops[crops.len() - m..]).unwrap();
        assert_close(
            &format!("stack of pedestrian {row}"),
            &got.data()[row * per..(row + 1) * per],
            expect.data(),
            1e-4,
        );
        assert!(expect.data().iter().all(|v| (0.0..=1.0).contains(v)));
    }
}

#[test]
fn crop_values_are_clipped_and_scaled() {
    // A constant flow field: every crop value is the normalised constant.
    let flow = Tensor::from_fn(&[2, 10, 10], |i| if i < 100 { 25.0 } else { -75.0 });
    let c = crop_flow_ref(&flow, [2, 3, 7, 9], 5, CLIP).unwrap();
    assert!(c.data()[..25].iter().all(|&v| (v - 0.75).abs() < 1e-6));
    assert!(c.data()[25..].iter().all(|&v| v == 0.0));
}

#[test]
fn bad_jobs_rejected() {
    let gpu = gpu();
    let ring = FlowRing::new(gpu, 2, 3, 8).unwrap();
    let flow = gpu.upload(&Tensor::zeros(&[2, 10, 10])).unwrap();
    let mut pass = gpu.pass();
    let bad = CropJob {
        row: 0,
        slot: 0,
        region: [0, 0, 11, 5],
    };
    assert!(ring.record_crops(&mut pass, &flow, &[bad]).is_err());
    let bad_row = CropJob {
        row: 2,
        slot: 0,
        region: [0, 0, 5, 5],
    };
    assert!(ring.record_crops(&mut pass, &flow, &[bad_row]).is_err());
    assert!(ring.record_stacks(&mut pass, &[(0, 0)], 4).is_err());
}

/// The RGB crop: at its own size it is the pixels normalised; halved, each
/// output is the mean of a 2x2 block (half-pixel centres fall between the
/// four); an empty or outside region is an error naming the op.
#[test]
fn rgb_crop_normalises_and_resizes_like_pytorch() {
    use dtp::ops::image::crop::crop_rgb;
    let s = seed(40);
    let (w, h) = (13u32, 9u32);
    let raw: Vec<u8> = Tensor::random(&[(w * h * 3) as usize], s, 0.0, 255.0)
        .data()
        .iter()
        .map(|v| *v as u8)
        .collect();
    let img = image::RgbImage::from_raw(w, h, raw).unwrap();
    let (mean, std) = ([0.4, 0.5, 0.6], [0.2, 0.25, 0.3]);
    let px = |x: usize, y: usize, c: usize| img.get_pixel(x as u32, y as u32)[c] as f64 / 255.0;
    let same = crop_rgb(&img, [3, 1, 9, 7], 6, mean, std).unwrap();
    assert_eq!(same.shape(), [3, 6, 6]);
    let half = crop_rgb(&img, [2, 0, 10, 8], 4, mean, std).unwrap();
    for c in 0..3 {
        for y in 0..6 {
            for x in 0..6 {
                let want = (px(3 + x, 1 + y, c) - mean[c] as f64) / std[c] as f64;
                let got = same.data()[(c * 6 + y) * 6 + x] as f64;
                assert!(
                    (got - want).abs() < 1e-5,
                    "same size {c},{y},{x}: {got} vs {want}"
                );
            }
        }
        for y in 0..4 {
            for x in 0..4 {
                let m = (0..2)
                    .flat_map(|dy| (0..2).map(move |dx| (dx, dy)))
                    .map(|(dx, dy)| px(2 + 2 * x + dx, 2 * y + dy, c))
                    .sum::<f64>()
                    / 4.0;
                let want = (m - mean[c] as f64) / std[c] as f64;
                let got = half.data()[(c * 4 + y) * 4 + x] as f64;
                assert!(
                    (got - want).abs() < 1e-5,
                    "halved {c},{y},{x}: {got} vs {want}"
                );
            }
        }
    }
    for region in [[4, 2, 4, 6], [0, 0, 14, 9]] {
        let err = crop_rgb(&img, region, 4, mean, std)
            .unwrap_err()
            .to_string();
        assert!(err.contains("crop_rgb"), "{err}");
    }
}
