//! The adapter's yardstick, which every row is read against: the plain
//! 8x8-tile matmul at 1024^3, beside the engine's fastest GEMM kernel at
//! that size (`dtp bench matmul`).

use serde::Serialize;

use super::timing::{median_time, Runs};
use super::{emit, Common};
use crate::engine::Gpu;
use crate::error::Result;
use crate::ops::nn::matmul::{macs, matmul_with, MatmulTile};
use crate::ops::{Activation, GpuConv2d, KernelPolicy};
use crate::Tensor;

#[derive(Serialize)]
pub struct Attainable {
    /// The yardstick every network is read against: the plain 8x8-tile
    /// matmul (`MatmulTile::Large`), in GFLOP/s.
    pub matmul_gflops: f64,
    /// The fastest of the engine's GEMM kernels at this size, and its rate.
    pub best_kernel: String,
    pub best_gflops: f64,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    /// Every kernel tried, with its GFLOP/s.
    pub tried: Vec<(String, f64)>,
}

/// The rates (2 FLOPs per multiply-add) of the engine's GEMM kernels at
/// m = n = k = 1024: both matmul tiles, and the kernel the models would run
/// on a 1x1 convolution of a [1, 1024, 32, 32] image by 1024 filters (the
/// same GEMM). The plain 8x8 tile is the yardstick; the 1x1 GEMM kernel
/// beats it on CPU adapters, and is printed beside it.
pub fn attainable(gpu: &Gpu, iters: usize) -> Result<Attainable> {
    let (m, n, k) = (1024, 1024, 1024);
    let flop = 2.0 * macs(m, k, n) as f64;
    let at = gpu.upload(&Tensor::random(&[k, m], 1, -1.0, 1.0))?;
    let b = gpu.upload(&Tensor::random(&[k, n], 2, -1.0, 1.0))?;
    let mut tried = Vec::new();
    for tile in [MatmulTile::Large, MatmulTile::Small] {
        let t = median_time(Runs::row(iters), || {
            let mut pass = gpu.pass();
            let c = matmul_with(&mut pass, &at, &b, tile)?;
            pass.finish(&[&c]).map(|_| ())
        })?;
        tried.push((format!("matmul {tile:?} tile"), flop / t / 1e9));
    }
    let x = gpu.upload(&Tensor::random(&[1, k, 32, 32], 3, -1.0, 1.0))?;
    let w = Tensor::random(&[m, k, 1, 1], 4, -1.0, 1.0);
    let conv = GpuConv2d::new(gpu, &w, None, (1, 1), (0, 0))?;
    let algo = conv.choose(&KernelPolicy::for_gpu(gpu)?, &x.shape)?;
    let t = median_time(Runs::row(iters), || {
        let mut pass = gpu.pass();
        let y = conv.record(&mut pass, &x, None, Activation::None, algo)?;
        pass.finish(&[&y]).map(|_| ())
    })?;
    tried.push((format!("conv2d 1x1 {algo:?}"), flop / t / 1e9));
    let (best_kernel, best_gflops) = tried
        .iter()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .cloned()
        .expect("three kernels were timed");
    Ok(Attainable {
        matmul_gflops: tried[0].1,
        best_kernel,
        best_gflops,
        m,
        n,
        k,
        tried,
    })
}

pub fn print_attainable(att: &Attainable) {
    let tried: Vec<String> = att
        .tried
        .iter()
        .map(|(k, g)| format!("{k} {g:.1}"))
        .collect();
    println!(
        "yardstick: the plain 8x8-tile matmul at {}x{}x{}: {:.1} GFLOP/s; fastest engine GEMM {} {:.1} ({:.2}x; tried: {})",
        att.m,
        att.k,
        att.n,
        att.matmul_gflops,
        att.best_kernel,
        att.best_gflops,
        att.best_gflops / att.matmul_gflops,
        tried.join(", ")
    );
}

/// `dtp bench matmul`.
pub fn run(args: Common, gpu: &Gpu) -> Result<()> {
    let att = attainable(gpu, args.iters)?;
    emit(args.json, &att, |att| {
        println!("adapter: {}", gpu.adapter_name());
        print_attainable(att);
    })
}
