//! FPL against a float64 PyTorch port (tools/fpl_reference.py): the
//! eval-mode forward, the gradients at the initial weights, and 1 and 3
//! training steps (Adam with coupled L2, every batch norm on batch
//! statistics), on the device and on the CPU
//! references, for all three streams and for loc alone, N = 13. Each error
//! (relative L2 against float64) is printed beside PyTorch float32's own
//! on the same case, and must be within a few times it: dtp is held to
//! "as close to float64 as PyTorch's float32 is". A missing fixture is a
//! visible skip, and a failure where `DTP_REQUIRE_REFERENCES` is set.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dtp::models::fpl::{Fpl, GpuFpl};
use dtp::models::Weights;
use dtp::ops::Backend;
use dtp::tensor::compare;
use dtp::train::{FplTrainer, FPL_ADAM};
use dtp::Tensor;

/// dtp may be this many times further from float64 than PyTorch's float32
/// is, or within a floor: `FLOOR` for tensors (where float32 itself lands on
/// float64's digits), `LOSS_FLOOR` for the few losses, where one float32
/// run's luck is no yardstick (a 3-step loss follows Adam's first steps,
/// which move each weight by about lr times the sign of its gradient, so a
/// gradient near zero flips them by rounding); train_pytorch's bar.
const FACTOR: f64 = 10.0;
const FLOOR: f64 = 1e-6;
const LOSS_FLOOR: f64 = 1e-4;

fn case_dir(case: &str) -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tools/out/fpl")
        .join(case);
    if dir.join("steps3_f32.safetensors").exists() {
        return Some(dir);
    }
    common::missing_fixture(&format!(
        "no PyTorch FPL reference in {}; run `make reference-fixtures` or `python3 tools/fpl_reference.py`",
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

fn concat(map: &BTreeMap<String, Tensor>, names: &[&String]) -> Vec<f32> {
    names
        .iter()
        .flat_map(|n| {
            map.get(*n)
                .unwrap_or_else(|| panic!("`{n}` missing"))
                .data()
                .to_vec()
        })
        .collect()
}

/// Relative L2 of `got` against `want`, beside PyTorch float32's
/// (`torch`), printed and checked against the bar.
fn check(what: &str, got: &[f32], want: &[f32], torch: &[f32]) {
    check_with(what, got, want, torch, FLOOR)
}

fn check_with(what: &str, got: &[f32], want: &[f32], torch: &[f32], floor: f64) {
    let c = compare(got, want);
    let t = compare(torch, want);
    eprintln!(
        "{what}: dtp {:.3e}, PyTorch f32 {:.3e} (relative L2 against float64)",
        c.rel_l2, t.rel_l2
    );
    let bar = (FACTOR * t.rel_l2).max(floor);
    assert!(
        c.rel_l2 <= bar,
        "{what}: dtp {c}, PyTorch float32 {:.3e}: over the bar {bar:.3e}",
        t.rel_l2
    );
}

fn inputs(model: &Fpl, batch: &BTreeMap<String, Tensor>) -> Vec<Tensor> {
    model
        .streams()
        .iter()
        .map(|s| batch[&format!("input.{s}")].clone())
        .collect()
}

fn run_case(case: &str) {
    let Some(dir) = case_dir(case) else { return };
    let model = Fpl::load(&dir.join("init.safetensors")).unwrap();
    let batch = tensors(&dir.join("batch.safetensors"));
    let xs = inputs(&model, &batch);
    let target = &batch["target"];

    let (want, torch) = (
        tensors(&dir.join("eval_f64.safetensors")),
        tensors(&dir.join("eval_f32.safetensors")),
    );
    let (want, torch) = (want["output"].data(), torch["output"].data());
    let gpu = common::gpu();
    check(
        &format!("{case}: eval forward, CPU reference"),
        model.forward(&xs).unwrap().data(),
        want,
        torch,
    );
    let folded = GpuFpl::new(gpu, &model).unwrap().forward(gpu, &xs).unwrap();
    check(
        &format!("{case}: eval forward, device (BN folded)"),
        folded.data(),
        want,
        torch,
    );

    let init = tensors(&dir.join("init.safetensors"));
    let (want_g, torch_g) = (
        tensors(&dir.join("grads_f64.safetensors")),
        tensors(&dir.join("grads_f32.safetensors")),
    );
    for (name, backend) in [("cpu", Backend::Cpu), ("gpu", Backend::Gpu(gpu))] {
        // The gradients at the initial weights: what every update is made of.
        let mut probe = FplTrainer::new(backend, &model, FPL_ADAM).unwrap();
        let (loss, grads) = probe.loss_and_gradients(&xs, target).unwrap();
        let got_g: BTreeMap<String, Tensor> = grads
            .into_iter()
            .map(|(n, g)| (format!("grad.{n}"), g))
            .collect();
        let names: Vec<&String> = want_g.keys().filter(|k| *k != "loss").collect();
        assert_eq!(
            got_g.keys().collect::<Vec<_>>(),
            names,
            "{case}: {name}: gradient names"
        );
        check_with(
            &format!("{case}: {name} loss at the initial weights"),
            &[loss as f32],
            want_g["loss"].data(),
            torch_g["loss"].data(),
            LOSS_FLOOR,
        );
        check(
            &format!("{case}: {name} gradients at the initial weights"),
            &concat(&got_g, &names),
            &concat(&want_g, &names),
            &concat(&torch_g, &names),
        );

        let mut trainer = FplTrainer::new(backend, &model, FPL_ADAM).unwrap();
        check(
            &format!("{case}: eval forward, {name} trainer"),
            trainer.predict(&xs).unwrap().data(),
            want,
            torch,
        );
        let mut losses = Vec::new();
        for steps in [1, 3] {
            while losses.len() < steps {
                losses.push(trainer.step(&xs, target).unwrap() as f32);
            }
            let what = format!("{case}: {name} after {steps} step(s)");
            let want = tensors(&dir.join(format!("steps{steps}_f64.safetensors")));
            let torch = tensors(&dir.join(format!("steps{steps}_f32.safetensors")));
            check_with(
                &format!("{what}: losses"),
                &losses,
                want["loss"].data(),
                torch["loss"].data(),
                LOSS_FLOOR,
            );
            let got: BTreeMap<String, Tensor> = trainer
                .to_model()
                .unwrap()
                .named_tensors()
                .into_iter()
                .collect();
            let params: Vec<&String> = want
                .keys()
                .filter(|k| *k != "loss" && !k.contains("running_"))
                .collect();
            let stats: Vec<&String> = want.keys().filter(|k| k.contains("running_")).collect();
            check(
                &format!("{what}: parameters"),
                &concat(&got, &params),
                &concat(&want, &params),
                &concat(&torch, &params),
            );
            let change = |map: &BTreeMap<String, Tensor>| -> Vec<f32> {
                concat(map, &params)
                    .iter()
                    .zip(concat(&init, &params))
                    .map(|(a, b)| (*a as f64 - b as f64) as f32)
                    .collect()
            };
            check(
                &format!("{what}: parameter change"),
                &change(&got),
                &change(&want),
                &change(&torch),
            );
            check(
                &format!("{what}: running statistics"),
                &concat(&got, &stats),
                &concat(&want, &stats),
                &concat(&torch, &stats),
            );
        }
    }
}

#[test]
fn fpl_all_streams_matches_pytorch_float64() {
    run_case("all");
}

#[test]
fn fpl_loc_alone_matches_pytorch_float64() {
    run_case("loc");
}
