//! DeepSORT (Wojke, Bewley, Paulus 2017): Kalman-filtered boxes, a matching
//! cascade that gives priority to recently seen tracks, IoU matching for what
//! is left, and a tentative -> confirmed -> deleted lifecycle.
//!
//! Per frame ([`Tracker::step`]):
//! 1. every track is predicted one frame ahead;
//! 2. cascade: for age = 1, 2, ..., max_age frames since the last update, the
//!    confirmed tracks of that age are assigned (Hungarian) to the detections
//!    still free; pairs outside the Mahalanobis gate (chi-square 0.95, 4 dof)
//!    are never matched;
//! 3. IoU matching (cost 1 - IoU, at most `max_iou_distance`) between the
//!    detections still free and the tentative tracks plus the confirmed ones
//!    missed only in the previous frame;
//! 4. matched tracks are corrected; unmatched tentative tracks and tracks
//!    unmatched for more than `max_age` frames are deleted; each unmatched
//!    detection starts a tentative track, confirmed after `n_init` hits in a row.
//!
//! The cascade's cost. With appearance embeddings (cosine distance to the
//! nearest of the track's last `nn_budget` embeddings, at most
//! `max_cosine_distance`) this is DeepSORT as published. Without them
//! DeepSORT's cost is the same for every gated pair, so the solver's visiting
//! order decides between close pedestrians ([`MotionCost::Constant`]
//! reproduces that). By default we use the gate's squared Mahalanobis distance
//! instead ([`MotionCost::Gate`]), so the most likely pairing wins.

use std::collections::VecDeque;

use super::assignment;
use super::iou_tlwh;
use super::kalman::{self, Gaussian, CHI2INV95};
use crate::data::mot::MotRecord;
use crate::error::{Error, Result};

/// What the matching cascade minimises for a track-detection pair inside the
/// gate when appearance embeddings are missing for it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum MotionCost {
    /// Squared Mahalanobis distance of the detection to the track's predicted
    /// box, over the gate (default).
    Gate,
    /// 1 - IoU of the predicted and the detected box.
    Iou,
    /// The same cost for every gated pair: ties broken by solver order, what
    /// DeepSORT does without appearance features (for comparisons).
    Constant,
}

/// Tracker parameters, with DeepSORT's defaults. Durations are in frames of
/// the tracked sequence; [`TrackerParams::at_fps`] converts from 30 fps.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackerParams {
    /// IoU matching accepts pairs with 1 - IoU up to this (0.7).
    pub max_iou_distance: f64,
    /// Frames a confirmed track survives without a match (30); also the
    /// cascade's depth.
    pub max_age: u32,
    /// Consecutive hits that confirm a tentative track (3).
    pub n_init: u32,
    /// Cosine distance above which appearance matching rejects a pair (0.2).
    pub max_cosine_distance: f64,
    /// Embeddings kept per track (100, the paper's); None keeps all.
    pub nn_budget: Option<usize>,
    /// Cascade cost where embeddings are missing.
    pub motion_cost: MotionCost,
}

impl Default for TrackerParams {
    fn default() -> Self {
        TrackerParams {
            max_iou_distance: 0.7,
            max_age: 30,
            n_init: 3,
            max_cosine_distance: 0.2,
            nn_budget: Some(100),
            motion_cost: MotionCost::Gate,
        }
    }
}

/// DeepSORT's durations were tuned on 30 fps video; `frames_at_30` frames at
/// 30 fps become `round(frames_at_30 * fps / 30)` frames at `fps`, at least 1.
pub fn frames_at_fps(frames_at_30: u32, fps: f64) -> u32 {
    ((frames_at_30 as f64 * fps / 30.0).round() as u32).max(1)
}

impl TrackerParams {
    /// These parameters with `max_age` and `n_init` read as frames at 30 fps
    /// and converted to frames at `fps` ([`frames_at_fps`]).
    pub fn at_fps(&self, fps: f64) -> Self {
        TrackerParams {
            max_age: frames_at_fps(self.max_age, fps),
            n_init: frames_at_fps(self.n_init, fps),
            ..self.clone()
        }
    }

    fn check(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Invalid(format!("tracker: {m}")));
        if !(self.max_iou_distance >= 0.0 && self.max_iou_distance <= 1.0) {
            return bad(format!(
                "max_iou_distance must be in 0..=1, found {}",
                self.max_iou_distance
            ));
        }
        if !(self.max_cosine_distance > 0.0 && self.max_cosine_distance <= 2.0) {
            return bad(format!(
                "max_cosine_distance must be in (0, 2], found {}",
                self.max_cosine_distance
            ));
        }
        if self.max_age == 0 || self.n_init == 0 {
            return bad("max_age and n_init must be at least 1".into());
        }
        if self.nn_budget == Some(0) {
            return bad("nn_budget must be at least 1".into());
        }
        Ok(())
    }
}

