//! The device pipeline from flows and boxes to DTP forecasts, against a
//! reference assembled from the CPU reference ops (crop, stack, ResNet-18,
//! CV head), on a synthetic clip with random weights.

mod common;

use common::{gpu, seed};
use dtp::models::dtp::{IMAGENET_MEAN, IMAGENET_STD};
use dtp::models::{DtpInput, DtpModel, DtpTarget, ResNet18};
use dtp::ops::crop::{crop_flow_ref, crop_region, crop_rgb, stack_ref, CLIP, CROP};
use dtp::pipeline::{Forecaster, ForecasterConfig};
use dtp::tensor::compare;
use dtp::trajectory::{apply_correction, constant_velocity, BBox, CvParams, PAST};
use dtp::Tensor;
use image::RgbImage;

const W: usize = 64;
const H: usize = 48;
const STEPS: u64 = 11;

/// Boxes of the synthetic clip at step s: id 1 walks right inside the image,
/// id 2 stands partly outside, id 3 appears at step 1, id 4 leaves the image
/// wholly at step 5 (no crop there, so its flow history restarts).
fn boxes(s: u64) -> Vec<(i64, BBox)> {
    let f = s as f32;
    let mut v = vec![
        (
            1,
            BBox::new(5.0 + 1.5 * f, 10.0, 20.0 + 1.5 * f, 40.0 + 0.2 * f),
        ),
        (2, BBox::new(-6.0, 20.5, 9.3, 47.9 + f)),
    ];
    if s >= 1 {
        v.push((3, BBox::new(30.0, 5.0 - 0.5 * f, 44.0, 25.0)));
    }
    if s == 5 {
        v.push((4, BBox::new(70.0, 0.0, 80.0, 10.0)));
    } else {
        v.push((4, BBox::new(40.0 + f, 30.0, 60.0 + f, 46.0)));
    }
    v
}

/// A model of the RGB input variant with the displacement target: its crop
/// at t only (cut on the CPU, `crop_rgb`), and `Lhat = L[t] + D`.
#[test]
fn rgb_displacement_model_matches_cpu_reference() {
    let gpu = gpu();
    let s = seed(2);
    let size = 40;
    let net = ResNet18::random(3, s);
    let frames: Vec<RgbImage> = (0..STEPS)
        .map(|i| {
            let t = Tensor::random(&[H * W * 3], s + 200 + i, 0.0, 255.0);
            RgbImage::from_raw(
                W as u32,
                H as u32,
                t.data().iter().map(|v| *v as u8).collect(),
            )
            .unwrap()
        })
        .collect();
    let model = DtpModel {
        net: net.clone(),
        input: DtpInput::Rgb,
        target: DtpTarget::Displacement,
        input_size: size,
    };
    let mut fc = Forecaster::new(
        gpu,
        Some(&model),
        ForecasterConfig {
            initial_rows: 2,
            input_size: size,
            ..Default::default()
        },
    )
    .unwrap();
    // Flow is refused: this model sees frames.
    assert!(fc.step(0, None, &boxes(0)).is_err());
    let mut got = Vec::new();
    for step in 0..STEPS {
        // Frame 3 is lost: no crop there, but the RGB input needs only t.
        let frame = (step != 3).then(|| &frames[step as usize]);
        got.extend(fc.step_frame(step, frame, &boxes(step)).unwrap());
    }
    // Every pedestrian with 10 centroids and a crop now, 4 too (its box is
    // back inside the image after step 5).
    let mut with_dtp: Vec<(i64, u64)> = got
        .iter()
        .filter(|f| f.dtp.is_some())
        .map(|f| (f.id, f.step))
        .collect();
    with_dtp.sort();
    let mut expect: Vec<(i64, u64)> = (9..STEPS)
        .flat_map(|t| [1, 2, 4].map(|id| (id, t)))
        .chain((10..STEPS).map(|t| (3, t)))
        .collect();
    expect.sort();
    assert_eq!(with_dtp, expect);
    let mut crops = Vec::new();
    for &(id, t) in &with_dtp {
        let b = boxes(t).into_iter().find(|(i, _)| *i == id).unwrap().1;
        let region = crop_region([b.x1, b.y1, b.x2, b.y2], W, H).unwrap();
        let crop = crop_rgb(
            &frames[t as usize],
            region,
            size,
            IMAGENET_MEAN,
            IMAGENET_STD,
        );
        crops.extend_from_slice(crop.unwrap().data());
    }
    let batch = Tensor::new(vec![with_dtp.len(), 3, size, size], crops).unwrap();
    let out = net.forward_cpu(&batch).unwrap();
    let (mut have, mut want) = (Vec::new(), Vec::new());
    for (j, &(id, t)) in with_dtp.iter().enumerate() {
        let f = got.iter().find(|f| f.id == id && f.step == t).unwrap();
        let now = f.past[PAST - 1];
        let d = &out.data()[j * 30..(j + 1) * 30];
        for k in 0..15 {
            want.extend([now.x + d[k], now.y + d[15 + k]]);
        }
        have.extend(f.dtp.unwrap().iter().flat_map(|p| [p.x, p.y]));
    }
    let c = compare(&have, &want);
    eprintln!("{} RGB displacement forecasts: {c}", with_dtp.len());
    assert!(c.rel_l2 < 1e-5, "{c}");
}

