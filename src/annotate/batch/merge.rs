//! The combined files of a list (`summary.json`, `samples.csv`), from one
//! directory at the end of a run or from the shards' directories by
//! `dtp annotate merge`.

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::resume::{remove_if_there, status, to_json, Settings, Status, Totals, VideoFiles};
use super::VideoEntry;
use crate::data::atomic::Outputs;
use crate::error::{Error, Result};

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
