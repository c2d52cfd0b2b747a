//! `dtp infer resnet18` against torchvision, using the tensors written by
//! `python3 tools/resnet18_reference.py` (skipped with a note when absent).

mod common;

use std::path::{Path, PathBuf};

use dtp::models::Weights;
use dtp::tensor::compare;

fn reference_dir() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/out/resnet18");
    if dir.join("expected.safetensors").exists() {
        Some(dir)
    } else {
        common::missing_fixture(&format!(
            "no PyTorch reference in {}; run `python3 tools/resnet18_reference.py`",
            dir.display()
        ));
        None
    }
}

fn infer(weights: &Path, input: &Path, backend: &str) -> Vec<f32> {
    let out = std::env::temp_dir().join(format!(
        "dtp-pt-{}-{}-{backend}.safetensors",
        std::process::id(),
        weights.file_stem().unwrap().to_string_lossy()
    ));
    let status = common::dtp_command()
        .args(["infer", "resnet18", "--backend", backend, "--weights"])
        .arg(weights)
        .arg("--input")
        .arg(input)
        .arg("--output")
        .arg(&out)
        .status()
        .expect("run dtp");
    assert!(
        status.success(),
        "dtp infer failed for {}",
        weights.display()
    );
    let w = Weights::open(&out).unwrap();
    w.tensor_any("output").unwrap().into_data()
}

fn expected(dir: &Path, name: &str) -> Vec<f32> {
    Weights::open(dir.join(name))
        .unwrap()
        .tensor_any("output")
        .unwrap()
        .into_data()
}

#[test]
fn matches_torchvision_every_prefix_dtype_and_backend() {
    let Some(dir) = reference_dir() else { return };
    let input = dir.join("input.safetensors");
    for (file, reference) in [
        ("weights.safetensors", "expected.safetensors"),
        ("weights_module_prefix.safetensors", "expected.safetensors"),
        ("weights_f16.safetensors", "expected_f16.safetensors"),
        (
            "weights_module_prefix_f16.safetensors",
            "expected_f16.safetensors",
        ),
    ] {
        let want = expected(&dir, reference);
        for (backend, tol) in [("cpu", 1e-4), ("gpu", 1e-3)] {
            let got = infer(&dir.join(file), &input, backend);
            let c = compare(&got, &want);
            eprintln!("{file} on {backend}: {c}");
            assert!(
                c.rel_l2 < tol,
                "{file} on {backend}: {c} (tolerance {tol:.0e})"
            );
        }
    }
}
