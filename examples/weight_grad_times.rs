//! Time both weight-gradient kernels (split-K and the GEMM path) on
//! ResNet-18's layer shapes at batch `N` (default 8), alternating them so
//! the machine's load falls on both alike, on the default adapter:
//! `N=8 cargo run --release --example weight_grad_times`. Prints wall time,
//! GFLOP/s of the direct algorithm's FLOPs, and this process's CPU time
//! (lavapipe's worker threads included), which a busy machine moves less.
//! The figures behind `WEIGHT_GRAD_GEMM_MIN_K` (src/ops/conv/policy.rs).
use std::time::Instant;

use dtp::engine::{Gpu, GpuOptions};
use dtp::ops::conv::grad::TrainConv2d;
use dtp::ops::conv::policy::WeightGradAlgo;
use dtp::ops::conv::weight_grad::WeightGradScratch;
use dtp::Tensor;

/// CPU time of this process (all threads) in seconds.
fn cpu_seconds() -> f64 {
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
    ticks / 100.0
}

fn main() {
    let gpu = Gpu::new(&GpuOptions::default()).unwrap();
    let n: usize = std::env::var("N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(8);
    // (cin, input side, cout, kernel, stride) of each distinct layer.
    let layers = [
        (18, 224, 64, 7, 2),
        (64, 56, 64, 3, 1),
        (64, 56, 128, 3, 2),
        (64, 56, 128, 1, 2),
        (128, 28, 128, 3, 1),
        (256, 14, 256, 3, 1),
        (512, 7, 512, 3, 1),
    ];
    println!("{} at batch {n}", gpu.adapter_name());
    let mut scratch = WeightGradScratch::default();
    for (cin, side, cout, k, s) in layers {
        let w = Tensor::random(&[cout, cin, k, k], 1, -0.1, 0.1);
        let conv = TrainConv2d::new(&gpu, &w, None, (s, s), (k / 2, k / 2)).unwrap();
        let x = gpu
            .upload(&Tensor::random(&[n, cin, side, side], 2, -1.0, 1.0))
            .unwrap();
        let so = (side + 2 * (k / 2) - k) / s + 1;
        let dy = gpu
            .upload(&Tensor::random(&[n, cout, so, so], 3, -1.0, 1.0))
            .unwrap();
        let flop = 2.0 * (n * cout * cin * k * k * so * so) as f64;
        let mut line = format!("{cin:>4}x{side:<3} -> {cout:>4} {k}x{k}/{s}:");
        // One untimed round (pipeline compilation), then two timed.
        for round in 0..3 {
            for algo in [WeightGradAlgo::SplitK, WeightGradAlgo::Im2rowGemm] {
                let (t0, c0) = (Instant::now(), cpu_seconds());
                let mut pass = gpu.pass();
                let dw = conv
                    .record_backward_weight_with(&mut pass, &x, &dy, algo, &mut scratch)
                    .unwrap();
                pass.finish(&[&dw]).unwrap();
                let wall = t0.elapsed().as_secs_f64();
                if round > 0 {
                    line += &format!(
                        "  {algo:?} {wall:.3} s ({:.1} GFLOP/s, cpu {:.2} s)",
                        flop / wall / 1e9,
                        cpu_seconds() - c0
                    );
                }
            }
        }
        println!("{line}");
    }
}
