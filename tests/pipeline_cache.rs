//! The driver's pipeline cache on disk (src/engine/pipeline_cache.rs): a
//! model's compile writes it, a new device reads it and computes the same,
//! a damaged file is replaced rather than handed to the driver, and
//! `DTP_PIPELINE_CACHE=off` writes nothing. One test: it sets the process's
//! environment, which tests running in parallel threads would race on.

mod common;

use std::path::Path;

use common::{assert_close, seed, temp_dir};
use dtp::engine::{Gpu, GpuOptions};
use dtp::ops::conv::conv2d::conv2d_ref;
use dtp::ops::{Activation, ConvAlgo, GpuConv2d};
use dtp::Tensor;

/// A 1x1 GEMM convolution (one of the slow compiles) compiled on a new
/// device, then run; its result against the CPU reference.
fn compile_and_run(x: &Tensor, w: &Tensor) {
    let gpu = Gpu::new(&GpuOptions {
        poison: true,
        ..Default::default()
    })
    .unwrap();
    let conv = GpuConv2d::new(&gpu, w, None, (1, 1), (0, 0)).unwrap();
    let gx = gpu.upload(x).unwrap();
    let mut pass = gpu.pass();
    let y = conv
        .record(&mut pass, &gx, None, Activation::Relu, ConvAlgo::Gemm1x1)
        .unwrap();
    pass.compile().unwrap();
    let got = pass.finish(&[&y]).unwrap().remove(0);
    let want = conv2d_ref(x, w, None, (1, 1), (0, 0)).unwrap();
    let want: Vec<f32> = want.data().iter().map(|v| v.max(0.0)).collect();
    assert_close("conv through the cached pipeline", got.data(), &want, 1e-4);
}

/// The one cache file in `dir`.
fn cache_file(dir: &Path) -> std::path::PathBuf {
    let files: Vec<_> = std::fs::read_dir(dir)
        .map(|d| d.map(|e| e.unwrap().path()).collect())
        .unwrap_or_default();
    assert_eq!(
        files.len(),
        1,
        "cache files in {}: {files:?}",
        dir.display()
    );
    files[0].clone()
}

#[test]
fn pipeline_cache_is_written_read_and_checked() {
    let gpu = Gpu::new(&GpuOptions::default()).unwrap();
    if !gpu
        .device
        .features()
        .contains(wgpu::Features::PIPELINE_CACHE)
    {
        eprintln!(
            "SKIP: {} has no pipeline cache (only Vulkan has one in wgpu)",
            gpu.adapter_name()
        );
        return;
    }
    drop(gpu);
    let s = seed(1);
    let x = Tensor::random(&[2, 7, 4, 5], s, -1.0, 1.0);
    let w = Tensor::random(&[33, 7, 1, 1], s + 1, -1.0, 1.0);
    let dir = temp_dir("pipeline_cache", "on").join("pipelines");
    std::env::set_var("DTP_PIPELINE_CACHE", &dir);

    // The first device writes the file once the compile is done.
    compile_and_run(&x, &w);
    let file = cache_file(&dir);
    let first = std::fs::read(&file).unwrap();
    assert!(first.len() > 8, "{}: {} bytes", file.display(), first.len());
    // A second device reads it and computes the same.
    compile_and_run(&x, &w);
    assert_eq!(cache_file(&dir), file);

    // A damaged file: dropped, not handed to the driver; the run is
    // unchanged and writes a valid file again.
    let mut damaged = std::fs::read(&file).unwrap();
    let last = damaged.len() - 1;
    damaged[last] ^= 0x5a;
    std::fs::write(&file, &damaged).unwrap();
    compile_and_run(&x, &w);
    let rewritten = std::fs::read(&file).unwrap();
    assert_ne!(rewritten, damaged, "the damaged file was kept");
    assert!(rewritten.len() > 8);

    // Off: nothing written, not even under the default folder (Mesa's own
    // shader cache may appear beside it).
    let home = temp_dir("pipeline_cache", "off");
    std::env::set_var("DTP_PIPELINE_CACHE", "off");
    std::env::set_var("XDG_CACHE_HOME", &home);
    compile_and_run(&x, &w);
    assert!(
        !home.join("dtp").exists(),
        "DTP_PIPELINE_CACHE=off wrote under {}",
        home.display()
    );
    // Unset, it goes under XDG_CACHE_HOME.
    std::env::remove_var("DTP_PIPELINE_CACHE");
    compile_and_run(&x, &w);
    cache_file(&home.join("dtp").join("pipelines"));
}
