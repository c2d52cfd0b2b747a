//! The adapter's attainable rate, which every row is read against: the
//! engine's own GEMM kernels at a large size (`dtp bench matmul`).

use serde::Serialize;

use super::timing::{median_time, Runs};
use super::{emit, Common};
use crate::engine::Gpu;
use crate::error::Result;
use crate::ops::matmul::{macs, matmul_with, MatmulTile};
use crate::ops::{Activation, GpuConv2d};
use crate::Tensor;

#[derive(Serialize)]
pub struct Attainable {
    /// The fastest of the engine's GEMM kernels at this size.
    pub kernel: String,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub median_s: f64,
    pub gflops: f64,
    /// Every kernel tried, with its GFLOP/s.
    pub tried: Vec<(String, f64)>,
}

/// The attainable rate: the best GFLOP/s (2 FLOPs per multiply-add) among the
/// engine's GEMM kernels at m = n = k = 1020 (= 30 x 34, the 1x1
/// convolution's image): both matmul tiles, and the convolution kernel the
/// models use, as a 1x1 convolution (the same GEMM).
pub fn attainable(gpu: &Gpu, iters: usize) -> Result<Attainable> {
    let (m, n, k) = (1020, 1020, 1020);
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
        tried.push((format!("matmul {tile:?} tile"), t));
    }
    // B as a [1, k, 30, 34] image, A as 1020 1x1 filters.
    let x = gpu.upload(&Tensor::random(&[1, k, 30, 34], 3, -1.0, 1.0))?;
    let w = Tensor::random(&[m, k, 1, 1], 4, -1.0, 1.0);
    let conv = GpuConv2d::new(gpu, &w, None, (1, 1), (0, 0))?;
    let algo = conv.choose(&gpu.kernels, &x.shape)?;
    let t = median_time(Runs::row(iters), || {
        let mut pass = gpu.pass();
        let y = conv.record(&mut pass, &x, None, Activation::None, algo)?;
        pass.finish(&[&y]).map(|_| ())
    })?;
    tried.push((format!("conv2d 1x1 {algo:?}"), t));
    let (kernel, median_s) = tried
        .iter()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .cloned()
        .expect("three kernels were timed");
    Ok(Attainable {
        kernel,
        m,
        n,
        k,
        median_s,
        gflops: flop / median_s / 1e9,
        tried: tried
            .into_iter()
            .map(|(name, t)| (name, flop / t / 1e9))
            .collect(),
    })
}

pub fn print_attainable(att: &Attainable) {
    let tried: Vec<String> = att
        .tried
        .iter()
        .map(|(k, g)| format!("{k} {g:.1}"))
        .collect();
    println!(
        "attainable: {:.1} GFLOP/s ({}, {}x{}x{}; tried: {})",
        att.gflops,
        att.kernel,
        att.m,
        att.k,
        att.n,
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
