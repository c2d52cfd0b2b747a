//! Online forecasting: raw frames in, forecasts out, one frame at a time.
//! [`OnlinePipeline`] joins the two per-frame halves that already exist,
//! `annotate::job::FrameTracker` (detect, DeepSORT, on the 15 fps time base)
//! and `pipeline::stepper::Stepper` (flow, the `Forecaster`), so a frame
//! pushed here goes through the same code as `dtp annotate` followed by
//! `dtp forecast --tracks`, and gives the same numbers.
//!
//! Post-filters. The height filter is per box, so it applies online exactly
//! as in `dtp annotate`. The length filter (tracks of fewer than
//! `min_steps` steps dropped) looks at whole tracks, which no online run
//! can see: `push_frame` reports every confirmed track that passes the
//! height filter, and [`OnlinePipeline::passes_length_filter`] says, over
//! the frames pushed so far, whether a track passes it. A pedestrian's
//! forecasts depend only on its own boxes, so dropping the short tracks'
//! rows after the last frame (what [`run_video`] and `dtp forecast
//! --detector` do) gives exactly the offline result.
//!
//! Threading. Everything happens on the thread that calls `push_frame`:
//! detection, tracking, flow and the ResNet-18 (device work, waited for), so
//! a call returns when the frame's forecasts are done. The type is not
//! `Sync`; decode on another thread and hand frames over a bounded channel
//! (as `run_video` does with the decode thread, and examples/online.rs with
//! an `ffmpeg` child process), so decoding overlaps the work here.
//!
//! Frames must come at a known rate (`OnlineConfig::fps`): the time base
//! picks frames by index, the index from the timestamp, and a frame that
//! skips indices makes the ones between lost (a real-time caller that drops
//! frames gets exactly that). [`OnlinePipeline::last_timing`] says where the
//! last frame's time went.
//!
//! video.rs feeds it from the decode thread (`dtp forecast --detector`, a
//! file or a live source, in real time or not); jsonl.rs writes its steps
//! as JSON lines; latency.rs sums up the per-frame times.

pub mod jsonl;
pub mod latency;
pub mod video;

pub use latency::FrameTiming;
pub use video::{run_video, OnlineSummary, VideoOptions};

use std::path::{Path, PathBuf};

use image::RgbImage;

use crate::annotate::job::{AnnotateParams, FrameTracker};
use crate::annotate::postfilter::{tall_enough, PostFilter, TrackLengths};
use crate::data::mot::MotRecord;
use crate::data::timebase::{WORK_H, WORK_W};
use crate::detect::{open_detector, Detector, DetectorSpec};
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::flow::FlowBackend;
use crate::models::DtpModel;
use crate::ops::Backend;
use crate::pipeline::fpl::FplSetup;
use crate::pipeline::source::{resize_bilinear, Picture};
use crate::pipeline::stepper::Stepper;
use crate::trajectory::{BBox, Forecast};

/// A gap in the timestamps longer than this is an error, not lost frames
/// (a clock jump, or timestamps in other units).
const MAX_GAP_SECONDS: f64 = 60.0;

/// What an [`OnlinePipeline`] is built from.
#[derive(Clone, Debug)]
pub struct OnlineConfig {
    /// The source's frame rate: the 15 fps time base keeps frames by index.
    pub fps: f64,
    /// Used by [`OnlinePipeline::new`]: HOG and YOLOv3 run on the GPU when
    /// one is given, else (HOG only) on the CPU.
    pub detector: DetectorSpec,
    pub flow: FlowBackend,
    /// Tracker settings and post-filters as `dtp annotate` takes them
    /// (`fps` there is ignored: see `fps` here; `min_steps`: see the module).
    pub params: AnnotateParams,
    /// What errors name: the video, the camera.
    pub source: PathBuf,
    /// An FPL model forecasting beside DTP, CV and CA (loc and ego: a
    /// pose file cannot name the tracks this pass makes).
    pub fpl: Option<FplSetup>,
}

impl OnlineConfig {
    /// The built-in detector, Farneback flow, `dtp annotate`'s defaults.
    pub fn new(fps: f64) -> Self {
        OnlineConfig {
            fps,
            detector: DetectorSpec::Builtin,
            flow: FlowBackend::Farneback,
            params: AnnotateParams::default(),
            source: PathBuf::from("<pushed frames>"),
            fpl: None,
        }
    }
}

/// One 15 fps step a pushed frame completed.
#[derive(Clone, Debug)]
pub struct Step {
    pub step: u64,
    /// 0-based source frame index.
    pub frame: u64,
    /// The frame never came (a gap in the timestamps): nothing was detected
    /// in it and there is no flow into or out of it, so flow histories
    /// restart; the tracks coast, so CV and CA go on.
    pub lost: bool,
    /// The confirmed tracks of the frame after the height filter, as
    /// `dtp annotate` writes them (1-based frame, source pixels).
    pub tracks: Vec<MotRecord>,
    /// The same tracks' boxes in 1280x720 pixels, as the forecasts see them.
    pub boxes: Vec<(i64, BBox)>,
    /// The step's forecasts (1280x720 pixels), as `dtp forecast` writes them.
    pub forecasts: Vec<Forecast>,
}

