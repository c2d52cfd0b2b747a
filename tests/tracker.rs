//! DeepSORT on synthetic scenes, judged by the MOT metrics, and the MOT file
//! reader on bad input.

mod common;

use std::path::Path;

use dtp::annotate::metrics::{evaluate, IOU_THRESHOLD};
use dtp::annotate::tracker::{track_mot, MotionCost, Tracker, TrackerDetection, TrackerParams};
use dtp::annotate::MotMetrics;
use dtp::data::mot::{format_mot, parse_mot_bytes, parse_mot_str, read_mot, write_mot, MotRecord};
use dtp::Error;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn rec(frame: u32, id: i64, cx: f64, cy: f64, w: f64, h: f64) -> MotRecord {
    MotRecord {
        frame,
        id,
        x: (cx - w / 2.0) as f32,
        y: (cy - h / 2.0) as f32,
        w: w as f32,
        h: h as f32,
        conf: 1.0,
    }
}

/// Detections from ground truth: ids removed, centre jitter of `noise` px.
fn detect(gt: &[MotRecord], noise: f64, rng: &mut ChaCha8Rng) -> Vec<MotRecord> {
    gt.iter()
        .map(|r| MotRecord {
            id: -1,
            x: r.x + (rng.gen_range(-noise..=noise)) as f32,
            y: r.y + (rng.gen_range(-noise..=noise)) as f32,
            ..*r
        })
        .collect()
}

/// Predicted ids that best cover ground-truth id `gt_id` (at IoU >= 0.5).
fn ids_for(gt: &[MotRecord], pred: &[MotRecord], gt_id: i64) -> Vec<i64> {
    let mut ids: Vec<i64> = gt
        .iter()
        .filter(|g| g.id == gt_id)
        .filter_map(|g| {
            pred.iter()
                .filter(|p| p.frame == g.frame)
                .max_by(|a, b| iou(g, a).total_cmp(&iou(g, b)))
                .filter(|p| iou(g, p) >= IOU_THRESHOLD)
                .map(|p| p.id)
        })
        .collect();
    ids.sort_unstable();
    ids.dedup();
    ids
}

fn iou(a: &MotRecord, b: &MotRecord) -> f64 {
    let t = |r: &MotRecord| [r.x as f64, r.y as f64, r.w as f64, r.h as f64];
    dtp::annotate::iou_tlwh(t(a), t(b))
}

fn run(dets: &[MotRecord], cost: MotionCost) -> Vec<MotRecord> {
    let params = TrackerParams {
        motion_cost: cost,
        ..TrackerParams::default()
    };
    track_mot(dets, &params, 0.0).unwrap()
}

fn report(scene: &str, m: &MotMetrics) {
    eprintln!("{scene}: {}", m.summary());
}

