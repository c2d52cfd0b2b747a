//! `dtp train step` against float64 PyTorch, using the files written by
//! `python3 tools/train_reference.py`: on the device and on the CPU
//! references, with partial BN and with every BN training, after 1 and 3
//! steps. Losses within 1e-4 relative; Adam's moments and the weight changes
//! within relative L2 5e-3 over all trained tensors; every model tensor
//! (BN running statistics included) within 1e-4. A missing fixture is a
//! visible skip, and a failure where `DTP_REQUIRE_REFERENCES` is set (CI).

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dtp::models::resnet18::PREFIXES;
use dtp::models::{ResNet18, Weights};
use dtp::ops::train::adam::AdamConfig;
use dtp::ops::Backend;
use dtp::tensor::compare;
use dtp::train::{BnMode, StepConfig, Trainer};
use dtp::Tensor;

fn reference_dir() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/out/train");
    if dir.join("expected_train_3.safetensors").exists() {
        return Some(dir);
    }
    common::missing_fixture(&format!(
        "no PyTorch training reference in {}; run `python3 tools/train_reference.py`",
        dir.display()
    ));
    None
}

fn tensors(path: &Path) -> BTreeMap<String, Tensor> {
    let w = Weights::open(path).unwrap();
    let keys: Vec<String> = w
        .keys()
        .filter(|k| !k.ends_with("num_batches_tracked"))
        .map(String::from)
        .collect();
    keys.into_iter()
        .map(|k| {
            let t = w.tensor_any(&k).unwrap();
            (k, t)
        })
        .collect()
}

struct Meta {
    lr: f64,
    weight_decay: f64,
}

fn meta(dir: &Path) -> Meta {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
    Meta {
        lr: v["lr"].as_f64().unwrap(),
        weight_decay: v["weight_decay"].as_f64().unwrap(),
    }
}

fn train_step(dir: &Path, backend: &str, bn: &str, steps: usize) -> BTreeMap<String, Tensor> {
    let m = meta(dir);
    let out = std::env::temp_dir().join(format!(
        "dtp-train-step-{}-{backend}-{bn}-{steps}.safetensors",
        std::process::id()
    ));
    let t = std::time::Instant::now();
    let status = common::dtp_command()
        .args(["train", "step", "--backend", backend, "--bn", bn])
        .arg("--weights")
        .arg(dir.join("init.safetensors"))
        .arg("--batch")
        .arg(dir.join("batch.safetensors"))
        .args(["--steps", &steps.to_string()])
        .args(["--lr", &m.lr.to_string()])
        .args(["--weight-decay", &m.weight_decay.to_string()])
        .arg("-o")
        .arg(&out)
        .status()
        .expect("run dtp");
    assert!(status.success(), "dtp train step {backend} {bn} {steps}");
    eprintln!(
        "dtp train step --backend {backend} --bn {bn} --steps {steps}: {:.1} s",
        t.elapsed().as_secs_f64()
    );
    let got = tensors(&out);
    std::fs::remove_file(&out).unwrap();
    got
}

/// All of `names`' values end to end.
fn concat(map: &BTreeMap<String, Tensor>, names: &[String]) -> Vec<f32> {
    names
        .iter()
        .flat_map(|n| {
            map.get(n)
                .unwrap_or_else(|| panic!("`{n}` missing"))
                .data()
                .to_vec()
        })
        .collect()
}

