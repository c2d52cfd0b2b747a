//! The device pipeline from flows and boxes to DTP forecasts, against a
//! reference assembled from the CPU reference ops (crop, stack, ResNet-18,
//! CV head), on a synthetic clip with random weights.

mod common;

use common::{gpu, seed};
use dtp::models::dtp::{IMAGENET_MEAN, IMAGENET_STD};
use dtp::models::{DtpInput, DtpModel, DtpTarget, ResNet18};
use dtp::ops::image::crop::{crop_flow_ref, crop_region, crop_rgb, stack_ref, CLIP, CROP};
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

/// `n` frames of H x W random RGB, frame i from seed `seed + i`.
fn random_frames(n: u64, seed: u64) -> Vec<RgbImage> {
    (0..n)
        .map(|i| {
            let t = Tensor::random(&[H * W * 3], seed + i, 0.0, 255.0);
            RgbImage::from_raw(
                W as u32,
                H as u32,
                t.data().iter().map(|v| *v as u8).collect(),
            )
            .unwrap()
        })
        .collect()
}

/// A model of the RGB input variant with the displacement target: its crop
/// at t only (cut on the CPU, `crop_rgb`), and `Lhat = L[t] + D`.
#[test]
fn rgb_displacement_model_matches_cpu_reference() {
    let gpu = gpu();
    let s = seed(2);
    let size = 40;
    let net = ResNet18::random(3, s);
    let frames = random_frames(STEPS, s + 200);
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

/// `n` pedestrians in a grid inside the 64x48 flow, drifting right.
fn crowd(n: usize, s: u64) -> Vec<(i64, BBox)> {
    (0..n)
        .map(|i| {
            let (x, y) = ((i % 10) as f32 * 4.5, (i / 10 % 10) as f32 * 3.0);
            let dx = 0.3 * s as f32 + 0.01 * i as f32;
            (i as i64, BBox::new(x + dx, y, x + dx + 12.0, y + 16.0))
        })
        .collect()
}

/// A crowd of 100 in ring chunks of 7 rows and ResNet-18 batches of 7 (a
/// lowered binding limit stands in for the adapter's) gives exactly the
/// forecasts of one ring and one batch, for flow stacks and RGB crops. Only
/// every fifth pedestrian stays in view at step 1, so 20 reach DTP at step
/// 9 (their rows spread over all chunks) and the others reuse freed rows.
#[test]
fn crowd_in_chunks_matches_one_batch() {
    let gpu = gpu();
    let s = seed(3);
    // Tiny crops keep the ResNet-18 runs cheap.
    let size = 16;
    let flows: Vec<Tensor> = (0..10)
        .map(|i| Tensor::random(&[2, H, W], s + 300 + i, -20.0, 20.0))
        .collect();
    let frames = random_frames(10, s + 400);
    let boxes = |step: u64| -> Vec<(i64, BBox)> {
        let all = crowd(100, step);
        all.into_iter()
            .filter(|(i, _)| step != 1 || i % 5 == 0)
            .collect()
    };
    for (input, per_item) in [
        (DtpInput::Flow(9), 9 * 2 * size * size * 4),
        (DtpInput::Rgb, 64 * 8 * 8 * 4),
    ] {
        let channels = if input == DtpInput::Rgb { 3 } else { 18 };
        let model = DtpModel {
            net: ResNet18::random(channels, s),
            input,
            target: DtpTarget::Correction,
            input_size: size,
        };
        let run = |max_binding: Option<u64>| {
            let config = ForecasterConfig {
                max_binding,
                ..Default::default()
            };
            let mut fc = Forecaster::new(gpu, Some(&model), config).unwrap();
            let mut got = Vec::new();
            for step in 0..10 {
                let out = if input == DtpInput::Rgb {
                    fc.step_frame(step, Some(&frames[step as usize]), &boxes(step))
                } else {
                    let flow = (step > 0).then(|| gpu.upload(&flows[step as usize]).unwrap());
                    fc.step(step, flow.as_ref(), &boxes(step))
                };
                got.extend(out.unwrap());
            }
            (fc.chunk_sizes().unwrap(), got)
        };
        let (whole_sizes, whole) = run(None);
        let (chunked_sizes, chunked) = run(Some(7 * per_item as u64 + 5));
        assert!(
            whole_sizes.0 >= 100 && whole_sizes.1 >= 100,
            "{whole_sizes:?}"
        );
        assert_eq!(chunked_sizes.1, 7, "{input:?}");
        if input != DtpInput::Rgb {
            assert_eq!(chunked_sizes.0, 7);
        }
        assert_eq!(
            whole.iter().filter(|f| f.dtp.is_some()).count(),
            20,
            "{input:?}"
        );
        assert_eq!(whole.len(), chunked.len());
        for (a, b) in whole.iter().zip(&chunked) {
            assert_eq!((a.id, a.step, a.cv, a.ca), (b.id, b.step, b.cv, b.ca));
            assert_eq!(
                a.dtp, b.dtp,
                "{input:?}: pedestrian {} at step {}",
                a.id, a.step
            );
        }
    }
}

/// 100 pedestrians at the paper's 224x224 crops: the ring alone would be
/// [128, 9, 2, 224, 224], beyond lavapipe's largest binding; the chunks
/// derived from the adapter's limits each fit it.
#[test]
fn crowd_at_full_size_fits_the_adapter() {
    let gpu = gpu();
    let dtp = DtpModel::paper(ResNet18::random(18, seed(4))).unwrap();
    let mut fc = Forecaster::new(gpu, Some(&dtp), ForecasterConfig::default()).unwrap();
    let flow = gpu.upload(&Tensor::zeros(&[2, H, W])).unwrap();
    // Crops into every row, no ResNet-18 yet (10 centroids needed).
    for step in 0..3 {
        let out = fc
            .step(step, (step > 0).then_some(&flow), &crowd(100, step))
            .unwrap();
        assert!(out.is_empty());
    }
    let limit = gpu
        .limits
        .max_storage_buffer_binding_size
        .min(gpu.limits.max_buffer_size);
    let (rows, batch) = fc.chunk_sizes().unwrap();
    assert!(rows as u64 * (9 * 2 * CROP * CROP * 4) as u64 <= limit);
    assert!(batch as u64 * (18 * CROP * CROP * 4) as u64 <= limit);
    assert!(batch as u64 * (64 * 112 * 112 * 4) as u64 <= limit);
}

/// Without a model nothing is allocated on the device, and the baselines
/// need no device at all: the same forecasts come from `baselines`.
#[test]
fn without_model_nothing_on_the_device() {
    let gpu = dtp::engine::Gpu::new(&Default::default()).unwrap();
    let flow = gpu.upload(&Tensor::zeros(&[2, H, W])).unwrap();
    let before = gpu.memory().live_bytes;
    let mut fc = Forecaster::new(&gpu, None, ForecasterConfig::default()).unwrap();
    let mut cpu = Forecaster::baselines(ForecasterConfig::default());
    assert!(fc.chunk_sizes().is_none() && !cpu.has_model());
    for step in 0..12 {
        let a = fc
            .step(step, (step > 0).then_some(&flow), &crowd(40, step))
            .unwrap();
        let b = cpu.step(step, None, &crowd(40, step)).unwrap();
        assert_eq!(a.len(), b.len());
        for (a, b) in a.iter().zip(&b) {
            assert_eq!((a.id, a.step, a.cv, a.ca), (b.id, b.step, b.cv, b.ca));
        }
    }
    assert_eq!(
        gpu.memory().live_bytes,
        before,
        "bytes allocated without a model"
    );
}

fn demo(name: &str) -> String {
    format!("{}/assets/demo/{name}", env!("CARGO_MANIFEST_DIR"))
}

/// `forecast` without DTP weights asks for no adapter: it runs with an
/// adapter name that matches none.
#[test]
fn forecast_without_weights_needs_no_gpu() {
    let dir = common::temp_dir("forecaster", "no-gpu");
    let csv = dir.join("f.csv");
    let out = common::dtp_output(&[
        "--adapter",
        "no-such-adapter-anywhere",
        "forecast",
        "--video",
        &demo("vtest_clip.mp4"),
        "--tracks",
        &demo("tracks.txt"),
        "--frames",
        "12",
        "-o",
        csv.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(text.lines().count() > 1, "{text}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Options that would have no effect are refused, before any work: flow
/// without DTP weights (flow feeds only DTP), `flow --method farneback
/// --weights`; tracks with a box twice in a frame or no boxes name the file.
#[test]
fn forecast_and_flow_refuse_options_without_effect() {
    let dir = common::temp_dir("forecaster", "no-effect");
    let csv = dir.join("f.csv");
    let text = dir.join("text.safetensors");
    std::fs::write(&text, "not weights").unwrap();
    let flow = format!("flownet2css:{}", text.display());
    let video = demo("vtest_clip.mp4");
    let forecast = |tracks: &str, extra: &[&str]| {
        let mut args = vec![
            "forecast",
            "--video",
            &video,
            "--tracks",
            tracks,
            "--frames",
            "3",
            "-o",
            csv.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let out = common::dtp_output(&args);
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let tracks = demo("tracks.txt");
    for f in [flow.as_str(), "farneback"] {
        let e = forecast(&tracks, &["--flow", f]);
        assert!(e.contains("--flow") && e.contains("--dtp-weights"), "{e}");
    }
    // An RGB-input model reads no flow: --flow is refused.
    let rgb = dir.join("rgb.safetensors");
    DtpModel {
        net: ResNet18::random(3, 1),
        input: DtpInput::Rgb,
        target: DtpTarget::Correction,
        input_size: CROP,
    }
    .save(&rgb, dtp::models::weights::SaveDtype::F16, &[])
    .unwrap();
    let e = forecast(
        &tracks,
        &[
            "--flow",
            "farneback",
            "--dtp-weights",
            rgb.to_str().unwrap(),
        ],
    );
    assert!(
        e.contains("RGB-input model") && e.contains("rgb.safetensors"),
        "{e}"
    );
    assert!(!e.contains("  "), "a run of spaces in the message: {e}");
    let dup = dir.join("dup.txt");
    std::fs::write(
        &dup,
        "1,1,10,20,30,40,1,-1,-1,-1\n1,1,50,20,30,40,1,-1,-1,-1\n",
    )
    .unwrap();
    let e = forecast(dup.to_str().unwrap(), &[]);
    assert!(e.contains("dup.txt:2: "), "{e}");
    let empty = dir.join("empty.txt");
    std::fs::write(&empty, "").unwrap();
    let e = forecast(empty.to_str().unwrap(), &[]);
    assert!(e.contains("empty.txt") && e.contains("no boxes"), "{e}");
    assert!(!csv.exists());

    let png = dir.join("a.png");
    image::RgbImage::new(8, 8).save(&png).unwrap();
    let p = png.to_str().unwrap();
    let out = common::dtp_output(&[
        "flow",
        "--method",
        "farneback",
        "--weights",
        text.to_str().unwrap(),
        p,
        p,
        "-o",
        dir.join("a.flo").to_str().unwrap(),
    ]);
    let e = common::stderr_failed(&out);
    assert!(e.contains("--weights") && e.contains("farneback"), "{e}");
    assert!(!dir.join("a.flo").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}
