//! CV, CA, the CV-correction head, the metrics and the sample builder
//! against hand-computed values.

use dtp::data::mot::{read_mot, write_mot, MotRecord};
use dtp::data::samples::{
    build_samples, frame_of_step, resample_track, tracks_from_mot, tracks_from_observations,
    SampleParams, SourceVideo,
};
use dtp::trajectory::head::CvHead;
use dtp::trajectory::metrics::evaluate;
use dtp::trajectory::predictors::{ca_velocity_acceleration, cv_velocity};
use dtp::trajectory::{
    apply_correction, constant_acceleration, constant_velocity, correction_target, flatten,
    unflatten, BBox, CaParams, CaVelocity, CvParams, MetricsAccumulator, Sample, Track, TrackBox,
    FUTURE, PAST,
};
use glam::{DVec2, Vec2};

/// `L[s]` for s = 0..25 of a walker; step t = 9 is "now".
fn walker(f: impl Fn(f64) -> DVec2) -> ([Vec2; PAST], [Vec2; FUTURE]) {
    (
        std::array::from_fn(|i| f(i as f64).as_vec2()),
        std::array::from_fn(|k| f((PAST + k) as f64).as_vec2()),
    )
}

fn max_error(a: &[Vec2; FUTURE], b: &[Vec2; FUTURE]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| (p.as_dvec2() - q.as_dvec2()).length())
        .fold(0.0, f64::max)
}

#[test]
fn stationary_pedestrian_is_forecast_where_it_stands() {
    let (past, future) = walker(|_| DVec2::new(640.0, 360.0));
    for k in 1..PAST {
        let cv = constant_velocity(&past, &CvParams::new(k).unwrap());
        assert_eq!(cv, [Vec2::new(640.0, 360.0); FUTURE]);
    }
    for velocity in [CaVelocity::Last, CaVelocity::Mean] {
        let ca = constant_acceleration(&past, &CaParams { velocity });
        assert_eq!(ca, future);
    }
    let cv = constant_velocity(&past, &CvParams::default());
    assert_eq!(correction_target(&future, &cv), [0.0; 30]);
    let m = evaluate([(&cv, &future)]);
    assert_eq!(
        (m.samples, m.mse, m.de5(), m.de10(), m.de15()),
        (1, 0.0, 0.0, 0.0, 0.0)
    );
}

#[test]
fn constant_velocity_walker_has_zero_cv_and_ca_error() {
    // 2.5 px right and 1 px up per step: every position is exact in f32.
    let (past, future) = walker(|s| DVec2::new(100.0 + 2.5 * s, 200.0 - s));
    for k in 1..PAST {
        let p = CvParams::new(k).unwrap();
        assert_eq!(cv_velocity(&past, &p), DVec2::new(2.5, -1.0));
        let cv = constant_velocity(&past, &p);
        assert_eq!(cv, future, "K = {k}");
        assert_eq!(max_error(&cv, &future), 0.0);
    }
    // Lcv[t+15] = L[t] + 15 v = (122.5 + 37.5, 191 - 15).
    let cv = constant_velocity(&past, &CvParams::default());
    assert_eq!(cv[14], Vec2::new(160.0, 176.0));
    for velocity in [CaVelocity::Last, CaVelocity::Mean] {
        let ca = constant_acceleration(&past, &CaParams { velocity });
        assert_eq!(max_error(&ca, &future), 0.0);
    }
}

