//! Criterion benchmark of the FlowNet2-CSS forward pass (random weights) on
//! the default adapter. Sizes (HEIGHTxWIDTH, comma-separated) from
//! `DTP_BENCH_FLOW_SIZES`, default 128x192 so that it finishes on lavapipe;
//! `dtp bench flownet2css` prints the full table with memory and GFLOP/s.

use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use dtp::engine::{Gpu, GpuOptions};
use dtp::models::GpuFlowNet2Css;
use dtp::Tensor;

fn sizes() -> Vec<(usize, usize)> {
    let spec = std::env::var("DTP_BENCH_FLOW_SIZES").unwrap_or_else(|_| "128x192".into());
    spec.split(',')
        .map(|s| {
            let (h, w) = s.trim().split_once('x').expect("sizes are HEIGHTxWIDTH");
            (h.parse().expect("height"), w.parse().expect("width"))
        })
        .collect()
}

fn flownet2css(c: &mut Criterion) {
    let gpu = Gpu::new(&GpuOptions::default()).expect("a wgpu adapter");
    let model = GpuFlowNet2Css::random(&gpu, 42).expect("random weights upload");
    let mut group = c.benchmark_group("flownet2css");
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(30));
    for (h, w) in sizes() {
        let x = Tensor::random(&[1, 3, 2, h, w], 9, 0.0, 255.0);
        group.bench_function(format!("{h}x{w}"), |b| {
            b.iter(|| model.forward(&gpu, &x).expect("forward"))
        });
    }
    group.finish();
}

criterion_group!(benches, flownet2css);
criterion_main!(benches);
