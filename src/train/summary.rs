//! The paper's way of reporting a model (Section IV-B): train once per
//! fold, score each fold's model on the test videos, and give the mean over
//! the folds with a 95% confidence interval. The interval is Student's t
//! for n runs: `mean ± t(0.975, n-1) · s / sqrt(n)`, s the sample standard
//! deviation (n-1 in its denominator); 5 folds give t = 2.776.

use serde::Serialize;

use super::score::TestReport;
use crate::error::{Error, Result};

/// The 0.975 quantile of Student's t with `dof` degrees of freedom
/// (two-sided 95%); tabulated to 30, the normal's 1.960 beyond.
pub fn t_975(dof: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match dof {
        0 => f64::NAN,
        d if d <= 30 => T[d - 1],
        _ => 1.960,
    }
}

/// Mean and the half-width of its 95% interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Interval {
    pub mean: f64,
    pub ci95: f64,
}

impl Interval {
    /// Over the values of n >= 2 runs.
    pub fn of(values: &[f64]) -> Interval {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
        Interval {
            mean,
            ci95: t_975(values.len() - 1) * (var / n).sqrt(),
        }
    }
}

/// One method over the runs.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MethodSummary {
    pub method: String,
    pub runs: usize,
    /// Test samples of each run (the same test videos give the same count).
    pub samples: Vec<u64>,
    pub mse: Interval,
    pub de5: Interval,
    pub de10: Interval,
    pub de15: Interval,
}

/// Each method of the first report over all `reports` (at least two, all
/// with the same methods); `names` label the reports in errors.
pub fn summarize(reports: &[TestReport], names: &[String]) -> Result<Vec<MethodSummary>> {
    if reports.len() < 2 {
        return Err(Error::Invalid(format!(
            "train summary: {} run(s): a confidence interval needs at least two",
            reports.len()
        )));
    }
    let mut out = Vec::new();
    for first in &reports[0].rows {
        let mut rows = Vec::new();
        for (r, name) in reports.iter().zip(names) {
            rows.push(r.row(&first.method).ok_or_else(|| {
                Error::Invalid(format!(
                    "train summary: {name} has no `{}` row (it has {})",
                    first.method,
                    r.rows
                        .iter()
                        .map(|r| r.method.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
            })?);
        }
        let over = |f: fn(&super::score::Score) -> f64| {
            Interval::of(&rows.iter().map(|r| f(r)).collect::<Vec<_>>())
        };
        out.push(MethodSummary {
            method: first.method.clone(),
            runs: rows.len(),
            samples: rows.iter().map(|r| r.samples).collect(),
            mse: over(|r| r.mse),
            de5: over(|r| r.de5),
            de10: over(|r| r.de10),
            de15: over(|r| r.de15),
        });
    }
    Ok(out)
}
