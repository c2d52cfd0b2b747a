//! The post-filters the DTP paper applies to machine-annotated tracks before
//! they become training samples: boxes under 50 px high (at 1280x720) are
//! dropped, then tracks with fewer than 25 steps at 15 fps.
//!
//! Steps follow the time base of docs/SPEC.md ([`TimeBase`]): step k of
//! a sequence at `fps` is the source frame nearest to time k/15 s (at 30 fps,
//! the even 0-based frames). A track's length is the number of steps whose frame it has,
//! so a 30 fps track needs about 50 frames. The filtered tracks keep their
//! boxes at the source rate; the sample builder subsamples them.

use std::collections::HashMap;

use crate::data::mot::MotRecord;
use crate::data::timebase::TimeBase;

/// Post-filter parameters (the paper's by [`PostFilter::paper`]).
#[derive(Clone, Debug, PartialEq)]
pub struct PostFilter {
    /// Boxes lower than this after scaling to 720 px of image height are dropped.
    pub min_height: f64,
    /// Tracks with fewer steps at 15 fps than this are dropped.
    pub min_steps: usize,
    /// Frame rate of the tracked sequence.
    pub fps: f64,
    /// Factor from the sequence's pixels to 1280x720: `720 / image height`.
    pub height_scale: f64,
}

impl PostFilter {
    /// 50 px, 25 steps, for a sequence at `fps` whose frames are `image_height` high.
    pub fn paper(fps: f64, image_height: f64) -> Self {
        PostFilter {
            min_height: 50.0,
            min_steps: 25,
            fps,
            height_scale: 720.0 / image_height,
        }
    }
}

/// How many 15 fps steps take 0-based source frame `i` of a sequence at `fps`
/// as their frame ([`TimeBase`]): 0 or 1 at 15 fps and above, possibly more
/// below; 0 for a rate that is not a positive number.
pub fn steps_at_frame(i: u64, fps: f64) -> usize {
    TimeBase::new(fps).map_or(0, |tb| tb.steps_of_frame(i).len())
}

/// The height filter on one box: SPEC.md drops boxes whose height is
/// <= 50 px at 720, as the JAAD protocol does. A box-level test, so the
/// online pipeline applies it frame by frame exactly as here.
pub fn tall_enough(r: &MotRecord, p: &PostFilter) -> bool {
    r.h as f64 * p.height_scale > p.min_height
}

/// The length filter's count: 15 fps steps per track id, over the boxes
/// added so far. Whole-track, so only final once the video has ended.
#[derive(Clone, Debug, Default)]
pub struct TrackLengths {
    steps: HashMap<i64, usize>,
}

impl TrackLengths {
    pub fn add(&mut self, r: &MotRecord, fps: f64) {
        // MOT frames are 1-based; the time base counts source frames from 0.
        *self.steps.entry(r.id).or_default() +=
            steps_at_frame(u64::from(r.frame).saturating_sub(1), fps);
    }

    /// The track has at least `min_steps` steps.
    pub fn passes(&self, id: i64, min_steps: usize) -> bool {
        self.steps.get(&id).is_some_and(|&n| n >= min_steps)
    }
}

/// Applies the height filter, then the length filter; records keep their order.
pub fn postfilter(tracks: &[MotRecord], p: &PostFilter) -> Vec<MotRecord> {
    let tall: Vec<MotRecord> = tracks
        .iter()
        .filter(|r| tall_enough(r, p))
        .copied()
        .collect();
    let mut lengths = TrackLengths::default();
    for r in &tall {
        lengths.add(r, p.fps);
    }
    tall.into_iter()
        .filter(|r| lengths.passes(r.id, p.min_steps))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(frame: u32, id: i64, h: f32) -> MotRecord {
        MotRecord {
            frame,
            id,
            x: 0.0,
            y: 0.0,
            w: h / 2.0,
            h,
            conf: 1.0,
        }
    }

    #[test]
    fn time_base_matches_spec() {
        // 30 fps keeps even 0-based frames; 15 fps keeps all.
        assert_eq!(steps_at_frame(0, 30.0), 1);
        assert_eq!(steps_at_frame(1, 30.0), 0);
        assert_eq!(steps_at_frame(2, 30.0), 1);
        assert!((0..100).all(|i| steps_at_frame(i, 15.0) == 1));
        // 7.5 fps: every frame stands for two steps.
        assert_eq!((0..100).map(|i| steps_at_frame(i, 7.5)).sum::<usize>(), 200);
        // 25 fps: 15 of every 25 frames.
        assert_eq!(
            (0..250).map(|i| steps_at_frame(i, 25.0)).sum::<usize>(),
            150
        );
    }

    #[test]
    fn drops_short_tracks_and_low_boxes() {
        let mut v = Vec::new();
        // id 1: 50 frames at 30 fps = 25 steps, tall: kept.
        v.extend((1..=50).map(|f| rec(f, 1, 120.0)));
        // id 2: 48 frames = 24 steps: dropped.
        v.extend((1..=48).map(|f| rec(f, 2, 120.0)));
        // id 3: 60 frames, but the last 20 low: 40 frames = 20 steps left: dropped.
        v.extend((1..=60).map(|f| rec(f, 3, if f > 40 { 30.0 } else { 80.0 })));
        let out = postfilter(&v, &PostFilter::paper(30.0, 720.0));
        assert!(out.iter().all(|r| r.id == 1));
        assert_eq!(out.len(), 50);
        // At 1080 px, a 70 px box is 46.7 px at 720: dropped.
        let out = postfilter(
            &[rec(1, 1, 70.0)],
            &PostFilter {
                min_steps: 1,
                ..PostFilter::paper(30.0, 1080.0)
            },
        );
        assert!(out.is_empty());
    }
}
