//! What FPL sees and learns from a sample (docs/fpl.md, "Inputs and
//! targets"): the streams over the 10 observed steps t-9..=t, each
//! `[channels][time]`, and the target over the 15 future steps, all in
//! 1280x720 pixels before normalisation.
//!
//! - loc: the box centroid (x, y) and its height as FPL's scale s (FPL
//!   takes s = |neck - hip midpoint| from the pose; the box height is its
//!   stand-in that needs no pose, proportional to it for an upright person).
//! - ego: the accumulated 4x3 grid flow (`train::egomotion`).
//! - pose: 18 keypoints relative to the hip midpoint, over the neck-hip
//!   distance (`train::fpl_pose`).
//!
//! Every stream is normalised per channel with the mean and standard
//! deviation of the training samples (FPL normalised loc with its dataset's
//! statistics and fed ego and pose raw; a per-channel scale is harmless
//! before the first convolution's batch norm and keeps the inputs near 1).
//!
//! The target is (x, y) at t+1..=t+15, channel-major `[x_1..x_15,
//! y_1..y_15]` like DTP's 30 outputs, divided by the loc stream's x and y
//! standard deviations: the displacement `L[t+k] - L[t]` (FPL's target:
//! normalised future minus normalised last observed location) or the CV
//! correction `E = L[t+k] - Lcv[t+k]` (the paper's C_t). FPL's scale
//! variant also predicts s; the samples hold future centroids only and the
//! metrics score centroids, so the decoder outputs (x, y).

use glam::Vec2;

use super::data::TrainSample;
use crate::error::{Error, Result};
use crate::models::fpl::{FplTarget, FPL_OUT};
use crate::trajectory::{apply_correction, constant_velocity, CvParams, FUTURE, PAST};

/// loc's channels: x, y, s.
pub const LOC_DIM: usize = 3;
/// The target's length: (x, y) at the 15 future steps.
pub const TARGET_LEN: usize = FPL_OUT * FUTURE;

/// A sample's loc stream, `[x, y, s][t-9..=t]` in pixels.
pub fn loc_stream(s: &TrainSample) -> [[f32; PAST]; LOC_DIM] {
    let mut out = [[0f32; PAST]; LOC_DIM];
    for (i, (p, b)) in s.past.iter().zip(&s.boxes).enumerate() {
        out[0][i] = p.x;
        out[1][i] = p.y;
        out[2][i] = b.height();
    }
    out
}

/// Per-channel mean and standard deviation of a stream.
#[derive(Clone, Debug, PartialEq)]
pub struct ChannelStats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// Streams' channels whose spread is below this are left unscaled (a
/// constant channel, e.g. the first accumulated ego step, which is 0).
const MIN_STD: f64 = 1e-6;

impl ChannelStats {
    /// Over every sample and time step of `streams` (each `dim * PAST`
    /// values, channel-major). The population deviation, as numpy's std.
    pub fn of(streams: &[Vec<f32>], dim: usize, what: &str) -> Result<ChannelStats> {
        if streams.is_empty() {
            return Err(Error::Invalid(format!(
                "{what}: no training samples to take the normalisation from"
            )));
        }
        let n = (streams.len() * PAST) as f64;
        let mut sum = vec![0f64; dim];
        let mut sq = vec![0f64; dim];
        for s in streams {
            for c in 0..dim {
                for &v in &s[c * PAST..(c + 1) * PAST] {
                    sum[c] += v as f64;
                    sq[c] += (v as f64) * (v as f64);
                }
            }
        }
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let std = (0..dim)
            .map(|c| {
                let var = (sq[c] / n - mean[c] * mean[c]).max(0.0);
                let sd = var.sqrt();
                (if sd < MIN_STD { 1.0 } else { sd }) as f32
            })
            .collect();
        Ok(ChannelStats {
            mean: mean.iter().map(|&m| m as f32).collect(),
            std,
        })
    }

    /// `(v - mean) / std` per channel, in place.
    pub fn normalise(&self, stream: &mut [f32]) {
        for (c, chunk) in stream.chunks_mut(PAST).enumerate() {
            for v in chunk {
                *v = (*v - self.mean[c]) / self.std[c];
            }
        }
    }
}

