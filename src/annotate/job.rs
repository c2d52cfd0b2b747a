//! One video through the annotation chain: decode, keep the frames of the
//! 15 fps time base, detect, track with DeepSORT, apply the paper's
//! post-filters, build training samples with the JAAD sample builder.
//!
//! Time base. The paper downsamples every video from 30 to 15 fps before
//! anything else, and the post-filters count 15 fps steps, so detection and
//! tracking run only on the frames the time base keeps ([`TimeBase`]: the
//! even frames of a 30 fps video, the nearest frame to each step otherwise;
//! every frame of a source at 15 fps or slower). The tracker's durations
//! (given in frames at 30 fps, DeepSORT's reference rate) are converted to
//! that rate with [`TrackerParams::at_fps`]: at 15 fps max age 30 becomes 15
//! tracked frames (one second) and n_init 3 becomes 2. Boxes are detected
//! and written in source pixels, with the source's 1-based frame numbers, so
//! the tracks line up with the video (`dtp forecast` reads them as they are).

use std::path::{Path, PathBuf};

use image::RgbImage;

use super::postfilter::{postfilter, PostFilter};
use super::tracker::{Tracker, TrackerDetection, TrackerParams};
use crate::data::csv::{write_samples_csv, SampleNames};
use crate::data::mot::MotRecord;
use crate::data::samples::{build_samples, tracks_from_mot, SampleParams, SourceVideo};
use crate::data::timebase::{TimeBase, STEP_FPS};
use crate::data::video::VideoReader;
use crate::detect::Detector;
use crate::error::{Error, Result};
use crate::trajectory::{CvParams, Sample, Track};

/// Settings of the annotation chain (the paper's by default).
#[derive(Clone, Debug, PartialEq)]
pub struct AnnotateParams {
    /// Tracker parameters with `max_age` and `n_init` in frames at 30 fps.
    pub tracker: TrackerParams,
    /// Detections scoring below this are dropped before tracking.
    pub min_confidence: Option<f32>,
    /// Frame rate to use instead of the container's.
    pub fps: Option<f64>,
    /// Post-filters: boxes at most this high (at 720 px) dropped (50).
    pub min_height: f64,
    /// Post-filters: tracks with fewer 15 fps steps dropped (25).
    pub min_steps: usize,
}

impl Default for AnnotateParams {
    fn default() -> Self {
        AnnotateParams {
            tracker: TrackerParams::default(),
            min_confidence: None,
            fps: None,
            min_height: 50.0,
            min_steps: 25,
        }
    }
}

/// What one video gave.
#[derive(Clone, Debug)]
pub struct Annotation {
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    /// Frames decoded.
    pub frames: u64,
    /// Frames detected on and tracked (those of the 15 fps time base).
    pub tracked_frames: u64,
    /// Detections passed to the tracker.
    pub detections: u64,
    /// Confirmed tracks the tracker reported.
    pub tracks: u64,
    /// Tracks left after the post-filters.
    pub tracks_kept: u64,
    /// The kept tracks' boxes, MOT records sorted by frame then id.
    pub records: Vec<MotRecord>,
    /// The kept tracks as the sample builder sees them (sorted by id).
    pub sample_tracks: Vec<Track>,
    /// Training samples; `sample.track` indexes `sample_tracks`.
    pub samples: Vec<Sample>,
}

/// Detection and tracking one frame at a time on the 15 fps time base: the
/// per-frame half of the chain, shared by [`annotate_video`] (which then
/// post-filters whole tracks) and the online pipeline (which cannot).
/// Frames must come in order, each index once; the detector is passed to
/// each call so that its owner decides where it lives.
pub struct FrameTracker {
    /// What errors name (the video, or the online source).
    source: PathBuf,
    time_base: TimeBase,
    tracker: Tracker,
    min_confidence: Option<f32>,
    /// Detections passed to the tracker so far.
    pub detections: u64,
    /// Frames tracked so far (those of the time base).
    pub tracked: u64,
    /// Seconds the detector took on the last frame tracked.
    pub last_detect_seconds: f64,
}

impl FrameTracker {
    /// `fps` is the source's frame rate; the tracker's durations follow it
    /// (at most 15 fps: only the time base's frames are tracked).
    pub fn new(source: impl Into<PathBuf>, fps: f64, params: &AnnotateParams) -> Result<Self> {
        let source = source.into();
        let time_base = TimeBase::new(fps)
            .ok_or_else(|| Error::video(&source, None, format!("unusable frame rate {fps}")))?;
        Ok(FrameTracker {
            source,
            time_base,
            tracker: Tracker::new(params.tracker.at_fps(fps.min(STEP_FPS)))?,
            min_confidence: params.min_confidence,
            detections: 0,
            tracked: 0,
            last_detect_seconds: 0.0,
        })
    }

    pub fn time_base(&self) -> &TimeBase {
        &self.time_base
    }

    /// What errors name.
    pub fn source(&self) -> &Path {
        &self.source
    }

    /// The 15 fps steps source frame `index` (0-based) stands for; none
    /// when the time base drops it (then call `skip`, not `track`).
    pub fn steps_of_frame(&self, index: u64) -> Vec<u64> {
        self.time_base.steps_of_frame(index)
    }

