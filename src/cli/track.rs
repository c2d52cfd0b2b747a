//! `dtp track`: DeepSORT alone on a MOTChallenge detection file.

use std::path::PathBuf;

use crate::annotate::tracker::track_mot;
use crate::cli::options::TrackerArgs;
use crate::cli::Global;
use crate::data::mot::{read_mot, write_mot};
use crate::error::Result;

/// Track MOTChallenge detections with DeepSORT (motion and IoU; no appearance
/// embeddings from a file) and write the confirmed tracks per frame, as the
/// reference DeepSORT application does: a confirmed track matched in a frame
/// or missed only in it, with its Kalman-filtered box. No post-filters.
///
/// Durations are given in frames at 30 fps (DeepSORT's reference rate) and
/// scaled to the input by fps/30, rounded, at least 1: at --fps 30 they are
/// used as given; at 15 fps, max age 30 becomes 15 frames (one second) and
/// n-init 3 becomes 2.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Detections, MOTChallenge text (`frame,id,x,y,w,h,conf,-1,-1,-1`).
    #[arg(long)]
    pub detections: PathBuf,
    /// Frame rate of the detected sequence.
    #[arg(long, value_parser = crate::cli::bounded::range(0.1_f64, 1000.0_f64))]
    pub fps: f64,
    /// Output tracks, MOTChallenge text (written atomically).
    #[arg(short, long)]
    pub output: PathBuf,
    #[command(flatten)]
    pub tracker: TrackerArgs,
    /// Detections with lower confidence are dropped before tracking
    /// (the reference application's default).
    #[arg(long, default_value_t = 0.8, value_parser = crate::cli::bounded::range(-1e9_f32, 1e9_f32))]
    pub min_confidence: f32,
}

pub fn run(args: Args, _global: &Global) -> Result<()> {
    let inputs = [("--detections", args.detections.as_path())];
    crate::data::atomic::check_outputs(&[("-o", &args.output)], &inputs)?;
    let params = args.tracker.params().at_fps(args.fps);
    let dets = read_mot(&args.detections)?;
    if dets.is_empty() {
        log::warn!(
            "{}: no boxes: the track file will be empty",
            args.detections.display()
        );
    }
    let degenerate = dets.iter().filter(|r| r.w <= 0.0 || r.h <= 0.0).count();
    if degenerate > 0 {
        log::warn!(
            "{}: {degenerate} boxes with zero width or height ignored",
            args.detections.display()
        );
    }
    let tracks = track_mot(&dets, &params, args.min_confidence)?;
    write_mot(&args.output, &tracks)?;
    let mut ids: Vec<i64> = tracks.iter().map(|r| r.id).collect();
    ids.sort_unstable();
    ids.dedup();
    eprintln!(
        "{} detections -> {} boxes in {} tracks (max age {} frames, n_init {} at {} fps) -> {}",
        dets.len(),
        tracks.len(),
        ids.len(),
        params.max_age,
        params.n_init,
        args.fps,
        args.output.display()
    );
    Ok(())
}