#[test]
fn constant_acceleration_walker_has_zero_ca_error() {
    // L[s] = L0 + v0 s + a s^2 / 2 with a = (0.5, -0.25).
    let (l0, v0, a) = (
        DVec2::new(300.0, 400.0),
        DVec2::new(1.0, 2.0),
        DVec2::new(0.5, -0.25),
    );
    let (past, future) = walker(|s| l0 + v0 * s + 0.5 * a * s * s);
    let last = CaParams {
        velocity: CaVelocity::Last,
    };
    let ca = constant_acceleration(&past, &last);
    assert_eq!(ca, future);
    assert_eq!(max_error(&ca, &future), 0.0);

    // Hand-computed: the mean of d_1..d_9 is v0 + 4.5 a, the velocity at
    // t = 9 is v0 + 9 a.
    let (v, acc) = ca_velocity_acceleration(&past, &last);
    assert!((v - (v0 + 9.0 * a)).length() < 1e-12);
    assert!((acc - a).length() < 1e-12);
    let (v_mean, _) = ca_velocity_acceleration(
        &past,
        &CaParams {
            velocity: CaVelocity::Mean,
        },
    );
    assert!((v_mean - (v0 + 4.5 * a)).length() < 1e-12);

    // SPEC.md's literal plain-mean velocity lags by 4.5 a k at step k.
    let ca_mean = constant_acceleration(
        &past,
        &CaParams {
            velocity: CaVelocity::Mean,
        },
    );
    for k in 1..=FUTURE {
        let want = future[k - 1].as_dvec2() - 4.5 * a * k as f64;
        assert!(
            (ca_mean[k - 1].as_dvec2() - want).length() < 1e-4,
            "k = {k}"
        );
    }

    // CV (K = 5) on it: velocity v0 + a (t - 2.5) = (4.25, 0.375), so
    // E[k] = L[t+k] - Lcv[t+k] = 2.5 a k + a k^2 / 2.
    let cv = constant_velocity(&past, &CvParams::default());
    assert_eq!(
        cv_velocity(&past, &CvParams::default()),
        DVec2::new(4.25, 0.375)
    );
    let e = correction_target(&future, &cv);
    for k in 1..=FUTURE {
        let kf = k as f64;
        let want = 2.5 * a * kf + 0.5 * a * kf * kf;
        assert!((e[k - 1] as f64 - want.x).abs() < 1e-4, "x, k = {k}");
        assert!(
            (e[FUTURE + k - 1] as f64 - want.y).abs() < 1e-4,
            "y, k = {k}"
        );
    }
}

#[test]
fn cv_uses_only_the_last_k_differences() {
    // Still for 5 steps, then 3 px per step: K = 4 sees only the walk.
    let (past, _) = walker(|s| {
        DVec2::new(
            if s < 5.0 {
                10.0
            } else {
                10.0 + 3.0 * (s - 5.0)
            },
            0.0,
        )
    });
    assert_eq!(
        cv_velocity(&past, &CvParams::new(4).unwrap()),
        DVec2::new(3.0, 0.0)
    );
    // K = 5 includes the step from s = 4 to 5 (0 px): mean (0+3*4)/5.
    assert_eq!(
        cv_velocity(&past, &CvParams::new(5).unwrap()),
        DVec2::new(2.4, 0.0)
    );
    // K = 9: 4 moving steps of 9.
    assert!((cv_velocity(&past, &CvParams::new(9).unwrap()).x - 12.0 / 9.0).abs() < 1e-12);
    assert!(CvParams::new(0).is_err());
    assert!(CvParams::new(10).is_err());
}

#[test]
fn head_orders_x_then_y_and_inverts_the_target() {
    let cv: [Vec2; FUTURE] = std::array::from_fn(|k| Vec2::new(k as f32, 100.0 + k as f32));
    let mut c = [0.0f32; 30];
    for k in 0..FUTURE {
        c[k] = 0.5 * (k + 1) as f32; // x_1..x_15
        c[FUTURE + k] = -(k as f32) - 1.0; // y_1..y_15
    }
    let hat = apply_correction(&cv, &c);
    assert_eq!(hat[0], Vec2::new(0.5, 99.0));
    assert_eq!(hat[14], Vec2::new(14.0 + 7.5, 114.0 - 15.0));
    // E is what C must be for the forecast to hit the truth.
    assert_eq!(correction_target(&hat, &cv), c);
    assert_eq!(flatten(&hat)[0], 0.5);
    assert_eq!(flatten(&hat)[FUTURE], 99.0);
    assert_eq!(unflatten(&flatten(&hat)), hat);
}

#[test]
fn head_batches_check_their_shape() {
    let (past, future) = walker(|s| DVec2::new(10.0 + s, 20.0 + 0.25 * s * s));
    let sample = Sample {
        video: 0,
        track: 0,
        step: 9,
        frame: 18,
        boxes: [BBox::default(); PAST],
        past,
        future,
    };
    let head = CvHead::default();
    let samples = vec![sample.clone(), sample];
    let e = head.targets(&samples);
    assert_eq!(e.len(), 60);
    // Feeding the targets back gives the truth.
    let hat = head.forecasts(&samples, &e).unwrap();
    assert!(max_error(&hat[1], &future) < 1e-4);
    let err = head.forecasts(&samples, &e[..59]).unwrap_err().to_string();
    assert!(err.contains("59") && err.contains("[N, 30]"), "{err}");
}