/// Two pedestrians walking towards each other, 15 px apart vertically, boxes
/// overlapping for several frames; detections listed left to right, so the
/// order flips when they pass.
fn crossing_scene() -> (Vec<MotRecord>, Vec<MotRecord>) {
    let mut gt = Vec::new();
    for f in 1..=60u32 {
        let t = f as f64;
        gt.push(rec(f, 1, 100.0 + 4.0 * t, 300.0, 40.0, 100.0));
        gt.push(rec(f, 2, 340.0 - 4.0 * t, 315.0, 40.0, 100.0));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut dets = detect(&gt, 1.0, &mut rng);
    dets.sort_by(|a, b| a.frame.cmp(&b.frame).then(a.x.total_cmp(&b.x)));
    (gt, dets)
}

#[test]
fn crossing_pedestrians_keep_their_ids() {
    let (gt, dets) = crossing_scene();
    let pred = run(&dets, MotionCost::Gate);
    let m = evaluate(&gt, &pred, IOU_THRESHOLD);
    report("crossing (gate)", &m);
    assert_eq!(m.id_switches, 0);
    assert_eq!(ids_for(&gt, &pred, 1).len(), 1);
    assert_eq!(ids_for(&gt, &pred, 2).len(), 1);
    assert_ne!(ids_for(&gt, &pred, 1), ids_for(&gt, &pred, 2));
    // Only the two frames before confirmation are missed, per pedestrian.
    assert_eq!(m.misses, 4);
    assert_eq!(m.false_positives, 0);
    assert!(m.mota() > 0.96 && m.idf1() > 0.98, "{}", m.summary());

    // DeepSORT's tie-breaking, for the record (not asserted: it depends on
    // the solver's visiting order).
    let pred = run(&dets, MotionCost::Constant);
    report(
        "crossing (constant, DeepSORT-like)",
        &evaluate(&gt, &pred, IOU_THRESHOLD),
    );
}

#[test]
fn crossing_with_appearance_keeps_ids_even_with_constant_motion_cost() {
    let (gt, dets) = crossing_scene();
    // Appearance decides: constant motion cost cannot break the tie.
    let mut tracker = Tracker::new(TrackerParams {
        motion_cost: MotionCost::Constant,
        ..TrackerParams::default()
    })
    .unwrap();
    let mut pred = Vec::new();
    for f in 1..=60u32 {
        let frame_dets: Vec<TrackerDetection> = dets
            .iter()
            .filter(|d| d.frame == f)
            .map(|d| {
                // Which pedestrian it is: the one nearer its true centre.
                let truth = gt
                    .iter()
                    .filter(|g| g.frame == f)
                    .max_by(|a, b| iou(a, d).total_cmp(&iou(b, d)))
                    .unwrap();
                let feature = if truth.id == 1 {
                    vec![1.0, 0.1, 0.0]
                } else {
                    vec![0.0, 0.1, 1.0]
                };
                TrackerDetection {
                    tlwh: [d.x as f64, d.y as f64, d.w as f64, d.h as f64],
                    confidence: 1.0,
                    feature: Some(feature),
                }
            })
            .collect();
        tracker.step(&frame_dets).unwrap();
        for b in tracker.outputs() {
            pred.push(b.mot_record(f));
        }
    }
    let m = evaluate(&gt, &pred, IOU_THRESHOLD);
    report("crossing (appearance)", &m);
    assert_eq!(m.id_switches, 0);
    assert_eq!(m.pred_ids, 2);
}

#[test]
fn pedestrian_missed_for_ten_frames_keeps_its_id() {
    let mut gt = Vec::new();
    for f in 1..=60u32 {
        gt.push(rec(
            f,
            7,
            200.0 + 3.0 * f as f64,
            400.0 + 0.5 * f as f64,
            50.0,
            120.0,
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let dets: Vec<MotRecord> = detect(&gt, 1.0, &mut rng)
        .into_iter()
        .filter(|d| !(21..=30).contains(&d.frame))
        .collect();
    let pred = run(&dets, MotionCost::Gate);
    let m = evaluate(&gt, &pred, IOU_THRESHOLD);
    report("missed 10 frames", &m);
    assert_eq!(ids_for(&gt, &pred, 7).len(), 1, "a new id after the gap");
    assert_eq!(m.pred_ids, 1);
    assert_eq!(m.id_switches, 0);
    // Frames 1-2 (tentative) and 22-30 (missed, not reported) are misses; the
    // first missed frame is covered by the prediction.
    assert_eq!(m.misses, 2 + 9);
    assert_eq!(m.false_positives, 0);
}

#[test]
fn one_frame_false_positive_gives_no_track() {
    let mut gt = Vec::new();
    for f in 1..=40u32 {
        gt.push(rec(f, 1, 300.0 + 2.0 * f as f64, 300.0, 40.0, 100.0));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut dets = detect(&gt, 1.0, &mut rng);
    dets.push(rec(15, -1, 900.0, 200.0, 40.0, 100.0));
    // A flicker close to the real pedestrian too.
    dets.push(rec(25, -1, 420.0, 300.0, 40.0, 100.0));
    let pred = run(&dets, MotionCost::Gate);
    let m = evaluate(&gt, &pred, IOU_THRESHOLD);
    report("one-frame false positive", &m);
    assert_eq!(m.pred_ids, 1);
    assert_eq!(m.false_positives, 0);
    assert_eq!(m.id_switches, 0);
}

#[test]
fn entering_pedestrian_gets_a_new_id() {
    let mut gt = Vec::new();
    for f in 1..=60u32 {
        gt.push(rec(f, 1, 200.0 + 2.0 * f as f64, 300.0, 40.0, 100.0));
        if f >= 30 {
            // Enters from the right edge at frame 30.
            gt.push(rec(
                f,
                2,
                1260.0 - 5.0 * (f - 30) as f64,
                320.0,
                45.0,
                110.0,
            ));
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let dets = detect(&gt, 1.0, &mut rng);
    let pred = run(&dets, MotionCost::Gate);
    let m = evaluate(&gt, &pred, IOU_THRESHOLD);
    report("entering pedestrian", &m);
    let (a, b) = (ids_for(&gt, &pred, 1), ids_for(&gt, &pred, 2));
    assert_eq!((a.len(), b.len()), (1, 1));
    assert_ne!(a, b);
    assert_eq!(m.id_switches, 0);
    // The newcomer is reported from its third frame, as n_init = 3 requires.
    let first = pred.iter().filter(|p| p.id == b[0]).map(|p| p.frame).min();
    assert_eq!(first, Some(32));
}

#[test]
fn params_scale_with_fps() {
    let p = TrackerParams::default().at_fps(15.0);
    assert_eq!((p.max_age, p.n_init), (15, 2));
    let p = TrackerParams::default().at_fps(30.0);
    assert_eq!((p.max_age, p.n_init), (30, 3));
    assert!(Tracker::new(TrackerParams {
        max_iou_distance: f64::NAN,
        ..TrackerParams::default()
    })
    .is_err());
}

#[test]
fn metrics_on_a_hand_counted_case() {
    // gt 1 seen by pred 10 then pred 11 (one switch); gt 2 missed once; one
    // false positive far away.
    let mut gt = Vec::new();
    let mut pred = Vec::new();
    for f in 1..=4u32 {
        gt.push(rec(f, 1, 100.0, 100.0, 20.0, 40.0));
        gt.push(rec(f, 2, 300.0, 100.0, 20.0, 40.0));
        pred.push(rec(
            f,
            if f <= 2 { 10 } else { 11 },
            100.0,
            100.0,
            20.0,
            40.0,
        ));
        if f != 3 {
            pred.push(rec(f, 20, 301.0, 100.0, 20.0, 40.0));
        }
    }
    pred.push(rec(2, 30, 600.0, 100.0, 20.0, 40.0));
    let m = evaluate(&gt, &pred, IOU_THRESHOLD);
    assert_eq!((m.gt_boxes, m.pred_boxes), (8, 8));
    assert_eq!(
        (m.matches, m.misses, m.false_positives, m.id_switches),
        (7, 1, 1, 1)
    );
    assert!((m.mota() - (1.0 - 3.0 / 8.0)).abs() < 1e-12);
    // Identity: gt1<->10 (2 frames) or 11 (2), gt2<->20 (3): IDTP 5.
    assert_eq!(m.idtp, 5);
    assert!((m.idf1() - 10.0 / 16.0).abs() < 1e-12);
}

// ---- MOT files -------------------------------------------------------------

fn line_error(text: &str) -> (usize, String) {
    match parse_mot_str(text, Path::new("det.txt")) {
        Err(e @ Error::Line { line, .. }) => {
            let msg = e.to_string();
            assert!(msg.starts_with(&format!("det.txt:{line}: ")), "{msg}");
            (line, msg)
        }
        other => panic!("expected a line error, got {other:?}"),
    }
}

#[test]
fn malformed_lines_are_named_by_file_and_line() {
    let good = "1,-1,10,20,30,40,0.9,-1,-1,-1\n";
    let cases = [
        ("1,-1,10,20,30,40\n", "fields"),
        ("1,-1,10,abc,30,40,0.9,-1,-1,-1\n", "not a number"),
        ("1,-1,10,NaN,30,40,0.9,-1,-1,-1\n", "not finite"),
        ("1,-1,10,20,inf,40,0.9,-1,-1,-1\n", "not finite"),
        ("1,-1,10,20,-30,40,0.9,-1,-1,-1\n", "negative"),
        ("1,-1,10,20,30,-1,0.9,-1,-1,-1\n", "negative"),
        ("0,-1,10,20,30,40,0.9,-1,-1,-1\n", "1-based"),
        ("2.5,-1,10,20,30,40,0.9,-1,-1,-1\n", "whole"),
        ("1,1.5,10,20,30,40,0.9,-1,-1,-1\n", "whole"),
        ("1,-1,10,20,30,40,0.9,-1,-1,-1,7\n", "fields"),
        ("1,-1,10,20,1e39,40,0.9,-1,-1,-1\n", "range"),
    ];
    for (bad, what) in cases {
        let text = format!("{good}\n{good}{bad}{good}");
        let (line, msg) = line_error(&text);
        assert_eq!(line, 4, "{msg}");
        assert!(msg.contains(what), "{msg} should say {what}");
    }
    let bytes = [good.as_bytes(), b"1,-1,\xff,2,3,4,1,-1,-1,-1\n"].concat();
    let e = parse_mot_bytes(&bytes, Path::new("det.txt")).unwrap_err();
    assert!(e.to_string().starts_with("det.txt:2: "), "{e}");
}

#[test]
fn read_names_the_file() {
    let dir = common::temp_dir("tracker", "read");
    let path = dir.join("det.txt");
    std::fs::write(&path, "1,-1,1,2,3,4,1,-1,-1,-1\r\n2,-1,1,2,3\r\n").unwrap();
    let e = read_mot(&path).unwrap_err().to_string();
    assert!(e.contains("det.txt:2: "), "{e}");
    let e = read_mot(dir.join("missing.txt")).unwrap_err().to_string();
    assert!(e.contains("missing.txt"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn cli_reports_the_bad_line() {
    let dir = common::temp_dir("tracker", "cli");
    let det = dir.join("det.txt");
    std::fs::write(&det, "1,-1,1,2,3,4,1,-1,-1,-1\n2,-1,1,2,x,4,1,-1,-1,-1\n").unwrap();
    let out = common::dtp_command()
        .args(["track", "--fps", "30", "-o"])
        .arg(dir.join("tracks.txt"))
        .arg("--detections")
        .arg(&det)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("det.txt:2: field 5 (w) is not a number"),
        "{stderr}"
    );
    assert!(!dir.join("tracks.txt").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn write_then_read_gives_the_records_back() {
    let (gt, _) = crossing_scene();
    let dir = common::temp_dir("tracker", "round-trip");
    let path = dir.join("tracks.txt");
    write_mot(&path, &gt).unwrap();
    assert_eq!(read_mot(&path).unwrap(), gt);
    // Nothing but the file itself is left behind.
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Bounded stand-in for the cargo-fuzz target (fuzz/): random bytes and
/// mutated valid lines must give records or a line error, never a panic, and
/// whatever parses must survive a write/read round trip.
#[test]
fn parser_survives_garbage() {
    let seed = std::env::var("DTP_TEST_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0xD7B);
    eprintln!("seed {seed}");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let alphabet = b"0123456789,.-+eE naNifINF\n\r\t\xff";
    let valid = "12,3,10.5,20,30,40,0.9,-1,-1,-1\n";
    for _ in 0..20_000 {
        let bytes: Vec<u8> = if rng.gen_bool(0.5) {
            let n = rng.gen_range(0..64);
            (0..n)
                .map(|_| alphabet[rng.gen_range(0..alphabet.len())])
                .collect()
        } else {
            let mut b = valid.repeat(rng.gen_range(1..4)).into_bytes();
            for _ in 0..rng.gen_range(1..4) {
                let i = rng.gen_range(0..b.len());
                match rng.gen_range(0..3) {
                    0 => b[i] = alphabet[rng.gen_range(0..alphabet.len())],
                    1 => {
                        b.remove(i);
                    }
                    _ => b.insert(i, alphabet[rng.gen_range(0..alphabet.len())]),
                }
            }
            b
        };
        match parse_mot_bytes(&bytes, Path::new("fuzz.txt")) {
            Ok(recs) => {
                for r in &recs {
                    assert!(r.frame >= 1 && r.w >= 0.0 && r.h >= 0.0 && r.x.is_finite());
                }
                let again = parse_mot_str(&format_mot(&recs), Path::new("again")).unwrap();
                assert_eq!(again, recs);
                // And the tracker takes whatever the reader accepts.
                track_mot(&recs, &TrackerParams::default(), f32::MIN).unwrap();
            }
            Err(Error::Line { line, .. }) => {
                assert!(line >= 1 && line <= bytes.split(|&b| b == b'\n').count())
            }
            Err(e) => panic!("unexpected error {e}"),
        }
    }
}

#[test]
fn duplicate_id_in_a_frame_is_refused_with_file_and_line() {
    let text = "1,3,1,2,3,4,1,-1,-1,-1\n1,4,1,2,3,4,1,-1,-1,-1\n2,3,1,2,3,4,1,-1,-1,-1\n\
                1,3,5,6,7,8,1,-1,-1,-1\n";
    let (line, msg) = line_error(text);
    assert_eq!(line, 4, "{msg}");
    assert!(
        msg.contains("id 3") && msg.contains("frame 1") && msg.contains("line 1"),
        "{msg}"
    );
    let e = parse_mot_bytes(text.as_bytes(), Path::new("det.txt")).unwrap_err();
    assert!(e.to_string().starts_with("det.txt:4: "), "{e}");
    // Detections (id -1) share a frame freely.
    let dets = "1,-1,1,2,3,4,1,-1,-1,-1\n1,-1,5,6,7,8,1,-1,-1,-1\n";
    assert_eq!(parse_mot_str(dets, Path::new("det.txt")).unwrap().len(), 2);
}

#[test]
fn utf8_bom_is_stripped() {
    let text = "\u{feff}1,2,10,20,30,40,1,-1,-1,-1\n2,2,11,20,30,40,1,-1,-1,-1\n";
    let want = parse_mot_str(&text[3..], Path::new("t.txt")).unwrap();
    assert_eq!(parse_mot_str(text, Path::new("t.txt")).unwrap(), want);
    assert_eq!(
        parse_mot_bytes(text.as_bytes(), Path::new("t.txt")).unwrap(),
        want
    );
    // Only at the start of the file: elsewhere it is a bad field.
    let inner = "1,2,10,20,30,40,1,-1,-1,-1\n\u{feff}2,2,11,20,30,40,1,-1,-1,-1\n";
    assert_eq!(line_error(inner).0, 2);
}

#[test]
fn track_and_mot_eval_refuse_bad_inputs_clearly() {
    let dir = common::temp_dir("tracker", "cli-inputs");
    let good = dir.join("good.txt");
    std::fs::write(
        &good,
        "1,1,10,20,30,40,1,-1,-1,-1\n2,1,11,20,30,40,1,-1,-1,-1\n",
    )
    .unwrap();
    let dup = dir.join("dup.txt");
    std::fs::write(
        &dup,
        "1,1,10,20,30,40,1,-1,-1,-1\n1,1,50,20,30,40,1,-1,-1,-1\n",
    )
    .unwrap();
    let empty = dir.join("empty.txt");
    std::fs::write(&empty, "\n").unwrap();
    let dtp = |args: &[&std::ffi::OsStr]| {
        let out = common::dtp_command().args(args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        (out.status.success(), stdout, stderr)
    };
    let o = dir.join("out.txt");
    let (ok, _, err) = dtp(&[
        "track".as_ref(),
        "--fps".as_ref(),
        "30".as_ref(),
        "--detections".as_ref(),
        dup.as_os_str(),
        "-o".as_ref(),
        o.as_os_str(),
    ]);
    assert!(
        !ok && err.contains("dup.txt:2: ") && err.contains("id 1"),
        "{err}"
    );
    assert!(!o.exists());
    for (gt, pred) in [(&dup, &good), (&good, &dup)] {
        let (ok, _, err) = dtp(&[
            "mot-eval".as_ref(),
            "--gt".as_ref(),
            gt.as_os_str(),
            "--pred".as_ref(),
            pred.as_os_str(),
        ]);
        assert!(!ok && err.contains("dup.txt:2: "), "{err}");
    }
    // Empty ground truth: no metric is defined, so an error, never NaN.
    let (ok, out, err) = dtp(&[
        "mot-eval".as_ref(),
        "--gt".as_ref(),
        empty.as_os_str(),
        "--pred".as_ref(),
        good.as_os_str(),
    ]);
    assert!(
        !ok && err.contains("empty.txt") && err.contains("no boxes"),
        "{err}"
    );
    assert!(!out.contains("NaN") && !err.contains("NaN"), "{out}{err}");
    // Empty predictions: defined metrics (all misses), a warning, no NaN.
    let (ok, out, err) = dtp(&[
        "mot-eval".as_ref(),
        "--gt".as_ref(),
        good.as_os_str(),
        "--pred".as_ref(),
        empty.as_os_str(),
    ]);
    assert!(ok, "{err}");
    assert!(
        err.contains("empty.txt") && err.contains("no boxes"),
        "{err}"
    );
    assert!(!out.contains("NaN") && out.contains("MOTA 0.0%"), "{out}");
    // Empty detections: a warning, and an empty track file.
    let (ok, _, err) = dtp(&[
        "track".as_ref(),
        "--fps".as_ref(),
        "30".as_ref(),
        "--detections".as_ref(),
        empty.as_os_str(),
        "-o".as_ref(),
        o.as_os_str(),
    ]);
    assert!(
        ok && err.contains("empty.txt") && err.contains("no boxes"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn metrics_of_empty_sides_are_not_nan() {
    let gt = [rec(1, 1, 50.0, 50.0, 10.0, 20.0)];
    // No predictions: every ground-truth box is missed; what divides by the
    // predictions or the matches is undefined and says so.
    let m = evaluate(&gt, &[], IOU_THRESHOLD);
    assert_eq!((m.mota(), m.idf1(), m.recall()), (0.0, 0.0, 0.0));
    let s = m.summary();
    assert!(
        !s.contains("NaN") && s.contains("precision n/a") && s.contains("MOTP n/a"),
        "{s}"
    );
    // No ground truth: MOTA, recall and IDR are undefined.
    let s = evaluate(&[], &gt, IOU_THRESHOLD).summary();
    assert!(!s.contains("NaN") && s.contains("MOTA n/a"), "{s}");
}
