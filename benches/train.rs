//! Criterion bench of one DTP ResNet-18 training step (upload, forward in
//! training mode, MSE, backward, Adam in one submission, loss read back) on
//! the default adapter, partial batch norm. `dtp bench train` times the
//! paper's sizes (224x224, batch 64) and prints FLOP rates.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use dtp::engine::{Gpu, GpuOptions};
use dtp::models::ResNet18;
use dtp::ops::Backend;
use dtp::train::{StepConfig, Trainer};
use dtp::Tensor;

fn bench(c: &mut Criterion) {
    let gpu = Gpu::new(&GpuOptions::default()).expect("an adapter");
    let model = ResNet18::random(18, 1);
    let mut group = c.benchmark_group(format!("train step on {}", gpu.info.name));
    group.sample_size(10);
    for (batch, side) in [(4usize, 64usize), (2, 112)] {
        let mut trainer = Trainer::new(Backend::Gpu(&gpu), &model, StepConfig::default()).unwrap();
        let x = Tensor::random(&[batch, 18, side, side], 2, 0.0, 1.0);
        let t = Tensor::random(&[batch, 30], 3, -5.0, 5.0);
        group.throughput(Throughput::Elements(batch as u64));
        group.bench_function(format!("batch {batch} at {side}x{side}"), |b| {
            b.iter(|| trainer.step(&x, &t).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