#[test]
fn metrics_match_hand_computed_values() {
    let truth = [Vec2::ZERO; FUTURE];
    // Sample 1: error (3, 4) at every step: squared 25, distance 5.
    let a = [Vec2::new(3.0, 4.0); FUTURE];
    // Sample 2: error (k, 0) at step k.
    let b: [Vec2; FUTURE] = std::array::from_fn(|i| Vec2::new((i + 1) as f32, 0.0));
    let mut acc = MetricsAccumulator::new();
    acc.add(&a, &truth);
    acc.add(&b, &truth);
    let m = acc.finish();
    assert_eq!(m.samples, 2);
    // MSE = (15 * 25 + sum k^2) / 30 = (375 + 1240) / 30.
    assert!((m.mse - 1615.0 / 30.0).abs() < 1e-12);
    assert_eq!(m.de5(), (5.0 + 5.0) / 2.0);
    assert_eq!(m.de10(), (5.0 + 10.0) / 2.0);
    assert_eq!(m.de15(), (5.0 + 15.0) / 2.0);
    assert_eq!(m.de(1), Some(3.0));
    assert_eq!(m.de(0), None);
    assert_eq!(m.de(16), None);
    for k in 1..=FUTURE {
        assert_eq!(m.mse_per_step[k - 1], (25.0 + (k * k) as f64) / 2.0);
    }
    // MSE is the mean of the per-step MSEs.
    let mean: f64 = m.mse_per_step.iter().sum::<f64>() / FUTURE as f64;
    assert!((m.mse - mean).abs() < 1e-12);

    // Merging two halves equals one pass.
    let (mut x, mut y) = (MetricsAccumulator::new(), MetricsAccumulator::new());
    x.add(&a, &truth);
    y.add(&b, &truth);
    x.merge(&y);
    assert_eq!(x.finish(), m);

    let empty = MetricsAccumulator::new().finish();
    assert_eq!(empty.samples, 0);
    assert!(empty.mse.is_nan());
}

fn dense_track(frames: std::ops::RangeInclusive<u32>, bbox: impl Fn(u32) -> BBox) -> Track {
    Track {
        id: "p".into(),
        label: "pedestrian".into(),
        boxes: frames
            .map(|f| TrackBox {
                frame: f,
                bbox: bbox(f),
                occluded: false,
                outside: false,
            })
            .collect(),
    }
}

const JAAD_1080: SourceVideo = SourceVideo {
    fps: 30.0,
    width: 1920,
    height: 1080,
};

/// A 150 px tall box walking 3 px per frame (2 px per frame at 1280x720).
fn walking_box(f: u32) -> BBox {
    BBox::new(3.0 * f as f32, 300.0, 3.0 * f as f32 + 60.0, 450.0)
}

#[test]
fn builder_keeps_even_frames_scales_and_windows() {
    // Frames 0..=60: steps 0..=30, 31 steps, 31 - 25 + 1 = 7 samples.
    let track = dense_track(0..=60, walking_box);
    let p = SampleParams::default();
    let steps = resample_track(&track, &JAAD_1080, &p);
    assert_eq!(steps.len(), 31);
    assert!(steps
        .iter()
        .enumerate()
        .all(|(k, s)| s.step == k as u32 && s.frame == 2 * k as u32));
    // Frame 2: x1 = 6 -> 4 at 1280 px wide; y 300 -> 200, 450 -> 300.
    assert_eq!(steps[1].bbox, BBox::new(4.0, 200.0, 44.0, 300.0));

    let samples = build_samples(std::slice::from_ref(&track), &JAAD_1080, &p, 7).unwrap();
    assert_eq!(samples.len(), 7);
    let s = &samples[0];
    assert_eq!((s.video, s.track, s.step, s.frame), (7, 0, 9, 18));
    // Step s is frame 2s: x1 = 6s -> 4s at 1280 px, x2 = 4s + 40, so the
    // centroid is (4s + 20, 250).
    assert_eq!(s.past[0], Vec2::new(20.0, 250.0));
    assert_eq!(s.current(), Vec2::new(56.0, 250.0));
    assert_eq!(s.future[14], Vec2::new(4.0 * 24.0 + 20.0, 250.0));
    assert_eq!(s.boxes[9], BBox::new(36.0, 200.0, 76.0, 300.0));
    assert_eq!(samples[6].step, 15);
    // The walker is constant velocity: CV is exact on every sample.
    for s in &samples {
        let cv = constant_velocity(&s.past, &CvParams::default());
        assert_eq!(max_error(&cv, &s.future), 0.0);
    }
}

