//! The JAAD tracking experiment, shared by tests/jaad_tracking.rs (a few
//! videos) and examples/jaad_tracking.rs (all of them): ground-truth boxes of
//! a video, perturbed (centre jitter, size jitter, dropped boxes), tracked by
//! DeepSORT, and scored against the unperturbed boxes with the MOT metrics.
//!
//! A small local reader of the CVAT XML, on purpose: the crate's JAAD reader
//! is written elsewhere, and this experiment needs only boxes and flags.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use dtp::annotate::metrics::MotAccumulator;
use dtp::annotate::tracker::{track_mot, MotionCost, TrackerParams};
use dtp::data::mot::{write_mot, MotRecord};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// JAAD videos are 30 fps.
pub const JAAD_FPS: f64 = 30.0;

pub fn annotations_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/jaad/annotations")
}

/// Ground-truth tracks of one video as MOT records: frame = JAAD frame + 1,
/// id = 1-based index of the `<track>` element. Boxes with `outside="1"` or
/// `occluded="1"` are dropped (the protocol's rule), and tracks whose label is
/// not in `labels`.
pub fn read_ground_truth(path: &Path, labels: &[&str]) -> Result<Vec<MotRecord>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let doc = roxmltree::Document::parse(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = Vec::new();
    let tracks = doc
        .root_element()
        .children()
        .filter(|n| n.has_tag_name("track"));
    for (k, track) in tracks.enumerate() {
        if !labels.contains(&track.attribute("label").unwrap_or("")) {
            continue;
        }
        for b in track.children().filter(|n| n.has_tag_name("box")) {
            if b.attribute("outside") == Some("1") || b.attribute("occluded") == Some("1") {
                continue;
            }
            let num = |name: &str| -> Result<f64, String> {
                b.attribute(name)
                    .and_then(|v| v.parse::<f64>().ok())
                    .ok_or_else(|| format!("{}: box without a numeric `{name}`", path.display()))
            };
            let (frame, x1, y1, x2, y2) = (
                num("frame")?,
                num("xtl")?,
                num("ytl")?,
                num("xbr")?,
                num("ybr")?,
            );
            if !(x2 > x1 && y2 > y1) {
                continue;
            }
            out.push(MotRecord {
                frame: frame as u32 + 1,
                id: k as i64 + 1,
                x: x1 as f32,
                y: y1 as f32,
                w: (x2 - x1) as f32,
                h: (y2 - y1) as f32,
                conf: 1.0,
            });
        }
    }
    out.sort_by_key(|r| (r.frame, r.id));
    Ok(out)
}

/// The perturbation: each box is dropped with probability `drop`; the others
/// get their centre moved by N(0, (noise*h)^2) on each axis and their width
/// and height multiplied by exp(N(0, noise^2)) each. Ids are removed.
#[derive(Clone, Copy, Debug)]
pub struct Perturbation {
    pub noise: f64,
    pub drop: f64,
    pub seed: u64,
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller; u1 in (0, 1] keeps the log finite.
    let u1: f64 = 1.0 - rng.gen::<f64>();
    let u2: f64 = rng.gen();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

pub fn perturb(gt: &[MotRecord], p: &Perturbation, video: u64) -> Vec<MotRecord> {
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed ^ video.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let mut out = Vec::new();
    for r in gt {
        if rng.gen_bool(p.drop) {
            continue;
        }
        let h = r.h as f64;
        let cx = r.x as f64 + r.w as f64 / 2.0 + p.noise * h * normal(&mut rng);
        let cy = r.y as f64 + h / 2.0 + p.noise * h * normal(&mut rng);
        let w = r.w as f64 * (p.noise * normal(&mut rng)).exp();
        let h = h * (p.noise * normal(&mut rng)).exp();
        out.push(MotRecord {
            id: -1,
            x: (cx - w / 2.0) as f32,
            y: (cy - h / 2.0) as f32,
            w: w as f32,
            h: h as f32,
            ..*r
        });
    }
    out
}

/// Metrics summed over videos, one accumulator per cascade cost.
pub struct Experiment {
    pub costs: Vec<MotionCost>,
    pub results: Vec<MotAccumulator>,
    pub videos: usize,
    /// Per video: its number and one metrics line per cost.
    pub per_video: Vec<(u32, Vec<dtp::annotate::MotMetrics>)>,
}

/// Runs the experiment on `videos` (numbers, 1-based) that exist on disk.
/// With `write`, each video's ground truth, detections and tracks go to
/// `write/video_NNNN/{gt,det,<cost>}.txt` for tools/jaad_deepsort_compare.py.
pub fn run(
    videos: &[u32],
    labels: &[&str],
    p: &Perturbation,
    costs: &[MotionCost],
    write: Option<&Path>,
) -> Experiment {
    let mut ex = Experiment {
        costs: costs.to_vec(),
        results: vec![MotAccumulator::default(); costs.len()],
        videos: 0,
        per_video: Vec::new(),
    };
    for &v in videos {
        let path = annotations_dir().join(format!("video_{v:04}.xml"));
        if !path.exists() {
            continue;
        }
        let gt = read_ground_truth(&path, labels).unwrap();
        let dets = perturb(&gt, p, v as u64);
        let dir = write.map(|w| w.join(format!("video_{v:04}")));
        if let Some(d) = &dir {
            std::fs::create_dir_all(d).unwrap();
            write_mot(d.join("gt.txt"), &gt).unwrap();
            write_mot(d.join("det.txt"), &dets).unwrap();
        }
        let mut line = Vec::new();
        for (acc, &cost) in ex.results.iter_mut().zip(costs) {
            let params = TrackerParams {
                motion_cost: cost,
                ..TrackerParams::default()
            }
            .at_fps(JAAD_FPS);
            let pred = track_mot(&dets, &params, 0.0).unwrap();
            if let Some(d) = &dir {
                write_mot(d.join(format!("{cost:?}.txt").to_lowercase()), &pred).unwrap();
            }
            line.push(acc.add_sequence(&gt, &pred));
        }
        ex.per_video.push((v, line));
        ex.videos += 1;
    }
    ex
}
