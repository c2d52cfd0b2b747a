//! FPL in the streaming pipeline (`pipeline::fpl`, `dtp forecast
//! --fpl-weights`, `dtp eval --fpl-weights`): each forecast is the model's
//! CPU reference on the streams training builds (loc from the tracks file,
//! ego from `train::egomotion::compute_ego`, pose from a `dtp pose` file),
//! and bad inputs are errors naming what is wrong.

mod common;

use std::path::Path;

use dtp::data::poses::{poses_csv, read_poses, Keypoint, Pose};
use dtp::data::timebase::{frame_of_step, WORK_H, WORK_W};
use dtp::data::tracks::read_tracks;
use dtp::flow::FlowBackend;
use dtp::models::fpl::{
    ego_stream, forecast, loc_stream, normalise_pose, Fpl, FplStream, FplStreams, FplTarget, Stats,
    EGO_DIM, TARGET_LEN,
};
use dtp::pipeline::fpl::FplSetup;
use dtp::pipeline::run::{run, RunOptions};
use dtp::tensor::Tensor;
use dtp::train::egomotion::compute_ego;
use dtp::trajectory::{constant_velocity, BBox, CvParams, Forecast, FUTURE, PAST};
use glam::Vec2;

fn demo(name: &str) -> String {
    format!("{}/assets/demo/{name}", env!("CARGO_MANIFEST_DIR"))
}

/// A random FPL over `streams` with normalisation of the scale real
/// samples have (pixels for loc, unit for the others).
fn model(streams: &str, target: FplTarget, seed: u64) -> Fpl {
    let streams: FplStreams = streams.parse().unwrap();
    let mut fpl = Fpl::random(&streams, target, seed);
    for (s, st) in &mut fpl.norm.streams {
        if *s == FplStream::Loc {
            *st = Stats {
                mean: vec![640.0, 360.0, 150.0],
                std: vec![210.0, 90.0, 60.0],
            };
        } else {
            st.mean = (0..s.dim()).map(|c| 0.01 * c as f32).collect();
            st.std = (0..s.dim()).map(|c| 0.5 + 0.02 * c as f32).collect();
        }
    }
    fpl.norm.target.std = vec![210.0, 90.0];
    fpl
}

/// A pose for every tracked box of the demo clip: keypoints spread over
/// the box (frame-dependent), some not found.
fn poses_of(tracks: &Path) -> Vec<Pose> {
    let (boxes, _) = read_tracks(tracks).unwrap();
    let mut out = Vec::new();
    for (&frame, list) in &boxes {
        for (id, b) in list {
            let keypoints = std::array::from_fn(|j| Keypoint {
                x: b.x1 + (b.x2 - b.x1) * ((j * 7 + frame as usize) % 11) as f32 / 10.0,
                y: b.y1 + (b.y2 - b.y1) * j as f32 / 17.0,
                score: 3.0,
                found: (j + frame as usize + *id as usize) % 9 != 4,
            });
            out.push(Pose {
                track: *id,
                frame,
                time: frame as f64 / 10.0,
                keypoints,
            });
        }
    }
    out
}

