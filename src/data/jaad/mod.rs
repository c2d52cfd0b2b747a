//! JAAD 2.0 annotations: CVAT "for video" XML, one file per video
//! (SPEC.md "JAAD protocol"). Every error names the file, line and column
//! and what was expected there. Two parsers read a file: `stream`, one pass
//! over the plain files JAAD ships, and `dom`, the reference, which reads
//! anything else and words every error.

mod dom;
mod stream;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

pub use dom::parse_jaad_dom;

use super::samples::{track_samples, SampleParams, SourceVideo};
use crate::error::{Error, Result};
use crate::trajectory::{Sample, Track};

/// A JAAD track: the generic track plus JAAD's second id.
#[derive(Clone, Debug, PartialEq)]
pub struct JaadTrack {
    /// `id` is the box attribute `id` (`0_1_3b`); a track without one gets
    /// `old_id`, else `track_<index>`.
    pub track: Track,
    /// The box attribute `old_id` (`pedestrian1`).
    pub old_id: Option<String>,
}

/// One annotation file.
#[derive(Clone, Debug, PartialEq)]
pub struct JaadVideo {
    pub path: PathBuf,
    /// `<meta><task><name>`, else the file stem (`video_0001`).
    pub name: String,
    /// The trailing number of the name (`video_0001` -> 1); splits use it.
    pub number: Option<u32>,
    /// `<original_size>`: the size the boxes are in.
    pub width: u32,
    pub height: u32,
    /// `<size>`: the number of frames; boxes have frame < this.
    pub num_frames: u32,
    /// `<video_attributes>` (`time_of_day`, `weather`, `location`).
    pub attributes: BTreeMap<String, String>,
    pub tracks: Vec<JaadTrack>,
}

impl JaadVideo {
    /// Tracks with one of `labels`, with their index in `tracks`.
    pub fn tracks_labelled<'a>(
        &'a self,
        labels: &'a [String],
    ) -> impl Iterator<Item = (usize, &'a JaadTrack)> + 'a {
        self.tracks
            .iter()
            .enumerate()
            .filter(move |(_, t)| labels.contains(&t.track.label))
    }
}

/// The trailing decimal number of a name: `video_0001` -> 1.
pub fn video_number(name: &str) -> Option<u32> {
    let digits = name.len() - name.trim_end_matches(|c: char| c.is_ascii_digit()).len();
    name[name.len() - digits..].parse().ok()
}

/// Parses one annotation file's text; `path` is only used in errors. The
/// streaming pass reads the plain files JAAD ships; anything else, and every
/// error, goes through the DOM parser.
pub fn parse_jaad(text: &str, path: &Path) -> Result<JaadVideo> {
    let plain = text.strip_prefix('\u{feff}').unwrap_or(text);
    match stream::parse_jaad_stream(plain, path) {
        Some(video) => Ok(video),
        None => parse_jaad_dom(text, path),
    }
}

/// Reads and parses one annotation file.
pub fn read_jaad_file(path: &Path) -> Result<JaadVideo> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let text = std::str::from_utf8(&bytes).map_err(|e| {
        Error::file(
            path,
            format!(
                "not UTF-8 text (invalid byte at offset {})",
                e.valid_up_to()
            ),
        )
    })?;
    parse_jaad(text, path)
}

/// The videos of a directory (or a single file), sorted by file name, and
/// what was skipped on the way.
#[derive(Clone, Debug, Default)]
pub struct JaadDir {
    pub videos: Vec<JaadVideo>,
    /// One line per skipped entry (not `.xml`, a directory), naming it.
    pub warnings: Vec<String>,
}

/// Reads every `*.xml` of `dir` (or `dir` itself when it is a file), on all
/// cores. Other entries are skipped with a warning (also logged); a
/// directory without annotation files and any malformed file are errors.
pub fn read_jaad_dir(dir: &Path) -> Result<JaadDir> {
    let meta = std::fs::metadata(dir).map_err(|e| Error::io(dir, e))?;
    if meta.is_file() {
        return Ok(JaadDir {
            videos: vec![read_jaad_file(dir)?],
            warnings: Vec::new(),
        });
    }
    let mut files = Vec::new();
    let mut skipped = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let p = entry.map_err(|e| Error::io(dir, e))?.path();
        if p.is_dir() {
            skipped.push((p, "a directory"));
        } else if p.extension().is_some_and(|x| x.eq_ignore_ascii_case("xml")) {
            files.push(p);
        } else {
            skipped.push((p, "not an .xml file"));
        }
    }
    files.sort();
    skipped.sort();
    let warnings: Vec<String> = skipped
        .iter()
        .map(|(p, why)| format!("{}: skipped, {why}", p.display()))
        .collect();
    for w in &warnings {
        log::warn!("{w}");
    }
    if files.is_empty() {
        return Err(Error::file(
            dir,
            "no JAAD annotation files (*.xml) in this directory",
        ));
    }
    let videos = parse_files(&files)?;
    Ok(JaadDir { videos, warnings })
}

/// Parses files on all cores; results in input order, the first error in
/// that order wins.
fn parse_files(files: &[PathBuf]) -> Result<Vec<JaadVideo>> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(files.len())
        .max(1);
    let next = AtomicUsize::new(0);
    let mut results: Vec<Option<Result<JaadVideo>>> = (0..files.len()).map(|_| None).collect();
    std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let mut mine = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(f) = files.get(i) else { break };
                        mine.push((i, read_jaad_file(f)));
                    }
                    mine
                })
            })
            .collect();
        for w in workers {
            let mine = w.join().unwrap_or_else(|p| std::panic::resume_unwind(p));
            for (i, r) in mine {
                results[i] = Some(r);
            }
        }
    });
    results
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(Error::Invalid("jaad: a file was not parsed".into()))))
        .collect()
}

/// The JAAD protocol's parameters, defaults from the paper.
#[derive(Clone, Debug, PartialEq)]
pub struct JaadParams {
    /// Track labels used (`pedestrian`: the behaviour-annotated ones).
    pub labels: Vec<String>,
    /// JAAD 2.0 videos are 30 fps; the XML does not say.
    pub fps: f64,
    pub samples: SampleParams,
}

impl Default for JaadParams {
    fn default() -> Self {
        JaadParams {
            labels: vec!["pedestrian".to_string()],
            fps: 30.0,
            samples: SampleParams::default(),
        }
    }
}

/// Samples of the videos' tracks with the protocol's labels; a sample's
/// `video` indexes `videos` and its `track` the video's `tracks`.
pub fn jaad_samples(videos: &[JaadVideo], params: &JaadParams) -> Result<Vec<Sample>> {
    let mut out = Vec::new();
    for (vi, v) in videos.iter().enumerate() {
        let source = SourceVideo::new(params.fps, v.width, v.height);
        params.samples.validate(&source)?;
        for (ti, t) in v.tracks_labelled(&params.labels) {
            track_samples(
                &t.track,
                &source,
                &params.samples,
                vi as u32,
                ti as u32,
                &mut out,
            );
        }
    }
    Ok(out)
}

impl super::csv::SampleNames for [JaadVideo] {
    fn video_name(&self, sample: &Sample) -> &str {
        self.get(sample.video as usize)
            .map_or("", |v| v.name.as_str())
    }

    fn track_id(&self, sample: &Sample) -> &str {
        self.get(sample.video as usize)
            .and_then(|v| v.tracks.get(sample.track as usize))
            .map_or("", |t| t.track.id.as_str())
    }
}
