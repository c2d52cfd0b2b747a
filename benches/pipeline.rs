//! Criterion bench of one forecasting step at 1280x720 after the flow:
//! `Forecaster::step` (crops into the ring, the batched ResNet-18, the CV
//! head, the read-back) for 1 and 5 pedestrians with full histories, from a
//! random flow already on the device. The flow methods have their own
//! benches; `dtp bench pipeline` times the whole frame.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use dtp::engine::{Gpu, GpuOptions};
use dtp::models::{DtpModel, ResNet18};
use dtp::pipeline::synthetic::synthetic_boxes;
use dtp::pipeline::{Forecaster, ForecasterConfig};
use dtp::Tensor;

fn bench(c: &mut Criterion) {
    let gpu = Gpu::new(&GpuOptions::default()).expect("an adapter");
    let model = ResNet18::random(18, 1);
    let flow = gpu
        .upload(&Tensor::random(&[2, 720, 1280], 2, -60.0, 60.0))
        .unwrap();
    let mut group = c.benchmark_group(format!("pipeline step on {}", gpu.info.name));
    group.sample_size(10);
    for n in [1usize, 5] {
        let config = ForecasterConfig {
            initial_rows: n,
            ..Default::default()
        };
        let dtp = DtpModel::paper(model.clone()).unwrap();
        let mut fc = Forecaster::new(&gpu, Some(&dtp), config).unwrap();
        // Ten steps give every pedestrian 10 centroids and 9 flows.
        for step in 0..10 {
            fc.step(step, (step > 0).then_some(&flow), &synthetic_boxes(n, step))
                .unwrap();
        }
        let mut step = 10;
        group.throughput(Throughput::Elements(n as u64));
        group.bench_function(format!("{n} pedestrians"), |b| {
            b.iter(|| {
                let out = fc
                    .step(step, Some(&flow), &synthetic_boxes(n, step))
                    .unwrap();
                assert!(out.iter().all(|f| f.dtp.is_some()));
                step += 1;
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
