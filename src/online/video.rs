//! A video, a camera or a stream through an [`OnlinePipeline`]: the
//! pipeline's decode thread feeds it (`dtp forecast --detector`).
//!
//! Real time (`VideoOptions::realtime`): the decode thread reads as fast as
//! the source sends, and a frame that arrives while the one before waits is
//! dropped, never queued without bound; the pipeline handles the gap as lost
//! frames (flow histories restart; tracks coast). Without it every frame is
//! processed, at whatever pace that takes.
//!
//! Each forecast frame's latency, from its arrival to its steps written, is
//! measured by stage ([`LatencyReport`]). Steps go to the JSON lines as they
//! are computed; once the source has ended, the tracks the length filter
//! drops are dropped from the kept outputs, so they equal `dtp annotate`
//! then `dtp forecast --tracks` (tests/online.rs).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use super::jsonl::JsonLines;
use super::latency::{FrameLatency, LatencyReport};
use super::{OnlineConfig, OnlinePipeline, Step};
use crate::data::live::SourceKind;
use crate::data::mot::MotRecord;
use crate::engine::Gpu;
use crate::error::Result;
use crate::models::DtpModel;
use crate::pipeline::render::{RenderSink, RenderTarget};
use crate::pipeline::source::{Decoder, Event, OnCorrupt, Picture, SourceOptions};
use crate::trajectory::Forecast;

/// How `run_video` reads its source.
#[derive(Clone, Debug)]
pub struct VideoOptions {
    /// A video file, a folder of numbered images, or a live source
    /// (`data::live`: a URL, a V4L2 camera, `-` for standard input).
    pub video: PathBuf,
    /// Frame rate of a folder of images; for a video it overrides the container's.
    pub fps: Option<f64>,
    /// Stop after this many source frames.
    pub max_frames: Option<u64>,
    pub on_corrupt: OnCorrupt,
    /// Draw each step's forecasts on its frame (a video file or a PNG folder).
    pub render: Option<PathBuf>,
    /// Drop frames that arrive while one waits (see the module).
    pub realtime: bool,
    /// How long a live source may send nothing before the wait ends.
    pub live_timeout: Duration,
    /// Keep the tracks and forecasts for the summary (what `-o` and
    /// `--tracks-out` write); without, a long live run keeps nothing.
    pub keep: bool,
}

impl VideoOptions {
    pub fn new(video: impl Into<PathBuf>) -> Self {
        VideoOptions {
            video: video.into(),
            fps: None,
            max_frames: None,
            on_corrupt: OnCorrupt::Stop,
            render: None,
            realtime: false,
            live_timeout: crate::data::live::DEFAULT_TIMEOUT,
            keep: true,
        }
    }
}

/// What `run_video` gave, after the length filter.
pub struct OnlineSummary {
    pub steps: u64,
    /// Steps with no frame: lost, corrupt, or dropped in real time.
    pub lost_steps: u64,
    /// The kept tracks' boxes, as `dtp annotate -o` writes them (with `keep`).
    pub tracks: Vec<MotRecord>,
    /// The kept tracks' forecasts, as `dtp forecast` writes them (with `keep`).
    pub forecasts: Vec<Forecast>,
    pub warnings: Vec<String>,
    pub rendered: Option<usize>,
    pub seconds: f64,
    pub latency: LatencyReport,
    /// Frames dropped in real time (a newer one arrived while they waited).
    pub dropped: u64,
    /// The source's frame rate.
    pub fps: f64,
    pub kind: SourceKind,
    /// Forecasts made, kept or not, and those with DTP.
    pub forecast_count: u64,
    pub dtp_count: u64,
}

