//! The batch form of `dtp annotate`: a list of videos, split deterministically
//! over machines, one set of output files per video, resume, and the merge
//! that gives the result of one machine.
//!
//! **List.** One video path a line; blank lines and lines starting with `#`
//! are skipped; relative paths are relative to the list file's directory.
//! Outputs are named by the file stem (`a/b/clip01.mp4` -> `clip01`), so two
//! entries with one stem are an error naming both lines.
//!
//! **Shards.** `--shard i/N` (0 <= i < N) takes the entries whose 0-based
//! position among the list's videos is i modulo N: round-robin, so long and
//! short videos spread evenly, and the split depends only on the list. Each
//! video is annotated on its own (track ids start at 1 per video; nothing is
//! numbered across videos), so where a video runs never changes its files.
//!
//! **Per-video files** in the output directory, each written atomically
//! (temporary file, then rename): `<stem>.txt` (MOT tracks),
//! `<stem>.samples.csv` (training samples), and last `<stem>.summary.json`
//! ([`VideoSummary`]), whose presence marks the video finished. A video that
//! cannot be annotated gets `<stem>.failed.json` ([`VideoFailure`]) instead.
//!
//! **Resume.** A video is skipped when its summary is there, names the same
//! video, and was made with the same settings, and its tracks and samples are
//! there too; anything else (nothing yet, a half-written video whose summary
//! is missing, a failure) is done again. Temporary files never count.
//!
//! **Combined files** (`summary.json` and `samples.csv`) are written by
//! [`combine`] from the per-video files of the whole list, in list order:
//! at the end of an unsharded run, or by `dtp annotate merge` from the shards'
//! directories, so the two give byte-identical directories.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::job::{samples_csv, AnnotateParams, Annotation};
use crate::data::atomic::{write_atomic, Outputs};
use crate::data::mot::format_mot;
use crate::error::{Error, Result};

/// One video of the list.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoEntry {
    /// 1-based line in the list file.
    pub line: usize,
    /// The path as written in the list (stored in the outputs).
    pub listed: String,
    /// The path to open.
    pub path: PathBuf,
    /// File stem: the outputs' names.
    pub stem: String,
}

/// Reads a list of videos (see the module notes).
pub fn read_video_list(list: &Path) -> Result<Vec<VideoEntry>> {
    let text = std::fs::read_to_string(list).map_err(|e| Error::io(list, e))?;
    let base = list.parent().unwrap_or(Path::new(""));
    let mut out: Vec<VideoEntry> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let listed = line.trim();
        if listed.is_empty() || listed.starts_with('#') {
            continue;
        }
        let path = base.join(listed);
        let stem = Path::new(listed)
            .file_stem()
            .and_then(|s| s.to_str())
            .filter(|s| !s.is_empty())
            .ok_or_else(|| Error::line(list, i + 1, format!("`{listed}` has no file name")))?
            .to_string();
        if let Some(other) = out.iter().find(|e| e.stem == stem) {
            return Err(Error::line(
                list,
                i + 1,
                format!(
                    "`{listed}` has the file stem `{stem}` of line {}; outputs are named by \
                     stem, so stems must be unique",
                    other.line
                ),
            ));
        }
        out.push(VideoEntry {
            line: i + 1,
            listed: listed.to_string(),
            path,
            stem,
        });
    }
    if out.is_empty() {
        return Err(Error::file(list, "the list names no videos"));
    }
    Ok(out)
}

/// `--shard i/N`: the i-th (0-based) of N machines.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// Whether the list's `position`-th video (0-based) is in this shard.
    pub fn contains(&self, position: usize) -> bool {
        position % self.count == self.index
    }
}

impl std::str::FromStr for Shard {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad = || format!("shard `{s}`: expected i/N with 0 <= i < N, e.g. 0/4");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse::<usize>().map_err(|_| bad())?,
            n.trim().parse::<usize>().map_err(|_| bad())?,
        );
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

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

fn to_json<T: Serialize>(value: &T) -> Vec<u8> {
    let mut v = serde_json::to_vec_pretty(value).expect("plain data serialises");
    v.push(b'\n');
    v
}

fn remove_if_there(path: &Path) -> Result<()> {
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

/// One failed video in `summary.json`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FailedVideo {
    pub video: String,
    pub error: String,
}

/// `summary.json`: the whole list.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BatchSummary {
    pub videos: usize,
    pub done: usize,
    pub failed: Vec<FailedVideo>,
    pub settings: Option<Settings>,
    #[serde(flatten)]
    pub totals: Totals,
}

/// Writes `summary.json` and `samples.csv` (the header, then every finished
/// video's sample rows in list order) into `dir` from the per-video files
/// there. Every video of the list must be finished or failed, all with one
/// set of settings.
pub fn combine(dir: &Path, entries: &[VideoEntry]) -> Result<BatchSummary> {
    let (csv, summary) = combined(entries, &vec![dir; entries.len()])?;
    let mut out = Outputs::new();
    out.add(&dir.join("samples.csv"), &csv)?;
    out.add(&dir.join("summary.json"), &to_json(&summary))?;
    out.commit()?;
    Ok(summary)
}

