//! The main job: a video and its pedestrian tracks to per-step forecasts.

use std::path::PathBuf;

use super::fpl::FplSetup;
use super::render::{RenderSink, RenderTarget};
use super::source::{Decoder, Event, OnCorrupt, Picture, SourceOptions};
use super::stepper::Stepper;
use crate::data::progress::Progress;
use crate::data::timebase::{WORK_H, WORK_W};
use crate::data::tracks::{read_tracks, FrameBoxes};
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::flow::FlowBackend;
use crate::models::DtpModel;
use crate::ops::image::crop::crop_region;
use crate::trajectory::{BBox, Forecast};

pub struct RunOptions {
    /// A video file or a folder of numbered images.
    pub video: PathBuf,
    pub tracks: PathBuf,
    pub flow: FlowBackend,
    /// Stop after this many source frames.
    pub max_frames: Option<u64>,
    /// Draw each step's forecasts on its frame: a video file (`.mp4`,
    /// `.mkv`, `.avi`, `.mov`) or a folder of PNGs.
    pub render: Option<PathBuf>,
    /// Frame rate of a folder of images; for a video it overrides the container's.
    pub fps: Option<f64>,
    pub on_corrupt: OnCorrupt,
    /// An FPL model (and its poses) forecasting beside DTP, CV and CA.
    pub fpl: Option<FplSetup>,
}

impl RunOptions {
    /// Farneback flow, every frame, no rendering, stop on corrupt frames.
    pub fn new(video: impl Into<PathBuf>, tracks: impl Into<PathBuf>) -> Self {
        RunOptions {
            video: video.into(),
            tracks: tracks.into(),
            flow: FlowBackend::Farneback,
            max_frames: None,
            render: None,
            fps: None,
            on_corrupt: OnCorrupt::Stop,
            fpl: None,
        }
    }
}

pub struct RunSummary {
    pub steps: u64,
    pub forecasts: Vec<Forecast>,
    pub seconds: f64,
    /// What was skipped, as printed on stderr.
    pub warnings: Vec<String>,
    /// Frames written by `--render`.
    pub rendered: Option<usize>,
}

fn warn(progress: &mut Progress, warnings: &mut Vec<String>, msg: String) {
    progress.println(&format!("warning: {msg}"));
    warnings.push(msg);
}

/// `model` (`DtpModel::load`), when given, forecasts beside CV and CA and
/// needs `gpu`: CV and CA are CPU work.
pub fn run(gpu: Option<&Gpu>, opts: &RunOptions, model: Option<&DtpModel>) -> Result<RunSummary> {
    let (tracks, track_size) = read_tracks(&opts.tracks)?;
    run_with_tracks(gpu, opts, model, &tracks, track_size)
}

