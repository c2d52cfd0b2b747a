//! `dtp forecast`: a video and its pedestrian tracks to one-second forecasts
//! (DTP, CV and CA) as CSV, optionally drawn on the frames. The tracks come
//! from a file (`--tracks`) or are made in the same pass (`--detector`, the
//! default: detect and track as `dtp annotate` does, through
//! `online::OnlinePipeline`), from a file or a live source, in real time or
//! not, with each step as a JSON line as it is computed.

use std::path::PathBuf;
use std::time::Duration;

use crate::cli::options::{BackendChoice, ChainArgs};
use crate::cli::Global;
use crate::data::atomic::{Outputs, Temporary};
use crate::data::forecasts::forecasts_csv;
use crate::data::mot::format_mot;
use crate::data::poses::read_poses;
use crate::detect::DetectorSpec;
use crate::error::{Error, Result};
use crate::flow::FlowBackend;
use crate::models::fpl::Fpl;
use crate::models::{DtpInput, DtpModel};
use crate::online::jsonl::JsonLines;
use crate::online::{run_video, OnlineConfig, VideoOptions};
use crate::pipeline::fpl::FplSetup;
use crate::pipeline::run::{run, RunOptions, RunSummary};
use crate::pipeline::source::OnCorrupt;

#[derive(clap::Args, Debug)]
#[command(group(clap::ArgGroup::new("boxes").args(["tracks", "detector"])))]
pub struct Args {
    /// The video (any container and codec FFmpeg reads), a folder of
    /// numbered PNG/JPEG images (needs --fps), or a live source: a URL
    /// (udp://, rtsp://, http://, ...), a V4L2 camera (/dev/video0), or `-`
    /// for a stream on standard input.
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
    /// `builtin` (HOG, also `hog`; the default without --tracks),
    /// `file:det.txt`, `yolov3:W.safetensors` or `fasterrcnn:W.safetensors`;
    /// the tracker and post-filter options are `dtp annotate`'s.
    #[arg(long)]
    pub detector: Option<DetectorSpec>,
    /// With --detector: drop the frames that arrive while one is being
    /// processed (counted and reported; each is a lost frame, so flow
    /// histories restart), instead of processing every frame. For live
    /// sources.
    #[arg(long)]
    pub realtime: bool,
    /// With --detector: write each step as a JSON line as soon as it is
    /// computed, flushed (`-`: standard output; README "Streaming output").
    #[arg(long, value_name = "PATH|-")]
    pub jsonl: Option<PathBuf>,
    /// How long a live source may send nothing, in seconds: before the
    /// first frame that is an error, later the end of the stream.
    #[arg(long, default_value_t = 5.0, value_parser = crate::cli::bounded::range(0.1_f64, 3600.0_f64))]
    pub live_timeout: f64,
    /// With --detector: also write the tracks (post-filtered, as `dtp
    /// annotate -o` writes them).
    #[arg(long)]
    pub tracks_out: Option<PathBuf>,
    /// `farneback` (built in, the default) or `flownet2css:W`;
    /// flow feeds only DTP, so it needs --dtp-weights.
    #[arg(long)]
    pub flow: Option<FlowBackend>,
    /// DTP ResNet-18 weights; without them only CV and CA are forecast.
    #[arg(long)]
    pub dtp_weights: Option<PathBuf>,
    /// FPL weights (`dtp train --model fpl`): FPL's forecasts beside the
    /// others (the CSV's `fpl_*` columns). Its ego stream reads --flow's
    /// flow, its pose stream --poses (with --tracks only).
    #[arg(long)]
    pub fpl_weights: Option<PathBuf>,
    /// The poses of --tracks' pedestrians (`dtp pose --video V --tracks T`),
    /// for an FPL model with the pose stream.
    #[arg(long, requires = "fpl_weights")]
    pub poses: Option<PathBuf>,
    /// The forecasts CSV (header in README), written when the run ends.
    /// One of -o, --jsonl and --render is needed.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Draw each step's forecasts on its frame: a video at 15 fps when the
    /// name ends in .mp4, .mkv, .avi or .mov (H.264, or MPEG-4 without
    /// libx264), else PNGs in this folder.
    #[arg(long)]
    pub render: Option<PathBuf>,
    /// Stop after this many source frames.
    #[arg(long, value_parser = crate::cli::bounded::range(1_u64, 100000000_u64))]
    pub frames: Option<u64>,
    // Last: the heading holds for every option declared after it.
    #[command(flatten, next_help_heading = "With --detector")]
    pub chain: ChainArgs,
}

