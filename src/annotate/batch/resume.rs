//! Per-video files and resume: what a video's files hold, where a video
//! stands in an output directory, and the writes that finish it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::VideoEntry;
use crate::annotate::job::{samples_csv, AnnotateParams, Annotation};
use crate::data::atomic::write_atomic;
use crate::data::mot::format_mot;
use crate::error::{Error, Result};

/// The settings a video's files were made with; resume and merge refuse to
/// mix files made with different ones.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    pub detector: String,
    pub min_confidence: Option<f32>,
    pub fps: Option<f64>,
    pub max_age: u32,
    pub n_init: u32,
    pub max_iou_distance: f64,
    pub motion_cost: String,
    pub min_height: f64,
    pub min_steps: usize,
}

impl Settings {
    pub fn new(detector: &str, p: &AnnotateParams) -> Self {
        Settings {
            detector: detector.to_string(),
            min_confidence: p.min_confidence,
            fps: p.fps,
            max_age: p.tracker.max_age,
            n_init: p.tracker.n_init,
            max_iou_distance: p.tracker.max_iou_distance,
            motion_cost: format!("{:?}", p.tracker.motion_cost).to_lowercase(),
            min_height: p.min_height,
            min_steps: p.min_steps,
        }
    }
}

/// `<stem>.summary.json`: what one video gave.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VideoSummary {
    pub video: String,
    pub settings: Settings,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    /// The counts, written inline (as fields of the summary itself).
    #[serde(flatten)]
    pub counts: Totals,
}

/// `<stem>.failed.json`: why a video could not be annotated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VideoFailure {
    pub video: String,
    pub settings: Settings,
    pub error: String,
}

/// The files of one video in an output directory.
pub struct VideoFiles {
    pub tracks: PathBuf,
    pub samples: PathBuf,
    pub summary: PathBuf,
    pub failed: PathBuf,
}

impl VideoFiles {
    pub fn new(dir: &Path, stem: &str) -> Self {
        VideoFiles {
            tracks: dir.join(format!("{stem}.txt")),
            samples: dir.join(format!("{stem}.samples.csv")),
            summary: dir.join(format!("{stem}.summary.json")),
            failed: dir.join(format!("{stem}.failed.json")),
        }
    }
}

/// Where a video stands in an output directory.
#[derive(Clone, Debug, PartialEq)]
pub enum Status {
    Done(VideoSummary),
    Failed(VideoFailure),
    Missing,
}

/// `None` when there is no such file; a file that is not valid JSON (cut
/// short, say) is an error, not "not annotated yet".
fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Option<T>> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(path, e)),
    };
    serde_json::from_slice(&bytes).map(Some).map_err(|e| {
        Error::file(
            path,
            format!("damaged ({e}); remove it to annotate the video again"),
        )
    })
}

/// A finished video's tracks and samples must hold what its summary counts:
/// an empty or cut-short file is damage, not a result.
fn check_counts(files: &VideoFiles, s: &VideoSummary) -> Result<()> {
    let lines = |p: &Path| -> Result<u64> {
        let b = std::fs::read(p).map_err(|e| Error::io(p, e))?;
        Ok(b.iter().filter(|&&c| c == b'\n').count() as u64)
    };
    for (path, found, expected, what) in [
        (
            &files.tracks,
            lines(&files.tracks)?,
            s.counts.boxes_kept,
            "boxes",
        ),
        // The header, then one row a sample.
        (
            &files.samples,
            lines(&files.samples)?.saturating_sub(1),
            s.counts.samples,
            "samples",
        ),
    ] {
        if found != expected {
            return Err(Error::file(
                path,
                format!(
                    "damaged: {found} {what}, but {} says {expected}; remove it to annotate the video again",
                    files.summary.display()
                ),
            ));
        }
    }
    Ok(())
}

