//! The one timing helper every target uses, and the per-dispatch profile.

use std::time::Instant;

use crate::engine::StepTime;
use crate::error::Result;

/// How a measurement repeats what it times.
#[derive(Clone, Copy, Debug)]
pub struct Runs {
    /// Untimed runs first (pipeline compilation, first allocations).
    pub warm: usize,
    /// Timed runs: at least `min`, at most `max`, no more once `budget_s`
    /// seconds have been spent.
    pub min: usize,
    pub max: usize,
    pub budget_s: f64,
}

impl Runs {
    /// A table row of `--iters`: one warm-up, then up to `iters` runs (at
    /// least 3), stopping once 20 s have been spent.
    pub fn row(iters: usize) -> Self {
        Runs {
            warm: 1,
            min: 3,
            max: iters.max(3),
            budget_s: 20.0,
        }
    }

    /// Exactly `n` timed runs (at least one) after `warm` untimed ones.
    pub fn exactly(warm: usize, n: usize) -> Self {
        Runs {
            warm,
            min: n.max(1),
            max: n.max(1),
            budget_s: f64::INFINITY,
        }
    }
}

/// The seconds of each timed run of `f`.
pub fn timed(runs: Runs, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    for _ in 0..runs.warm {
        f()?;
    }
    let start = Instant::now();
    let mut times = Vec::new();
    while times.len() < runs.max.max(runs.min) {
        let t = Instant::now();
        f()?;
        times.push(t.elapsed().as_secs_f64());
        if times.len() >= runs.min && start.elapsed().as_secs_f64() > runs.budget_s {
            break;
        }
    }
    Ok(times)
}

/// The median of `times` (the upper one of an even count); not empty.
pub fn median(mut times: Vec<f64>) -> f64 {
    times.sort_by(|a, b| a.total_cmp(b));
    times[times.len() / 2]
}

/// The median seconds of `f` under `runs`.
pub fn median_time(runs: Runs, f: impl FnMut() -> Result<()>) -> Result<f64> {
    timed(runs, f).map(median)
}

/// Per-layer wall times of one run, slowest first, to stderr.
pub fn print_profile(times: Vec<StepTime>, shape: &[usize], flop: f64) {
    let mut by_label: Vec<(String, f64, usize)> = Vec::new();
    for t in times {
        match by_label.iter_mut().find(|(l, _, _)| *l == t.label) {
            Some(e) => {
                e.1 += t.seconds;
                e.2 += 1;
            }
            None => by_label.push((t.label, t.seconds, 1)),
        }
    }
    let total: f64 = by_label.iter().map(|e| e.1).sum();
    by_label.sort_by(|a, b| b.1.total_cmp(&a.1));
    eprintln!(
        "profile of {shape:?} ({total:.3} s dispatch by dispatch, {:.2} GFLOP/s):",
        flop / total / 1e9
    );
    for (label, s, n) in by_label {
        eprintln!(
            "  {label:<28} {s:>9.4} s {:>5.1}% ({n} dispatches)",
            100.0 * s / total
        );
    }
}
