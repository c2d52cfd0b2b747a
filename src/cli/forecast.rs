//! `dtp forecast`: a video and its pedestrian tracks to one-second forecasts
//! (DTP, CV and CA) as CSV, optionally drawn on the frames.

use std::path::PathBuf;

use crate::cli::Global;
use crate::error::Result;
use crate::flow::FlowBackend;
use crate::models::weights::write_atomic;
use crate::pipeline::run::{forecasts_csv, run, RunOptions};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The video (any container and codec FFmpeg reads).
    #[arg(long)]
    pub video: PathBuf,
    /// Pedestrian tracks: MOTChallenge text (frame 1-based) or JAAD XML.
    #[arg(long)]
    pub tracks: PathBuf,
    /// `farneback` (built in) or `flownet2css:W.safetensors`.
    #[arg(long, default_value = "farneback")]
    pub flow: FlowBackend,
    /// DTP ResNet-18 weights; without them only CV and CA are forecast.
    #[arg(long)]
    pub dtp_weights: Option<PathBuf>,
    /// The forecasts CSV (header in README).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Draw each step's forecasts on its frame, as PNGs in this folder.
    #[arg(long)]
    pub render: Option<PathBuf>,
    /// Stop after this many source frames.
    #[arg(long)]
    pub frames: Option<u64>,
}

pub fn run_cli(args: Args, global: &Global) -> Result<()> {
    if args.dtp_weights.is_none() {
        eprintln!("no --dtp-weights: forecasting CV and CA only");
    }
    let gpu = global.gpu()?;
    let summary = run(
        &gpu,
        &RunOptions {
            video: args.video,
            tracks: args.tracks,
            flow: args.flow,
            dtp_weights: args.dtp_weights,
            max_frames: args.frames,
            render: args.render.clone(),
        },
    )?;
    write_atomic(&args.output, forecasts_csv(&summary.forecasts).as_bytes())?;
    eprintln!(
        "{} steps, {} forecasts ({} with DTP) in {:.1} s; wrote {}{}",
        summary.steps,
        summary.forecasts.len(),
        summary.forecasts.iter().filter(|f| f.dtp.is_some()).count(),
        summary.seconds,
        args.output.display(),
        args.render
            .map(|d| format!(" and frames in {}", d.display()))
            .unwrap_or_default()
    );
    Ok(())
}