/// One detection in one frame as the tracker takes it (`detect::Detection`
/// is a detector's output, without an appearance embedding).
#[derive(Clone, Debug, PartialEq)]
pub struct TrackerDetection {
    /// `[x, y, w, h]`, top-left corner, pixels.
    pub tlwh: [f64; 4],
    pub confidence: f32,
    /// Appearance embedding from a re-identification network, if any.
    pub feature: Option<Vec<f32>>,
}

impl TrackerDetection {
    pub fn new(tlwh: [f64; 4], confidence: f32) -> Self {
        TrackerDetection {
            tlwh,
            confidence,
            feature: None,
        }
    }

    /// Boxes the filter can hold: finite, positive width and height.
    fn is_usable(&self) -> bool {
        self.tlwh.iter().all(|v| v.is_finite()) && self.tlwh[2] > 0.0 && self.tlwh[3] > 0.0
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrackState {
    Tentative,
    Confirmed,
    Deleted,
}

/// A track while the tracker follows it: its Kalman filter, counters and
/// appearance gallery (`trajectory::Track` is a finished, stored track).
#[derive(Clone, Debug)]
pub struct LiveTrack {
    pub id: u64,
    pub state: TrackState,
    pub filter: Gaussian,
    /// Matched detections in total.
    pub hits: u32,
    /// Frames since the track started.
    pub age: u32,
    /// Frames since the last match (0 right after one).
    pub time_since_update: u32,
    /// Last embeddings, unit length, oldest first.
    gallery: VecDeque<Vec<f32>>,
}

impl LiveTrack {
    /// The filtered (or predicted, if missed) box as `[x, y, w, h]`.
    pub fn tlwh(&self) -> [f64; 4] {
        kalman::xyah_to_tlwh(&self.filter.mean[..4])
    }

    fn cosine_distance(&self, feature: &[f32]) -> Option<f64> {
        self.gallery
            .iter()
            .map(|g| {
                1.0 - g
                    .iter()
                    .zip(feature)
                    .map(|(a, b)| (a * b) as f64)
                    .sum::<f64>()
            })
            .reduce(f64::min)
    }
}

/// A box the tracker reports for one frame: a confirmed track matched in it
/// or missed only in it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReportedBox {
    pub id: u64,
    pub tlwh: [f64; 4],
}

impl ReportedBox {
    /// The box as a MOTChallenge track line of `frame` (confidence 1).
    pub fn mot_record(&self, frame: u32) -> MotRecord {
        MotRecord {
            frame,
            id: self.id as i64,
            x: self.tlwh[0] as f32,
            y: self.tlwh[1] as f32,
            w: self.tlwh[2] as f32,
            h: self.tlwh[3] as f32,
            conf: 1.0,
        }
    }
}

/// The DeepSORT multi-target tracker.
#[derive(Clone, Debug)]
pub struct Tracker {
    params: TrackerParams,
    tracks: Vec<LiveTrack>,
    next_id: u64,
    feature_dim: Option<usize>,
}

/// Cost given to pairs a cost function forbids; clipped like any other cost
/// above the threshold, so it is only a marker.
const FORBIDDEN: f64 = 1e5;

impl Tracker {
    pub fn new(params: TrackerParams) -> Result<Self> {
        params.check()?;
        Ok(Tracker {
            params,
            tracks: Vec::new(),
            next_id: 1,
            feature_dim: None,
        })
    }

    pub fn params(&self) -> &TrackerParams {
        &self.params
    }

    /// Live tracks (tentative and confirmed).
    pub fn tracks(&self) -> &[LiveTrack] {
        &self.tracks
    }

    /// What the reference DeepSORT application writes for the frame just
    /// stepped: confirmed tracks updated in it or missed only in it.
    pub fn outputs(&self) -> Vec<ReportedBox> {
        self.tracks
            .iter()
            .filter(|t| t.state == TrackState::Confirmed && t.time_since_update <= 1)
            .map(|t| ReportedBox {
                id: t.id,
                tlwh: t.tlwh(),
            })
            .collect()
    }

