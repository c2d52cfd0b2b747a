//! `dtp forecast`: a video and its pedestrian tracks to one-second forecasts
//! (DTP, CV and CA) as CSV, optionally drawn on the frames.

use std::path::PathBuf;

use crate::cli::Global;
use crate::data::atomic::write_atomic;
use crate::data::forecasts::forecasts_csv;
use crate::error::Result;
use crate::flow::FlowBackend;
use crate::pipeline::run::{run, RunOptions};
use crate::pipeline::source::OnCorrupt;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The video (any container and codec FFmpeg reads), or a folder of
    /// numbered PNG/JPEG images (needs --fps).
    #[arg(long)]
    pub video: PathBuf,
    /// Frame rate of a folder of images; for a video it overrides the container's.
    #[arg(long)]
    pub fps: Option<f64>,
    /// A frame that cannot be decoded: `stop` with an error naming it, or
    /// `skip` it with a warning (CV and CA go on; flow histories restart).
    #[arg(long, value_enum, default_value = "stop")]
    pub on_corrupt: OnCorrupt,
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
    /// Draw each step's forecasts on its frame: a video at 15 fps when the
    /// name ends in .mp4, .mkv, .avi or .mov (H.264, or MPEG-4 without
    /// libx264), else PNGs in this folder.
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
            fps: args.fps,
            on_corrupt: args.on_corrupt,
        },
    )?;
    write_atomic(&args.output, forecasts_csv(&summary.forecasts).as_bytes())?;
    eprintln!(
        "{} steps, {} forecasts ({} with DTP) in {:.1} s{}; wrote {}{}",
        summary.steps,
        summary.forecasts.len(),
        summary.forecasts.iter().filter(|f| f.dtp.is_some()).count(),
        summary.seconds,
        match summary.warnings.len() {
            0 => String::new(),
            n => format!(", {n} warnings"),
        },
        args.output.display(),
        match (&args.render, summary.rendered) {
            (Some(r), Some(n)) => format!(" and {n} rendered frames to {}", r.display()),
            _ => String::new(),
        }
    );
    Ok(())
}
