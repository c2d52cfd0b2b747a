//! Offline equals online: `dtp annotate` then `dtp forecast --tracks` gives,
//! byte for byte, the tracks and forecasts of `dtp forecast --detector` (one
//! pass), and `OnlinePipeline::push_frame` fed decoded frames with their
//! timestamps gives the same forecasts. On the demo clip (768x576, 10 fps,
//! so frames repeat on the 15 fps time base) with its replayed detections
//! (fast), the built-in HOG detector on the CPU (a few frames), and DTP
//! weights on the test adapter (a few frames). Then the type's edges: bad
//! frames named, duplicate timestamps dropped, gaps as lost frames.

mod common;

use std::path::{Path, PathBuf};

use dtp::data::forecasts::forecasts_csv;
use dtp::data::mot::MotRecord;
use dtp::detect::FileDetector;
use dtp::online::{OnlineConfig, OnlinePipeline, Step};
use dtp::trajectory::Forecast;

fn asset(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Offline (annotate, then forecast --tracks) and online (forecast
/// --detector) with the same options; returns (offline tracks, online
/// tracks, offline CSV, online CSV).
fn both(
    dir: &Path,
    detector: &str,
    chain: &[&str],
    forecast: &[&str],
) -> (String, String, String, String) {
    let video = asset("assets/demo/vtest_clip.mp4");
    let video = video.to_str().unwrap();
    let p = |n: &str| dir.join(n).to_str().unwrap().to_string();
    let (t_off, t_on, off, on) = (p("off.txt"), p("on.txt"), p("off.csv"), p("on.csv"));
    let mut a = vec![
        "annotate",
        "--video",
        video,
        "--detector",
        detector,
        "-o",
        &t_off,
    ];
    a.extend(chain);
    common::dtp_ok(&a);
    let mut f = vec!["forecast", "--video", video, "--tracks", &t_off, "-o", &off];
    f.extend(forecast);
    common::dtp_ok(&f);
    let mut o = vec![
        "forecast",
        "--video",
        video,
        "--detector",
        detector,
        "--tracks-out",
        &t_on,
        "-o",
        &on,
    ];
    o.extend(chain);
    o.extend(forecast);
    common::dtp_ok(&o);
    let r = |s: &str| read(Path::new(s));
    (r(&t_off), r(&t_on), r(&off), r(&on))
}

fn detections() -> String {
    format!("file:{}", asset("assets/demo/detections.txt").display())
}

#[test]
fn replayed_detections_give_the_offline_tracks_and_forecasts() {
    let dir = common::temp_dir("online", "file");
    // The default post-filters (tracks of 25+ steps), then none: online
    // drops the short tracks once the video has ended, as annotate does.
    for chain in [&[][..], &["--min-steps", "1"][..]] {
        let (t_off, t_on, off, on) = both(&dir, &detections(), chain, &[]);
        assert!(t_off.lines().count() > 50, "too few tracks to test with");
        assert!(off.lines().count() > 50, "too few forecasts to test with");
        assert_eq!(t_off, t_on, "tracks differ ({chain:?})");
        assert_eq!(off, on, "forecasts differ ({chain:?})");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn builtin_detector_online_equals_offline() {
    // HOG on the CPU is slow: forecast the first 14 frames (21 steps).
    let dir = common::temp_dir("online", "hog");
    let chain = ["--backend", "cpu", "--min-steps", "1"];
    let (t_off, t_on, off, on) = both(&dir, "builtin", &chain, &["--frames", "14"]);
    // Offline annotated the whole clip; tracks are causal, so online's are
    // its first 14 frames.
    let head: String = t_off
        .lines()
        .filter(|l| l.split(',').next().unwrap().parse::<u32>().unwrap() <= 14)
        .map(|l| format!("{l}\n"))
        .collect();
    assert!(!t_on.is_empty(), "no HOG tracks to test with");
    assert_eq!(head, t_on);
    assert!(
        off.lines().count() > 3,
        "too few forecasts to test with:\n{off}"
    );
    assert_eq!(off, on);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn dtp_forecasts_online_equal_offline() {
    // DTP on the test adapter: 11 frames (17 steps) give the first DTP rows.
    let dir = common::temp_dir("online", "dtp");
    let w = asset("models/dtp_vtest.safetensors");
    let forecast = ["--dtp-weights", w.to_str().unwrap(), "--frames", "11"];
    let (_, _, off, on) = both(&dir, &detections(), &["--min-steps", "1"], &forecast);
    // Column 4 is dtp_x1, empty on a row without DTP.
    let with_dtp = off
        .lines()
        .skip(1)
        .filter(|l| !l.split(',').nth(4).unwrap().is_empty())
        .count();
    assert!(with_dtp > 0, "no DTP forecasts to compare:\n{off}");
    assert_eq!(off, on);
    std::fs::remove_dir_all(&dir).ok();
}

/// FPL (loc and ego, random weights) in the one pass equals FPL over the
/// annotated tracks: the same histories, flows and batches.
#[test]
fn fpl_forecasts_online_equal_offline() {
    use dtp::models::fpl::{Fpl, FplTarget};
    let dir = common::temp_dir("online", "fpl");
    let w = dir.join("fpl.safetensors");
    let streams = "loc,ego".parse().unwrap();
    let mut fpl = Fpl::random(&streams, FplTarget::Correction, common::seed(90));
    // Loc normalised as training would (pixels), ego raw.
    fpl.norm.streams[0].1.mean = vec![640.0, 360.0, 150.0];
    fpl.norm.streams[0].1.std = vec![200.0, 90.0, 60.0];
    fpl.norm.target.std = vec![200.0, 90.0];
    fpl.save(&w).unwrap();
    let forecast = ["--fpl-weights", w.to_str().unwrap(), "--frames", "11"];
    let (_, _, off, on) = both(&dir, &detections(), &["--min-steps", "1"], &forecast);
    let header: Vec<&str> = off.lines().next().unwrap().split(',').collect();
    let x1 = header.iter().position(|c| *c == "fpl_x1").unwrap();
    let with_fpl = off
        .lines()
        .skip(1)
        .filter(|l| !l.split(',').nth(x1).unwrap().is_empty())
        .count();
    assert!(with_fpl > 0, "no FPL forecasts to compare:\n{off}");
    assert_eq!(off, on);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn push_frame_with_timestamps_gives_the_offline_forecasts() {
    let dir = common::temp_dir("online", "push");
    let video = asset("assets/demo/vtest_clip.mp4");
    let csv = dir.join("off.csv");
    let tracks = dir.join("off.txt");
    let (v, t, c) = (
        video.to_str().unwrap(),
        tracks.to_str().unwrap(),
        csv.to_str().unwrap(),
    );
    common::dtp_ok(&[
        "annotate",
        "--video",
        v,
        "--detector",
        &detections(),
        "--min-steps",
        "1",
        "-o",
        t,
    ]);
    common::dtp_ok(&["forecast", "--video", v, "--tracks", t, "-o", c]);
    let mut config = OnlineConfig::new(10.0);
    config.detector = detections().parse().unwrap();
    let mut online = OnlinePipeline::new(None, &config, None).unwrap();
    let mut all: Vec<Forecast> = Vec::new();
    for frame in dtp::data::video::VideoReader::open(&video).unwrap() {
        let f = frame.unwrap();
        let (w, h) = f.image.dimensions();
        // Timestamps from the container, whatever their origin.
        let steps = online
            .push_frame(f.image.as_raw(), w, h, f.timestamp.unwrap() + 100.0)
            .unwrap();
        all.extend(steps.into_iter().flat_map(|s| s.forecasts));
    }
    assert_eq!(forecasts_csv(&all), read(&csv));
    std::fs::remove_dir_all(&dir).ok();
}

/// A pipeline on 64x48 frames at 15 fps replaying one detection per frame
/// of a pedestrian walking right, without a GPU.
fn walker() -> OnlinePipeline<'static> {
    let records: Vec<MotRecord> = (1..=100)
        .map(|f| MotRecord {
            frame: f,
            id: -1,
            x: f as f32 * 0.2,
            y: 2.0,
            w: 10.0,
            h: 40.0,
            conf: 1.0,
        })
        .collect();
    let mut config = OnlineConfig::new(15.0);
    config.params.min_height = 0.0;
    config.params.tracker.n_init = 1;
    let det = Box::new(FileDetector::from_records(&records, "walker"));
    OnlinePipeline::with_detector(None, det, &config, None).unwrap()
}

const FRAME: [u8; 64 * 48 * 3] = [0u8; 64 * 48 * 3];

#[test]
fn bad_frames_are_named_and_late_ones_dropped() {
    let mut p = walker();
    let err = p
        .push_frame(&FRAME[1..], 64, 48, 0.0)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("frame 0") && err.contains("9215 bytes"),
        "{err}"
    );
    assert!(p.push_frame(&FRAME, 64, 48, 0.0).unwrap().len() == 1);
    let err = p.push_frame(&FRAME[..32 * 48 * 3], 32, 48, 1.0 / 15.0);
    let err = err.unwrap_err().to_string();
    assert!(err.contains("frame 1") && err.contains("32x48"), "{err}");
    // The same index again, or an earlier one: dropped and counted.
    assert!(p.push_frame(&FRAME, 64, 48, 0.01).unwrap().is_empty());
    assert!(p.push_frame(&FRAME, 64, 48, -1.0).unwrap().is_empty());
    assert_eq!(p.dropped(), 2);
    let err = p
        .push_frame(&FRAME, 64, 48, 3600.0)
        .unwrap_err()
        .to_string();
    assert!(err.contains("more than 60 s"), "{err}");
    assert!(p.push_frame(&FRAME, 64, 48, f64::NAN).is_err());
}

#[test]
fn a_gap_in_the_timestamps_is_lost_frames() {
    let mut p = walker();
    let mut steps: Vec<Step> = Vec::new();
    for i in 0..12 {
        steps.extend(p.push_frame(&FRAME, 64, 48, i as f64 / 15.0).unwrap());
    }
    assert!(
        steps.last().unwrap().forecasts.len() == 1,
        "CV after 10 steps"
    );
    // Frames 12 and 13 never come: their steps are lost, the track coasts
    // (DeepSORT reports a confirmed track missed in one frame only).
    let gap = p.push_frame(&FRAME, 64, 48, 14.0 / 15.0).unwrap();
    let kinds: Vec<(u64, bool, usize)> = gap
        .iter()
        .map(|s| (s.step, s.lost, s.tracks.len()))
        .collect();
    assert_eq!(kinds, [(12, true, 1), (13, true, 0), (14, false, 1)]);
    // The replayed file stayed in step: frame 14 (MOT frame 15) has its detection.
    assert_eq!(gap[2].tracks[0].frame, 15);
    assert!(!p.passes_length_filter(1), "fewer than 25 steps");
}

#[test]
fn forecast_takes_at_most_one_of_tracks_and_detector() {
    let dir = common::temp_dir("online", "args");
    let out = dir.join("f.csv");
    let base = ["forecast", "--video", "v.mp4", "-o", out.to_str().unwrap()];
    for (extra, want) in [
        // Neither: the built-in detector, which then finds no video.
        (&[][..], "v.mp4: No such file"),
        (
            &["--tracks", "t.txt", "--max-age", "5", "--min-steps", "2"][..],
            "--max-age, --min-steps set the detector, tracker and post-filters, which --tracks t.txt replaces",
        ),
        (
            &["--tracks", "t.txt", "--realtime"][..],
            "--realtime goes with --detector",
        ),
        (
            &["--tracks", "t.txt", "--jsonl", "-"][..],
            "--jsonl goes with --detector",
        ),
        (
            &["--tracks", "t.txt", "--detector", "builtin"][..],
            "cannot be used with",
        ),
        (
            &["--tracks", "t.txt", "--tracks-out", "u.txt"][..],
            "--tracks-out u.txt goes with --detector",
        ),
    ] {
        let args: Vec<&str> = base.iter().chain(extra).copied().collect();
        let out = common::dtp_output(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(want),
            "{extra:?}: {err}"
        );
    }
    let out = common::dtp_output(&["forecast", "--video", "v.mp4"]);
    let err = common::stderr_failed(&out);
    assert!(err.contains("nothing to write: give -o"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
