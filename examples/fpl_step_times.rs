//! Time one FPL training step (forward, MSE, backward, Adam) at a batch of
//! 64, for loc alone and for all three streams, on the default adapter and
//! on the CPU references, so the data side can pick the faster backend:
//! `cargo run --release --example fpl_step_times [BATCH] [STEPS] [--profile]`.
//! Prints the median wall time per step after one warm-up step, and the
//! process's CPU time per step (all threads: lavapipe's workers and the
//! references' too; steadier than wall time on a shared machine); with
//! `--profile`, also the device time per label of one step (each dispatch
//! submitted and timed on its own), largest first.
use std::time::Instant;

use dtp::engine::{Gpu, GpuOptions};
use dtp::models::fpl::{Fpl, FplStreams, FplTarget, FPL_OBS, FPL_PRED};
use dtp::ops::Backend;
use dtp::train::{FplTrainer, FPL_ADAM};
use dtp::Tensor;

/// CPU time of this process (all threads) in ms.
fn cpu_ms() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let fields: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    let ticks: f64 = fields.get(11..13).map_or(0.0, |f| {
        f.iter().filter_map(|v| v.parse::<f64>().ok()).sum()
    });
    ticks * 10.0
}

fn main() {
    let mut args = std::env::args().skip(1);
    let batch: usize = args.next().map_or(64, |s| s.parse().expect("BATCH"));
    let steps: usize = args.next().map_or(10, |s| s.parse().expect("STEPS"));
    let profile = args.next().is_some_and(|a| a == "--profile");
    let gpu = Gpu::new(&GpuOptions::default()).unwrap();
    println!(
        "FPL training step, batch {batch}, median of {steps} after a warm-up; adapter {}",
        gpu.adapter_name()
    );
    for streams in ["loc", "loc,ego,pose"] {
        let streams: FplStreams = streams.parse().unwrap();
        let fpl = Fpl::random(&streams, FplTarget::Correction, 1);
        let xs: Vec<Tensor> = streams
            .iter()
            .enumerate()
            .map(|(i, s)| Tensor::random(&[batch, s.dim(), FPL_OBS], i as u64, -1.0, 1.0))
            .collect();
        let target = Tensor::random(&[batch, 3, FPL_PRED], 9, -1.0, 1.0);
        for (name, backend) in [("gpu", Backend::Gpu(&gpu)), ("cpu", Backend::Cpu)] {
            let mut t = FplTrainer::new(backend, &fpl, FPL_ADAM).unwrap();
            t.step(&xs, &target).unwrap();
            let cpu_start = cpu_ms();
            let mut times: Vec<f64> = (0..steps)
                .map(|_| {
                    let start = Instant::now();
                    t.step(&xs, &target).unwrap();
                    start.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            let cpu_per_step = (cpu_ms() - cpu_start) / steps as f64;
            times.sort_by(f64::total_cmp);
            if profile && name == "gpu" {
                let (_, steps) = t.step_profiled(&xs, &target).unwrap();
                let mut by_label: Vec<(String, f64, usize)> = Vec::new();
                for s in steps {
                    // Layer names aside: the phase (forward, weight grad, adam...).
                    let key = s.kernel.entry.to_string();
                    match by_label.iter_mut().find(|(k, _, _)| *k == key) {
                        Some(e) => {
                            e.1 += s.seconds;
                            e.2 += 1;
                        }
                        None => by_label.push((key, s.seconds, 1)),
                    }
                }
                by_label.sort_by(|a, b| b.1.total_cmp(&a.1));
                let total: f64 = by_label.iter().map(|e| e.1).sum();
                println!("  profile: {:.2} ms in all dispatches", total * 1e3);
                for (k, sec, count) in by_label.iter().take(12) {
                    println!("  {:8.2} ms  {count:4} x  {k}", sec * 1e3);
                }
            }
            println!(
                "{:<14} {name}: {:8.2} ms per step (min {:.2}, max {:.2}), CPU time {:.0} ms per step",
                streams.to_string(),
                times[times.len() / 2],
                times[0],
                times[times.len() - 1],
                cpu_per_step
            );
        }
    }
}
