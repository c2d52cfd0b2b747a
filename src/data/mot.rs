//! MOTChallenge text files for detections and tracks (docs/SPEC.md, "Files"):
//! one box per line, `frame,id,x,y,w,h,conf,-1,-1,-1`, frame 1-based, box as
//! top-left corner plus width and height in pixels.
//!
//! Reading accepts 7 to 10 fields, so MOT16/17 ground truth (9 fields:
//! `...,conf,class,visibility`) and short detection files load too; fields after
//! `conf` are checked to be numbers and otherwise ignored. Blank lines are skipped,
//! and so is a UTF-8 byte order mark at the start (editors on Windows write one).
//! Every malformed line is an error naming the file and the 1-based line, and so
//! is a track id (any id but -1, the detections' id) twice in one frame.

use std::path::Path;

use crate::error::{Error, Result};

/// One box of a detection or track file.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotRecord {
    /// 1-based frame number.
    pub frame: u32,
    /// Track id; -1 for detections.
    pub id: i64,
    /// Top-left corner.
    pub x: f32,
    pub y: f32,
    pub w: f32,
    pub h: f32,
    /// Detector confidence (1 for tracks and ground truth).
    pub conf: f32,
}

impl MotRecord {
    /// The box as `[x1, y1, x2, y2]`.
    pub fn xyxy(&self) -> [f32; 4] {
        [self.x, self.y, self.x + self.w, self.y + self.h]
    }
}

/// Reads a MOTChallenge file, in file order.
pub fn read_mot(path: impl AsRef<Path>) -> Result<Vec<MotRecord>> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_mot_bytes(&bytes, path)
}

/// Parses the bytes of a MOTChallenge file; `origin` names it in errors.
/// Lines that are not UTF-8 are errors too (the fuzz target's entry point).
pub fn parse_mot_bytes(bytes: &[u8], origin: &Path) -> Result<Vec<MotRecord>> {
    let bytes = bytes.strip_prefix(BOM.as_bytes()).unwrap_or(bytes);
    let mut out = Records::new(origin);
    for (i, raw) in bytes.split(|&b| b == b'\n').enumerate() {
        let line =
            std::str::from_utf8(raw).map_err(|_| Error::line(origin, i + 1, "not UTF-8 text"))?;
        out.add(line, i + 1)?;
    }
    Ok(out.records)
}

/// Parses the text of a MOTChallenge file; `origin` names it in errors.
pub fn parse_mot_str(text: &str, origin: &Path) -> Result<Vec<MotRecord>> {
    let text = text.strip_prefix(BOM).unwrap_or(text);
    let mut out = Records::new(origin);
    for (i, line) in text.split('\n').enumerate() {
        out.add(line, i + 1)?;
    }
    Ok(out.records)
}

const BOM: &str = "\u{feff}";

/// The records read so far, and the line of each (frame, track id), so a
/// second box of a track in one frame is refused where it is.
struct Records<'a> {
    origin: &'a Path,
    records: Vec<MotRecord>,
    seen: std::collections::HashMap<(u32, i64), usize>,
}

impl<'a> Records<'a> {
    fn new(origin: &'a Path) -> Self {
        Records {
            origin,
            records: Vec::new(),
            seen: Default::default(),
        }
    }

    fn add(&mut self, line: &str, n: usize) -> Result<()> {
        let Some(r) = parse_line_numbered(line, self.origin, n)? else {
            return Ok(());
        };
        if r.id != -1 {
            if let Some(first) = self.seen.insert((r.frame, r.id), n) {
                return Err(Error::line(
                    self.origin,
                    n,
                    format!(
                        "id {} has a second box in frame {} (the first is on line {first}); \
                         a track has one box per frame",
                        r.id, r.frame
                    ),
                ));
            }
        }
        self.records.push(r);
        Ok(())
    }
}

