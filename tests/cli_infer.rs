//! `dtp infer` on bad inputs: one clear message naming file and tensor, exit code 1.

mod common;

use std::path::PathBuf;

use dtp::models::weights::{save, SaveDtype};
use dtp::models::ResNet18;
use dtp::Tensor;

fn dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("dtp-cli-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(weights: &PathBuf, input: &PathBuf) -> (bool, String) {
    let out = common::dtp_command()
        .args(["infer", "resnet18", "--backend", "cpu", "--weights"])
        .arg(weights)
        .arg("--input")
        .arg(input)
        .arg("--output")
        .arg(dir().join("out.safetensors"))
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn weights() -> PathBuf {
    let p = dir().join("w.safetensors");
    if !p.exists() {
        ResNet18::random(4, 1).save(&p, "", SaveDtype::F16).unwrap();
    }
    p
}

#[test]
fn good_input_runs_and_writes_output() {
    let input = dir().join("good.safetensors");
    save(
        &input,
        &[(
            "input".into(),
            &Tensor::random(&[2, 4, 20, 24], 1, 0.0, 1.0),
        )],
        SaveDtype::F32,
    )
    .unwrap();
    let (ok, err) = run(&weights(), &input);
    assert!(ok, "{err}");
    let out = dtp::models::Weights::open(dir().join("out.safetensors")).unwrap();
    assert_eq!(out.shape("output").unwrap(), [2, 30]);
}

#[test]
fn input_tensor_missing() {
    let input = dir().join("noinput.safetensors");
    save(
        &input,
        &[("x".into(), &Tensor::zeros(&[1, 4, 8, 8]))],
        SaveDtype::F32,
    )
    .unwrap();
    let (ok, err) = run(&weights(), &input);
    assert!(!ok);
    assert!(
        err.contains("noinput.safetensors") && err.contains("`input`") && err.contains("missing"),
        "{err}"
    );
}

#[test]
fn input_wrong_channels() {
    let input = dir().join("wrongc.safetensors");
    save(
        &input,
        &[("input".into(), &Tensor::zeros(&[1, 18, 8, 8]))],
        SaveDtype::F32,
    )
    .unwrap();
    let (ok, err) = run(&weights(), &input);
    assert!(!ok);
    assert!(
        err.contains("wrongc.safetensors") && err.contains("[N, 4, H, W]"),
        "{err}"
    );
}

#[test]
fn input_with_nan() {
    let input = dir().join("nan.safetensors");
    let mut t = Tensor::zeros(&[1, 4, 8, 8]);
    t.data_mut()[70] = f32::NAN;
    save(&input, &[("input".into(), &t)], SaveDtype::F32).unwrap();
    let (ok, err) = run(&weights(), &input);
    assert!(!ok);
    assert!(
        err.contains("nan.safetensors")
            && err.contains("non-finite")
            && err.contains("[0, 1, 0, 6]"),
        "{err}"
    );
}

#[test]
fn input_not_safetensors() {
    let input = dir().join("garbage.safetensors");
    std::fs::write(&input, b"\x93NUMPY not a safetensors file").unwrap();
    let (ok, err) = run(&weights(), &input);
    assert!(!ok);
    assert!(
        err.contains("garbage.safetensors") && err.contains("not a safetensors"),
        "{err}"
    );
}