/// `run` with the tracks (and the size their boxes are in, when not the
/// video's) already loaded; `opts.tracks` only names them.
pub fn run_with_tracks(
    gpu: Option<&Gpu>,
    opts: &RunOptions,
    model: Option<&DtpModel>,
    tracks: &FrameBoxes,
    track_size: Option<(u32, u32)>,
) -> Result<RunSummary> {
    let start = std::time::Instant::now();
    let mut stepper = Stepper::new(gpu, model, opts.fpl.clone(), &opts.flow)?;
    let mut warnings = Vec::new();
    let mut decoder = Decoder::spawn(SourceOptions {
        path: opts.video.clone(),
        fps: opts.fps,
        on_corrupt: opts.on_corrupt,
        max_frames: opts.max_frames,
        // Working frames feed only DTP (flow, or RGB crops).
        work_frames: stepper.needs_work_frames(),
        source_frames: opts.render.is_some(),
        capacity: 4,
        realtime: false,
        live_timeout: crate::data::live::DEFAULT_TIMEOUT,
    })?;
    let info = decoder.info().video.clone();
    // The bar runs over source frames (the header's count, or --frames).
    let mut progress = Progress::new(match (info.frames, opts.max_frames) {
        (Some(n), Some(m)) => Some(n.min(m)),
        (n, m) => n.or(m),
    });
    let (bw, bh) = track_size.unwrap_or((info.width, info.height));
    if (bw, bh) != (info.width, info.height) {
        // JAAD boxes are in the XML's original_size: scaled from it they fit
        // a resized copy of the video, but not a video of another shape.
        let (vw, vh) = (info.width, info.height);
        let ratio = (bw as f64 * vh as f64) / (bh as f64 * vw as f64);
        if (ratio - 1.0).abs() > 0.01 {
            return Err(Error::file(
                &opts.tracks,
                format!(
                    "original_size {bw}x{bh} has another shape than the video's {vw}x{vh} \
                     ({}): the annotations are not of this video",
                    opts.video.display()
                ),
            ));
        }
        let msg = format!(
            "{}: original_size {bw}x{bh} differs from the video's {vw}x{vh} ({}); the boxes \
             are scaled from {bw}x{bh}",
            opts.tracks.display(),
            opts.video.display()
        );
        warn(&mut progress, &mut warnings, msg);
    }
    let (sx, sy) = (WORK_W as f64 / bw as f64, WORK_H as f64 / bh as f64);
    let mut render = opts
        .render
        .as_ref()
        .map(|p| RenderSink::spawn(RenderTarget::from_path(p), (info.width, info.height)))
        .transpose()?;
    // Source frames read, from the decoder's end event.
    let mut frames = 0u64;
    let mut outside: Vec<(i64, u64)> = Vec::new();
    let mut all = Vec::new();
    let mut steps = 0u64;
    while let Some(event) = decoder.next_event()? {
        let sf = match event {
            Event::Warning(w) => {
                warn(&mut progress, &mut warnings, w);
                continue;
            }
            Event::End { frames: n } => {
                frames = n;
                continue;
            }
            Event::Step(sf) => sf,
        };
        let f = sf.frame;
        let mut picture = sf.picture;
        // The source frame goes to the renderer, the rest to the stepper.
        let source = match &mut picture {
            Picture::New { source, .. } => source.take(),
            _ => None,
        };
        let boxes: Vec<(i64, BBox)> = tracks
            .get(&f)
            .map(|v| v.iter().map(|(id, b)| (*id, b.scaled(sx, sy))).collect())
            .unwrap_or_default();
        for (id, b) in &boxes {
            if crop_region([b.x1, b.y1, b.x2, b.y2], WORK_W as usize, WORK_H as usize).is_none() {
                outside.push((*id, f));
            }
        }
        let out = stepper.step(sf.step, f, picture, &boxes)?;
        if let Some(r) = &mut render {
            r.send(sf.step, source, &out)?;
        }
        all.extend(out);
        steps += 1;
        // 0-based step and frame, as in the forecasts CSV.
        let rate = steps as f64 / start.elapsed().as_secs_f64().max(1e-9);
        progress.update(f + 1, || {
            format!("step {} (frame {f}), {rate:.2} steps/s", sf.step)
        });
    }
    progress.finish();
    if let Some(&(id, f)) = outside.first() {
        warn(
            &mut progress,
            &mut warnings,
            format!(
                "{}: {} boxes lie wholly outside the image (the first: pedestrian {id} at frame {f}); \
                 they count for CV and CA but have no flow crop, so DTP restarts 9 steps after each",
                opts.tracks.display(),
                outside.len()
            ),
        );
    }
    // Boxes after the video's end (not after --frames, which stops on purpose).
    if opts.max_frames.is_none_or(|m| frames < m) {
        let beyond: Vec<u64> = tracks.range(frames..).map(|(&f, _)| f).collect();
        if let (Some(first), Some(last)) = (beyond.first(), beyond.last()) {
            warn(
                &mut progress,
                &mut warnings,
                format!(
                    "{} has boxes at frames {first}..={last} (0-based) but {} ends after {frames} frames; those boxes are ignored",
                    opts.tracks.display(),
                    opts.video.display()
                ),
            );
        }
    }
    let rendered = render.map(RenderSink::finish).transpose()?;
    Ok(RunSummary {
        steps,
        forecasts: all,
        seconds: start.elapsed().as_secs_f64(),
        warnings,
        rendered,
    })
}