#[test]
fn gaps_split_tracks() {
    let p = SampleParams::default();
    let count = |t: &Track| {
        build_samples(std::slice::from_ref(t), &JAAD_1080, &p, 0)
            .unwrap()
            .len()
    };

    // A missing odd frame changes nothing (odd frames are dropped anyway).
    let mut t = dense_track(0..=60, walking_box);
    t.boxes.retain(|b| b.frame != 21);
    assert_eq!(count(&t), 7);

    // A missing even frame (step 10): runs 0..=9 and 11..=30, both < 25.
    let mut t = dense_track(0..=60, walking_box);
    t.boxes.retain(|b| b.frame != 20);
    assert_eq!(count(&t), 0);

    // Frames 0..=120 (steps 0..=60) with step 30 missing: runs of 30 steps
    // each, 6 samples each; none crosses the gap.
    let mut t = dense_track(0..=120, walking_box);
    t.boxes.retain(|b| b.frame != 60);
    let samples = build_samples(std::slice::from_ref(&t), &JAAD_1080, &p, 0).unwrap();
    assert_eq!(samples.len(), 12);
    assert!(samples.iter().all(|s| s.step + 15 < 30 || s.step >= 31 + 9));

    // An occluded even frame is a gap; its odd neighbour does not fill it.
    let mut t = dense_track(0..=60, walking_box);
    t.boxes[20].occluded = true;
    assert_eq!(count(&t), 0);
    let keep = SampleParams {
        drop_occluded: false,
        ..SampleParams::default()
    };
    assert_eq!(
        build_samples(std::slice::from_ref(&t), &JAAD_1080, &keep, 0)
            .unwrap()
            .len(),
        7
    );

    // So is an outside box.
    let mut t = dense_track(0..=60, walking_box);
    t.boxes[40].outside = true;
    assert_eq!(count(&t), 0);

    // Height: 75 px at 1080p is exactly 50 px at 720p and dropped; 76 is kept.
    let small = |h: f32| {
        dense_track(0..=60, move |f| {
            BBox::new(f as f32, 300.0, f as f32 + 30.0, 300.0 + h)
        })
    };
    assert_eq!(count(&small(75.0)), 0);
    assert_eq!(count(&small(76.0)), 7);

    // Boxes out of order give the same samples.
    let mut t = dense_track(0..=60, walking_box);
    t.boxes.reverse();
    assert_eq!(count(&t), 7);

    // Exactly 25 steps: one sample; 24: none.
    assert_eq!(count(&dense_track(0..=48, walking_box)), 1);
    assert_eq!(count(&dense_track(0..=47, walking_box)), 0);
}

#[test]
fn other_frame_rates_take_the_nearest_frame() {
    // 25 fps: step k takes frame round(5k / 3).
    assert_eq!(
        (0..7)
            .map(|k| frame_of_step(k, 25.0, 15.0))
            .collect::<Vec<_>>(),
        [0, 2, 3, 5, 7, 8, 10]
    );
    let src = SourceVideo::new(25.0, 1280, 720);
    let t = dense_track(0..=10, walking_box);
    let steps = resample_track(&t, &src, &SampleParams::default());
    let frames: Vec<u32> = steps.iter().map(|s| s.frame).collect();
    assert_eq!(frames, [0, 2, 3, 5, 7, 8, 10]);
    assert_eq!(
        steps.iter().map(|s| s.step).collect::<Vec<_>>(),
        [0, 1, 2, 3, 4, 5, 6]
    );

    // 10 fps: steps 0, 1, 2, 3 take frames 0, 1, 1, 2.
    let src = SourceVideo::new(10.0, 1280, 720);
    let t = dense_track(0..=2, walking_box);
    let steps = resample_track(&t, &src, &SampleParams::default());
    assert_eq!(
        steps.iter().map(|s| (s.step, s.frame)).collect::<Vec<_>>(),
        [(0, 0), (1, 1), (2, 1), (3, 2)]
    );

    // 60 fps keeps every 4th frame.
    assert_eq!(frame_of_step(3, 60.0, 15.0), 12);

    let bad = SourceVideo::new(0.0, 1280, 720);
    assert!(build_samples(&[], &bad, &SampleParams::default(), 0).is_err());
    let bad = SourceVideo::new(30.0, 0, 720);
    assert!(build_samples(&[], &bad, &SampleParams::default(), 0).is_err());
}