/// Runs `opts.video` through an `OnlinePipeline` built from `config` (its
/// `fps` and `source` come from the video) and `model`, writing each step to `jsonl`
/// as it is computed.
pub fn run_video(
    gpu: Option<&Gpu>,
    opts: &VideoOptions,
    config: &OnlineConfig,
    model: Option<&DtpModel>,
    mut jsonl: Option<&mut JsonLines>,
) -> Result<OnlineSummary> {
    let start = Instant::now();
    if crate::data::live::source_kind(&opts.video).is_live() {
        eprintln!(
            "opening {} (live: waits of up to {:.1} s for data)",
            opts.video.display(),
            opts.live_timeout.as_secs_f64()
        );
    }
    let mut decoder = Decoder::spawn(SourceOptions {
        path: opts.video.clone(),
        fps: opts.fps,
        on_corrupt: opts.on_corrupt,
        max_frames: opts.max_frames,
        // The pipeline resizes what it needs; the detector sees the source.
        work_frames: false,
        source_frames: true,
        capacity: 4,
        realtime: opts.realtime,
        live_timeout: opts.live_timeout,
    })?;
    let info = decoder.info().clone();
    let kind = decoder.source_kind();
    let mut warnings = Vec::new();
    if kind.loses_unread_frames() && !opts.realtime {
        let w = format!(
            "{}: a live source without --realtime: every frame is processed, and when that is \
             slower than the source, frames wait in FFmpeg's buffers (and are lost when they \
             overflow)",
            opts.video.display()
        );
        eprintln!("warning: {w}");
        warnings.push(w);
    }
    if !kind.is_live() && opts.realtime {
        let w = format!(
            "{}: --realtime on a file: it is read as fast as the disk goes, so every frame that \
             arrives while the one before is still processed is dropped; without --realtime \
             every frame is processed",
            opts.video.display()
        );
        eprintln!("warning: {w}");
        warnings.push(w);
    }
    let config = OnlineConfig {
        fps: info.time_base.source_fps,
        source: opts.video.clone(),
        ..config.clone()
    };
    let mut online = OnlinePipeline::new(gpu, &config, model)?;
    let mut render = opts
        .render
        .as_ref()
        .map(|p| {
            RenderSink::spawn(
                RenderTarget::from_path(p),
                (info.video.width, info.video.height),
            )
        })
        .transpose()?;
    let mut latency = LatencyReport::default();
    let (mut steps_done, mut lost_steps) = (0u64, 0u64);
    let (mut forecast_count, mut dtp_count) = (0u64, 0u64);
    // With `keep`: each frame's tracks once, and every forecast.
    let mut tracks: Vec<MotRecord> = Vec::new();
    let mut forecasts: Vec<Forecast> = Vec::new();
    let mut last_frame = None;
    while let Some(event) = decoder.next_event()? {
        let sf = match event {
            Event::Warning(w) => {
                eprintln!("warning: {w}");
                warnings.push(w);
                continue;
            }
            Event::End { .. } => continue,
            Event::Step(sf) => sf,
        };
        let taken = Instant::now();
        let (steps, image) = match sf.picture {
            Picture::New {
                source: Some(img), ..
            } => {
                let steps =
                    online.push_indexed(sf.frame, img.as_raw(), img.width(), img.height())?;
                (steps, Some(img))
            }
            Picture::Lost => (online.push_lost(sf.frame)?, None),
            // The pushed frame made its repeats already.
            Picture::Repeat | Picture::New { source: None, .. } => continue,
        };
        let pushed = Instant::now();
        let forecast_frame = image.is_some() && steps.iter().any(|s| s.frame == sf.frame);
        let mut image = image;
        for s in &steps {
            if let Some(j) = jsonl.as_deref_mut() {
                j.write(s, Some(sf.arrived.elapsed().as_secs_f64()))?;
            }
            if let Some(r) = &mut render {
                // The image goes with its frame's first step; lost frames
                // and repeats draw on the last one.
                let frame = if s.frame == sf.frame {
                    image.take()
                } else {
                    None
                };
                r.send(s.step, frame, &s.forecasts)?;
            }
        }
        if forecast_frame {
            let mut stages = online.last_timing();
            stages.wait = (taken - sf.arrived).as_secs_f64();
            stages.output = pushed.elapsed().as_secs_f64();
            latency.add(FrameLatency {
                decode: sf.decode_seconds,
                stages,
            });
        }
        steps_done += steps.len() as u64;
        for s in &steps {
            forecast_count += s.forecasts.len() as u64;
            dtp_count += s.forecasts.iter().filter(|f| f.dtp.is_some()).count() as u64;
        }
        lost_steps += steps.iter().filter(|s| s.lost).count() as u64;
        if opts.keep {
            keep_step_outputs(&steps, &mut last_frame, &mut tracks, &mut forecasts);
        }
    }
    let rendered = render.map(RenderSink::finish).transpose()?;
    let kept = |id: i64| online.passes_length_filter(id);
    tracks.retain(|r| kept(r.id));
    forecasts.retain(|f| kept(f.id));
    Ok(OnlineSummary {
        steps: steps_done,
        lost_steps,
        tracks,
        forecasts,
        warnings,
        rendered,
        seconds: start.elapsed().as_secs_f64(),
        latency,
        dropped: decoder.dropped(),
        fps: info.time_base.source_fps,
        kind,
        forecast_count,
        dtp_count,
    })
}

/// A frame's tracks once, however many steps it stands for, and every
/// step's forecasts.
fn keep_step_outputs(
    steps: &[Step],
    last_frame: &mut Option<u64>,
    tracks: &mut Vec<MotRecord>,
    forecasts: &mut Vec<Forecast>,
) {
    for s in steps {
        if *last_frame != Some(s.frame) {
            tracks.extend(s.tracks.iter().copied());
            *last_frame = Some(s.frame);
        }
        forecasts.extend(s.forecasts.iter().cloned());
    }
}
