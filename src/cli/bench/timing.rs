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

/// One label's dispatches in a profile.
struct LayerTime {
    label: String,
    /// Distinct kernels in order, Winograd's three as one, with their time.
    kernels: Vec<(String, f64)>,
    seconds: f64,
    flop: f64,
    dispatches: usize,
}

/// Per-layer wall times of one run in execution order, to stderr: each
/// layer's kernels, time, direct-convolution GFLOP and effective GFLOP/s,
/// and that rate against `yardstick` (the plain matmul's GFLOP/s) if given.
pub fn print_profile(times: Vec<StepTime>, shape: &[usize], flop: f64, yardstick: Option<f64>) {
    let mut layers: Vec<LayerTime> = Vec::new();
    for t in times {
        // Entry points name kernels uniquely; Winograd's three passes are one
        // (its weight transform, in the trainer's packing, is apart).
        let name = if *t.kernel.shader == crate::ops::conv::winograd::SHADER
            && t.kernel != crate::ops::conv::winograd::WINOGRAD_WEIGHTS
        {
            "winograd".to_string()
        } else {
            t.kernel.entry.to_string()
        };
        let i = match layers.iter().position(|l| l.label == t.label) {
            Some(i) => i,
            None => {
                layers.push(LayerTime {
                    label: t.label,
                    kernels: Vec::new(),
                    seconds: 0.0,
                    flop: 0.0,
                    dispatches: 0,
                });
                layers.len() - 1
            }
        };
        let l = &mut layers[i];
        match l.kernels.iter_mut().find(|(k, _)| *k == name) {
            Some((_, s)) => *s += t.seconds,
            None => l.kernels.push((name, t.seconds)),
        }
        l.seconds += t.seconds;
        l.flop += t.flop;
        l.dispatches += 1;
    }
    let total: f64 = layers.iter().map(|l| l.seconds).sum();
    eprintln!(
        "profile of {shape:?} ({total:.3} s dispatch by dispatch, {:.2} GFLOP/s{}):",
        flop / total / 1e9,
        yardstick.map_or(String::new(), |y| format!(
            ", {:.2}x the plain matmul's {y:.2}",
            flop / total / 1e9 / y
        ))
    );
    eprintln!(
        "  {:<34} {:>9} {:>6} {:>8} {:>8} {:>8}  kernels",
        "layer", "s", "%", "GFLOP", "GFLOP/s", "x matmul"
    );
    for l in layers {
        let rate = l.flop / l.seconds / 1e9;
        let (gflop, rate, x) = if l.flop > 0.0 {
            (
                format!("{:.3}", l.flop / 1e9),
                format!("{rate:.2}"),
                yardstick.map_or(String::new(), |y| format!("{:.2}", rate / y)),
            )
        } else {
            Default::default()
        };
        // One kernel: its name; several: each with its share of the time.
        let kernels = match l.kernels.as_slice() {
            [(k, _)] => k.clone(),
            ks => ks
                .iter()
                .map(|(k, s)| format!("{k} {s:.3}"))
                .collect::<Vec<_>>()
                .join(" + "),
        };
        eprintln!(
            "  {:<34} {:>9.4} {:>5.1}% {gflop:>8} {rate:>8} {x:>8}  {kernels}",
            l.label,
            l.seconds,
            100.0 * l.seconds / total
        );
    }
}
