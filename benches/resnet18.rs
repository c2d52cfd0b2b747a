//! Criterion bench of the DTP ResNet-18 forward pass (upload, one submission,
//! read-back) on the default adapter, plus the engine's matmul.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use dtp::engine::{Gpu, GpuOptions};
use dtp::models::{GpuResNet18, ResNet18};
use dtp::ops::nn::matmul::{matmul, transpose};
use dtp::Tensor;

fn bench(c: &mut Criterion) {
    let gpu = Gpu::new(&GpuOptions::default()).expect("an adapter");
    let model = ResNet18::random(18, 1);
    let net = GpuResNet18::new(&gpu, &model).unwrap();
    let mut group = c.benchmark_group(format!("resnet18 on {}", gpu.info.name));
    group.sample_size(10);
    for batch in [1usize, 8] {
        let x = Tensor::random(&[batch, 18, 224, 224], 2, 0.0, 1.0);
        group.throughput(Throughput::Elements(batch as u64));
        group.bench_function(format!("batch {batch}"), |b| {
            b.iter(|| net.forward(&gpu, &x).unwrap())
        });
    }
    let n = 512;
    let at = gpu
        .upload(&transpose(&Tensor::random(&[n, n], 3, -1.0, 1.0)).unwrap())
        .unwrap();
    let bm = gpu.upload(&Tensor::random(&[n, n], 4, -1.0, 1.0)).unwrap();
    group.bench_function(format!("matmul {n}^3"), |b| {
        b.iter(|| {
            let mut pass = gpu.pass();
            let c = matmul(&mut pass, &at, &bm).unwrap();
            pass.finish(&[&c]).unwrap()
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
