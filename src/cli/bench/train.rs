//! `dtp bench train`: training steps per second of the DTP ResNet-18 (the
//! step `dtp train` runs: forward in training mode, MSE, backward, Adam),
//! read against the adapter's attainable matmul rate measured in the same
//! run. `tools/bench_train.sh` puts PyTorch's CPU step beside it.
//! `--profile` times one step dispatch by dispatch, per layer and phase.

use serde::Serialize;

use super::attainable::{attainable, print_attainable};
use super::timing::{median, print_profile, timed, Runs};
use super::{emit, FrameSize};
use crate::engine::Gpu;
use crate::error::Result;
use crate::models::ResNet18;
use crate::ops::shape::ConvGeom;
use crate::ops::train::adam::AdamConfig;
use crate::ops::Backend;
use crate::tensor::Tensor;
use crate::train::{BnMode, StepConfig, Trainer};

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Batch sizes (repeatable).
    #[arg(long = "batch", default_values_t = [8],
          value_parser = crate::cli::bounded::range(1_usize, 1024_usize))]
    pub batches: Vec<usize>,
    /// Input size HEIGHTxWIDTH of the flow stacks.
    #[arg(long, default_value = "224x224")]
    pub size: FrameSize,
    /// Flows per stack (2m input channels).
    #[arg(long, default_value_t = 9, value_parser = crate::cli::bounded::range(1_usize, 9_usize))]
    pub m: usize,
    /// Which batch norms train.
    #[arg(long, value_enum, default_value = "partial")]
    pub bn: crate::cli::train::BnArg,
    /// Timed steps per row, after one untimed warm-up step (a step of 64
    /// stacks at 224x224 takes minutes on lavapipe: 1 is enough there).
    #[arg(long, default_value_t = 3, value_parser = crate::cli::bounded::range(1_usize, 10000_usize))]
    pub iters: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Also time one step of the first batch size dispatch by dispatch, to
    /// stderr: per layer its forward, input gradient and weight gradient,
    /// each with its kernels, seconds and GFLOP/s against the plain matmul.
    #[arg(long)]
    pub profile: bool,
}

#[derive(Serialize)]
struct Row {
    batch: usize,
    median_s: f64,
    samples_per_s: f64,
    gflops: f64,
    x_matmul: f64,
}

#[derive(Serialize)]
struct Report {
    adapter: String,
    bn: &'static str,
    size: [usize; 2],
    m: usize,
    /// FLOPs of one sample's step: 2 x multiply-adds of the forward pass,
    /// of every input gradient but conv1's (the network input needs none)
    /// and of every weight gradient; pools, norms and Adam are not counted.
    gflop_per_sample: f64,
    /// Bytes of the step's parameter state: weights, gradients and Adam's
    /// two moments, each read or written at least once per step.
    state_bytes: u64,
    /// The plain 8x8-tile matmul yardstick, and the fastest engine GEMM.
    matmul_gflops: f64,
    best_gemm_gflops: f64,
    rows: Vec<Row>,
}

/// Multiply-adds of one sample's training step at `h x w`.
pub fn step_macs(model: &ResNet18, h: usize, w: usize) -> u64 {
    let forward = model.macs(h, w);
    let ws = model.conv1.weight.shape();
    let conv1 = ConvGeom::new(
        [1, model.in_channels, h, w],
        [ws[0], ws[1], ws[2], ws[3]],
        (2, 2),
        (3, 3),
    )
    .map(|g| g.macs())
    .unwrap_or(0);
    3 * forward - conv1
}

pub fn run(args: TrainArgs, gpu: &Gpu) -> Result<()> {
    let bn = BnMode::from(args.bn);
    let model = ResNet18::random(2 * args.m, 42);
    let flop = 2.0 * step_macs(&model, args.size.h, args.size.w) as f64;
    let params: u64 = model
        .named_tensors()
        .iter()
        .map(|(_, t)| t.len() as u64 * 4)
        .sum();
    let att = attainable(gpu, 3)?;
    let mut rows = Vec::new();
    for &batch in &args.batches {
        let config = StepConfig {
            bn,
            adam: AdamConfig::default(),
            momentum: 0.1,
        };
        let mut trainer = Trainer::new(Backend::Gpu(gpu), &model, config)?;
        let x = Tensor::random(&[batch, 2 * args.m, args.size.h, args.size.w], 7, 0.0, 1.0);
        let t = Tensor::random(&[batch, 30], 8, -5.0, 5.0);
        let median_s = median(timed(Runs::exactly(1, args.iters), || {
            trainer.step(&x, &t).map(|_| ())
        })?);
        if args.profile && rows.is_empty() {
            let (_, times) = trainer.step_profiled(&x, &t)?;
            print_profile(
                times,
                x.shape(),
                flop * batch as f64,
                Some(att.matmul_gflops),
            );
        }
        let gflops = flop * batch as f64 / median_s / 1e9;
        rows.push(Row {
            batch,
            median_s,
            samples_per_s: batch as f64 / median_s,
            gflops,
            x_matmul: gflops / att.matmul_gflops,
        });
    }
    let report = Report {
        adapter: gpu.adapter_name(),
        bn: bn.name(),
        size: [args.size.h, args.size.w],
        m: args.m,
        gflop_per_sample: flop / 1e9,
        state_bytes: 4 * params,
        matmul_gflops: att.matmul_gflops,
        best_gemm_gflops: att.best_gflops,
        rows,
    };
    emit(args.json, &report, |report| {
        println!("adapter: {}", report.adapter);
        print_attainable(&att);
        println!(
        "training step, bn {}, 2m = {}, {}: {:.3} GFLOP per sample, {:.1} MiB of weights, gradients and moments",
        report.bn,
        2 * args.m,
        args.size,
        report.gflop_per_sample,
        report.state_bytes as f64 / (1 << 20) as f64
    );
        println!(
            "{:>6} {:>12} {:>10} {:>10} {:>14}",
            "batch", "median_s", "samples/s", "GFLOP/s", "x matmul"
        );
        for r in &report.rows {
            println!(
                "{:>6} {:>12.3} {:>10.3} {:>10.2} {:>13.2}x",
                r.batch, r.median_s, r.samples_per_s, r.gflops, r.x_matmul
            );
        }
    })
}