/// `samples.csv` and `summary.json` of the list, each video's files read
/// from its folder in `dirs`.
fn combined(entries: &[VideoEntry], dirs: &[&Path]) -> Result<(Vec<u8>, BatchSummary)> {
    let mut summary = BatchSummary {
        videos: entries.len(),
        done: 0,
        failed: Vec::new(),
        settings: None,
        totals: Totals::default(),
    };
    let mut csv: Vec<u8> = Vec::new();
    let mut missing = Vec::new();
    for (e, &dir) in entries.iter().zip(dirs) {
        let st = status(dir, e, summary.settings.as_ref())?;
        let made = match &st {
            Status::Done(s) => &s.settings,
            Status::Failed(f) => &f.settings,
            Status::Missing => {
                missing.push(e.listed.as_str());
                continue;
            }
        };
        summary.settings.get_or_insert_with(|| made.clone());
        match st {
            Status::Done(s) => {
                let path = VideoFiles::new(dir, &e.stem).samples;
                let bytes = std::fs::read(&path).map_err(|err| Error::io(&path, err))?;
                let split = bytes
                    .iter()
                    .position(|&b| b == b'\n')
                    .map_or(bytes.len(), |p| p + 1);
                let (header, rows) = bytes.split_at(split);
                if csv.is_empty() {
                    csv.extend_from_slice(header);
                }
                csv.extend_from_slice(rows);
                summary.done += 1;
                summary.totals.add(&s.counts);
            }
            Status::Failed(f) => summary.failed.push(FailedVideo {
                video: f.video,
                error: f.error,
            }),
            Status::Missing => unreachable!("skipped above"),
        }
    }
    if !missing.is_empty() {
        let shown: Vec<&str> = missing.iter().take(10).copied().collect();
        let mut named: Vec<String> = Vec::new();
        for d in dirs {
            let d = d.display().to_string();
            if !named.contains(&d) {
                named.push(d);
            }
        }
        return Err(Error::file(
            named.join(", "),
            format!(
                "{} of {} videos not annotated yet: {}{}",
                missing.len(),
                entries.len(),
                shown.join(", "),
                if missing.len() > shown.len() {
                    ", ..."
                } else {
                    ""
                }
            ),
        ));
    }
    if csv.is_empty() {
        csv = format!("{}\n", crate::data::csv::csv_header()).into_bytes();
    }
    Ok((csv, summary))
}

/// `dtp annotate merge`: gathers each video's files from the shards'
/// directories into `out` (a finished video wins over a failed one; the
/// same video finished in two directories must have identical files), then
/// [`combine`]s them.
pub fn merge(inputs: &[PathBuf], out: &Path, entries: &[VideoEntry]) -> Result<BatchSummary> {
    if let Ok(out_abs) = out.canonicalize() {
        for d in inputs {
            if d.canonicalize().map_err(|e| Error::io(d, e))? == out_abs {
                return Err(Error::file(
                    out,
                    "the merge output must not be one of the --out-dir inputs",
                ));
            }
        }
    }
    // Every check before anything is written: a failed merge leaves `out`
    // as it was.
    let mut source: Vec<(&Path, bool)> = Vec::with_capacity(entries.len());
    let mut missing = Vec::new();
    for e in entries {
        let mut done: Option<&Path> = None;
        let mut failed: Option<&Path> = None;
        for d in inputs {
            match status(d, e, None)? {
                Status::Done(_) => match done {
                    None => done = Some(d),
                    Some(first) => same_files(first, d, &e.stem)?,
                },
                Status::Failed(_) => {
                    failed.get_or_insert(d);
                }
                Status::Missing => {}
            }
        }
        match (done, failed) {
            (Some(d), _) => source.push((d, true)),
            (None, Some(d)) => source.push((d, false)),
            (None, None) => missing.push(e.listed.as_str()),
        }
    }
    if !missing.is_empty() {
        return Err(Error::Invalid(format!(
            "merge: {} of {} videos not annotated yet (in none of the --out-dir folders): {}",
            missing.len(),
            entries.len(),
            missing.join(", ")
        )));
    }
    let dirs: Vec<&Path> = source.iter().map(|s| s.0).collect();
    let (csv, summary) = combined(entries, &dirs)?;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut staged = Outputs::new();
    for (e, &(d, done)) in entries.iter().zip(&source) {
        let (from, to) = (VideoFiles::new(d, &e.stem), VideoFiles::new(out, &e.stem));
        if done {
            copy(&mut staged, &from.tracks, &to.tracks)?;
            copy(&mut staged, &from.samples, &to.samples)?;
            copy(&mut staged, &from.summary, &to.summary)?;
        } else {
            copy(&mut staged, &from.failed, &to.failed)?;
        }
    }
    staged.add(&out.join("samples.csv"), &csv)?;
    staged.add(&out.join("summary.json"), &to_json(&summary))?;
    staged.commit()?;
    // The other state of each video, from an earlier merge.
    for (e, &(_, done)) in entries.iter().zip(&source) {
        let to = VideoFiles::new(out, &e.stem);
        remove_if_there(if done { &to.failed } else { &to.summary })?;
    }
    Ok(summary)
}