    /// A frame the time base drops: only the detector is told, so that a
    /// replayed detection file stays in step with the video.
    pub fn skip(&mut self, detector: &mut dyn Detector) {
        detector.skip_frame();
    }

    /// Detect on frame `index` (`None`: the frame was lost, so nothing is
    /// detected and the tracks coast on their motion model) and track it.
    /// Returns the confirmed tracks DeepSORT reports for it as MOT records
    /// (1-based frame, source pixels, sorted by id), before any post-filter.
    pub fn track(
        &mut self,
        detector: &mut dyn Detector,
        index: u64,
        image: Option<&RgbImage>,
    ) -> Result<Vec<MotRecord>> {
        let at = usize::try_from(index).ok();
        let started = std::time::Instant::now();
        let dets = match image {
            Some(img) => detector
                .detect(img)
                .map_err(|e| Error::video(&self.source, at, format!("detection failed: {e}")))?,
            None => {
                detector.skip_frame();
                Vec::new()
            }
        };
        self.last_detect_seconds = started.elapsed().as_secs_f64();
        let dets: Vec<TrackerDetection> = dets
            .iter()
            .filter(|d| self.min_confidence.is_none_or(|m| d.score >= m))
            .map(|d| {
                TrackerDetection::new([d.x as f64, d.y as f64, d.w as f64, d.h as f64], d.score)
            })
            .collect();
        self.detections += dets.len() as u64;
        self.tracker.step(&dets)?;
        self.tracked += 1;
        let mut boxes = self.tracker.outputs();
        boxes.sort_by_key(|b| b.id);
        let frame = u32::try_from(index + 1)
            .map_err(|_| Error::video(&self.source, at, "more than 2^32 frames"))?;
        Ok(boxes.iter().map(|b| b.mot_record(frame)).collect())
    }
}

/// Runs the chain on `path`. `progress` is called after each decoded frame
/// with the number of frames decoded so far and the container's frame count.
pub fn annotate_video(
    path: &Path,
    detector: &mut dyn Detector,
    params: &AnnotateParams,
    progress: &mut dyn FnMut(u64, Option<u64>),
) -> Result<Annotation> {
    let mut reader = VideoReader::open(path)?;
    let info = reader.info().clone();
    let fps = params
        .fps
        .or(info.frame_rate)
        .ok_or_else(|| Error::video(path, None, "the video has no frame rate; give --fps"))?;
    let mut ft = FrameTracker::new(path, fps, params)?;
    let mut raw: Vec<MotRecord> = Vec::new();
    let mut frames = 0u64;
    loop {
        let index = reader.position() as u64;
        if ft.steps_of_frame(index).is_empty() {
            if !reader.skip_frame()? {
                break;
            }
            ft.skip(detector);
        } else {
            let Some(frame) = reader.next_frame()? else {
                break;
            };
            raw.extend(ft.track(detector, index, Some(&frame.image))?);
        }
        frames += 1;
        progress(frames, info.frames);
    }
    if frames == 0 {
        return Err(Error::video(path, None, "the video has no frames"));
    }
    let filter = PostFilter {
        min_height: params.min_height,
        min_steps: params.min_steps,
        fps,
        height_scale: 720.0 / info.height as f64,
    };
    let records = postfilter(&raw, &filter);
    let sample_tracks = tracks_from_mot(&records, "pedestrian")?;
    let samples = build_samples(
        &sample_tracks,
        &SourceVideo::new(fps, info.width, info.height),
        &SampleParams {
            min_height: params.min_height as f32,
            ..SampleParams::default()
        },
        0,
    )?;
    Ok(Annotation {
        width: info.width,
        height: info.height,
        fps,
        frames,
        tracked_frames: ft.tracked,
        detections: ft.detections,
        tracks: distinct_ids(&raw),
        tracks_kept: sample_tracks.len() as u64,
        records,
        sample_tracks,
        samples,
    })
}

fn distinct_ids(records: &[MotRecord]) -> u64 {
    let mut ids: Vec<i64> = records.iter().map(|r| r.id).collect();
    ids.sort_unstable();
    ids.dedup();
    ids.len() as u64
}

/// A video's samples named by the video's name and the tracker's ids.
struct Names<'a> {
    video: &'a str,
    tracks: &'a [Track],
}

impl SampleNames for Names<'_> {
    fn video_name(&self, _sample: &Sample) -> &str {
        self.video
    }

    fn track_id(&self, sample: &Sample) -> &str {
        self.tracks
            .get(sample.track as usize)
            .map_or("", |t| t.id.as_str())
    }
}

/// The samples as `dtp dataset` CSV (header included), the video column
/// holding `video`, the track column the tracker's id.
pub fn samples_csv(video: &str, annotation: &Annotation) -> Vec<u8> {
    let mut out = Vec::new();
    let names = Names {
        video,
        tracks: &annotation.sample_tracks,
    };
    write_samples_csv(&mut out, &annotation.samples, &names, &CvParams::default())
        .expect("writing to memory does not fail");
    out
}