/// The normalised target of `s`: see the module comment. `std` is the loc
/// stream's (x, y) deviation.
pub fn target(s: &TrainSample, kind: FplTarget, std: [f32; 2]) -> [f32; TARGET_LEN] {
    let last = s.past[PAST - 1];
    std::array::from_fn(|i| {
        let (axis, k) = (i / FUTURE, i % FUTURE);
        let v = match kind {
            FplTarget::Displacement => (s.future[k] - last)[axis],
            // E = L - Lcv, the CSV's `e_*` columns, already in this layout.
            FplTarget::Correction => s.target[i],
        };
        v / std[axis]
    })
}

/// The forecast `L^[t+1..=t+15]` from the network's output (`target`'s
/// layout): the last centroid plus the displacement, or CV (K = 5, as the
/// samples' E) plus the correction.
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
    use crate::trajectory::{BBox, CORRECTION_DIM};

    fn sample() -> TrainSample {
        let past: [Vec2; PAST] =
            std::array::from_fn(|i| Vec2::new(100.0 + 3.0 * i as f32, 200.0 - i as f32));
        let future: [Vec2; FUTURE] = std::array::from_fn(|k| {
            Vec2::new(
                130.0 + 3.5 * k as f32,
                190.0 - 1.2 * k as f32 + 0.1 * (k * k) as f32,
            )
        });
        let cv = constant_velocity(&past, &CvParams::default());
        let target: [f32; CORRECTION_DIM] = std::array::from_fn(|i| {
            let k = i % FUTURE;
            (future[k] - cv[k])[i / FUTURE]
        });
        TrainSample {
            line: 2,
            video: "v".into(),
            track: "1".into(),
            step: 30,
            boxes: std::array::from_fn(|i| {
                BBox::new(90.0, 150.0, 110.0 + 3.0 * i as f32, 250.0 + i as f32)
            }),
            target,
            past,
            future,
        }
    }

    #[test]
    fn both_targets_forecast_the_truth_back() {
        let s = sample();
        for kind in [FplTarget::Displacement, FplTarget::Correction] {
            let std = [40.0, 12.5];
            let t = target(&s, kind, std);
            let f = forecast(&s.past, kind, std, &t);
            for (k, (got, want)) in f.iter().zip(&s.future).enumerate() {
                assert!((*got - *want).length() < 1e-3, "{kind:?} step {k}");
            }
        }
        // A zero correction is CV; a zero displacement stays at L[t].
        let zero = [0f32; TARGET_LEN];
        let f = forecast(&s.past, FplTarget::Displacement, [1.0, 1.0], &zero);
        assert!(f.iter().all(|p| *p == s.past[PAST - 1]));
        let f = forecast(&s.past, FplTarget::Correction, [1.0, 1.0], &zero);
        assert_eq!(f, constant_velocity(&s.past, &CvParams::default()));
    }

    #[test]
    fn loc_is_centroid_and_height_and_normalises_per_channel() {
        let s = sample();
        let loc = loc_stream(&s);
        assert_eq!(loc[0][3], s.past[3].x);
        assert_eq!(loc[2][4], s.boxes[4].height());
        let flat: Vec<Vec<f32>> = vec![loc.concat(), loc.map(|r| r.map(|v| v + 2.0)).concat()];
        let st = ChannelStats::of(&flat, LOC_DIM, "test").unwrap();
        let mut all: Vec<f32> = Vec::new();
        for f in &flat {
            let mut f = f.clone();
            st.normalise(&mut f);
            all.extend(f);
        }
        // Each channel of the normalised streams has mean 0 and deviation 1.
        for c in 0..LOC_DIM {
            let vals: Vec<f64> = all
                .chunks(PAST)
                .skip(c)
                .step_by(LOC_DIM)
                .flatten()
                .map(|&v| v as f64)
                .collect();
            let m = vals.iter().sum::<f64>() / vals.len() as f64;
            let v = vals.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / vals.len() as f64;
            assert!(
                m.abs() < 1e-5 && (v.sqrt() - 1.0).abs() < 1e-4,
                "channel {c}: {m} {v}"
            );
        }
        assert!(ChannelStats::of(&[], 3, "fold 1")
            .unwrap_err()
            .to_string()
            .contains("fold 1"));
    }
}
