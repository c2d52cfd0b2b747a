//! `dtp infer flownet2css` against the plain-PyTorch FlowNet2-CSS of
//! tools/flownet2css_reference.py with the same random weights. Runs when
//! the fixtures exist (`python3 tools/flownet2css_reference.py` writes them
//! to tools/out/flownet2css/); otherwise prints how to make them.

use std::path::{Path, PathBuf};

use dtp::models::weights::Weights;
use dtp::tensor::compare;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/out/flownet2css")
}

fn tensor(path: &Path, name: &str) -> dtp::Tensor {
    Weights::open(path).unwrap().tensor_any(name).unwrap()
}

#[test]
fn infer_matches_pytorch() {
    let dir = fixtures();
    let weights = dir.join("weights.safetensors");
    if !weights.exists() {
        eprintln!(
            "skipped: no PyTorch fixtures in {} (run `python3 tools/flownet2css_reference.py`)",
            dir.display()
        );
        return;
    }
    let mut cases: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("expected.safetensors").exists())
        .collect();
    cases.sort();
    assert!(
        !cases.is_empty(),
        "{} has weights but no cases",
        dir.display()
    );
    let out_dir = std::env::temp_dir().join(format!("dtp-flownet-pt-{}", std::process::id()));
    std::fs::create_dir_all(&out_dir).unwrap();
    for case in cases {
        let name = case.file_name().unwrap().to_string_lossy().into_owned();
        let out = out_dir.join(format!("{name}.safetensors"));
        let run = std::process::Command::new(env!("CARGO_BIN_EXE_dtp"))
            .args(["infer", "flownet2css", "--weights"])
            .arg(&weights)
            .arg("--input")
            .arg(case.join("input.safetensors"))
            .arg("--output")
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&run.stderr)
        );
        let got = tensor(&out, "output");
        let expect = tensor(&case.join("expected.safetensors"), "output");
        assert_eq!(got.shape(), expect.shape(), "{name}");
        let c = compare(got.data(), expect.data());
        eprintln!("{name}: dtp infer (gpu) vs PyTorch: {c}");
        assert!(c.rel_l2 < 1e-3, "{name}: {c}");
    }
}
