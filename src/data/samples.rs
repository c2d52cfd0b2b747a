//! The generic sample builder (SPEC.md "Time base and image space" and the
//! JAAD protocol's box steps): any tracks, from JAAD or a tracker's
//! MOTChallenge file, become 25-step samples at 15 fps in 1280x720 pixels.

use std::collections::BTreeMap;

use super::mot::MotRecord;
use crate::error::{Error, Result};
use crate::trajectory::{BBox, Sample, Track, TrackBox, PAST, WINDOW};

/// What the builder needs to know about the source video.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SourceVideo {
    pub fps: f64,
    pub width: u32,
    pub height: u32,
}

impl SourceVideo {
    pub fn new(fps: f64, width: u32, height: u32) -> Self {
        SourceVideo { fps, width, height }
    }
}

/// The protocol's thresholds, defaults from the paper.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleParams {
    /// Step rate the samples use (15 fps).
    pub target_fps: f64,
    /// Image size boxes are scaled to (1280x720).
    pub target_width: u32,
    pub target_height: u32,
    /// Boxes whose height after scaling is <= this are dropped (50 px).
    pub min_height: f32,
    /// Drop boxes flagged occluded (JAAD `occluded="1"`).
    pub drop_occluded: bool,
    /// Drop boxes flagged outside (CVAT `outside="1"`).
    pub drop_outside: bool,
}

impl Default for SampleParams {
    fn default() -> Self {
        SampleParams {
            target_fps: 15.0,
            target_width: 1280,
            target_height: 720,
            min_height: 50.0,
            drop_occluded: true,
            drop_outside: true,
        }
    }
}

/// Largest target/source frame-rate ratio accepted: a source slower than
/// that would repeat each box over many steps.
const MAX_UPSAMPLING: f64 = 100.0;

impl SampleParams {
    pub fn validate(&self, source: &SourceVideo) -> Result<()> {
        let bad = |m: String| Err(Error::Invalid(format!("sample builder: {m}")));
        if !(self.target_fps.is_finite() && self.target_fps > 0.0) {
            return bad(format!("target fps {} is not positive", self.target_fps));
        }
        if !(source.fps.is_finite() && source.fps > 0.0) {
            return bad(format!("source fps {} is not positive", source.fps));
        }
        if self.target_fps / source.fps > MAX_UPSAMPLING {
            return bad(format!(
                "source fps {} is more than {MAX_UPSAMPLING} times below the target {}",
                source.fps, self.target_fps
            ));
        }
        if source.width == 0 || source.height == 0 {
            return bad(format!(
                "source image size {}x{} is empty",
                source.width, source.height
            ));
        }
        if self.target_width == 0 || self.target_height == 0 {
            return bad(format!(
                "target image size {}x{} is empty",
                self.target_width, self.target_height
            ));
        }
        if self.min_height.is_nan() {
            return bad("minimum height is NaN".into());
        }
        Ok(())
    }
}

pub use crate::data::timebase::frame_of_step;

/// One kept box of a track: step at 15 fps, its source frame, the box in
/// 1280x720 pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepBox {
    pub step: u32,
    pub frame: u32,
    pub bbox: BBox,
}

/// The track at the target rate and size, with the box filters applied:
/// outside/occluded dropped (before subsampling, so a dropped even frame is
/// a gap, not replaced by its odd neighbour), scaled, too-small dropped.
/// Sorted by step.
pub fn resample_track(track: &Track, source: &SourceVideo, params: &SampleParams) -> Vec<StepBox> {
    let sx = params.target_width as f64 / source.width as f64;
    let sy = params.target_height as f64 / source.height as f64;
    let ratio = params.target_fps / source.fps;
    let mut out: Vec<StepBox> = Vec::new();
    for b in &track.boxes {
        if (params.drop_outside && b.outside) || (params.drop_occluded && b.occluded) {
            continue;
        }
        // The height test on (y2 - y1) * 720 / H in f64: exact for integer
        // pixels, so a 75 px box of a 1080p video is exactly 50 and dropped,
        // where the difference of two rounded scaled coordinates might not be.
        let height = (b.bbox.y2 as f64 - b.bbox.y1 as f64) * params.target_height as f64
            / source.height as f64;
        // NaN heights are dropped too.
        if height.is_nan() || height <= params.min_height as f64 {
            continue;
        }
        let bbox = b.bbox.scaled(sx, sy);
        // The steps whose nearest frame is this one lie within half a frame
        // of f * ratio; check each candidate exactly.
        let f = b.frame as f64;
        let lo = ((f - 0.5) * ratio).floor().max(0.0) as u64;
        let hi = ((f + 0.5) * ratio).ceil() as u64;
        for k in lo..=hi {
            if frame_of_step(k, source.fps, params.target_fps) != b.frame as u64 {
                continue;
            }
            let Ok(step) = u32::try_from(k) else { continue };
            out.push(StepBox {
                step,
                frame: b.frame,
                bbox,
            });
        }
    }
    // Boxes come sorted by frame from the readers; a hand-made track might
    // not, and two boxes at one frame keep the first.
    out.sort_by_key(|s| s.step);
    out.dedup_by_key(|s| s.step);
    out
}

