//! FPL's ego-motion stream (docs/fpl.md, "Ego-motion"): the grid flow of
//! every step of a video (`flow::egomotion::grid_flow` of the flow into the
//! step from the one before, on the 15 fps time base at 1280x720), kept as
//! one CSV per video, and a sample's stream from it.
//!
//! The file (`dtp egomotion -o`, and the training cache's
//! `ego/<flow method>/<video>.csv`):
//!
//! ```text
//! step,frame,r0c0_dx,r0c0_dy,r0c1_dx,...,r2c3_dy
//! ```
//!
//! `step` is the 15 fps step (the samples' `step` column) and `frame` the
//! 0-based source frame it was decoded from; both come from the pipeline's
//! time base (timestamps), never from counting. A step has a row when there
//! is a flow into it: not the video's first step, nor a step after a
//! corrupt frame. A step that repeats the frame before (a source slower than
//! 15 fps) has zero flow, as in the forecaster.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::data::TrainSample;
use super::flow_source::FlowSource;
use crate::data::atomic::write_atomic;
use crate::data::progress::Progress;
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::flow::egomotion::{ego_columns, grid_flow, EGO_DIM};
use crate::flow::FlowBackend;
use crate::models::fpl::ego_stream;
use crate::pipeline::source::{Decoder, Event, Picture, SourceOptions};
use crate::trajectory::PAST;

/// One video's grid flow by step.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EgoTable {
    /// step -> (source frame, grid flow into the step).
    pub rows: BTreeMap<u64, (u64, [f32; EGO_DIM])>,
}

fn header() -> String {
    format!("step,frame,{}", ego_columns().join(","))
}

impl EgoTable {
    pub fn to_csv(&self) -> String {
        let mut text = header();
        text.push('\n');
        for (step, (frame, g)) in &self.rows {
            let _ = write!(text, "{step},{frame}");
            for v in g {
                // `{}` prints the shortest text that reads back to the same f32.
                let _ = write!(text, ",{v}");
            }
            text.push('\n');
        }
        text
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        write_atomic(path, self.to_csv().as_bytes())
    }

    /// Reads a file of `to_csv`'s format; errors name the file and line.
    pub fn read(path: &Path) -> Result<EgoTable> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let mut lines = text.lines().enumerate();
        match lines.next() {
            Some((_, h)) if h.trim_end() == header() => {}
            _ => {
                return Err(Error::line(
                    path,
                    1,
                    format!("not an ego-motion file: the header must be `{}`", header()),
                ))
            }
        }
        let mut table = EgoTable::default();
        for (i, line) in lines {
            let n = i + 1;
            if line.trim().is_empty() {
                continue;
            }
            let fields: Vec<&str> = line.split(',').collect();
            if fields.len() != 2 + EGO_DIM {
                return Err(Error::line(
                    path,
                    n,
                    format!("{} fields, the header has {}", fields.len(), 2 + EGO_DIM),
                ));
            }
            let int = |k: usize, name: &str| {
                fields[k].trim().parse::<u64>().map_err(|_| {
                    Error::line(
                        path,
                        n,
                        format!("{name} `{}` is not a step number", fields[k]),
                    )
                })
            };
            let (step, frame) = (int(0, "step")?, int(1, "frame")?);
            let mut g = [0f32; EGO_DIM];
            for (j, v) in g.iter_mut().enumerate() {
                let f = fields[2 + j].trim();
                *v = f
                    .parse::<f32>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| {
                        Error::line(
                            path,
                            n,
                            format!("column {}: `{f}` is not a finite number", ego_columns()[j]),
                        )
                    })?;
            }
            if table.rows.insert(step, (frame, g)).is_some() {
                return Err(Error::line(path, n, format!("step {step} appears twice")));
            }
        }
        Ok(table)
    }
}

/// The grid flow of every step of `video` up to `last_step` (all without),
/// decoding on the pipeline's time base at 1280x720.
pub fn compute_ego(
    video: &Path,
    flow: &FlowBackend,
    gpu: Option<&Gpu>,
    last_step: Option<u64>,
) -> Result<EgoTable> {
    let source = FlowSource::new(flow, gpu)?;
    let mut decoder = Decoder::spawn(SourceOptions::new(video))?;
    let mut table = EgoTable::default();
    let mut prev = None;
    let mut bar = Progress::new(last_step.map(|s| s + 1));
    let start = std::time::Instant::now();
    while let Some(event) = decoder.next_event()? {
        let sf = match event {
            Event::Step(sf) => sf,
            Event::Warning(w) => {
                bar.println(&format!("warning: {}: {w}", video.display()));
                continue;
            }
            Event::End { .. } => break,
        };
        match sf.picture {
            Picture::New { work: Some(b), .. } => {
                if let Some(a) = &prev {
                    table
                        .rows
                        .insert(sf.step, (sf.frame, grid_flow(&source.field(a, &b)?)?));
                }
                prev = Some(b);
            }
            Picture::Repeat if prev.is_some() => {
                table.rows.insert(sf.step, (sf.frame, [0.0; EGO_DIM]));
            }
            _ => prev = None,
        }
        let rate = (sf.step + 1) as f64 / start.elapsed().as_secs_f64().max(1e-9);
        bar.update(sf.step + 1, || {
            format!(
                "ego-motion: {}, step {} ({rate:.2} steps/s)",
                video.display(),
                sf.step
            )
        });
        if last_step.is_some_and(|l| sf.step >= l) {
            break;
        }
    }
    bar.finish();
    Ok(table)
}