/// The video's status in `dir`. With `settings`, finished files made with
/// other settings, or belonging to another video of the same stem, are an
/// error (the directory belongs to another job).
pub fn status(dir: &Path, entry: &VideoEntry, settings: Option<&Settings>) -> Result<Status> {
    let files = VideoFiles::new(dir, &entry.stem);
    let check = |video: &str, made: &Settings, path: &Path| -> Result<()> {
        if video != entry.listed {
            return Err(Error::file(
                path,
                format!(
                    "made for video `{video}`, not `{}` (line {}); use another --out-dir",
                    entry.listed, entry.line
                ),
            ));
        }
        match settings {
            Some(s) if s != made => Err(Error::file(
                path,
                format!(
                    "made with other settings ({}) than this run ({}); use another --out-dir",
                    serde_json::to_string(made).unwrap_or_default(),
                    serde_json::to_string(s).unwrap_or_default()
                ),
            )),
            _ => Ok(()),
        }
    };
    if let Some(s) = read_json::<VideoSummary>(&files.summary)? {
        check(&s.video, &s.settings, &files.summary)?;
        if files.tracks.is_file() && files.samples.is_file() {
            check_counts(&files, &s)?;
            return Ok(Status::Done(s));
        }
    }
    if let Some(f) = read_json::<VideoFailure>(&files.failed)? {
        check(&f.video, &f.settings, &files.failed)?;
        return Ok(Status::Failed(f));
    }
    Ok(Status::Missing)
}

pub(super) fn to_json<T: Serialize>(value: &T) -> Vec<u8> {
    let mut v = serde_json::to_vec_pretty(value).expect("plain data serialises");
    v.push(b'\n');
    v
}

pub(super) fn remove_if_there(path: &Path) -> Result<()> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(Error::io(path, e)),
        _ => Ok(()),
    }
}

/// Writes a finished video's files, the summary last.
pub fn write_video(
    dir: &Path,
    entry: &VideoEntry,
    settings: &Settings,
    a: &Annotation,
) -> Result<VideoSummary> {
    let files = VideoFiles::new(dir, &entry.stem);
    write_atomic(&files.tracks, format_mot(&a.records).as_bytes())?;
    write_atomic(&files.samples, &samples_csv(&entry.stem, a))?;
    let summary = VideoSummary {
        video: entry.listed.clone(),
        settings: settings.clone(),
        width: a.width,
        height: a.height,
        fps: a.fps,
        counts: Totals {
            frames: a.frames,
            tracked_frames: a.tracked_frames,
            detections: a.detections,
            tracks: a.tracks,
            tracks_kept: a.tracks_kept,
            boxes_kept: a.records.len() as u64,
            samples: a.samples.len() as u64,
        },
    };
    write_atomic(&files.summary, &to_json(&summary))?;
    remove_if_there(&files.failed)?;
    Ok(summary)
}

/// Records that a video could not be annotated.
pub fn write_failure(
    dir: &Path,
    entry: &VideoEntry,
    settings: &Settings,
    error: &Error,
) -> Result<VideoFailure> {
    let files = VideoFiles::new(dir, &entry.stem);
    let failure = VideoFailure {
        video: entry.listed.clone(),
        settings: settings.clone(),
        error: error.to_string(),
    };
    write_atomic(&files.failed, &to_json(&failure))?;
    Ok(failure)
}

/// The counts of one video, or their totals over videos.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Totals {
    pub frames: u64,
    pub tracked_frames: u64,
    pub detections: u64,
    pub tracks: u64,
    pub tracks_kept: u64,
    pub boxes_kept: u64,
    pub samples: u64,
}

impl Totals {
    pub fn add(&mut self, s: &Totals) {
        self.frames += s.frames;
        self.tracked_frames += s.tracked_frames;
        self.detections += s.detections;
        self.tracks += s.tracks;
        self.tracks_kept += s.tracks_kept;
        self.boxes_kept += s.boxes_kept;
        self.samples += s.samples;
    }
}
