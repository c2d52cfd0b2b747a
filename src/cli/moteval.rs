//! `dtp mot-eval`: MOT metrics of a track file against ground truth.

use std::path::PathBuf;

use crate::annotate::metrics::evaluate;
use crate::cli::Global;
use crate::data::mot::read_mot;
use crate::error::{Error, Result};

/// Compare tracks with ground-truth tracks (both MOTChallenge text, one
/// sequence) and print MOTA, IDF1, ID switches and the counts behind them.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Ground-truth tracks.
    #[arg(long)]
    pub gt: PathBuf,
    /// Tracks to evaluate.
    #[arg(long)]
    pub pred: PathBuf,
    /// Boxes match when their IoU is at least this (MOTChallenge: 0.5).
    #[arg(long, default_value_t = 0.5, value_parser = crate::cli::bounded::above(0.0_f64, 1.0_f64))]
    pub iou: f64,
}

pub fn run(args: Args, _global: &Global) -> Result<()> {
    if !(args.iou > 0.0 && args.iou <= 1.0) {
        return Err(Error::Invalid(format!(
            "mot-eval: --iou must be in (0, 1], found {}",
            args.iou
        )));
    }
    let gt = read_mot(&args.gt)?;
    let pred = read_mot(&args.pred)?;
    // Every metric is relative to the ground truth: without it none is defined.
    if gt.is_empty() {
        return Err(Error::file(
            &args.gt,
            "no boxes: the ground truth is empty, so MOTA, IDF1 and recall are undefined",
        ));
    }
    if pred.is_empty() {
        log::warn!(
            "{}: no boxes: every ground-truth box counts as missed",
            args.pred.display()
        );
    }
    println!("{}", evaluate(&gt, &pred, args.iou).summary());
    Ok(())
}
