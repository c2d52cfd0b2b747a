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
//!
//! Here: the list and the shards; resume.rs: the per-video files and resume;
//! merge.rs: the combined files.

mod merge;
mod resume;

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

pub use merge::{combine, merge, BatchSummary, FailedVideo};
pub use resume::{
    status, write_failure, write_video, Settings, Status, Totals, VideoFailure, VideoFiles,
    VideoSummary,
};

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
