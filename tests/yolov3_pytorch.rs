//! `dtp convert darknet` + `dtp infer yolov3` against a PyTorch YOLOv3 built
//! from the cfg, using the files written by `python3 tools/yolov3_reference.py`
//! (skipped with a note when absent): random weights in a Darknet .weights
//! file, the input and the raw heads.

mod common;

use std::path::{Path, PathBuf};

use dtp::models::Weights;
use dtp::tensor::compare;

fn reference_dir() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/out/yolov3");
    if dir.join("expected.safetensors").exists() {
        Some(dir)
    } else {
        common::missing_fixture(&format!(
            "no PyTorch reference in {}; run `python3 tools/yolov3_reference.py`",
            dir.display()
        ));
        None
    }
}

#[test]
fn converted_darknet_weights_match_pytorch_heads() {
    let Some(dir) = reference_dir() else { return };
    let tmp = common::temp_dir("yolov3-pytorch", "out");
    let converted = tmp.join("yolov3.safetensors");
    common::dtp_ok(&[
        "convert".as_ref(),
        "darknet".as_ref(),
        "--weights".as_ref(),
        dir.join("yolov3.weights").as_os_str(),
        "-o".as_ref(),
        converted.as_os_str(),
    ]);
    // The conversion is the PyTorch state dict, name for name, bit for bit.
    let (ours, theirs) = (
        Weights::open(&converted).unwrap(),
        Weights::open(dir.join("state.safetensors")).unwrap(),
    );
    let mut names: Vec<&str> = theirs.keys().collect();
    names.sort();
    let mut our_names: Vec<&str> = ours.keys().collect();
    our_names.sort();
    assert_eq!(names, our_names);
    for n in names {
        assert_eq!(
            ours.tensor_any(n).unwrap(),
            theirs.tensor_any(n).unwrap(),
            "{n}"
        );
    }
    let expected = Weights::open(dir.join("expected.safetensors")).unwrap();
    for backend in ["gpu", "cpu"] {
        let out = tmp.join(format!("heads-{backend}.safetensors"));
        common::dtp_ok(&[
            "infer".as_ref(),
            "yolov3".as_ref(),
            "--backend".as_ref(),
            backend.as_ref(),
            "--weights".as_ref(),
            converted.as_os_str(),
            "--input".as_ref(),
            dir.join("input.safetensors").as_os_str(),
            "--output".as_ref(),
            out.as_os_str(),
        ]);
        let got = Weights::open(&out).unwrap();
        for head in ["head0", "head1", "head2"] {
            let (g, e) = (
                got.tensor_any(head).unwrap(),
                expected.tensor_any(head).unwrap(),
            );
            assert_eq!(g.shape(), e.shape(), "{head}");
            let c = compare(g.data(), e.data());
            eprintln!("{head} on {backend}: {c}");
            assert!(c.rel_l2 < 1e-3, "{head} on {backend}: {c}");
        }
    }
    std::fs::remove_dir_all(&tmp).unwrap();
}