/// Ego-motion files of one flow method under `DIR/ego/<method>/`, one per
/// video, computed when missing (a whole file at a time, atomically, so a
/// killed run leaves either none or a complete one).
pub struct EgoCache {
    dir: PathBuf,
}

impl EgoCache {
    pub fn open(cache_dir: &Path, flow: &FlowBackend) -> EgoCache {
        // The method as one safe path component (weights paths hold `/`).
        let method: String = flow
            .to_string()
            .bytes()
            .map(|b| {
                if b.is_ascii_alphanumeric() || b == b'-' || b == b'_' {
                    (b as char).to_string()
                } else {
                    format!("%{b:02X}")
                }
            })
            .collect();
        EgoCache {
            dir: cache_dir.join("ego").join(method),
        }
    }

    pub fn path(&self, video: &str) -> PathBuf {
        let safe: String = video
            .chars()
            .map(|c| if c == '/' || c == '\\' { '_' } else { c })
            .collect();
        self.dir.join(format!("{safe}.csv"))
    }

    /// The tables of `videos` (name -> file) up to each one's `last step`,
    /// read from the cache or computed into it.
    pub fn tables(
        &self,
        videos: &BTreeMap<String, (PathBuf, u64)>,
        flow: &FlowBackend,
        gpu: Option<&Gpu>,
    ) -> Result<BTreeMap<String, EgoTable>> {
        std::fs::create_dir_all(&self.dir).map_err(|e| Error::io(&self.dir, e))?;
        let mut out = BTreeMap::new();
        for (name, (path, last)) in videos {
            let file = self.path(name);
            let cached = file
                .is_file()
                .then(|| EgoTable::read(&file))
                .transpose()
                .unwrap_or_else(|e| {
                    eprintln!("warning: {e}; computing it again");
                    None
                });
            // A cached table made for fewer steps than now needed is redone.
            let table = match cached {
                Some(t) if t.rows.keys().next_back().is_some_and(|&s| s >= *last) => t,
                _ => {
                    let t = compute_ego(path, flow, gpu, Some(*last))?;
                    t.write(&file)?;
                    t
                }
            };
            out.insert(name.clone(), table);
        }
        Ok(out)
    }
}

/// A sample's ego stream `[EGO_DIM][PAST]` (`models::fpl::ego_stream`)
/// from its video's table. Errors name the samples file, line and step.
pub fn sample_ego(
    table: &EgoTable,
    sample: &TrainSample,
    samples_file: &Path,
) -> Result<[[f32; PAST]; EGO_DIM]> {
    let first = sample.step + 1 - PAST as u64;
    let mut flows = [[0f32; EGO_DIM]; PAST - 1];
    for (i, f) in flows.iter_mut().enumerate() {
        let step = first + 1 + i as u64;
        let (_, g) = table.rows.get(&step).ok_or_else(|| {
            Error::line(
                samples_file,
                sample.line,
                format!(
                    "video {}: no ego-motion at step {step} (no flow into it: the video's first \
                     step, a corrupt frame, or past its end)",
                    sample.video
                ),
            )
        })?;
        *f = *g;
    }
    Ok(ego_stream(&flows))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::{BBox, CORRECTION_DIM, FUTURE};
    use glam::Vec2;

    fn sample(step: u64) -> TrainSample {
        TrainSample {
            line: 7,
            video: "v".into(),
            track: "1".into(),
            step,
            boxes: [BBox::new(0.0, 0.0, 10.0, 60.0); PAST],
            target: [0.0; CORRECTION_DIM],
            past: [Vec2::new(5.0, 30.0); PAST],
            future: [Vec2::new(5.0, 30.0); FUTURE],
        }
    }

    #[test]
    fn the_stream_accumulates_the_flows_since_the_first_observed_step() {
        let mut t = EgoTable::default();
        for s in 1..30u64 {
            t.rows.insert(
                s,
                (2 * s, std::array::from_fn(|c| s as f32 + c as f32 * 0.5)),
            );
        }
        let e = sample_ego(&t, &sample(20), Path::new("s.csv")).unwrap();
        // Steps 11..=20 observed: zero at 11, then 12, 12+13, ...
        for (c, row) in e.iter().enumerate() {
            assert_eq!(row[0], 0.0);
            let mut acc = 0.0;
            for (i, v) in row.iter().enumerate().skip(1) {
                acc += (11 + i) as f32 + c as f32 * 0.5;
                assert!((v - acc).abs() < 1e-4);
            }
        }
        // Round trip through the file format.
        let dir = std::env::temp_dir().join(format!("dtp-ego-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("v.csv");
        t.write(&p).unwrap();
        assert_eq!(EgoTable::read(&p).unwrap(), t);
        // A missing step names the file, line, video and step.
        t.rows.remove(&15);
        let err = sample_ego(&t, &sample(20), Path::new("s.csv"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("s.csv") && err.contains('7') && err.contains("step 15"),
            "{err}"
        );
        std::fs::write(&p, "step,frame\n1,2\n").unwrap();
        assert!(EgoTable::read(&p)
            .unwrap_err()
            .to_string()
            .contains("header"));
        let mut text = t.to_csv();
        text.push_str("40,80,nan");
        text.push_str(&",0".repeat(EGO_DIM - 1));
        text.push('\n');
        std::fs::write(&p, text).unwrap();
        let err = EgoTable::read(&p).unwrap_err().to_string();
        assert!(err.contains("r0c0_dx") && err.contains("finite"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