/// Samples of one resampled track (steps sorted, as `resample_track` gives
/// them): one at every step t whose steps t-9..=t+15 are all present.
pub fn samples_from_steps(steps: &[StepBox], video: u32, track: u32, out: &mut Vec<Sample>) {
    let mut start = 0;
    while start < steps.len() {
        // A run of consecutive steps.
        let mut end = start + 1;
        while end < steps.len() && steps[end].step == steps[end - 1].step + 1 {
            end += 1;
        }
        let run = &steps[start..end];
        if run.len() >= WINDOW {
            for w in run.windows(WINDOW) {
                let now = &w[PAST - 1];
                out.push(Sample {
                    video,
                    track,
                    step: now.step,
                    frame: now.frame,
                    boxes: std::array::from_fn(|i| w[i].bbox),
                    past: std::array::from_fn(|i| w[i].bbox.centroid()),
                    future: std::array::from_fn(|i| w[PAST + i].bbox.centroid()),
                });
            }
        }
        start = end;
    }
}

/// Samples of one track; `video` and `track` are stored in each sample.
pub fn track_samples(
    track: &Track,
    source: &SourceVideo,
    params: &SampleParams,
    video: u32,
    track_index: u32,
    out: &mut Vec<Sample>,
) {
    let steps = resample_track(track, source, params);
    samples_from_steps(&steps, video, track_index, out);
}

/// Samples of all tracks of one video, in track then step order; a sample's
/// `track` is the index in `tracks`.
pub fn build_samples(
    tracks: &[Track],
    source: &SourceVideo,
    params: &SampleParams,
    video: u32,
) -> Result<Vec<Sample>> {
    params.validate(source)?;
    let mut out = Vec::new();
    for (i, t) in tracks.iter().enumerate() {
        let i = u32::try_from(i).map_err(|_| Error::Invalid("more than 2^32 tracks".into()))?;
        track_samples(t, source, params, video, i, &mut out);
    }
    Ok(out)
}

/// Tracks from generic `(frame, id, box)` observations, such as the records
/// of a MOTChallenge file (`BBox::from_xywh(x, y, w, h)`). `first_frame` is
/// the number of the video's first frame (1 for MOTChallenge, 0 for JAAD);
/// frames become 0-based. Tracks come out sorted by id, boxes by frame, all
/// with `label`. Two boxes of one id at one frame, a frame before
/// `first_frame` and a non-finite box are errors naming frame and id.
pub fn tracks_from_observations(
    observations: impl IntoIterator<Item = (u32, i64, BBox)>,
    first_frame: u32,
    label: &str,
) -> Result<Vec<Track>> {
    let mut by_id: BTreeMap<i64, Vec<TrackBox>> = BTreeMap::new();
    for (frame, id, bbox) in observations {
        let Some(f) = frame.checked_sub(first_frame) else {
            return Err(Error::Invalid(format!(
                "track {id}: frame {frame} is before the first frame {first_frame}"
            )));
        };
        if !bbox.is_finite() {
            return Err(Error::Invalid(format!(
                "track {id}, frame {frame}: box {bbox:?} is not finite"
            )));
        }
        by_id.entry(id).or_default().push(TrackBox {
            frame: f,
            bbox,
            occluded: false,
            outside: false,
        });
    }
    let mut tracks = Vec::with_capacity(by_id.len());
    for (id, mut boxes) in by_id {
        boxes.sort_by_key(|b| b.frame);
        if let Some(w) = boxes.windows(2).find(|w| w[0].frame == w[1].frame) {
            return Err(Error::Invalid(format!(
                "track {id}: two boxes at frame {}",
                w[0].frame as u64 + first_frame as u64
            )));
        }
        tracks.push(Track {
            id: id.to_string(),
            label: label.to_string(),
            boxes,
        });
    }
    Ok(tracks)
}

/// Tracks from the records of a MOTChallenge track file (`data::mot`):
/// 1-based frames, boxes from top-left corner and size. Records with a
/// negative id are detections, which belong to no track, and are left out.
pub fn tracks_from_mot(records: &[MotRecord], label: &str) -> Result<Vec<Track>> {
    tracks_from_observations(
        records
            .iter()
            .filter(|r| r.id >= 0)
            .map(|r| (r.frame, r.id, BBox::from_xywh(r.x, r.y, r.w, r.h))),
        1,
        label,
    )
}