/// What FPL should forecast for each of `forecasts` with an FPL column:
/// the streams built as training builds them, through the CPU reference.
/// Returns (pipeline, expected) corrections over CV, flattened.
fn expected(
    fpl: &Fpl,
    forecasts: &[Forecast],
    poses: Option<&dtp::data::poses::Poses>,
) -> (Vec<f32>, Vec<f32>) {
    let video = demo("vtest_clip.mp4");
    let (tracks, _) = read_tracks(Path::new(&demo("tracks.txt"))).unwrap();
    let last = forecasts.iter().map(|f| f.step).max().unwrap();
    // The clip is 10 fps at a constant rate.
    let frame_of = |step: u64| frame_of_step(step, 10.0, 15.0);
    let ego = fpl.streams().contains(FplStream::Ego).then(|| {
        let t = compute_ego(
            Path::new(&video),
            &FlowBackend::Farneback,
            Some(common::gpu()),
            Some(last),
        )
        .unwrap();
        for (step, (frame, _)) in &t.rows {
            assert_eq!(*frame, frame_of(*step), "step {step}");
        }
        t
    });
    let (sx, sy) = (WORK_W as f64 / 768.0, WORK_H as f64 / 576.0);
    let (mut got, mut want) = (Vec::new(), Vec::new());
    for f in forecasts.iter().filter(|f| f.fpl.is_some()) {
        let first = f.step + 1 - PAST as u64;
        let boxes: [BBox; PAST] = std::array::from_fn(|i| {
            let frame = frame_of(first + i as u64);
            let (_, b) = tracks[&frame].iter().find(|(id, _)| *id == f.id).unwrap();
            b.scaled(sx, sy)
        });
        let past: [Vec2; PAST] = std::array::from_fn(|i| boxes[i].centroid());
        for (a, b) in past.iter().zip(&f.past) {
            assert!((*a - *b).length() < 1e-3, "track {} step {}", f.id, f.step);
        }
        let inputs: Vec<Tensor> = fpl
            .streams()
            .iter()
            .map(|s| {
                let mut row = match s {
                    FplStream::Loc => loc_stream(&past, &boxes).concat(),
                    FplStream::Ego => {
                        let flows: [[f32; EGO_DIM]; PAST - 1] = std::array::from_fn(|i| {
                            ego.as_ref().unwrap().rows[&(first + 1 + i as u64)].1
                        });
                        ego_stream(&flows).concat()
                    }
                    FplStream::Pose => {
                        let mut out = vec![0f32; s.dim() * PAST];
                        for i in 0..PAST {
                            let p = poses
                                .unwrap()
                                .get(f.id, frame_of(first + i as u64))
                                .unwrap();
                            for (c, v) in normalise_pose(p).into_iter().enumerate() {
                                out[c * PAST + i] = v;
                            }
                        }
                        out
                    }
                };
                fpl.norm.stream(s).unwrap().normalise(&mut row);
                Tensor::new(vec![1, s.dim(), PAST], row).unwrap()
            })
            .collect();
        let y = fpl.forward(&inputs).unwrap();
        assert_eq!(y.len(), TARGET_LEN);
        let std = [fpl.norm.target.std[0], fpl.norm.target.std[1]];
        let w = forecast(&past, fpl.target, std, y.data());
        let cv = constant_velocity(&f.past, &CvParams::default());
        for k in 0..FUTURE {
            let g = f.fpl.unwrap()[k] - cv[k];
            let e = w[k] - cv[k];
            got.extend([g.x, g.y]);
            want.extend([e.x, e.y]);
        }
    }
    (got, want)
}

/// The first 20 frames of the demo clip (30 steps; flow on lavapipe is slow).
fn run_demo(gpu: bool, setup: FplSetup) -> Vec<Forecast> {
    let opts = RunOptions {
        fpl: Some(setup),
        max_frames: Some(20),
        ..RunOptions::new(demo("vtest_clip.mp4"), demo("tracks.txt"))
    };
    run(gpu.then(common::gpu), &opts, None).unwrap().forecasts
}

/// loc + ego on the device: every forecast with 9 flows before it has an
/// FPL column, equal to the reference on the training streams. (The
/// displacement target differs only in `forecast`, checked in its module.)
#[test]
fn pipeline_fpl_is_the_model_on_the_training_streams() {
    let seed = common::seed(70);
    {
        let target = FplTarget::Correction;
        let fpl = model("loc,ego", target, seed);
        let setup = FplSetup::new(fpl.clone(), None, Path::new("fpl.safetensors")).unwrap();
        let forecasts = run_demo(true, setup);
        let with = forecasts.iter().filter(|f| f.fpl.is_some()).count();
        // Step 0 has no flow into it, so a track there waits one step more
        // than CV does; every other forecast has FPL.
        let first_steps = forecasts
            .iter()
            .filter(|f| f.step == PAST as u64 - 1)
            .count();
        assert_eq!(with + first_steps, forecasts.len(), "{target:?}");
        assert!(with > 10, "{with} FPL forecasts");
        let (got, want) = expected(&fpl, &forecasts, None);
        common::assert_close(&format!("{target:?}: FPL over CV"), &got, &want, 1e-4);
    }
}

