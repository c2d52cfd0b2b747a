//! `dtp forecast`: a video and its pedestrian tracks to one-second forecasts
//! (DTP, CV and CA) as CSV, optionally drawn on the frames. The tracks come
//! from a file (`--tracks`) or are made in the same pass (`--detector`:
//! detect and track as `dtp annotate` does, through `online::OnlinePipeline`).

use std::path::PathBuf;

use crate::cli::annotate::ChainArgs;
use crate::cli::infer::Backend as BackendArg;
use crate::cli::Global;
use crate::data::atomic::{Outputs, Temporary};
use crate::data::forecasts::forecasts_csv;
use crate::data::mot::format_mot;
use crate::detect::DetectorSpec;
use crate::error::{Error, Result};
use crate::flow::FlowBackend;
use crate::online::{run_video, OnlineConfig, VideoOptions};
use crate::pipeline::run::{run, RunOptions, RunSummary};
use crate::pipeline::source::OnCorrupt;

#[derive(clap::Args, Debug)]
#[command(group(clap::ArgGroup::new("boxes").args(["tracks", "detector"]).required(true)))]
pub struct Args {
    /// The video (any container and codec FFmpeg reads), or a folder of
    /// numbered PNG/JPEG images (needs --fps).
    #[arg(long)]
    pub video: PathBuf,
    /// Frame rate of a folder of images; for a video it overrides the container's.
    #[arg(long, value_parser = crate::cli::bounded::range(0.1_f64, 1000.0_f64))]
    pub fps: Option<f64>,
    /// A frame that cannot be decoded: `stop` with an error naming it, or
    /// `skip` it with a warning (CV and CA go on; flow histories restart).
    #[arg(long, value_enum, default_value = "stop")]
    pub on_corrupt: OnCorrupt,
    /// Pedestrian tracks: MOTChallenge text (frame 1-based) or JAAD XML.
    #[arg(long)]
    pub tracks: Option<PathBuf>,
    /// Detect and track in the same pass instead of reading --tracks:
    /// `builtin` (HOG), `file:det.txt`, `yolov3:W.safetensors`; the tracker
    /// and post-filter options are `dtp annotate`'s.
    #[arg(long)]
    pub detector: Option<DetectorSpec>,
    /// With --detector: also write the tracks (post-filtered, as `dtp
    /// annotate -o` writes them).
    #[arg(long)]
    pub tracks_out: Option<PathBuf>,
    #[command(flatten, next_help_heading = "With --detector")]
    pub chain: ChainArgs,
    /// `farneback` (built in, the default) or `flownet2css:W.safetensors`;
    /// flow feeds only DTP, so it needs --dtp-weights.
    #[arg(long)]
    pub flow: Option<FlowBackend>,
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
    #[arg(long, value_parser = crate::cli::bounded::range(1_u64, 100000000_u64))]
    pub frames: Option<u64>,
}

pub fn run_cli(args: Args, global: &Global) -> Result<()> {
    // Every output's folder before any work; a video render is a file.
    let mut outputs = vec![("-o", args.output.as_path())];
    outputs.extend(args.tracks_out.as_deref().map(|t| ("--tracks-out", t)));
    // A video render is staged under a temporary name and renamed with the
    // CSV: both or neither.
    let mut staged_video = None;
    if let Some(r) = &args.render {
        if let crate::pipeline::render::RenderTarget::Video(_) =
            crate::pipeline::render::RenderTarget::from_path(r)
        {
            outputs.push(("--render", r));
            let to = crate::data::atomic::resolve(r)?;
            let ext = r.extension().unwrap_or_default().to_string_lossy();
            let name = Temporary::name_beside(to.path(), "staged");
            staged_video = Some(Temporary::reserve(
                format!("{}.{ext}", name.display()).into(),
            ));
        }
    }
    if let (Some(t), Some(_)) = (&args.tracks_out, &args.tracks) {
        return Err(Error::Invalid(format!(
            "--tracks-out {} goes with --detector: with --tracks the tracks are known already",
            t.display()
        )));
    }
    crate::data::atomic::check_outputs(&outputs)?;
    if let (Some(flow), None) = (&args.flow, &args.dtp_weights) {
        return Err(Error::Invalid(format!(
            "--flow {flow} has no effect without --dtp-weights: flow feeds only DTP \
             (CV and CA come from the tracks); drop --flow or give --dtp-weights"
        )));
    }
    if let (Some(flow), Some(w)) = (&args.flow, &args.dtp_weights) {
        if crate::models::dtp::read_metadata(w)?
            .get("input")
            .map(String::as_str)
            == Some("rgb")
        {
            return Err(Error::file(
                w,
                format!(
                    "--flow {flow} has no effect with an RGB-input model (it reads RGB crops, \
                     not flow); drop --flow"
                ),
            ));
        }
    }
    let render = match &staged_video {
        Some(t) => Some(t.path().to_path_buf()),
        None => args.render.clone(),
    };
    let flow = args.flow.clone().unwrap_or(FlowBackend::Farneback);
    // The device: for DTP, and for a detector that runs on it.
    let detector_on_gpu = args.detector.as_ref().is_some_and(|d| {
        !matches!(d, DetectorSpec::File(_)) && args.chain.backend == BackendArg::Gpu
    });
    if args.dtp_weights.is_none() {
        eprintln!("no --dtp-weights: forecasting CV and CA only");
    }
    let gpu = (args.dtp_weights.is_some() || detector_on_gpu)
        .then(|| global.gpu())
        .transpose()?;
    let (summary, tracks) = match (&args.tracks, &args.detector) {
        (Some(tracks), _) => {
            let summary = run(
                gpu.as_ref(),
                &RunOptions {
                    video: args.video,
                    tracks: tracks.clone(),
                    flow,
                    dtp_weights: args.dtp_weights,
                    max_frames: args.frames,
                    render,
                    fps: args.fps,
                    on_corrupt: args.on_corrupt,
                },
            )?;
            (summary, None)
        }
        (None, Some(detector)) => {
            let config = OnlineConfig {
                detector: detector.clone(),
                flow,
                dtp_weights: args.dtp_weights,
                params: args.chain.params(args.fps),
                ..OnlineConfig::new(args.fps.unwrap_or(15.0))
            };
            let opts = VideoOptions {
                video: args.video,
                fps: args.fps,
                max_frames: args.frames,
                on_corrupt: args.on_corrupt,
                render,
            };
            let s = run_video(gpu.as_ref(), &opts, &config)?;
            let summary = RunSummary {
                steps: s.steps,
                forecasts: s.forecasts,
                seconds: s.seconds,
                warnings: s.warnings,
                rendered: s.rendered,
            };
            (summary, Some(s.tracks))
        }
        (None, None) => unreachable!("clap requires --tracks or --detector"),
    };
    let mut out = Outputs::new();
    out.add(&args.output, forecasts_csv(&summary.forecasts).as_bytes())?;
    if let (Some(t), Some(tracks)) = (&args.tracks_out, &tracks) {
        out.add(t, format_mot(tracks).as_bytes())?;
    }
    if let (Some(r), Some(t)) = (&args.render, staged_video) {
        out.add_written(r, t)?;
    }
    out.commit()?;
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
