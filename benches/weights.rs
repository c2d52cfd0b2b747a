//! Loading a 167 MB checkpoint (torchvision's Faster R-CNN, the fixture of
//! tools/pth_reference.py): the safetensors file against the same weights
//! as torch.save wrote them in both formats. Each iteration reads the file
//! and converts every tensor to f32, as a model load does before upload.
//! Skipped with a note when the fixtures are absent. `cargo bench --bench weights`.

use std::path::Path;
use std::time::Duration;

use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};
use dtp::models::weights::Weights;

fn load_all(path: &Path) -> usize {
    let w = Weights::open(path).unwrap();
    let names: Vec<String> = w.keys().map(String::from).collect();
    names
        .iter()
        .map(|n| w.tensor_any(n).unwrap().data().len())
        .sum()
}

fn bench(c: &mut Criterion) {
    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/out");
    let files = [
        ("safetensors", out.join("fasterrcnn/weights.safetensors")),
        ("pth_zip", out.join("pth/fasterrcnn_zip.pth")),
        ("pth_legacy", out.join("pth/fasterrcnn_legacy.pth")),
    ];
    if let Some((_, f)) = files.iter().find(|(_, f)| !f.exists()) {
        eprintln!(
            "note: {} is absent (make reference-fixtures); nothing to bench",
            f.display()
        );
        return;
    }
    let mut g = c.benchmark_group("weights_load");
    g.sample_size(10).measurement_time(Duration::from_secs(10));
    for (name, path) in &files {
        g.throughput(Throughput::Bytes(std::fs::metadata(path).unwrap().len()));
        g.bench_function(*name, |b| b.iter(|| load_all(black_box(path))));
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