/// loc + pose on the CPU references (no adapter), poses looked up by the
/// source frame of each step; a pose missing for a tracked box is an error
/// naming the poses file, the track and the frame.
#[test]
fn pose_stream_reads_the_poses_file_by_frame() {
    let dir = common::temp_dir("fpl_pipeline", "pose");
    let seed = common::seed(71);
    let fpl = model("loc,pose", FplTarget::Correction, seed);
    let all = poses_of(Path::new(&demo("tracks.txt")));
    let path = dir.join("poses.csv");
    std::fs::write(&path, poses_csv(&all)).unwrap();
    let poses = read_poses(&path).unwrap();
    let setup = FplSetup::new(fpl.clone(), Some(poses.clone()), Path::new("w")).unwrap();
    let forecasts = run_demo(false, setup);
    assert!(
        forecasts.iter().all(|f| f.fpl.is_some()),
        "loc and pose need no flow"
    );
    let (got, want) = expected(&fpl, &forecasts, Some(&poses));
    common::assert_close("loc,pose: FPL over CV", &got, &want, 1e-4);

    // Track 2 loses its pose at frame 7.
    let holed: Vec<Pose> = all
        .into_iter()
        .filter(|p| !(p.track == 2 && p.frame == 7))
        .collect();
    let path = dir.join("holed.csv");
    std::fs::write(&path, poses_csv(&holed)).unwrap();
    let setup = FplSetup::new(
        fpl.clone(),
        Some(read_poses(&path).unwrap()),
        Path::new("w"),
    )
    .unwrap();
    let opts = RunOptions {
        fpl: Some(setup),
        ..RunOptions::new(demo("vtest_clip.mp4"), demo("tracks.txt"))
    };
    let e = run(None, &opts, None)
        .err()
        .expect("a pose missing")
        .to_string();
    assert!(
        e.contains("holed.csv") && e.contains("track 2") && e.contains('7'),
        "{e}"
    );
    // A pose model without poses is refused, naming the weights.
    let e = FplSetup::new(fpl, None, Path::new("pose-model.safetensors"))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("pose-model.safetensors") && e.contains("--poses"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `dtp forecast --fpl-weights`: the CSV's fpl columns; a DTP file given
/// as FPL weights and the reverse, and --poses with --detector, are refused.
#[test]
fn forecast_cli_writes_fpl_columns_and_refuses_wrong_files() {
    let dir = common::temp_dir("fpl_pipeline", "cli");
    let fpl_path = dir.join("fpl.safetensors");
    model("loc", FplTarget::Correction, common::seed(72))
        .save(&fpl_path)
        .unwrap();
    let csv = dir.join("f.csv");
    let (video, tracks) = (demo("vtest_clip.mp4"), demo("tracks.txt"));
    let base = |weights: (&str, &Path), extra: &[&str]| {
        let mut args = vec![
            "forecast".to_string(),
            "--video".into(),
            video.clone(),
            "--frames".into(),
            "20".into(),
            "-o".into(),
            csv.display().to_string(),
            weights.0.into(),
            weights.1.display().to_string(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        common::dtp_output(&args)
    };
    let out = base(("--fpl-weights", &fpl_path), &["--tracks", &tracks]);
    let stderr = common::stderr_ok(&out);
    assert!(stderr.contains("with FPL"), "{stderr}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header.len(), 4 + 4 * 30);
    let x1 = header.iter().position(|c| *c == "fpl_x1").unwrap();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert!(!rows.is_empty());
    for r in &rows {
        assert_eq!(r.len(), header.len());
        assert!(
            r[x1].parse::<f32>().is_ok(),
            "a loc model forecasts every row: {r:?}"
        );
    }

    // A DTP file as FPL weights, and an FPL file as DTP weights.
    let dtp_path = dir.join("dtp.safetensors");
    dtp::models::DtpModel {
        net: dtp::models::ResNet18::random(18, 1),
        input: dtp::models::DtpInput::Flow(9),
        target: dtp::models::DtpTarget::Correction,
        input_size: 224,
    }
    .save(&dtp_path, dtp::models::weights::SaveDtype::F32, &[])
    .unwrap();
    let e = common::stderr_failed(&base(("--fpl-weights", &dtp_path), &["--tracks", &tracks]));
    assert!(e.contains("dtp.safetensors") && e.contains("DTP"), "{e}");
    let e = common::stderr_failed(&base(("--dtp-weights", &fpl_path), &["--tracks", &tracks]));
    assert!(e.contains("fpl.safetensors") && e.contains("FPL"), "{e}");
    // A poses file names a tracks file's tracks, not the detect-and-track
    // pass's own.
    let poses = dir.join("poses.csv");
    std::fs::write(&poses, "").unwrap();
    let e = common::stderr_failed(&base(
        ("--fpl-weights", &fpl_path),
        &["--detector", "hog", "--poses", poses.to_str().unwrap()],
    ));
    assert!(e.contains("--poses") && e.contains("--tracks"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
