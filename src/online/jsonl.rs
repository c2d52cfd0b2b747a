//! `--jsonl`: one JSON object per 15 fps step, written and flushed as soon
//! as the step is computed, so another process can follow a live run.
//!
//! Each line (README, "Streaming output"): `step`, `frame` (0-based source
//! frame), `time` (the step's time, `step / 15` s), `lost` (no frame for the
//! step), `latency_ms` (the frame's arrival to this line; `null` for a lost
//! step), and `pedestrians`: per confirmed track of the step, `id`, `box`
//! `[x1, y1, x2, y2]` and `centroid` `[x, y]` in 1280x720 pixels, and the
//! `dtp`, `cv`, `ca` and `fpl` forecasts (15 `[x, y]` points each, the next
//! second), `null` until the track has the history a forecast needs (and
//! `dtp` without DTP weights or before 9 flows, `fpl` without FPL weights). Online no track's length is known
//! yet, so tracks the length filter drops later (`--min-steps`) are here too.
//!
//! Where it goes: `-` is standard output; a FIFO or device is written in
//! place; a regular file is written under a temporary name and renamed when
//! the run ends well (as every output), so follow a live run through `-`
//! or a FIFO.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::Step;
use crate::data::atomic::{resolve, Target, Temporary};
use crate::error::{Error, Result};
use glam::Vec2;

#[derive(Serialize)]
struct Line<'a> {
    step: u64,
    frame: u64,
    time: f64,
    lost: bool,
    latency_ms: Option<f64>,
    pedestrians: Vec<Pedestrian<'a>>,
}

#[derive(Serialize)]
struct Pedestrian<'a> {
    id: i64,
    #[serde(rename = "box")]
    bbox: [f32; 4],
    centroid: [f32; 2],
    dtp: Option<Points<'a>>,
    cv: Option<Points<'a>>,
    ca: Option<Points<'a>>,
    fpl: Option<Points<'a>>,
}

/// Forecast points as `[[x, y], ...]`.
struct Points<'a>(&'a [Vec2]);

impl Serialize for Points<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_seq(self.0.iter().map(|p| [p.x, p.y]))
    }
}

enum Sink {
    Stdout(std::io::Stdout),
    /// A FIFO or a device, written in place.
    InPlace(BufWriter<File>),
    /// A regular file under a temporary name.
    Staged(BufWriter<File>, Temporary),
}

pub struct JsonLines {
    /// What errors name, as the user wrote it.
    path: PathBuf,
    sink: Sink,
    lines: u64,
}

impl JsonLines {
    /// `-` for standard output, else a file (see the module).
    pub fn create(path: &Path) -> Result<JsonLines> {
        let sink = if path.as_os_str() == "-" {
            Sink::Stdout(std::io::stdout())
        } else {
            match resolve(path)? {
                Target::Special(p) => {
                    // Opening a FIFO to write waits for a reader: say so
                    // first. The probe stays open until the real writer is,
                    // so a reader that came never sees the writers gone.
                    let probe = fifo_probe(&p);
                    if let Err(e) = &probe {
                        if e.raw_os_error() == Some(libc::ENXIO) {
                            eprintln!(
                                "{}: a FIFO nothing reads yet; waiting for a reader (--jsonl)",
                                path.display()
                            );
                        }
                    }
                    let file = std::fs::OpenOptions::new()
                        .write(true)
                        .open(&p)
                        .map_err(|e| Error::io(path, e))?;
                    drop(probe);
                    Sink::InPlace(BufWriter::new(file))
                }
                Target::Regular(p) => {
                    let name = Temporary::name_beside(&p, "partial");
                    let (tmp, file) = Temporary::create(name, false, |p| File::create(p))
                        .map_err(|e| Error::io(path, e))?;
                    Sink::Staged(BufWriter::new(file), tmp)
                }
            }
        };
        Ok(JsonLines {
            path: path.to_path_buf(),
            sink,
            lines: 0,
        })
    }

    /// Where the lines go, as given.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// One step's line, flushed. `latency` is the seconds from the frame's
    /// arrival to now.
    pub fn write(&mut self, step: &Step, latency: Option<f64>) -> Result<()> {
        let pedestrians = step
            .boxes
            .iter()
            .map(|(id, b)| {
                let f = step.forecasts.iter().find(|f| f.id == *id);
                let c = b.centroid();
                Pedestrian {
                    id: *id,
                    bbox: [b.x1, b.y1, b.x2, b.y2],
                    centroid: [c.x, c.y],
                    dtp: f.and_then(|f| f.dtp.as_ref()).map(|p| Points(p)),
                    cv: f.map(|f| Points(&f.cv)),
                    ca: f.map(|f| Points(&f.ca)),
                    fpl: f.and_then(|f| f.fpl.as_ref()).map(|p| Points(p)),
                }
            })
            .collect();
        let line = Line {
            step: step.step,
            frame: step.frame,
            time: step.step as f64 / crate::data::timebase::STEP_FPS,
            lost: step.lost,
            latency_ms: latency.filter(|_| !step.lost).map(|s| s * 1e3),
            pedestrians,
        };
        let mut text = serde_json::to_string(&line)
            .map_err(|e| Error::file(&self.path, format!("writing JSON: {e}")))?;
        text.push('\n');
        let written = match &mut self.sink {
            Sink::Stdout(out) => {
                let mut out = out.lock();
                out.write_all(text.as_bytes()).and_then(|()| out.flush())
            }
            Sink::InPlace(w) | Sink::Staged(w, _) => {
                w.write_all(text.as_bytes()).and_then(|()| w.flush())
            }
        };
        written.map_err(|e| match e.kind() {
            std::io::ErrorKind::BrokenPipe => Error::file(
                &self.path,
                format!(
                    "the reader of the JSON lines went away after {} lines (broken pipe)",
                    self.lines
                ),
            ),
            _ => Error::io(&self.path, e),
        })?;
        self.lines += 1;
        Ok(())
    }

    /// Lines written so far.
    pub fn lines(&self) -> u64 {
        self.lines
    }

    /// Done: a regular file's temporary, to be renamed over it with the
    /// run's other outputs (`Outputs::add_written`).
    pub fn finish(self) -> Result<Option<Temporary>> {
        match self.sink {
            Sink::Stdout(_) | Sink::InPlace(_) => Ok(None),
            Sink::Staged(w, tmp) => {
                let file = w
                    .into_inner()
                    .map_err(|e| Error::io(&self.path, e.into_error()))?;
                file.sync_all().map_err(|e| Error::io(&self.path, e))?;
                Ok(Some(tmp))
            }
        }
    }
}

/// A non-blocking open for writing of `p` where it is a FIFO: ENXIO when
/// no process has it open for reading. Not a FIFO: `Ok(None)`.
fn fifo_probe(p: &Path) -> std::io::Result<Option<File>> {
    use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
    if !std::fs::metadata(p)?.file_type().is_fifo() {
        return Ok(None);
    }
    std::fs::OpenOptions::new()
        .write(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(p)
        .map(Some)
}