fn copy(staged: &mut Outputs, from: &Path, to: &Path) -> Result<()> {
    let bytes = std::fs::read(from).map_err(|e| Error::io(from, e))?;
    staged.add(to, &bytes)
}

fn same_files(a: &Path, b: &Path, stem: &str) -> Result<()> {
    let (fa, fb) = (VideoFiles::new(a, stem), VideoFiles::new(b, stem));
    for (x, y) in [
        (&fa.tracks, &fb.tracks),
        (&fa.samples, &fb.samples),
        (&fa.summary, &fb.summary),
    ] {
        let bx = std::fs::read(x).map_err(|e| Error::io(x, e))?;
        let by = std::fs::read(y).map_err(|e| Error::io(y, e))?;
        if bx != by {
            return Err(Error::file(
                y,
                format!(
                    "differs from {}: the same video annotated twice differently",
                    x.display()
                ),
            ));
        }
    }
    Ok(())
}

/// How far a batch run is, for its progress line: videos finished, and the
/// frames of the one being annotated. No I/O, so the ETA is testable.
#[derive(Clone, Debug)]
pub struct BatchProgress {
    pub total: usize,
    pub done: usize,
    /// Frames decoded so far in this run, over all its videos.
    pub frames: u64,
    /// The current video: its name, frames decoded, and frames in all when
    /// the header says. `None` between videos, so a finished video is not
    /// counted twice (that made the ETA 0:00:00 after the first video).
    current: Option<(String, u64, Option<u64>)>,
}

impl BatchProgress {
    pub fn new(total: usize) -> Self {
        BatchProgress {
            total,
            done: 0,
            frames: 0,
            current: None,
        }
    }

    pub fn start(&mut self, name: &str) {
        self.current = Some((name.to_string(), 0, None));
    }

    /// The current video has `frames` decoded of `total`.
    pub fn frame(&mut self, frames: u64, total: Option<u64>) {
        if let Some((_, f, t)) = &mut self.current {
            self.frames += frames.saturating_sub(*f);
            *f = frames;
            *t = total;
        }
    }

    /// The current video finished (or failed).
    pub fn finish_video(&mut self) {
        self.done += 1;
        self.current = None;
    }

    /// The part of the batch done: whole videos plus the current one's share.
    pub fn fraction(&self) -> f64 {
        let part = match &self.current {
            Some((_, f, Some(t))) if *t > 0 => (*f as f64 / *t as f64).min(1.0),
            _ => 0.0,
        };
        ((self.done as f64 + part) / self.total.max(1) as f64).min(1.0)
    }

    /// Seconds left after `elapsed` seconds of this run.
    pub fn eta(&self, elapsed: f64) -> Option<f64> {
        crate::data::progress::eta_seconds(elapsed, self.fraction())
    }

    /// "[1/3 videos] 120 frames, 30.0 frames/s, ETA 0:00:08 | clip02 frame 40/100"
    pub fn status(&self, elapsed: f64) -> String {
        let fps = self.frames as f64 / elapsed.max(1e-9);
        let current = match &self.current {
            None => String::new(),
            Some((name, f, Some(t))) => format!(" | {name} {f}/{t} frames"),
            Some((name, f, None)) => format!(" | {name} {f} frames"),
        };
        format!(
            "[{}/{} videos] {} frames, {fps:.1} frames/s, ETA {}{current}",
            self.done,
            self.total,
            self.frames,
            crate::data::progress::clock(self.eta(elapsed))
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_round_robin() {
        let s: Shard = "1/3".parse().unwrap();
        let picked: Vec<usize> = (0..8).filter(|&i| s.contains(i)).collect();
        assert_eq!(picked, [1, 4, 7]);
        // Every position in exactly one shard.
        for i in 0..20 {
            let n = (0..3)
                .filter(|&k| Shard { index: k, count: 3 }.contains(i))
                .count();
            assert_eq!(n, 1);
        }
        for bad in ["3/3", "1", "a/2", "0/0", "-1/2"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn list_resolves_paths_and_rejects_duplicate_stems() {
        let dir = std::env::temp_dir().join(format!("dtp-list-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let list = dir.join("list.txt");
        std::fs::write(&list, "# videos\n\na/one.mp4\n/abs/two.avi\n").unwrap();
        let v = read_video_list(&list).unwrap();
        assert_eq!(v.len(), 2);
        assert_eq!((v[0].line, v[0].stem.as_str()), (3, "one"));
        assert_eq!(v[0].path, dir.join("a/one.mp4"));
        assert_eq!(v[1].path, PathBuf::from("/abs/two.avi"));
        std::fs::write(&list, "a/one.mp4\nb/one.avi\n").unwrap();
        let e = read_video_list(&list).unwrap_err().to_string();
        assert!(e.contains("list.txt:2") && e.contains("line 1"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
