//! `dtp infer flownet2css` (and the library) against the plain-PyTorch FlowNet2-CSS of
//! tools/flownet2css_reference.py with the same random weights. Runs when
//! the fixtures exist (`python3 tools/flownet2css_reference.py` writes them
//! to tools/out/flownet2css/); otherwise prints how to make them.

mod common;

use std::path::{Path, PathBuf};

use dtp::models::weights::Weights;
use dtp::models::GpuFlowNet2Css;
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
        common::missing_fixture(&format!(
            "no PyTorch fixtures in {} (run `python3 tools/flownet2css_reference.py`)",
            dir.display()
        ));
        return;
    }
    let mut cases: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("expected.safetensors").exists())
        .collect();
    // 128x192 (through `dtp infer`) first, then 192x256, then the resized 120x200.
    cases.sort_by_key(|p| {
        let n = p.file_name().unwrap().to_string_lossy().into_owned();
        (n != "128x192", n != "192x256", n)
    });
    assert!(
        !cases.is_empty(),
        "{} has weights but no cases",
        dir.display()
    );
    let out_dir = common::temp_dir("flownet2css-pytorch", "out");
    // The first case through the command line; the others in process, so
    // the 466 MB of weights are read twice, not once per case.
    let mut model = None;
    for (i, case) in cases.iter().enumerate() {
        let name = case.file_name().unwrap().to_string_lossy().into_owned();
        let input = case.join("input.safetensors");
        let got = if i == 0 {
            let out = out_dir.join(format!("{name}.safetensors"));
            let run = common::dtp_command()
                .args(["infer", "flownet2css", "--weights"])
                .arg(&weights)
                .arg("--input")
                .arg(&input)
                .arg("--output")
                .arg(&out)
                .output()
                .unwrap();
            assert!(
                run.status.success(),
                "{name}: {}",
                String::from_utf8_lossy(&run.stderr)
            );
            tensor(&out, "output")
        } else {
            let gpu = common::gpu();
            let m = model.get_or_insert_with(|| GpuFlowNet2Css::load(gpu, &weights).unwrap());
            m.forward(gpu, &tensor(&input, "input")).unwrap()
        };
        let expect = tensor(&case.join("expected.safetensors"), "output");
        assert_eq!(got.shape(), expect.shape(), "{name}");
        let c = compare(got.data(), expect.data());
        let how = if i == 0 { "dtp infer" } else { "library" };
        eprintln!("{name}: {how} (gpu) vs PyTorch: {c}");
        assert!(c.rel_l2 < 1e-3, "{name}: {c}");
    }
}