pub struct OnlinePipeline<'g> {
    detector: Box<dyn Detector + 'g>,
    tracker: FrameTracker,
    stepper: Stepper<'g>,
    fps: f64,
    min_height: f64,
    min_steps: usize,
    lengths: TrackLengths,
    /// The first frame's size and timestamp: later frames must have the
    /// size; indices count from the timestamp.
    size: Option<(u32, u32)>,
    first_timestamp: Option<f64>,
    /// The index the next frame should have.
    next_index: u64,
    dropped: u64,
    timing: FrameTiming,
}

impl<'g> OnlinePipeline<'g> {
    /// The detector of `config.detector`; `gpu` runs it (HOG, YOLOv3) and
    /// `model` (`DtpModel::load`; without it only CV and CA are forecast),
    /// and may be `None` for HOG on the CPU or a replayed file without DTP.
    pub fn new(
        gpu: Option<&'g Gpu>,
        config: &OnlineConfig,
        model: Option<&DtpModel>,
    ) -> Result<Self> {
        let backend = gpu.map_or(Backend::Cpu, Backend::Gpu);
        let detector = open_detector(&config.detector, backend)?;
        Self::with_detector(gpu, detector, config, model)
    }

    /// With a detector of the caller's (`config.detector` is not used).
    pub fn with_detector(
        gpu: Option<&'g Gpu>,
        detector: Box<dyn Detector + 'g>,
        config: &OnlineConfig,
        model: Option<&DtpModel>,
    ) -> Result<Self> {
        let stepper = Stepper::new(gpu, model, config.fpl.clone(), &config.flow)?;
        Ok(OnlinePipeline {
            detector,
            tracker: FrameTracker::new(&config.source, config.fps, &config.params)?,
            stepper,
            fps: config.fps,
            min_height: config.params.min_height,
            min_steps: config.params.min_steps,
            lengths: TrackLengths::default(),
            size: None,
            first_timestamp: None,
            next_index: 0,
            dropped: 0,
            timing: FrameTiming::default(),
        })
    }

    /// One frame, `width` x `height` RGB (3 bytes a pixel, rows top to
    /// bottom), taken at `timestamp` seconds (any origin: the first frame
    /// pushed is frame 0). Returns the steps it completes: none when the
    /// time base drops it, several when the source is slower than 15 fps,
    /// and before them those of frames a gap in the timestamps lost. A frame
    /// whose index is not after the last one's is dropped (`dropped`).
    pub fn push_frame(
        &mut self,
        rgb: &[u8],
        width: u32,
        height: u32,
        timestamp: f64,
    ) -> Result<Vec<Step>> {
        if !timestamp.is_finite() {
            return Err(Error::video(
                self.source(),
                None,
                format!(
                    "frame {}: timestamp {timestamp} is not a number",
                    self.next_index
                ),
            ));
        }
        let t0 = *self.first_timestamp.get_or_insert(timestamp);
        let index = ((timestamp - t0) * self.fps).round();
        if index < self.next_index as f64 {
            self.dropped += 1;
            return Ok(Vec::new());
        }
        if (index - self.next_index as f64) > MAX_GAP_SECONDS * self.fps {
            return Err(Error::video(
                self.source(),
                None,
                format!(
                    "the frame at {timestamp} s comes {:.1} s after the previous one: \
                     more than {MAX_GAP_SECONDS} s of lost frames",
                    (index - self.next_index as f64) / self.fps
                ),
            ));
        }
        self.push_indexed(index as u64, rgb, width, height)
    }

    /// `push_frame` for a caller whose decoder numbers the frames already
    /// (0-based, at `fps`; what `run_video` does with the video reader's
    /// indices, so frame identity is the one `dtp annotate` uses).
    pub fn push_indexed(
        &mut self,
        index: u64,
        rgb: &[u8],
        width: u32,
        height: u32,
    ) -> Result<Vec<Step>> {
        if index < self.next_index {
            self.dropped += 1;
            return Ok(Vec::new());
        }
        let at = usize::try_from(index).ok();
        let expected = width as usize * height as usize * 3;
        if rgb.len() != expected || width == 0 || height == 0 {
            return Err(Error::video(
                self.source(),
                at,
                format!(
                    "{} bytes for a {width}x{height} RGB frame, which has {expected}",
                    rgb.len()
                ),
            ));
        }
        match self.size {
            None => self.size = Some((width, height)),
            Some(s) if s != (width, height) => {
                return Err(Error::video(
                    self.source(),
                    at,
                    format!(
                        "the frame is {width}x{height}, the first one was {}x{}",
                        s.0, s.1
                    ),
                ))
            }
            Some(_) => {}
        }
        let mut out = self.lose_until(index)?;
        self.timing = FrameTiming::default();
        out.extend(self.frame(index, Some(rgb))?);
        self.next_index = index + 1;
        Ok(out)
    }