    /// Advances one frame with its detections. Detections without a finite box
    /// of positive width and height are ignored. Embeddings are normalised to
    /// unit length; they must all have the same length.
    pub fn step(&mut self, detections: &[TrackerDetection]) -> Result<()> {
        let mut dets: Vec<TrackerDetection> = detections
            .iter()
            .filter(|d| d.is_usable())
            .cloned()
            .collect();
        for d in dets.iter_mut() {
            if let Some(f) = d.feature.as_mut() {
                match self.feature_dim {
                    None => self.feature_dim = Some(f.len()),
                    Some(n) if n != f.len() => {
                        return Err(Error::Invalid(format!(
                            "tracker: appearance embeddings of length {} and {n} mixed",
                            f.len()
                        )))
                    }
                    _ => {}
                }
                let norm = f.iter().map(|v| v * v).sum::<f32>().sqrt();
                if norm > 0.0 && norm.is_finite() {
                    f.iter_mut().for_each(|v| *v /= norm);
                } else {
                    // A zero or broken embedding says nothing: match on motion.
                    d.feature = None;
                }
            }
        }

        for t in self.tracks.iter_mut() {
            t.filter = kalman::predict(&t.filter);
            t.age += 1;
            t.time_since_update += 1;
        }

        let (matches, unmatched_tracks, unmatched_dets) = self.associate(&dets);

        for &(ti, di) in &matches {
            let z = kalman::tlwh_to_xyah(dets[di].tlwh);
            let t = &mut self.tracks[ti];
            match kalman::update(&t.filter, z) {
                Some(g) => t.filter = g,
                // Unreachable for usable boxes; restart rather than keep NaNs.
                None => t.filter = kalman::initiate(z),
            }
            t.hits += 1;
            t.time_since_update = 0;
            if t.state == TrackState::Tentative && t.hits >= self.params.n_init {
                t.state = TrackState::Confirmed;
            }
            if let Some(f) = &dets[di].feature {
                t.gallery.push_back(f.clone());
                if let Some(b) = self.params.nn_budget {
                    while t.gallery.len() > b {
                        t.gallery.pop_front();
                    }
                }
            }
        }
        for &ti in &unmatched_tracks {
            let t = &mut self.tracks[ti];
            if t.state == TrackState::Tentative || t.time_since_update > self.params.max_age {
                t.state = TrackState::Deleted;
            }
        }
        for &di in &unmatched_dets {
            let d = &dets[di];
            let mut gallery = VecDeque::new();
            if let Some(f) = &d.feature {
                gallery.push_back(f.clone());
            }
            self.tracks.push(LiveTrack {
                id: self.next_id,
                // One hit can already be enough (n_init 1, e.g. at low fps).
                state: if self.params.n_init <= 1 {
                    TrackState::Confirmed
                } else {
                    TrackState::Tentative
                },
                filter: kalman::initiate(kalman::tlwh_to_xyah(d.tlwh)),
                hits: 1,
                age: 1,
                time_since_update: 0,
                gallery,
            });
            self.next_id += 1;
        }
        self.tracks.retain(|t| t.state != TrackState::Deleted);
        Ok(())
    }

    /// Cascade then IoU matching. Returns (track, detection) pairs and the
    /// unmatched tracks and detections, as indices.
    fn associate(
        &self,
        dets: &[TrackerDetection],
    ) -> (Vec<(usize, usize)>, Vec<usize>, Vec<usize>) {
        let confirmed: Vec<usize> = (0..self.tracks.len())
            .filter(|&i| self.tracks[i].state == TrackState::Confirmed)
            .collect();
        let unconfirmed: Vec<usize> = (0..self.tracks.len())
            .filter(|&i| self.tracks[i].state != TrackState::Confirmed)
            .collect();

        // Matching cascade: recently updated tracks choose first.
        let mut free: Vec<usize> = (0..dets.len()).collect();
        let mut matches = Vec::new();
        for level in 1..=self.params.max_age {
            if free.is_empty() {
                break;
            }
            let rows: Vec<usize> = confirmed
                .iter()
                .copied()
                .filter(|&i| self.tracks[i].time_since_update == level)
                .collect();
            if rows.is_empty() {
                continue;
            }
            let (m, _, rest) = min_cost_matching(&rows, &free, 1.0, |ti, di| {
                self.cascade_cost(&self.tracks[ti], &dets[di])
            });
            matches.extend(m);
            free = rest;
        }
        let matched: Vec<bool> = {
            let mut v = vec![false; self.tracks.len()];
            for &(t, _) in &matches {
                v[t] = true;
            }
            v
        };
        let cascade_left: Vec<usize> = confirmed.iter().copied().filter(|&i| !matched[i]).collect();

        // IoU matching for tentative tracks and those missed only last frame.
        let mut candidates = unconfirmed;
        candidates.extend(
            cascade_left
                .iter()
                .copied()
                .filter(|&i| self.tracks[i].time_since_update == 1),
        );
        let mut unmatched_tracks: Vec<usize> = cascade_left
            .iter()
            .copied()
            .filter(|&i| self.tracks[i].time_since_update != 1)
            .collect();
        let (m, left, rest) = min_cost_matching(
            &candidates,
            &free,
            self.params.max_iou_distance,
            |ti, di| {
                let t = &self.tracks[ti];
                if t.time_since_update > 1 {
                    FORBIDDEN
                } else {
                    1.0 - iou_tlwh(t.tlwh(), dets[di].tlwh)
                }
            },
        );
        matches.extend(m);
        unmatched_tracks.extend(left);
        (matches, unmatched_tracks, rest)
    }