#[test]
fn gpu_pipeline_matches_cpu_reference() {
    let gpu = gpu();
    let s = seed(1);
    let model = ResNet18::random(18, s);
    let flows: Vec<Tensor> = (0..=STEPS)
        .map(|i| Tensor::random(&[2, H, W], s + 100 + i, -60.0, 60.0))
        .collect();
    let dtp = DtpModel::paper(model.clone()).unwrap();
    let mut fc = Forecaster::new(
        gpu,
        Some(&dtp),
        ForecasterConfig {
            initial_rows: 2,
            ..Default::default()
        },
    )
    .unwrap();
    let mut got = Vec::new();
    for step in 0..STEPS {
        let flow = (step > 0).then(|| gpu.upload(&flows[step as usize]).unwrap());
        got.extend(fc.step(step, flow.as_ref(), &boxes(step)).unwrap());
    }
    // Who gets DTP: 10 centroids and 9 consecutive crops.
    let with_dtp: Vec<(i64, u64)> = got
        .iter()
        .filter(|f| f.dtp.is_some())
        .map(|f| (f.id, f.step))
        .collect();
    let mut expect_ids = Vec::new();
    for t in 9..STEPS {
        for id in [1, 2, 4] {
            if id == 4 && t < 5 + 9 {
                continue;
            }
            expect_ids.push((id, t));
        }
        if t >= 10 {
            expect_ids.push((3, t));
        }
    }
    let mut sorted = with_dtp.clone();
    sorted.sort();
    expect_ids.sort();
    assert_eq!(sorted, expect_ids, "pedestrians with a full stack");
    // CV/CA for every pedestrian with 10 centroids, DTP or not.
    assert!(got
        .iter()
        .any(|f| f.id == 4 && f.dtp.is_none() && f.step >= 9));

    // The CPU reference of every DTP forecast, in one batched forward pass.
    let mut stacks = Vec::new();
    for &(id, t) in &with_dtp {
        let crops: Vec<Tensor> = (t - 8..=t)
            .map(|k| {
                let b = boxes(k).into_iter().find(|(i, _)| *i == id).unwrap().1;
                let region = crop_region([b.x1, b.y1, b.x2, b.y2], W, H).unwrap();
                crop_flow_ref(&flows[k as usize], region, CROP, CLIP).unwrap()
            })
            .collect();
        stacks.extend_from_slice(stack_ref(&crops).unwrap().data());
    }
    let batch = Tensor::new(vec![with_dtp.len(), 18, CROP, CROP], stacks).unwrap();
    let corrections = model.forward_cpu(&batch).unwrap();
    let mut want = Vec::new();
    let mut have = Vec::new();
    for (j, &(id, t)) in with_dtp.iter().enumerate() {
        let f = got.iter().find(|f| f.id == id && f.step == t).unwrap();
        let past: [glam::Vec2; PAST] = std::array::from_fn(|i| {
            let k = t - 9 + i as u64;
            boxes(k)
                .into_iter()
                .find(|(i, _)| *i == id)
                .unwrap()
                .1
                .centroid()
        });
        assert_eq!(f.past, past);
        let cv = constant_velocity(&past, &CvParams::default());
        assert_eq!(f.cv, cv);
        let c: [f32; 30] = corrections.data()[j * 30..(j + 1) * 30].try_into().unwrap();
        let reference = apply_correction(&cv, &c);
        want.extend(reference.iter().flat_map(|p| [p.x, p.y]));
        have.extend(f.dtp.unwrap().iter().flat_map(|p| [p.x, p.y]));
    }
    let c = compare(&have, &want);
    eprintln!("{} DTP forecasts: {c}", with_dtp.len());
    assert!(c.rel_l2 < 1e-5, "{c}");
}

#[test]
fn without_model_only_baselines() {
    let gpu = gpu();
    let mut fc = Forecaster::new(gpu, None, ForecasterConfig::default()).unwrap();
    let flow = gpu.upload(&Tensor::zeros(&[2, H, W])).unwrap();
    let mut n = 0;
    for step in 0..11 {
        for f in fc
            .step(step, (step > 0).then_some(&flow), &boxes(step))
            .unwrap()
        {
            assert!(f.dtp.is_none());
            n += 1;
        }
    }
    assert!(n > 0);
}

#[test]
fn bad_boxes_are_errors() {
    let gpu = gpu();
    let mut fc = Forecaster::new(gpu, None, ForecasterConfig::default()).unwrap();
    let nan = [(1, BBox::new(f32::NAN, 0.0, 1.0, 1.0))];
    assert!(fc
        .step(0, None, &nan)
        .unwrap_err()
        .to_string()
        .contains("non-finite"));
    let twice = [
        (1, BBox::new(0.0, 0.0, 1.0, 1.0)),
        (1, BBox::new(0.0, 0.0, 2.0, 2.0)),
    ];
    assert!(fc
        .step(1, None, &twice)
        .unwrap_err()
        .to_string()
        .contains("two boxes"));
}
