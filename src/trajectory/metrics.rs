//! MSE and DE@n (SPEC.md "Trajectory maths"), accumulated in f64 so 100k
//! samples sum without drift.

use glam::Vec2;
use serde::Serialize;

use super::types::FUTURE;

/// Running sums over samples; `merge` joins the sums of parallel workers.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MetricsAccumulator {
    samples: u64,
    squared: [f64; FUTURE],
    distance: [f64; FUTURE],
}

impl MetricsAccumulator {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn add(&mut self, predicted: &[Vec2; FUTURE], truth: &[Vec2; FUTURE]) {
        for k in 0..FUTURE {
            let e = predicted[k].as_dvec2() - truth[k].as_dvec2();
            let sq = e.length_squared();
            self.squared[k] += sq;
            self.distance[k] += sq.sqrt();
        }
        self.samples += 1;
    }

    pub fn merge(&mut self, other: &MetricsAccumulator) {
        self.samples += other.samples;
        for k in 0..FUTURE {
            self.squared[k] += other.squared[k];
            self.distance[k] += other.distance[k];
        }
    }

    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// The metrics; NaN everywhere when no sample was added.
    pub fn finish(&self) -> Metrics {
        let n = self.samples as f64;
        let mse_per_step: [f64; FUTURE] = std::array::from_fn(|k| self.squared[k] / n);
        let de_per_step: [f64; FUTURE] = std::array::from_fn(|k| self.distance[k] / n);
        Metrics {
            samples: self.samples,
            mse: self.squared.iter().sum::<f64>() / (n * FUTURE as f64),
            mse_per_step,
            de_per_step,
        }
    }
}

/// Errors in 1280x720 pixels over a set of samples.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Metrics {
    pub samples: u64,
    /// Mean over samples and k = 1..=15 of the squared Euclidean error
    /// (mse_x + mse_y).
    pub mse: f64,
    /// Mean squared Euclidean error at each step k = 1..=15.
    pub mse_per_step: [f64; FUTURE],
    /// Mean Euclidean error at each step k = 1..=15 (`de_per_step[n-1]` is
    /// DE@n).
    pub de_per_step: [f64; FUTURE],
}

impl Metrics {
    /// DE@n for n in 1..=15.
    pub fn de(&self, n: usize) -> Option<f64> {
        (1..=FUTURE).contains(&n).then(|| self.de_per_step[n - 1])
    }

    pub fn de5(&self) -> f64 {
        self.de_per_step[4]
    }

    pub fn de10(&self) -> f64 {
        self.de_per_step[9]
    }

    pub fn de15(&self) -> f64 {
        self.de_per_step[14]
    }
}

/// Metrics of paired forecasts and truths (the shorter list decides).
pub fn evaluate<'a>(
    pairs: impl IntoIterator<Item = (&'a [Vec2; FUTURE], &'a [Vec2; FUTURE])>,
) -> Metrics {
    let mut acc = MetricsAccumulator::new();
    for (p, t) in pairs {
        acc.add(p, t);
    }
    acc.finish()
}
