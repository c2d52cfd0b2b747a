//! Training samples: the CSV that `dtp annotate --samples` and `dtp dataset`
//! write (`data::csv`, 154 columns), checked cell by cell, and the videos
//! they come from, found by name as `dtp eval` finds them.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use glam::Vec2;

use crate::data::csv::csv_header;
use crate::data::timebase::{WORK_H, WORK_W};
use crate::error::{Error, Result};
use crate::models::dtp::{DtpInput, DtpTarget, MAX_FLOWS};
use crate::ops::image::crop::crop_region;
use crate::pipeline::render::VIDEO_EXTENSIONS;
use crate::trajectory::{BBox, CORRECTION_DIM, FUTURE, PAST};

// The CSV holds the boxes of t-9..=t, and the flow of the oldest box would
// need the frame before it.
const _: () = assert!(MAX_FLOWS == PAST - 1);

/// One row of a samples CSV, as training uses it.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainSample {
    /// 1-based line in the CSV, for messages.
    pub line: usize,
    pub video: String,
    pub track: String,
    /// The current step t at 15 fps.
    pub step: u64,
    /// Boxes at steps t-9..=t in 1280x720 pixels.
    pub boxes: [BBox; PAST],
    /// `E = L - Lcv`, ordered `[x_1..x_15, y_1..y_15]` like the model's output.
    pub target: [f32; CORRECTION_DIM],
    /// Centroids `L[t-9..=t]` and `L[t+1..=t+15]`.
    pub past: [Vec2; PAST],
    pub future: [Vec2; FUTURE],
}

impl TrainSample {
    /// What the network learns to output: `E = L - Lcv` (the CSV's `e_*`
    /// columns) or `ΔL = L[t+k] - L[t]`, both `[x_1..x_15, y_1..y_15]`.
    pub fn target_of(&self, target: DtpTarget) -> [f32; CORRECTION_DIM] {
        match target {
            DtpTarget::Correction => self.target,
            DtpTarget::Displacement => {
                let last = self.past[PAST - 1];
                std::array::from_fn(|i| {
                    let d = self.future[i % FUTURE] - last;
                    if i < FUTURE {
                        d.x
                    } else {
                        d.y
                    }
                })
            }
        }
    }

    /// Step and box of each of the last `m` crops (a stack of m flows, or
    /// the one RGB crop at t), oldest first (`t-m+1..=t`).
    pub fn crop_steps(&self, m: usize) -> impl Iterator<Item = (u64, BBox)> + '_ {
        (PAST - m..PAST).map(move |i| (self.step + i as u64 + 1 - PAST as u64, self.boxes[i]))
    }
}

/// Splits one CSV line into fields (RFC 4180 quoting, no line breaks inside
/// quotes), each with the 1-based character column where it starts.
fn split_fields(line: &str) -> std::result::Result<Vec<(String, usize)>, (usize, String)> {
    let chars: Vec<char> = line.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    loop {
        let start = i + 1;
        let mut field = String::new();
        if chars.get(i) == Some(&'"') {
            i += 1;
            loop {
                match chars.get(i) {
                    None => return Err((start, "unterminated quoted field".into())),
                    Some('"') if chars.get(i + 1) == Some(&'"') => {
                        field.push('"');
                        i += 2;
                    }
                    Some('"') => {
                        i += 1;
                        break;
                    }
                    Some(&c) => {
                        field.push(c);
                        i += 1;
                    }
                }
            }
            if !matches!(chars.get(i), None | Some(',')) {
                return Err((i + 1, "text after a closing quote".into()));
            }
        } else {
            while let Some(&c) = chars.get(i).filter(|&&c| c != ',') {
                field.push(c);
                i += 1;
            }
        }
        out.push((field, start));
        if i >= chars.len() {
            return Ok(out);
        }
        i += 1; // the comma
    }
}

