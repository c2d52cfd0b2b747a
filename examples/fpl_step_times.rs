//! Time one FPL training step (forward, MSE, backward, Adam) at a batch of
//! 64, for loc alone and for all three streams, on the default adapter and
//! on the CPU references, so the data side can pick the faster backend:
//! `cargo run --release --example fpl_step_times [BATCH] [STEPS]`.
//! Prints the median wall time per step after one warm-up step.
use std::time::Instant;

use dtp::engine::{Gpu, GpuOptions};
use dtp::models::fpl::{Fpl, FplStreams, FplTarget, FPL_OBS, FPL_PRED};
use dtp::ops::Backend;
use dtp::train::{FplTrainer, FPL_ADAM};
use dtp::Tensor;

fn main() {
    let mut args = std::env::args().skip(1);
    let batch: usize = args.next().map_or(64, |s| s.parse().expect("BATCH"));
    let steps: usize = args.next().map_or(10, |s| s.parse().expect("STEPS"));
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
            let mut times: Vec<f64> = (0..steps)
                .map(|_| {
                    let start = Instant::now();
                    t.step(&xs, &target).unwrap();
                    start.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            times.sort_by(f64::total_cmp);
            println!(
                "{:<14} {name}: {:8.2} ms per step (min {:.2}, max {:.2})",
                streams.to_string(),
                times[times.len() / 2],
                times[0],
                times[times.len() - 1]
            );
        }
    }
}