fn parse_line_numbered(line: &str, origin: &Path, n: usize) -> Result<Option<MotRecord>> {
    // Windows line ends and trailing blanks are not errors.
    let line = line.trim();
    if line.is_empty() {
        return Ok(None);
    }
    parse_mot_line(line)
        .map(Some)
        .map_err(|msg| Error::line(origin, n, msg))
}

/// The largest box coordinate or side a MOT line may hold, in pixels.
const MAX_COORDINATE: f64 = 1e5;

/// Parses one non-blank line; the message says what is wrong with it.
pub fn parse_mot_line(line: &str) -> std::result::Result<MotRecord, String> {
    let fields: Vec<&str> = line.split(',').map(str::trim).collect();
    if !(7..=10).contains(&fields.len()) {
        return Err(format!(
            "expected 10 comma-separated fields `frame,id,x,y,w,h,conf,-1,-1,-1` \
             (7 to 10 accepted), found {}",
            fields.len()
        ));
    }
    const NAMES: [&str; 10] = [
        "frame", "id", "x", "y", "w", "h", "conf", "8th", "9th", "10th",
    ];
    let mut v = [0f64; 10];
    for (k, f) in fields.iter().enumerate() {
        let x: f64 = f.parse().map_err(|_| {
            format!(
                "field {} ({}) is not a number: `{}`",
                k + 1,
                NAMES[k],
                crate::error::quote(f)
            )
        })?;
        if !x.is_finite() {
            return Err(format!(
                "field {} ({}) is not finite: `{f}`",
                k + 1,
                NAMES[k]
            ));
        }
        v[k] = x;
    }
    let frame = v[0];
    if frame.fract() != 0.0 || frame < 1.0 || frame > u32::MAX as f64 {
        return Err(format!(
            "frame must be a whole number >= 1 (MOT frames are 1-based), found `{}`",
            fields[0]
        ));
    }
    let id = v[1];
    // 2^53: past it an f64 no longer holds every whole number.
    if id.fract() != 0.0 {
        return Err(format!("id must be a whole number, found `{}`", fields[1]));
    }
    if id.abs() > 9.007_199_254_740_992e15 {
        return Err(format!(
            "id {} is out of range: ids up to 2^53 (9007199254740992) are read exactly",
            fields[1]
        ));
    }
    // A box is pixels of a frame: beyond ±1e5 (80 widths of a 1280 frame)
    // it is not one, and such values overflow what the tracker computes.
    for k in 2..6 {
        if v[k].abs() > MAX_COORDINATE {
            return Err(format!(
                "field {} ({}) is out of range: `{}` (boxes are pixels, within ±{MAX_COORDINATE})",
                k + 1,
                NAMES[k],
                fields[k]
            ));
        }
    }
    if v[6].abs() > f32::MAX as f64 {
        return Err(format!("field 7 (conf) is out of range: `{}`", fields[6]));
    }
    if v[4] < 0.0 || v[5] < 0.0 {
        return Err(format!(
            "width and height must not be negative, found w={} h={}",
            fields[4], fields[5]
        ));
    }
    Ok(MotRecord {
        frame: frame as u32,
        id: id as i64,
        x: v[2] as f32,
        y: v[3] as f32,
        w: v[4] as f32,
        h: v[5] as f32,
        conf: v[6] as f32,
    })
}

/// Formats records as MOTChallenge text, one line each, in the given order.
/// Floats are written in their shortest exact form, so reading gives them back.
pub fn format_mot(records: &[MotRecord]) -> String {
    let mut s = String::with_capacity(records.len() * 48);
    for r in records {
        use std::fmt::Write as _;
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},-1,-1,-1",
            r.frame, r.id, r.x, r.y, r.w, r.h, r.conf
        );
    }
    s
}

/// Writes records to `path` through the one atomic writer: a reader never
/// sees half a file and a failure leaves the old one.
pub fn write_mot(path: impl AsRef<Path>, records: &[MotRecord]) -> Result<()> {
    super::atomic::write_atomic(path.as_ref(), format_mot(records).as_bytes())
}