/// Reads and checks a samples CSV: every column of `data::csv::csv_header`
/// present (any order, extra columns ignored), every numeric cell a finite
/// number (step an integer), and every box that gets a flow crop at least
/// partly inside the 1280x720 image. Errors name the file, line and column.
pub fn read_samples(path: &Path, input: DtpInput) -> Result<Vec<TrainSample>> {
    let m = input.steps();
    if !(1..=MAX_FLOWS).contains(&m) {
        return Err(Error::Invalid(format!(
            "--input {input}: the samples hold boxes for 1..={MAX_FLOWS} flows per stack"
        )));
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    // A byte-order mark (spreadsheets write one) is not part of `video`.
    let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
    let mut lines = text.lines().enumerate();
    let Some((_, header)) = lines.next() else {
        return Err(Error::file(path, "empty file: expected the samples header"));
    };
    let fields = split_fields(header).map_err(|(c, msg)| Error::parse(path, 1, c, msg))?;
    let index: HashMap<&str, usize> = fields
        .iter()
        .enumerate()
        .map(|(i, (name, _))| (name.trim(), i))
        .collect();
    let expected = csv_header();
    let mut columns = Vec::new();
    for name in expected.split(',') {
        let Some(&i) = index.get(name) else {
            return Err(Error::parse(
                path,
                1,
                header.chars().count() + 1,
                format!(
                    "missing column `{name}` (the header must hold the {} columns of \
                     `dtp dataset` / `dtp annotate --samples`)",
                    expected.split(',').count()
                ),
            ));
        };
        columns.push((name, i));
    }
    let col = |name: &str| columns.iter().find(|(n, _)| *n == name).expect("listed").1;
    let (video_col, track_col, step_col) = (col("video"), col("track_id"), col("step"));
    let target_cols: Vec<usize> = ["x", "y"]
        .iter()
        .flat_map(|a| (1..=FUTURE).map(move |k| format!("e_{a}_{k}")))
        .map(|n| col(&n))
        .collect();
    let point_cols = |prefix: &str, range: std::ops::Range<usize>| -> Vec<[usize; 2]> {
        range
            .map(|i| ["x", "y"].map(|a| col(&format!("{prefix}_{a}_{i}"))))
            .collect()
    };
    let past_cols = point_cols("past", 0..PAST);
    let future_cols = point_cols("future", 1..FUTURE + 1);
    let box_cols: Vec<[usize; 4]> = (0..PAST)
        .map(|i| ["x1", "y1", "x2", "y2"].map(|c| col(&format!("box_{i}_{c}"))))
        .collect();

    let mut out = Vec::new();
    for (n, line) in lines {
        let line_no = n + 1;
        if line.trim().is_empty() {
            continue;
        }
        let cells = split_fields(line).map_err(|(c, msg)| Error::parse(path, line_no, c, msg))?;
        if cells.len() != fields.len() {
            return Err(Error::line(
                path,
                line_no,
                format!("{} fields, the header has {}", cells.len(), fields.len()),
            ));
        }
        // Every numeric column must parse, used by training or not: a NaN
        // anywhere means the row was not written by the sample builder.
        let mut numbers = vec![0f32; cells.len()];
        for &(name, i) in &columns {
            if name == "video" || name == "track_id" || name == "step" || name == "frame" {
                continue;
            }
            let (text, c) = &cells[i];
            numbers[i] = text
                .trim()
                .parse::<f32>()
                .ok()
                .filter(|v| v.is_finite() && v.abs() <= MAX_COORDINATE)
                .ok_or_else(|| {
                    Error::parse(
                        path,
                        line_no,
                        *c,
                        format!(
                            "column `{name}`: `{}` is not a number within \
                             ±{MAX_COORDINATE} pixels",
                            crate::error::quote(text)
                        ),
                    )
                })?;
        }
        let integer = |i: usize, name: &str| {
            let (text, c) = &cells[i];
            text.trim().parse::<u64>().map_err(|_| {
                Error::parse(
                    path,
                    line_no,
                    *c,
                    format!(
                        "column `{name}`: `{}` is not a step number",
                        crate::error::quote(text)
                    ),
                )
            })
        };
        let step = integer(step_col, "step")?;
        integer(col("frame"), "frame")?;
        if step < PAST as u64 - 1 {
            return Err(Error::parse(
                path,
                line_no,
                cells[step_col].1,
                format!("column `step`: step {step} has no 10 past steps"),
            ));
        }
        let boxes: [BBox; PAST] = std::array::from_fn(|i| {
            let [a, b, c, d] = box_cols[i].map(|j| numbers[j]);
            BBox::new(a, b, c, d)
        });
        for (i, b) in boxes.iter().enumerate().skip(PAST - m) {
            if crop_region([b.x1, b.y1, b.x2, b.y2], WORK_W as usize, WORK_H as usize).is_none() {
                return Err(Error::parse(
                    path,
                    line_no,
                    cells[box_cols[i][0]].1,
                    format!(
                        "box_{i} ({}, {}, {}, {}) lies outside the {WORK_W}x{WORK_H} image: \
                         no flow crop can be taken",
                        b.x1, b.y1, b.x2, b.y2
                    ),
                ));
            }
        }
        let video = cells[video_col].0.clone();
        if video.is_empty() {
            return Err(Error::parse(
                path,
                line_no,
                cells[video_col].1,
                "column `video` is empty",
            ));
        }
        // A name, looked up inside --videos: no folder may lead out of it.
        if video.contains(['/', '\\']) || video == ".." || video == "." {
            return Err(Error::parse(
                path,
                line_no,
                cells[video_col].1,
                format!(
                    "column `video`: `{}` is not a video name (a file stem inside --videos, \
                     without folders)",
                    crate::error::quote(&video)
                ),
            ));
        }
        out.push(TrainSample {
            line: line_no,
            video,
            track: cells[track_col].0.clone(),
            step,
            boxes,
            target: std::array::from_fn(|k| numbers[target_cols[k]]),
            past: std::array::from_fn(|i| {
                Vec2::new(numbers[past_cols[i][0]], numbers[past_cols[i][1]])
            }),
            future: std::array::from_fn(|i| {
                Vec2::new(numbers[future_cols[i][0]], numbers[future_cols[i][1]])
            }),
        });
    }
    if out.is_empty() {
        return Err(Error::file(path, "no samples after the header"));
    }
    warn_duplicates(path, &out);
    Ok(out)
}

/// Coordinates (and their differences) beyond this are not pixels of a
/// 1280x720 frame, whatever the track did: 80 frame widths.
const MAX_COORDINATE: f32 = 1e5;

/// A sample twice (same video, track and step) trains twice: said, with
/// the lines, since a concatenated or re-exported file makes them.
fn warn_duplicates(path: &Path, samples: &[TrainSample]) {
    let mut first: HashMap<(&str, &str, u64), usize> = HashMap::new();
    let mut repeats = Vec::new();
    for s in samples {
        if let Some(&line) = first.get(&(s.video.as_str(), s.track.as_str(), s.step)) {
            repeats.push((s.line, line));
        } else {
            first.insert((&s.video, &s.track, s.step), s.line);
        }
    }
    if let Some(&(line, of)) = repeats.first() {
        eprintln!(
            "warning: {}: {} samples repeat an earlier one (video, track and step; first: line \
             {line} repeats line {of}); each copy trains as a sample of its own",
            path.display(),
            repeats.len()
        );
    }
}

/// `DIR/NAME.mp4` or another video extension, as `dtp eval` looks for
/// videos; `dtp annotate` writes a video's file stem as its name.
pub fn find_video(dir: &Path, name: &str) -> Option<PathBuf> {
    VIDEO_EXTENSIONS
        .iter()
        .map(|e| dir.join(format!("{name}.{e}")))
        .find(|p| p.is_file())
}

/// The video of every sample's name; a missing one is an error naming the
/// first sample (file and line) that needs it.
pub fn find_videos(
    samples: &[TrainSample],
    samples_path: &Path,
    dir: &Path,
) -> Result<BTreeMap<String, PathBuf>> {
    if !dir.is_dir() {
        return Err(Error::file(dir, "not a directory of videos (--videos)"));
    }
    let mut out = BTreeMap::new();
    for s in samples {
        if out.contains_key(&s.video) {
            continue;
        }
        let path = find_video(dir, &s.video).ok_or_else(|| {
            Error::line(
                samples_path,
                s.line,
                format!(
                    "video `{}` not found in {} (looked for {})",
                    s.video,
                    dir.display(),
                    VIDEO_EXTENSIONS
                        .iter()
                        .map(|e| format!("{}.{e}", s.video))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )
        })?;
        out.insert(s.video.clone(), path);
    }
    Ok(out)
}

/// Splits machine-annotated samples into training and validation by track,
/// never by sample: neighbouring samples of one track share 24 of their 25
/// steps, so a split by sample would validate on the training data. Tracks
/// (video and track id) are taken in an order shuffled by `seed` whenever
/// one brings the validation set closer to `fraction` of the samples; at
/// least one track stays on each side. Both sides keep the file's order.
pub fn split_by_track(
    samples: Vec<TrainSample>,
    fraction: f64,
    seed: u64,
    path: &Path,
) -> Result<(Vec<TrainSample>, Vec<TrainSample>)> {
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    if !(fraction > 0.0 && fraction < 1.0) {
        return Err(Error::Invalid(format!(
            "--val-fraction {fraction}: expected a number between 0 and 1 (0.2 keeps 20% for validation)"
        )));
    }
    let mut tracks: Vec<(&str, &str)> = Vec::new();
    let mut count: HashMap<(&str, &str), usize> = HashMap::new();
    for s in &samples {
        let key = (s.video.as_str(), s.track.as_str());
        let n = count.entry(key).or_insert(0);
        if *n == 0 {
            tracks.push(key);
        }
        *n += 1;
    }
    if tracks.len() < 2 {
        return Err(Error::file(
            path,
            format!(
                "--val-fraction: all {} samples come from one track; a split by track needs two",
                samples.len()
            ),
        ));
    }
    tracks.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    // In the shuffled order, a track goes to validation when it brings the
    // held-out count closer to the target; the first always goes, the last
    // stays (one track on each side).
    let want = fraction * samples.len() as f64;
    let mut val_tracks = std::collections::HashSet::new();
    let mut held = 0usize;
    for (i, key) in tracks[..tracks.len() - 1].iter().enumerate() {
        let with = held + count[key];
        if i == 0 || (with as f64 - want).abs() < (held as f64 - want).abs() {
            val_tracks.insert(*key);
            held = with;
        }
    }
    let val_tracks: std::collections::HashSet<(String, String)> = val_tracks
        .into_iter()
        .map(|(v, t)| (v.to_string(), t.to_string()))
        .collect();
    let (val, train): (Vec<_>, Vec<_>) = samples
        .into_iter()
        .partition(|s| val_tracks.contains(&(s.video.clone(), s.track.clone())));
    Ok((train, val))
}
