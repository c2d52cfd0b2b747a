//! The compile cost of one convolution kernel on drivers that compile at a
//! pipeline's first launch (lavapipe): the first and second launch of the
//! kernel on a few layer shapes. Run it with the driver's shader cache off:
//! `MESA_SHADER_CACHE_DISABLE=true DTP_PIPELINE_CACHE=off cargo run
//! --release --example first_launch [gemm1x1|wide|deep]`. The first launch
//! of the first shape pays the compile; the other shapes show that the
//! driver compiles once per kernel, not per layer shape.
use std::time::Instant;

use dtp::engine::{Gpu, GpuOptions};
use dtp::ops::{Activation, ConvAlgo, GpuConv2d};
use dtp::tensor::Tensor;

fn main() {
    let gpu = Gpu::new(&GpuOptions::default()).unwrap();
    let algo = match std::env::args().nth(1).as_deref() {
        None | Some("gemm1x1") => ConvAlgo::Gemm1x1,
        Some("wide") => ConvAlgo::BlockedWide,
        Some("deep") => ConvAlgo::BlockedDeep,
        Some(other) => panic!("no kernel {other:?}: gemm1x1, wide or deep"),
    };
    let k: usize = if algo == ConvAlgo::Gemm1x1 { 1 } else { 3 };
    println!("{} on {}", algo.kernel().entry, gpu.adapter_name());
    for (cin, cout, hw) in [(64usize, 128usize, 32usize), (96, 64, 32), (64, 128, 16)] {
        let w = Tensor::new(vec![cout, cin, k, k], vec![0.01; cout * cin * k * k]).unwrap();
        let conv = GpuConv2d::new(&gpu, &w, None, (1, 1), (k / 2, k / 2)).unwrap();
        let x = Tensor::new(vec![1, cin, hw, hw], vec![1.0; cin * hw * hw]).unwrap();
        let x = gpu.upload(&x).unwrap();
        for launch in ["first", "second"] {
            let t = Instant::now();
            let mut pass = gpu.pass();
            let y = conv
                .record(&mut pass, &x, None, Activation::None, algo)
                .unwrap();
            pass.finish(&[&y]).unwrap();
            println!(
                "{cin} -> {cout} channels, {hw}x{hw}: {launch} launch {:.2} s",
                t.elapsed().as_secs_f64()
            );
        }
    }
}