#[test]
fn observations_become_tracks() {
    // MOTChallenge-style: 1-based frames, top-left + size, ids in any order.
    let obs = vec![
        (2, 7, BBox::from_xywh(10.0, 20.0, 30.0, 60.0)),
        (1, 7, BBox::from_xywh(8.0, 20.0, 30.0, 60.0)),
        (1, -3, BBox::from_xywh(0.0, 0.0, 5.0, 5.0)),
    ];
    let tracks = tracks_from_observations(obs, 1, "pedestrian").unwrap();
    assert_eq!(tracks.len(), 2);
    assert_eq!(tracks[0].id, "-3");
    assert_eq!(tracks[1].id, "7");
    assert_eq!(tracks[1].label, "pedestrian");
    assert_eq!(
        tracks[1].boxes.iter().map(|b| b.frame).collect::<Vec<_>>(),
        [0, 1]
    );
    assert_eq!(tracks[1].boxes[1].bbox, BBox::new(10.0, 20.0, 40.0, 80.0));
    assert_eq!(tracks[1].boxes[1].bbox.to_xywh(), [10.0, 20.0, 30.0, 60.0]);

    let dup = tracks_from_observations([(5, 1, BBox::default()), (5, 1, BBox::default())], 1, "p");
    let err = dup.unwrap_err().to_string();
    assert!(err.contains("track 1") && err.contains("frame 5"), "{err}");
    let early = tracks_from_observations([(0, 1, BBox::default())], 1, "p").unwrap_err();
    assert!(early.to_string().contains("frame 0"), "{early}");
    let nan = tracks_from_observations([(1, 1, BBox::new(f32::NAN, 0.0, 1.0, 1.0))], 1, "p");
    assert!(nan.is_err());

    // The same builder works on them: a 30 fps 1280x720 tracker output.
    let walk = (1..=61).map(|f| (f, 4, BBox::from_xywh(2.0 * f as f32, 100.0, 40.0, 120.0)));
    let tracks = tracks_from_observations(walk, 1, "pedestrian").unwrap();
    let samples = build_samples(
        &tracks,
        &SourceVideo::new(30.0, 1280, 720),
        &SampleParams::default(),
        0,
    )
    .unwrap();
    assert_eq!(samples.len(), 7);
    // Step 9 is 0-based frame 18, MOT frame 19: x = 38 + 20 = 58.
    assert_eq!(samples[0].current(), Vec2::new(58.0, 160.0));
}

#[test]
fn mot_files_feed_the_same_builder() {
    // A tracker's output at 25 fps, 1920x1080: one walker over 2.4 s
    // (frames 1..=60), one detection line (id -1) that is not a track.
    let mut records: Vec<MotRecord> = (1..=60)
        .map(|f| MotRecord {
            frame: f,
            id: 3,
            x: 900.0 + 3.0 * f as f32,
            y: 400.0,
            w: 60.0,
            h: 150.0,
            conf: 1.0,
        })
        .collect();
    records.push(MotRecord {
        frame: 5,
        id: -1,
        x: 0.0,
        y: 0.0,
        w: 10.0,
        h: 10.0,
        conf: 0.4,
    });
    let path = std::env::temp_dir().join(format!("dtp-traj-{}-tracks.txt", std::process::id()));
    write_mot(&path, &records).unwrap();
    let back = read_mot(&path).unwrap();
    let _ = std::fs::remove_file(&path);
    let tracks = tracks_from_mot(&back, "pedestrian").unwrap();
    assert_eq!(tracks.len(), 1);
    assert_eq!(tracks[0].id, "3");
    let src = SourceVideo::new(25.0, 1920, 1080);
    let samples = build_samples(&tracks, &src, &SampleParams::default(), 0).unwrap();
    // 0-based frames 0..=59 cover steps 0..=35 (frame round(5k/3) <= 59):
    // 36 steps, 12 samples.
    assert_eq!(samples.len(), 12);
    // Step 9 is 0-based frame 15, MOT frame 16: x1 = 948 -> 632, centroid
    // 632 + 20 at 1280 px; y (400 + 550) / 2 * 2/3.
    let c = samples[0].current();
    assert!(
        (c.x - 652.0).abs() < 1e-3 && (c.y - 316.666_66).abs() < 1e-3,
        "{c}"
    );
}

/// The paper's CA baseline (SPEC.md's plain mean velocity) is the default
/// everywhere CA is computed; `last` is the option.
#[test]
fn ca_default_is_the_mean_velocity() {
    assert_eq!(CaParams::default().velocity, CaVelocity::Mean);
    assert_eq!(
        dtp::pipeline::ForecasterConfig::default().ca.velocity,
        CaVelocity::Mean
    );
}
