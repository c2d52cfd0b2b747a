//! What FPL reads and returns for one pedestrian at step t (docs/fpl.md,
//! "Inputs and targets"), the same for training (`train::fpl_data`) and for
//! the streaming pipeline (`pipeline::fpl`): the streams over the 10
//! observed steps t-9..=t, each `[channels][time]` in 1280x720 pixels
//! before normalisation, and the forecast from the network's output.
//!
//! - loc: the box centroid (x, y) and its height as FPL's scale s (FPL
//!   takes s = |neck - hip midpoint| from the pose; the box height is its
//!   stand-in that needs no pose, proportional to it for an upright person).
//! - ego: the 4x3 grid flow (`flow::egomotion`) accumulated from t-9.
//! - pose: 18 keypoints relative to the hip midpoint, over the neck-hip
//!   distance.
//!
//! The output is (x, y) at t+1..=t+15, channel-major `[x_1..x_15,
//! y_1..y_15]` like DTP's 30 outputs, in units of the loc stream's x and y
//! standard deviations: the displacement `L[t+k] - L[t]` or the CV
//! correction `E = L[t+k] - Lcv[t+k]`.

use glam::Vec2;

use super::{FplStream, FplTarget, Stats, FPL_OUT};
use crate::data::poses::Pose;
use crate::trajectory::{apply_correction, constant_velocity, BBox, CvParams, FUTURE, PAST};

/// loc's channels: x, y, s.
pub const LOC_DIM: usize = FplStream::Loc.dim();
/// ego's channels: (dx, dy) of each of the 12 grid cells.
pub const EGO_DIM: usize = FplStream::Ego.dim();
/// pose's channels: (x, y) of each of the 18 keypoints, `2 * k + {0, 1}`.
pub const POSE_DIM: usize = FplStream::Pose.dim();
/// The output's length: (x, y) at the 15 future steps.
pub const TARGET_LEN: usize = FPL_OUT * FUTURE;

/// The loc stream `[x, y, s][t-9..=t]` of centroids `past` and their boxes.
pub fn loc_stream(past: &[Vec2; PAST], boxes: &[BBox; PAST]) -> [[f32; PAST]; LOC_DIM] {
    let mut out = [[0f32; PAST]; LOC_DIM];
    for (i, (p, b)) in past.iter().zip(boxes).enumerate() {
        out[0][i] = p.x;
        out[1][i] = p.y;
        out[2][i] = b.height();
    }
    out
}

/// The ego stream `[EGO_DIM][t-9..=t]` from the grid flows into the steps
/// t-8..=t: FPL's accumulated grid flow, zero at the first observed step
/// and, at each later one, the sum of the flows into the steps since (the
/// same 9 flows DTP's stack uses).
pub fn ego_stream(flows: &[[f32; EGO_DIM]; PAST - 1]) -> [[f32; PAST]; EGO_DIM] {
    let mut out = [[0f32; PAST]; EGO_DIM];
    let mut acc = [0f64; EGO_DIM];
    for (i, g) in flows.iter().enumerate() {
        for (c, v) in g.iter().enumerate() {
            acc[c] += *v as f64;
            out[c][i + 1] = acc[c] as f32;
        }
    }
    out
}

/// OpenPose-18 keypoint indices the pose's frame hangs on.
pub const NECK: usize = 1;
pub const R_HIP: usize = 8;
pub const L_HIP: usize = 11;
/// FPL's floor on the scale, against a division by zero.
const MIN_SCALE: f32 = 1e-8;

/// One frame's 36 pose values: keypoints relative to the hip midpoint over
/// the neck-hip distance, as FPL normalises OpenPose's output. A keypoint
/// not found is 0, the hip midpoint (FPL fed OpenPose's zeros for missing
/// joints, and 0 is where an unknown joint says least after
/// normalisation); a frame without a found neck or both hips has no scale,
/// and every value of it is 0.
pub fn normalise_pose(p: &Pose) -> [f32; POSE_DIM] {
    let k = &p.keypoints;
    let mut out = [0f32; POSE_DIM];
    if !(k[NECK].found && k[R_HIP].found && k[L_HIP].found) {
        return out;
    }
    let (hx, hy) = (
        (k[R_HIP].x + k[L_HIP].x) / 2.0,
        (k[R_HIP].y + k[L_HIP].y) / 2.0,
    );
    let scale = ((k[NECK].x - hx).powi(2) + (k[NECK].y - hy).powi(2))
        .sqrt()
        .max(MIN_SCALE);
    for (j, kp) in k.iter().enumerate() {
        if kp.found {
            out[2 * j] = (kp.x - hx) / scale;
            out[2 * j + 1] = (kp.y - hy) / scale;
        }
    }
    out
}

/// The pose stream `[POSE_DIM][t-9..=t]` of the poses at the 10 observed
/// steps (`normalise_pose` each).
pub fn pose_stream(poses: &[&Pose; PAST]) -> [[f32; PAST]; POSE_DIM] {
    let mut out = [[0f32; PAST]; POSE_DIM];
    for (i, p) in poses.iter().enumerate() {
        for (c, v) in normalise_pose(p).into_iter().enumerate() {
            out[c][i] = v;
        }
    }
    out
}

impl Stats {
    /// `(v - mean) / std` per channel of a `[channels][PAST]` stream, in place.
    pub fn normalise(&self, stream: &mut [f32]) {
        for (c, chunk) in stream.chunks_mut(PAST).enumerate() {
            for v in chunk {
                *v = (*v - self.mean[c]) / self.std[c];
            }
        }
    }
}

/// The forecast `L^[t+1..=t+15]` from the network's output (see the
/// module comment; `std` is the loc stream's (x, y) deviation): the last
/// centroid plus the displacement, or CV (K = 5, as the samples' E) plus
/// the correction.
pub fn forecast(
    past: &[Vec2; PAST],
    kind: FplTarget,
    std: [f32; 2],
    out: &[f32],
) -> [Vec2; FUTURE] {
    let px: [f32; TARGET_LEN] = std::array::from_fn(|i| out[i] * std[i / FUTURE]);
    match kind {
        FplTarget::Displacement => {
            let last = past[PAST - 1];
            std::array::from_fn(|k| last + Vec2::new(px[k], px[FUTURE + k]))
        }
        FplTarget::Correction => {
            apply_correction(&constant_velocity(past, &CvParams::default()), &px)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ego_starts_at_zero_and_sums_the_flows_since() {
        let flows: [[f32; EGO_DIM]; PAST - 1] =
            std::array::from_fn(|i| std::array::from_fn(|c| (i + 1) as f32 * (c as f32 - 3.0)));
        let s = ego_stream(&flows);
        for (c, channel) in s.iter().enumerate() {
            for (i, v) in channel.iter().enumerate() {
                // 0 at t-9, then 1 + 2 + .. + i times the channel's factor.
                let want = (i * (i + 1) / 2) as f32 * (c as f32 - 3.0);
                assert!((v - want).abs() < 1e-4, "channel {c} step {i}");
            }
        }
    }

    #[test]
    fn a_zero_output_is_cv_or_stays_put() {
        let past: [Vec2; PAST] =
            std::array::from_fn(|i| Vec2::new(100.0 + 3.0 * i as f32, 200.0 - i as f32));
        let zero = [0f32; TARGET_LEN];
        let f = forecast(&past, FplTarget::Displacement, [1.0, 1.0], &zero);
        assert!(f.iter().all(|p| *p == past[PAST - 1]));
        let f = forecast(&past, FplTarget::Correction, [1.0, 1.0], &zero);
        assert_eq!(f, constant_velocity(&past, &CvParams::default()));
    }
}