    /// Frame `index` is lost (a corrupt frame): its steps, and those of any
    /// frames before it not pushed yet, with nothing detected and no flow.
    pub fn push_lost(&mut self, index: u64) -> Result<Vec<Step>> {
        if self.size.is_none() {
            // Before any frame: no image size to scale boxes with and no
            // track to coast; only a replayed file needs to hear of it.
            while self.next_index <= index {
                self.detector.skip_frame();
                self.next_index += 1;
            }
            return Ok(Vec::new());
        }
        self.lose_until(index + 1)
    }

    /// Whether track `id` passes `dtp annotate`'s length filter over the
    /// frames pushed so far (final after the last one).
    pub fn passes_length_filter(&self, id: i64) -> bool {
        self.lengths.passes(id, self.min_steps)
    }

    /// Frames dropped for an index not after the previous frame's.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Where the time of the last frame pushed went (zero for a frame the
    /// time base drops): detection, tracking, flow, forecasts.
    pub fn last_timing(&self) -> FrameTiming {
        self.timing
    }

    /// Detections passed to the tracker so far.
    pub fn detections(&self) -> u64 {
        self.tracker.detections
    }

    fn source(&self) -> &Path {
        self.tracker.source()
    }

    /// The frames from `next_index` up to `end` (excluded) are lost.
    fn lose_until(&mut self, end: u64) -> Result<Vec<Step>> {
        let mut out = Vec::new();
        while self.next_index < end {
            out.extend(self.frame(self.next_index, None)?);
            self.next_index += 1;
        }
        Ok(out)
    }

    /// Track frame `index` (`None`: lost) and run the steps it stands for.
    fn frame(&mut self, index: u64, rgb: Option<&[u8]>) -> Result<Vec<Step>> {
        let steps = self.tracker.steps_of_frame(index);
        if steps.is_empty() {
            self.tracker.skip(self.detector.as_mut());
            return Ok(Vec::new());
        }
        let (w, h) = self.size.expect("set by the first frame");
        let image = rgb.map(|raw| RgbImage::from_raw(w, h, raw.to_vec()).expect("size checked"));
        let filter = PostFilter {
            min_height: self.min_height,
            min_steps: self.min_steps,
            fps: self.fps,
            height_scale: WORK_H as f64 / h as f64,
        };
        let started = std::time::Instant::now();
        let tracked = self
            .tracker
            .track(self.detector.as_mut(), index, image.as_ref())?;
        let detect = self.tracker.last_detect_seconds;
        let track = started.elapsed().as_secs_f64() - detect;
        let tracks: Vec<MotRecord> = tracked
            .into_iter()
            .filter(|r| tall_enough(r, &filter))
            .collect();
        for r in &tracks {
            self.lengths.add(r, self.fps);
        }
        // As `dtp forecast --tracks` reads a MOT file and scales it.
        let (sx, sy) = (WORK_W as f64 / w as f64, WORK_H as f64 / h as f64);
        let boxes: Vec<(i64, BBox)> = tracks
            .iter()
            .map(|r| (r.id, BBox::from_xywh(r.x, r.y, r.w, r.h).scaled(sx, sy)))
            .collect();
        let resizing = std::time::Instant::now();
        let mut work = image
            .as_ref()
            .filter(|_| self.stepper.needs_work_frames())
            .map(|img| resize_bilinear(img, WORK_W, WORK_H));
        let resize = resizing.elapsed().as_secs_f64();
        let mut out = Vec::with_capacity(steps.len());
        for (i, &step) in steps.iter().enumerate() {
            let picture = match &image {
                None => Picture::Lost,
                Some(_) if i > 0 => Picture::Repeat,
                Some(_) => Picture::New {
                    work: work.take(),
                    source: None,
                },
            };
            let forecasts = self.stepper.step(step, index, picture, &boxes)?;
            if image.is_some() {
                let t = &mut self.timing;
                t.flow += self.stepper.last_flow_seconds;
                t.forecast += self.stepper.last_forecast_seconds;
            }
            out.push(Step {
                step,
                frame: index,
                lost: image.is_none(),
                tracks: tracks.clone(),
                boxes: boxes.clone(),
                forecasts,
            });
        }
        if image.is_some() {
            self.timing.detect = detect;
            self.timing.track = track;
            self.timing.resize = resize;
        }
        Ok(out)
    }
}
