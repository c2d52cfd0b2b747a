//! Parsing the JAAD annotations and building the samples, on the real
//! training annotations in ../shared/data/jaad/annotations (skipped with a
//! note when absent). `cargo bench --bench jaad`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};
use dtp::data::jaad::{jaad_samples, parse_jaad, read_jaad_dir, JaadParams};
use dtp::trajectory::{
    constant_acceleration, constant_velocity, CaParams, CvParams, MetricsAccumulator,
};

fn annotations() -> Option<PathBuf> {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/jaad/annotations");
    d.is_dir().then_some(d)
}

fn bench(c: &mut Criterion) {
    let Some(dir) = annotations() else {
        eprintln!("note: ../shared/data/jaad/annotations is absent; nothing to bench");
        return;
    };
    let bytes: u64 = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok()?.metadata().ok())
        .map(|m| m.len())
        .sum();
    let mut g = c.benchmark_group("jaad");
    g.sample_size(10).measurement_time(Duration::from_secs(10));

    // The whole directory, all cores: read, parse, build tracks.
    g.throughput(Throughput::Bytes(bytes));
    g.bench_function("read_dir", |b| {
        b.iter(|| read_jaad_dir(black_box(&dir)).unwrap())
    });

    // One file from memory on one core: the parser alone.
    let one = dir.join("video_0001.xml");
    let text = std::fs::read_to_string(&one).unwrap();
    g.throughput(Throughput::Bytes(text.len() as u64));
    g.bench_function("parse_one_file", |b| {
        b.iter(|| parse_jaad(black_box(&text), &one).unwrap())
    });

    // The protocol on the parsed videos, then both baselines' metrics.
    let videos = read_jaad_dir(&dir).unwrap().videos;
    let params = JaadParams::default();
    let samples = jaad_samples(&videos, &params).unwrap();
    g.throughput(Throughput::Elements(samples.len() as u64));
    g.bench_function("build_samples", |b| {
        b.iter(|| jaad_samples(black_box(&videos), &params).unwrap())
    });
    g.bench_function("cv_ca_metrics", |b| {
        b.iter(|| {
            let (mut cv, mut ca) = (MetricsAccumulator::new(), MetricsAccumulator::new());
            for s in black_box(&samples) {
                cv.add(&constant_velocity(&s.past, &CvParams::default()), &s.future);
                ca.add(
                    &constant_acceleration(&s.past, &CaParams::default()),
                    &s.future,
                );
            }
            (cv.finish(), ca.finish())
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
