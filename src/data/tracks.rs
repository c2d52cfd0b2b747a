//! Pedestrian tracks as boxes per frame, from a MOTChallenge or JAAD file:
//! what `dtp forecast` and `dtp eval` feed the pipeline.

use std::collections::BTreeMap;
use std::path::Path;

use super::jaad::JaadVideo;
use crate::error::{Error, Result};
use crate::trajectory::BBox;

/// Boxes per source frame (0-based), in source pixels.
pub type FrameBoxes = BTreeMap<u64, Vec<(i64, BBox)>>;

/// Tracks from a MOTChallenge file (frames 1-based) or a JAAD XML file.
/// Returns the boxes and, for JAAD, the size they are in. A file without a
/// box (inside the image, for JAAD) is an error: there is nothing to forecast.
pub fn read_tracks(path: &Path) -> Result<(FrameBoxes, Option<(u32, u32)>)> {
    let (out, size) = if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("xml"))
    {
        let video = super::jaad::read_jaad_file(path)?;
        (jaad_boxes(&video, None), Some((video.width, video.height)))
    } else {
        let mut out = FrameBoxes::new();
        for r in super::mot::read_mot(path)? {
            out.entry(r.frame as u64 - 1)
                .or_default()
                .push((r.id, BBox::from_xywh(r.x, r.y, r.w, r.h)));
        }
        (out, None)
    };
    if out.is_empty() {
        return Err(Error::file(
            path,
            "no boxes (none in the file, or all marked outside): nothing to forecast",
        ));
    }
    Ok((out, size))
}

/// The boxes of a JAAD video's tracks (all, or those with one of `labels`),
/// `outside` ones dropped; pedestrian ids are 1 + the track's index in the
/// file, so a sample's `track` is id - 1.
pub fn jaad_boxes(video: &JaadVideo, labels: Option<&[String]>) -> FrameBoxes {
    let mut out = FrameBoxes::new();
    for (i, t) in video.tracks.iter().enumerate() {
        if labels.is_some_and(|l| !l.contains(&t.track.label)) {
            continue;
        }
        for b in t.track.boxes.iter().filter(|b| !b.outside) {
            out.entry(b.frame as u64)
                .or_default()
                .push((i as i64 + 1, b.bbox));
        }
    }
    out
}