    /// Cascade cost, scaled so that 1 is the acceptance threshold.
    fn cascade_cost(&self, t: &LiveTrack, d: &TrackerDetection) -> f64 {
        let z = kalman::tlwh_to_xyah(d.tlwh);
        let gate = CHI2INV95[4];
        let m2 = kalman::gating_distance(&t.filter, &[z], false)[0];
        if m2.is_nan() || m2 > gate {
            return FORBIDDEN;
        }
        if let Some(c) = d.feature.as_deref().and_then(|f| t.cosine_distance(f)) {
            return c / self.params.max_cosine_distance;
        }
        match self.params.motion_cost {
            MotionCost::Gate => m2 / gate,
            MotionCost::Iou => 1.0 - iou_tlwh(t.tlwh(), d.tlwh),
            MotionCost::Constant => 0.0,
        }
    }
}

/// DeepSORT's `min_cost_matching`: costs above `max_cost` are clipped to just
/// above it, the assignment is solved, and pairs above `max_cost` rejected.
/// Returns (matches, unmatched rows, unmatched columns) in the given ids.
fn min_cost_matching(
    rows: &[usize],
    cols: &[usize],
    max_cost: f64,
    cost: impl Fn(usize, usize) -> f64,
) -> (Vec<(usize, usize)>, Vec<usize>, Vec<usize>) {
    if rows.is_empty() || cols.is_empty() {
        return (Vec::new(), rows.to_vec(), cols.to_vec());
    }
    let clip = max_cost + 1e-5;
    let mut c = Vec::with_capacity(rows.len() * cols.len());
    for &r in rows {
        for &k in cols {
            let v = cost(r, k);
            c.push(if v > max_cost || !v.is_finite() {
                clip
            } else {
                v
            });
        }
    }
    let mut row_used = vec![false; rows.len()];
    let mut col_used = vec![false; cols.len()];
    let mut matches = Vec::new();
    for (i, j) in assignment::solve(&c, rows.len(), cols.len()) {
        if c[i * cols.len() + j] <= max_cost {
            row_used[i] = true;
            col_used[j] = true;
            matches.push((rows[i], cols[j]));
        }
    }
    let left_rows = rows
        .iter()
        .zip(&row_used)
        .filter(|(_, &u)| !u)
        .map(|(&r, _)| r)
        .collect();
    let left_cols = cols
        .iter()
        .zip(&col_used)
        .filter(|(_, &u)| !u)
        .map(|(&k, _)| k)
        .collect();
    (matches, left_rows, left_cols)
}

/// Runs the tracker over a MOT detection file's records, frame by frame from
/// the first frame to the last with any record (frames without detections
/// still advance the tracks), and returns the confirmed tracks' boxes per
/// frame as the reference DeepSORT application writes them, sorted by frame
/// then id, with confidence 1. Records below `min_confidence` are dropped first.
pub fn track_mot(
    detections: &[MotRecord],
    params: &TrackerParams,
    min_confidence: f32,
) -> Result<Vec<MotRecord>> {
    let mut tracker = Tracker::new(params.clone())?;
    let mut by_frame: Vec<&MotRecord> = detections
        .iter()
        .filter(|r| r.conf >= min_confidence)
        .collect();
    by_frame.sort_by_key(|r| r.frame);
    let (Some(first), Some(last)) = (by_frame.first(), by_frame.last()) else {
        return Ok(Vec::new());
    };
    let (mut frame, last) = (first.frame, last.frame);
    let mut out = Vec::new();
    let mut k = 0;
    while frame <= last {
        // With nothing alive, jump over empty frames (a file may leave long
        // gaps; frame numbers go up to 2^32).
        if tracker.tracks().is_empty() && k < by_frame.len() {
            frame = frame.max(by_frame[k].frame);
        }
        let mut dets = Vec::new();
        while k < by_frame.len() && by_frame[k].frame == frame {
            let r = by_frame[k];
            dets.push(TrackerDetection::new(
                [r.x as f64, r.y as f64, r.w as f64, r.h as f64],
                r.conf,
            ));
            k += 1;
        }
        tracker.step(&dets)?;
        let mut boxes = tracker.outputs();
        boxes.sort_by_key(|b| b.id);
        out.extend(boxes.iter().map(|b| b.mot_record(frame)));
        if frame == u32::MAX {
            break;
        }
        frame += 1;
    }
    Ok(out)
}
