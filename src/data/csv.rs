//! Samples as CSV (`dtp dataset`), one row per sample, so they can be used
//! to train elsewhere. Columns, x before y like the model output `C`:
//!
//! `video,track_id,step,frame`, `past_x_0..past_x_9` and `past_y_0..9`
//! (`L[t-9..=t]`, index 9 is t), `future_x_1..15` and `future_y_1..15`
//! (`L[t+1..=t+15]`), `cv_x_1..15` and `cv_y_1..15` (the CV forecast),
//! `e_x_1..15` and `e_y_1..15` (the target `E = L - Lcv`), then the past
//! boxes `box_0_x1,box_0_y1,box_0_x2,box_0_y2 .. box_9_y2`. All in 1280x720
//! pixels; `step` is t at 15 fps, `frame` its source frame (0-based).

use std::fmt::Write as _;
use std::io::Write;

use crate::trajectory::{constant_velocity, correction_target, CvParams, Sample, FUTURE, PAST};

/// Names of a sample's video and track.
pub trait SampleNames {
    fn video_name(&self, sample: &Sample) -> &str;
    fn track_id(&self, sample: &Sample) -> &str;
}

pub fn csv_header() -> String {
    let mut h = String::from("video,track_id,step,frame");
    for (prefix, range) in [("past", 0..PAST), ("future", 1..FUTURE + 1)] {
        for axis in ["x", "y"] {
            for i in range.clone() {
                let _ = write!(h, ",{prefix}_{axis}_{i}");
            }
        }
    }
    for prefix in ["cv", "e"] {
        for axis in ["x", "y"] {
            for k in 1..=FUTURE {
                let _ = write!(h, ",{prefix}_{axis}_{k}");
            }
        }
    }
    for i in 0..PAST {
        for c in ["x1", "y1", "x2", "y2"] {
            let _ = write!(h, ",box_{i}_{c}");
        }
    }
    h
}

/// A field quoted as RFC 4180 wants when it holds a comma, quote or newline.
fn field(s: &str) -> std::borrow::Cow<'_, str> {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\"")).into()
    } else {
        s.into()
    }
}

/// Writes the header and one row per sample.
pub fn write_samples_csv<W: Write, N: SampleNames + ?Sized>(
    mut w: W,
    samples: &[Sample],
    names: &N,
    cv: &CvParams,
) -> std::io::Result<()> {
    writeln!(w, "{}", csv_header())?;
    let mut row = String::with_capacity(2048);
    for s in samples {
        row.clear();
        let _ = write!(
            row,
            "{},{},{},{}",
            field(names.video_name(s)),
            field(names.track_id(s)),
            s.step,
            s.frame
        );
        for p in [&s.past[..], &s.future[..]] {
            for q in p {
                let _ = write!(row, ",{}", q.x);
            }
            for q in p {
                let _ = write!(row, ",{}", q.y);
            }
        }
        let pred = constant_velocity(&s.past, cv);
        for q in &pred {
            let _ = write!(row, ",{}", q.x);
        }
        for q in &pred {
            let _ = write!(row, ",{}", q.y);
        }
        for e in correction_target(&s.future, &pred) {
            let _ = write!(row, ",{e}");
        }
        for b in &s.boxes {
            let _ = write!(row, ",{},{},{},{}", b.x1, b.y1, b.x2, b.y2);
        }
        row.push('\n');
        w.write_all(row.as_bytes())?;
    }
    w.flush()
}
