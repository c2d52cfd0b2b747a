//! `dtp bench resnet18`: the DTP ResNet-18's forward pass per batch size.

use serde::Serialize;

use super::attainable::{attainable, print_attainable};
use super::timing::{median_time, print_profile, Runs};
use super::{emit, Common};
use crate::engine::Gpu;
use crate::error::Result;
use crate::models::{GpuResNet18, ResNet18};
use crate::ops::KernelPolicy;
use crate::Tensor;

#[derive(clap::Args, Debug)]
pub struct ResnetArgs {
    /// Batch sizes (repeatable).
    #[arg(long = "batch", default_values_t = [1, 8, 32],
          value_parser = crate::cli::bounded::range(1_usize, 1024_usize))]
    pub batches: Vec<usize>,
    /// Also time every layer on its own (one submission each) at each batch.
    #[arg(long)]
    pub profile: bool,
    /// Weights to use; random weights without it (speed does not depend on them).
    #[arg(long)]
    pub weights: Option<std::path::PathBuf>,
    #[command(flatten)]
    pub common: Common,
}

#[derive(Serialize)]
struct Row {
    batch: usize,
    median_s: f64,
    gflops: f64,
    /// GFLOP/s over the plain matmul yardstick's.
    x_matmul: f64,
    /// Bytes of weights read plus input uploaded and output read back per run.
    bytes: u64,
}

#[derive(Serialize)]
struct Report {
    model: &'static str,
    adapter: String,
    conv_kernel: String,
    gflop_per_stack: f64,
    /// The plain 8x8-tile matmul yardstick, and the fastest engine GEMM.
    matmul_gflops: f64,
    best_gemm_gflops: f64,
    rows: Vec<Row>,
}

pub fn run(args: ResnetArgs, gpu: &Gpu) -> Result<()> {
    let model = match &args.weights {
        Some(p) => ResNet18::load(p)?,
        None => ResNet18::random(18, 42),
    };
    let g = GpuResNet18::new(gpu, &model)?;
    let flop = 2.0 * model.macs(224, 224) as f64;
    let weight_bytes: u64 = model
        .named_tensors()
        .iter()
        .map(|(_, t)| t.len() as u64 * 4)
        .sum();
    let att = attainable(gpu, args.common.iters)?;
    let mut rows = Vec::new();
    for &batch in &args.batches {
        let x = Tensor::random(&[batch, model.in_channels, 224, 224], 7, 0.0, 1.0);
        g.prepare(gpu, x.shape())?;
        let median_s = median_time(Runs::row(args.common.iters), || {
            g.forward(gpu, &x).map(|_| ())
        })?;
        let gflops = flop * batch as f64 / median_s / 1e9;
        rows.push(Row {
            batch,
            median_s,
            gflops,
            x_matmul: gflops / att.matmul_gflops,
            bytes: weight_bytes + (x.len() as u64 + 30 * batch as u64) * 4,
        });
        if args.profile {
            let times = g.forward_profiled(gpu, &x)?.1;
            print_profile(
                times,
                x.shape(),
                flop * batch as f64,
                Some(att.matmul_gflops),
            );
        }
    }
    let report = Report {
        model: "resnet18",
        adapter: gpu.adapter_name(),
        conv_kernel: KernelPolicy::for_gpu(gpu)?.summary(),
        gflop_per_stack: flop / 1e9,
        matmul_gflops: att.matmul_gflops,
        best_gemm_gflops: att.best_gflops,
        rows,
    };
    emit(args.common.json, &report, |report| {
        println!("adapter: {}", report.adapter);
        println!("conv kernel: {}", report.conv_kernel);
        print_attainable(&att);
        println!(
            "resnet18 (2m = {}, 224x224): {:.3} GFLOP per stack",
            model.in_channels, report.gflop_per_stack
        );
        println!(
            "{:>6} {:>12} {:>10} {:>14} {:>12}",
            "batch", "median_s", "GFLOP/s", "x matmul", "stacks/s"
        );
        for r in &report.rows {
            println!(
                "{:>6} {:>12.4} {:>10.2} {:>13.2}x {:>12.1}",
                r.batch,
                r.median_s,
                r.gflops,
                r.x_matmul,
                r.batch as f64 / r.median_s
            );
        }
    })
}
