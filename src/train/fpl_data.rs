//! What FPL learns from a training sample (docs/fpl.md, "Inputs and
//! targets"): its loc stream, the normalisation of every stream taken from
//! the training samples, and the target. The per-pedestrian input and
//! output math is the model's (`models::fpl::streams`), shared with the
//! streaming pipeline.
//!
//! Every stream is normalised per channel with the mean and standard
//! deviation of the training samples (FPL normalised loc with its dataset's
//! statistics and fed ego and pose raw; a per-channel scale is harmless
//! before the first convolution's batch norm and keeps the inputs near 1).
//!
//! The target is the model's output layout divided by the loc stream's x
//! and y standard deviations: the displacement `L[t+k] - L[t]` (FPL's
//! target: normalised future minus normalised last observed location) or
//! the CV correction `E = L[t+k] - Lcv[t+k]` (the paper's C_t). FPL's scale
//! variant also predicts s; the samples hold future centroids only and the
//! metrics score centroids, so the decoder outputs (x, y).

use super::data::TrainSample;
use crate::error::{Error, Result};
use crate::models::fpl::{loc_stream, FplTarget, Stats, LOC_DIM, TARGET_LEN};
use crate::trajectory::{FUTURE, PAST};

/// A sample's loc stream, `[x, y, s][t-9..=t]` in pixels.
pub fn sample_loc(s: &TrainSample) -> [[f32; PAST]; LOC_DIM] {
    loc_stream(&s.past, &s.boxes)
}

/// Streams' channels whose spread is below this are left unscaled (a
/// constant channel, e.g. the first accumulated ego step, which is 0).
const MIN_STD: f64 = 1e-6;

/// Per-channel mean and standard deviation over every sample and time step
/// of `streams` (each `dim * PAST` values, channel-major). The population
/// deviation, as numpy's std.
pub fn channel_stats(streams: &[Vec<f32>], dim: usize, what: &str) -> Result<Stats> {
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
    Ok(Stats {
        mean: mean.iter().map(|&m| m as f32).collect(),
        std,
    })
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::fpl::forecast;
    use crate::trajectory::{constant_velocity, BBox, CvParams, CORRECTION_DIM};
    use glam::Vec2;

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
    }

    #[test]
    fn loc_is_centroid_and_height_and_normalises_per_channel() {
        let s = sample();
        let loc = sample_loc(&s);
        assert_eq!(loc[0][3], s.past[3].x);
        assert_eq!(loc[2][4], s.boxes[4].height());
        let flat: Vec<Vec<f32>> = vec![loc.concat(), loc.map(|r| r.map(|v| v + 2.0)).concat()];
        let st = channel_stats(&flat, LOC_DIM, "test").unwrap();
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
        assert!(channel_stats(&[], 3, "fold 1")
            .unwrap_err()
            .to_string()
            .contains("fold 1"));
    }
}