fn check(dir: &Path, backend: &str, bn: &str, steps: usize) {
    let what = format!("{backend} bn={bn} after {steps} step(s)");
    let want = tensors(&dir.join(format!("expected_{bn}_{steps}.safetensors")));
    let got = train_step(dir, backend, bn, steps);
    let init = tensors(&dir.join("init.safetensors"));

    // Same names: the model's tensors, moments for exactly the trained ones, the losses.
    let want_keys: Vec<&String> = want.keys().collect();
    let got_keys: Vec<&String> = got.keys().collect();
    assert_eq!(got_keys, want_keys, "{what}: tensor names differ");

    let (gl, wl) = (got["loss"].data(), want["loss"].data());
    for (k, (g, w)) in gl.iter().zip(wl).enumerate() {
        let rel = ((g - w) / w).abs();
        eprintln!("{what}: loss {} = {g} (PyTorch {w}, rel {rel:.2e})", k + 1);
        assert!(rel < 1e-4, "{what}: loss {} is {g}, PyTorch {w}", k + 1);
    }

    let trained: Vec<String> = want
        .keys()
        .filter_map(|k| k.strip_prefix("adam.m.").map(String::from))
        .collect();
    for which in ["m", "v"] {
        let names: Vec<String> = trained
            .iter()
            .map(|n| format!("adam.{which}.{n}"))
            .collect();
        let c = compare(&concat(&got, &names), &concat(&want, &names));
        eprintln!("{what}: Adam {which}: {c}");
        assert!(c.rel_l2 < 5e-3, "{what}: Adam {which}: {c}");
    }
    let change = |map: &BTreeMap<String, Tensor>| -> Vec<f32> {
        trained
            .iter()
            .flat_map(|n| {
                map[n]
                    .data()
                    .iter()
                    .zip(init[n].data())
                    .map(|(a, b)| (*a as f64 - *b as f64) as f32)
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    let c = compare(&change(&got), &change(&want));
    eprintln!("{what}: weight change: {c}");
    assert!(c.rel_l2 < 5e-3, "{what}: weight change: {c}");

    let mut worst = (0.0f64, String::new());
    for (name, w) in want
        .iter()
        .filter(|(k, _)| !k.starts_with("adam.") && *k != "loss")
    {
        let c = compare(got[name].data(), w.data());
        assert!(c.rel_l2 < 1e-4, "{what}: `{name}`: {c}");
        if c.rel_l2 > worst.0 {
            worst = (c.rel_l2, name.clone());
        }
    }
    eprintln!(
        "{what}: every model tensor within {:.2e} (worst `{}`)",
        worst.0, worst.1
    );
}

#[test]
fn train_step_matches_pytorch_float64() {
    let Some(dir) = reference_dir() else { return };
    for backend in ["cpu", "gpu"] {
        for bn in ["partial", "train"] {
            for steps in [1, 3] {
                check(&dir, backend, bn, steps);
            }
        }
    }
}

/// The gradients at the initial weights, tensor by tensor, through the
/// library: where a parity failure starts.
#[test]
fn gradients_match_pytorch_float64() {
    let Some(dir) = reference_dir() else { return };
    let mut w = Weights::open(dir.join("init.safetensors")).unwrap();
    w.strip_common_prefix(&PREFIXES);
    let model = ResNet18::from_weights(&w).unwrap();
    let batch = tensors(&dir.join("batch.safetensors"));
    for (backend, bn) in [
        (Backend::Cpu, BnMode::Partial),
        (Backend::Cpu, BnMode::Train),
        (Backend::Gpu(common::gpu()), BnMode::Partial),
        (Backend::Gpu(common::gpu()), BnMode::Train),
    ] {
        let want = tensors(&dir.join(format!("grads_{}.safetensors", bn.name())));
        let config = StepConfig {
            bn,
            adam: AdamConfig::default(),
            momentum: 0.1,
        };
        let mut trainer = Trainer::new(backend, &model, config).unwrap();
        let (loss, grads) = trainer
            .loss_and_gradients(&batch["input"], &batch["target"])
            .unwrap();
        let what = format!("{backend:?} bn={}", bn.name());
        let wl = want["loss"].data()[0] as f64;
        assert!(
            ((loss - wl) / wl).abs() < 1e-4,
            "{what}: loss {loss}, PyTorch {wl}"
        );
        assert_eq!(
            grads.len(),
            want.len() - 1,
            "{what}: gradients for {} tensors, PyTorch has {}",
            grads.len(),
            want.len() - 1
        );
        // All gradients together within 1e-4; tensor by tensor against the
        // larger of its own norm and a floor, since some are zero in exact
        // arithmetic (conv1.bias before a training-mode norm: the batch mean
        // removes it) and f32 leaves only rounding there.
        let names: Vec<String> = grads.iter().map(|(n, _)| format!("grad.{n}")).collect();
        let got: BTreeMap<String, Tensor> = grads
            .iter()
            .map(|(n, g)| (format!("grad.{n}"), g.clone()))
            .collect();
        let all = compare(&concat(&got, &names), &concat(&want, &names));
        eprintln!("{what}: loss {loss} (PyTorch {wl}); all gradients: {all}");
        assert!(all.rel_l2 < 1e-4, "{what}: all gradients: {all}");
        let norm = |v: &[f32]| v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        let floor = 1e-2 * norm(&concat(&want, &names)) / (names.len() as f64).sqrt();
        let mut worst = (0.0f64, String::new());
        for name in &names {
            let (g, r) = (got[name].data(), want[name].data());
            let diff: Vec<f32> = g.iter().zip(r).map(|(a, b)| a - b).collect();
            let rel = norm(&diff) / norm(r).max(floor);
            assert!(
                rel < 1e-4,
                "{what}: `{name}`: relative error {rel:.3e} ({})",
                compare(g, r)
            );
            if rel > worst.0 {
                worst = (rel, name.clone());
            }
        }
        eprintln!(
            "{what}: every gradient within {:.2e} of max(its norm, {floor:.2e}) (worst `{}`)",
            worst.0, worst.1
        );
    }
}
