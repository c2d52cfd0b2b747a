//! `dtp bench flownet2css`: FlowNet2-CSS on one frame pair per size.

use serde::Serialize;

use super::attainable::{attainable, print_attainable};
use super::timing::{median_time, print_profile, Runs};
use super::{emit, Common, FrameSize};
use crate::engine::Gpu;
use crate::error::Result;
use crate::models::flownet2css::{macs, run_size, GpuFlowNet2Css};
use crate::ops::KernelPolicy;
use crate::Tensor;

#[derive(clap::Args, Debug)]
pub struct FlowArgs {
    /// Frame sizes as HEIGHTxWIDTH (repeatable); each runs at the nearest
    /// multiples of 64.
    #[arg(long = "size", default_values_t = [FrameSize { h: 384, w: 512 }])]
    pub sizes: Vec<FrameSize>,
    /// Weights to use; random weights without it (speed does not depend on them).
    #[arg(long)]
    pub weights: Option<std::path::PathBuf>,
    /// Also time every layer on its own (one submission each) at each size.
    #[arg(long)]
    pub profile: bool,
    #[command(flatten)]
    pub common: Common,
}

#[derive(Serialize)]
struct Row {
    /// HEIGHTxWIDTH of the frames.
    size: String,
    /// HEIGHTxWIDTH the network ran at.
    run_size: String,
    median_s: f64,
    /// 2 FLOPs per multiply-add of the convolutions, deconvolutions and
    /// the correlation.
    gflop: f64,
    gflops: f64,
    /// The engine's peak device memory during a run, weights included.
    peak_bytes: u64,
}

#[derive(Serialize)]
struct Report {
    model: &'static str,
    adapter: String,
    conv_kernel: String,
    parameters: usize,
    weight_bytes: u64,
    rows: Vec<Row>,
}

pub fn run(args: FlowArgs, gpu: &Gpu) -> Result<()> {
    let model = match &args.weights {
        Some(p) => GpuFlowNet2Css::load(gpu, p)?,
        None => GpuFlowNet2Css::random(gpu, 42)?,
    };
    let yardstick = match args.profile {
        true => Some(attainable(gpu, 3)?),
        false => None,
    };
    if let Some(a) = &yardstick {
        print_attainable(a);
    }
    let mut rows = Vec::new();
    for size in &args.sizes {
        let (h64, w64) = run_size(size.h, size.w);
        let flop = 2.0 * macs(1, h64, w64)? as f64;
        let x = Tensor::random(&[1, 3, 2, size.h, size.w], 9, 0.0, 255.0);
        model.prepare(gpu, x.shape())?;
        let mut peak = 0;
        let median_s = median_time(Runs::row(args.common.iters), || {
            let (_, mem) = model.forward_with_memory(gpu, &x)?;
            peak = peak.max(mem.peak_bytes);
            Ok(())
        })?;
        if args.profile {
            let times = model.forward_profiled(gpu, &x)?.1;
            print_profile(
                times,
                x.shape(),
                flop,
                yardstick.as_ref().map(|a| a.matmul_gflops),
            );
        }
        rows.push(Row {
            size: size.to_string(),
            run_size: format!("{h64}x{w64}"),
            median_s,
            gflop: flop / 1e9,
            gflops: flop / median_s / 1e9,
            peak_bytes: peak,
        });
    }
    let policy = KernelPolicy::for_gpu(gpu)?;
    let report = Report {
        model: "flownet2css",
        adapter: gpu.adapter_name(),
        conv_kernel: format!("{}; deconv {:?}", policy.summary(), policy.deconv()),
        parameters: model.parameters(),
        weight_bytes: model.weight_bytes(),
        rows,
    };
    emit(args.common.json, &report, |report| {
        println!("adapter: {}", report.adapter);
        println!(
            "flownet2css: {} parameters, {:.1} MiB of weights on the device, conv kernel {}",
            report.parameters,
            report.weight_bytes as f64 / (1 << 20) as f64,
            report.conv_kernel
        );
        println!(
            "{:>10} {:>10} {:>10} {:>10} {:>10} {:>12}",
            "size", "run at", "median_s", "GFLOP", "GFLOP/s", "peak MiB"
        );
        for r in &report.rows {
            println!(
                "{:>10} {:>10} {:>10.3} {:>10.1} {:>10.2} {:>12.1}",
                r.size,
                r.run_size,
                r.median_s,
                r.gflop,
                r.gflops,
                r.peak_bytes as f64 / (1 << 20) as f64
            );
        }
    })
}