pub fn run_cli(args: Args, global: &Global) -> Result<()> {
    if args.output.is_none() && args.jsonl.is_none() && args.render.is_none() {
        return Err(Error::Invalid(
            "nothing to write: give -o (the forecasts CSV), --jsonl or --render".into(),
        ));
    }
    if let Some(tracks) = &args.tracks {
        let changed = args.chain.changed();
        if !changed.is_empty() {
            return Err(Error::Invalid(format!(
                "{} set the detector, tracker and post-filters, which --tracks {} replaces; \
                 drop them, or use --detector",
                changed.join(", "),
                tracks.display()
            )));
        }
        for (given, option) in [
            (args.realtime, "--realtime"),
            (args.jsonl.is_some(), "--jsonl"),
        ] {
            if given {
                return Err(Error::Invalid(format!(
                    "{option} goes with --detector: with --tracks {} every frame's boxes are \
                     known, and the frames are replayed in full",
                    tracks.display()
                )));
            }
        }
    }
    // Every output's folder before any work; a video render is a file.
    let mut outputs = Vec::new();
    outputs.extend(args.output.as_deref().map(|o| ("-o", o)));
    outputs.extend(args.tracks_out.as_deref().map(|t| ("--tracks-out", t)));
    outputs.extend(
        args.jsonl
            .as_deref()
            .filter(|j| j.as_os_str() != "-")
            .map(|j| ("--jsonl", j)),
    );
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
    let mut inputs = vec![("--video", args.video.as_path())];
    inputs.extend(args.tracks.as_deref().map(|t| ("--tracks", t)));
    inputs.extend(
        args.detector
            .as_ref()
            .and_then(|d| d.path())
            .map(|p| ("--detector", p)),
    );
    inputs.extend(args.dtp_weights.as_deref().map(|w| ("--dtp-weights", w)));
    inputs.extend(args.fpl_weights.as_deref().map(|w| ("--fpl-weights", w)));
    inputs.extend(args.poses.as_deref().map(|p| ("--poses", p)));
    inputs.extend(
        args.flow
            .as_ref()
            .and_then(|f| f.weights())
            .map(|w| ("--flow", w)),
    );
    crate::data::atomic::check_outputs(&outputs, &inputs)?;
    if let Some(r) = &args.render {
        if let crate::pipeline::render::RenderTarget::Pngs(dir) =
            crate::pipeline::render::RenderTarget::from_path(r)
        {
            let ours = crate::pipeline::render::is_step_png;
            crate::data::atomic::check_folder_keeps_inputs("--render", &dir, &ours, &inputs)?;
        }
    }
    if let (Some(p), None) = (&args.poses, &args.tracks) {
        return Err(Error::Invalid(format!(
            "--poses {} goes with --tracks: a poses file names the tracks of a tracks file, \
             and the detect-and-track pass makes its own",
            p.display()
        )));
    }
    // The weights before any decoding: a wrong file fails first.
    let model = args
        .dtp_weights
        .as_deref()
        .map(DtpModel::load)
        .transpose()?;
    let fpl = match &args.fpl_weights {
        Some(w) => {
            let poses = args.poses.as_deref().map(read_poses).transpose()?;
            Some(FplSetup::new(Fpl::load(w)?, poses, w)?)
        }
        None => None,
    };
    if let Some(flow) = &args.flow {
        let fpl_flow = fpl.as_ref().is_some_and(FplSetup::needs_flow);
        match (&model, &args.dtp_weights) {
            (None, _) if !fpl_flow => {
                return Err(Error::Invalid(format!(
                    "--flow {flow} has no effect without --dtp-weights or an FPL model with the \
                     ego stream: flow feeds only those (CV and CA come from the tracks); drop \
                     --flow or give --dtp-weights"
                )))
            }
            (Some(m), Some(w)) if m.input == DtpInput::Rgb && !fpl_flow => {
                return Err(Error::file(
                    w,
                    format!(
                        "--flow {flow} has no effect with an RGB-input model (it reads RGB \
                         crops, not flow); drop --flow"
                    ),
                ));
            }
            _ => {}
        }
    }
    // Errors name the user's --render, not the hidden file staged for it.
    let staged_path = staged_video.as_ref().map(|t| t.path().to_path_buf());
    let user_render = args.render.clone();
    let shown = |e: Error| match (&staged_path, &user_render) {
        (Some(t), Some(r)) => e.naming(t, r),
        _ => e,
    };
    let render = match &staged_video {
        Some(t) => Some(t.path().to_path_buf()),
        None => args.render.clone(),
    };
    let flow = args.flow.clone().unwrap_or(FlowBackend::Farneback);
    // Without --tracks, the tracks are made here: the built-in detector
    // unless another is named.
    let detector = match (&args.tracks, args.detector.clone()) {
        (Some(_), _) => None,
        (None, Some(d)) => Some(args.chain.detector(&d)?),
        (None, None) => {
            eprintln!("no --tracks: detecting with the built-in HOG detector (--detector)");
            Some(args.chain.detector(&DetectorSpec::Builtin)?)
        }
    };
    // The device: for DTP, and for a detector that runs on it.
    let detector_on_gpu = detector.as_ref().is_some_and(|d| {
        !matches!(d, DetectorSpec::File(_)) && args.chain.backend == BackendChoice::Gpu
    });
    if model.is_none() {
        eprintln!("no --dtp-weights: forecasting CV and CA only");
    }
    let gpu = (model.is_some() || fpl.is_some() || detector_on_gpu)
        .then(|| global.gpu())
        .transpose()?;
    let mut jsonl = args.jsonl.as_deref().map(JsonLines::create).transpose()?;
    let (summary, tracks, (made, with_dtp, with_fpl)) = match (&args.tracks, &detector) {
        (Some(tracks), _) => {
            let summary = run(
                gpu.as_ref(),
                &RunOptions {
                    video: args.video,
                    tracks: tracks.clone(),
                    flow,
                    max_frames: args.frames,
                    render,
                    fps: args.fps,
                    on_corrupt: args.on_corrupt,
                    fpl: fpl.clone(),
                },
                model.as_ref(),
            )
            .map_err(shown)?;
            let made = summary.forecasts.len() as u64;
            let dtp = summary.forecasts.iter().filter(|f| f.dtp.is_some()).count() as u64;
            let fpl = summary.forecasts.iter().filter(|f| f.fpl.is_some()).count() as u64;
            (summary, None, (made, dtp, Some(fpl)))
        }
        (None, Some(detector)) => {
            let config = OnlineConfig {
                detector: detector.clone(),
                flow,
                params: args.chain.params(args.fps),
                fpl: fpl.clone(),
                ..OnlineConfig::new(args.fps.unwrap_or(15.0))
            };
            let opts = VideoOptions {
                video: args.video,
                fps: args.fps,
                max_frames: args.frames,
                on_corrupt: args.on_corrupt,
                render,
                realtime: args.realtime,
                live_timeout: Duration::from_secs_f64(args.live_timeout),
                keep: args.output.is_some() || args.tracks_out.is_some(),
            };
            let s = run_video(gpu.as_ref(), &opts, &config, model.as_ref(), jsonl.as_mut())
                .map_err(shown)?;
            eprint!("{}", s.latency.table(!s.kind.is_live()));
            if args.realtime {
                eprintln!(
                    "real time: {} frames dropped (a newer one arrived while they waited); \
                     {} of {} steps had no frame (dropped, lost or corrupt)",
                    s.dropped, s.lost_steps, s.steps
                );
            }
            // The forecasts are kept only for -o and --tracks-out.
            let kept = args.output.is_some() || args.tracks_out.is_some();
            let fpl = (fpl.is_some() && kept)
                .then(|| s.forecasts.iter().filter(|f| f.fpl.is_some()).count() as u64);
            let counts = (s.forecast_count, s.dtp_count, fpl);
            let summary = RunSummary {
                steps: s.steps,
                forecasts: s.forecasts,
                seconds: s.seconds,
                warnings: s.warnings,
                rendered: s.rendered,
            };
            (summary, Some(s.tracks), counts)
        }
        (None, None) => unreachable!("the built-in detector without --tracks"),
    };
    let mut out = Outputs::new();
    if let Some(o) = &args.output {
        out.add(o, forecasts_csv(&summary.forecasts).as_bytes())?;
    }
    let lines = jsonl.as_ref().map(JsonLines::lines);
    if let (Some(path), Some(j)) = (&args.jsonl, jsonl) {
        if let Some(tmp) = j.finish()? {
            out.add_written(path, tmp)?;
        }
    }
    if let (Some(t), Some(tracks)) = (&args.tracks_out, &tracks) {
        out.add(t, format_mot(tracks).as_bytes())?;
    }
    if let (Some(r), Some(t)) = (&args.render, staged_video) {
        out.add_written(r, t)?;
    }
    out.commit()?;
    let mut wrote: Vec<String> = Vec::new();
    wrote.extend(args.output.iter().map(|o| o.display().to_string()));
    if let (Some(j), Some(n)) = (&args.jsonl, lines) {
        wrote.push(format!("{n} JSON lines to {}", j.display()));
    }
    eprintln!(
        "{} steps, {} forecasts ({} with DTP{}) in {:.1} s{}; wrote {}{}",
        summary.steps,
        made,
        with_dtp,
        with_fpl.map_or(String::new(), |n| format!(", {n} with FPL")),
        summary.seconds,
        match summary.warnings.len() {
            0 => String::new(),
            n => format!(", {n} warnings"),
        },
        if wrote.is_empty() {
            "nothing else".to_string()
        } else {
            wrote.join(" and ")
        },
        match (&args.render, summary.rendered) {
            (Some(r), Some(n)) => format!(" and {n} rendered frames to {}", r.display()),
            _ => String::new(),
        }
    );
    Ok(())
}
