//! The CV-correction head: the model outputs `C` (30 values ordered
//! `[x_1..x_15, y_1..y_15]`) and the forecast is `Lhat = Lcv + C`; the
//! training target is `E = L - Lcv` in the same order. The GPU pipeline reads
//! and writes this layout, so it is defined once here.

use glam::Vec2;

use super::predictors::{constant_velocity, CvParams};
use super::types::{Sample, CORRECTION_DIM, FUTURE};
use crate::error::{Error, Result};

/// Points to the `[x_1..x_15, y_1..y_15]` layout.
pub fn flatten(points: &[Vec2; FUTURE]) -> [f32; CORRECTION_DIM] {
    std::array::from_fn(|i| {
        if i < FUTURE {
            points[i].x
        } else {
            points[i - FUTURE].y
        }
    })
}

/// The `[x_1..x_15, y_1..y_15]` layout to points.
pub fn unflatten(c: &[f32; CORRECTION_DIM]) -> [Vec2; FUTURE] {
    std::array::from_fn(|k| Vec2::new(c[k], c[FUTURE + k]))
}

/// `Lhat[t+k] = Lcv[t+k] + (C[k-1], C[15+k-1])`.
pub fn apply_correction(cv: &[Vec2; FUTURE], c: &[f32; CORRECTION_DIM]) -> [Vec2; FUTURE] {
    std::array::from_fn(|k| cv[k] + Vec2::new(c[k], c[FUTURE + k]))
}

/// `E[k] = L[t+k] - Lcv[t+k]`, laid out like `C`. The difference is taken in
/// f64 and rounded once.
pub fn correction_target(future: &[Vec2; FUTURE], cv: &[Vec2; FUTURE]) -> [f32; CORRECTION_DIM] {
    std::array::from_fn(|i| {
        let (k, y) = (i % FUTURE, i >= FUTURE);
        let (l, p) = if y {
            (future[k].y, cv[k].y)
        } else {
            (future[k].x, cv[k].x)
        };
        (l as f64 - p as f64) as f32
    })
}

/// The head with its CV parameter, for whole batches of samples.
#[derive(Clone, Copy, Debug, Default)]
pub struct CvHead {
    pub cv: CvParams,
}

impl CvHead {
    pub fn new(cv: CvParams) -> Self {
        CvHead { cv }
    }

    pub fn cv(&self, sample: &Sample) -> [Vec2; FUTURE] {
        constant_velocity(&sample.past, &self.cv)
    }

    pub fn target(&self, sample: &Sample) -> [f32; CORRECTION_DIM] {
        correction_target(&sample.future, &self.cv(sample))
    }

    /// Targets of a batch as one row-major `[N, 30]` buffer, as the training
    /// loss reads them.
    pub fn targets(&self, samples: &[Sample]) -> Vec<f32> {
        let mut out = Vec::with_capacity(samples.len() * CORRECTION_DIM);
        for s in samples {
            out.extend_from_slice(&self.target(s));
        }
        out
    }

    /// Forecasts of a batch from the model's `[N, 30]` output.
    pub fn forecasts(&self, samples: &[Sample], c: &[f32]) -> Result<Vec<[Vec2; FUTURE]>> {
        if c.len() != samples.len() * CORRECTION_DIM {
            return Err(Error::Invalid(format!(
                "cv head: {} corrections for {} samples, expected {} values ([N, {CORRECTION_DIM}])",
                c.len(),
                samples.len(),
                samples.len() * CORRECTION_DIM
            )));
        }
        Ok(samples
            .iter()
            .zip(c.chunks_exact(CORRECTION_DIM))
            .map(|(s, row)| {
                let row: &[f32; CORRECTION_DIM] = row.try_into().expect("chunks_exact length");
                apply_correction(&self.cv(s), row)
            })
            .collect())
    }
}
