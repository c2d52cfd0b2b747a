//! The training step: finite differences through the whole network, the
//! device step against the CPU references in every batch-norm mode,
//! overfitting a few samples, resuming from saved Adam state, bad input.

mod common;

use common::{assert_close, gpu, seed};
use dtp::models::ResNet18;
use dtp::ops::train::adam::AdamConfig;
use dtp::ops::Backend;
use dtp::train::{BnMode, StepConfig, Trainer};
use dtp::Tensor;

fn config(bn: BnMode, lr: f64, weight_decay: f64) -> StepConfig {
    StepConfig {
        bn,
        adam: AdamConfig {
            lr,
            weight_decay,
            ..AdamConfig::default()
        },
        momentum: 0.1,
    }
}

fn batch(n: usize, m: usize, h: usize, w: usize, s: u64) -> (Tensor, Tensor) {
    (
        Tensor::random(&[n, 2 * m, h, w], s, 0.0, 1.0),
        Tensor::random(&[n, 30], s + 1, -2.0, 2.0),
    )
}

fn norm(v: &[f32]) -> f64 {
    v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt()
}

/// The seed of a whole-network device-vs-CPU comparison: fixed, so each
/// has one known outcome. f32 rounding of the device's forward pass (about
/// 5e-6 where training-mode norms centre conv outputs, 1e-6 otherwise) puts
/// some ReLU input within rounding of zero in a fraction of seeds (about one
/// in three with every norm training): the device and the CPU then route
/// one element's gradient differently, and the difference spreads upstream
/// (seen: 8e-3 from layer3.1.bn1 on, 7e-6 below it). That is a
/// discontinuity of the function, not a kernel error; every kernel has
/// fresh-seed tests of its own (tests/backward_*.rs), and
/// tests/train_pytorch.rs compares the step with float64 PyTorch.
fn whole_network_seed(salt: u64) -> u64 {
    0x5EED_0000 + salt
}

/// Device gradients against the CPU references': all together within 1e-4
/// relative L2, each tensor within 1e-3 of the larger of its own norm and a
/// floor (conv1.bias before a training-mode norm has a zero gradient). A
/// training-mode norm over few values per channel (tens, at these sizes)
/// amplifies f32 rounding in single tensors; each op's kernels are held to
/// 1e-4 on their own in tests/backward_*.rs.
fn check_gradients(what: &str, got: &[(String, Tensor)], want: &[(String, Tensor)]) {
    assert_eq!(got.len(), want.len(), "{what}: number of gradients");
    let flat = |v: &[(String, Tensor)]| -> Vec<f32> {
        v.iter().flat_map(|(_, t)| t.data().to_vec()).collect()
    };
    assert_close(
        &format!("{what}: all gradients"),
        &flat(got),
        &flat(want),
        1e-4,
    );
    let floor = 1e-2 * norm(&flat(want)) / (want.len() as f64).sqrt();
    for ((name, a), (_, b)) in got.iter().zip(want) {
        let diff: Vec<f32> = a.data().iter().zip(b.data()).map(|(p, q)| p - q).collect();
        let rel = norm(&diff) / norm(b.data()).max(floor);
        assert!(
            rel < 1e-3,
            "{what}: gradient of `{name}`: relative error {rel:.2e}"
        );
    }
}

/// Directional derivatives of the CPU loss along `d = g/|g| + r/|r|` (r
/// random) for a selection of tensors, against central differences.
#[test]
fn whole_network_gradient_matches_finite_differences() {
    let s = seed(1);
    let model = ResNet18::random(2, s);
    let (x, t) = batch(3, 1, 40, 36, s + 10);
    let names = [
        "conv1.weight",
        "conv1.bias",
        "bn1.weight",
        "bn1.bias",
        "layer1.0.conv1.weight",
        "layer1.1.bn2.weight",
        "layer2.0.downsample.0.weight",
        "layer2.0.downsample.1.bias",
        "layer3.1.conv2.weight",
        "layer4.0.conv1.weight",
        "fc.weight",
        "fc.bias",
    ];
    for bn in [BnMode::Train, BnMode::Partial] {
        let mut trainer = Trainer::new(Backend::Cpu, &model, config(bn, 0.0, 0.0)).unwrap();
        let (_, grads) = trainer.loss_and_gradients(&x, &t).unwrap();
        for name in names {
            let Some((_, g)) = grads.iter().find(|(n, _)| n == name) else {
                // A frozen affine has no gradient in partial mode.
                assert!(
                    bn == BnMode::Partial && !name.starts_with("bn1."),
                    "{name} has no gradient under {bn:?}"
                );
                continue;
            };
            let r = Tensor::random(g.shape(), s + 99, -1.0, 1.0);
            let (gn, rn) = (norm(g.data()), norm(r.data()));
            let d: Vec<f32> = g
                .data()
                .iter()
                .zip(r.data())
                .map(|(a, b)| (*a as f64 / gn + *b as f64 / rn) as f32)
                .collect();
            let analytic: f64 = g
                .data()
                .iter()
                .zip(&d)
                .map(|(a, b)| *a as f64 * *b as f64)
                .sum();
            let mut theta = 0.0;
            let mut probe = model.clone();
            probe.for_each_tensor_mut(|n, v| {
                if n == name {
                    theta = norm(v.data());
                }
            });
            let h = 1e-4 * theta.max(1.0) / norm(&d);
            let loss_at = |sign: f64| {
                let mut p = model.clone();
                p.for_each_tensor_mut(|n, v| {
                    if n == name {
                        for (a, b) in v.data_mut().iter_mut().zip(&d) {
                            *a = (*a as f64 + sign * h * *b as f64) as f32;
                        }
                    }
                });
                Trainer::new(Backend::Cpu, &p, config(bn, 0.0, 0.0))
                    .unwrap()
                    .loss(&x, &t)
                    .unwrap()
            };
            let numeric = (loss_at(1.0) - loss_at(-1.0)) / (2.0 * h);
            // 2% (the step crosses ReLU and max-pool kinks) plus an absolute
            // allowance for the f32 loss's rounding (about 1e-6 over 2h);
            // conv1.bias before a training-mode norm has a zero gradient,
            // which only the allowance can judge. A wrong sign, factor or
            // missing term is far outside this; tests/train_pytorch.rs holds
            // the gradients to 1e-4.
            let err = (numeric - analytic).abs();
            eprintln!(
                "{bn:?} {name}: analytic {analytic:.6e}, numeric {numeric:.6e}, error {err:.2e}"
            );
            assert!(
                err < 2e-2 * analytic.abs() + 5e-3,
                "{bn:?} {name}: analytic {analytic}, numeric {numeric}"
            );
        }
    }
}

/// The device step against the CPU references in every batch-norm mode:
/// the gradients at the start tensor by tensor (< 1e-4), then after two
/// Adam steps the losses (< 1e-4), the weight changes and moments over all
/// trained tensors (< 5e-3: Adam divides by the gradient's size, so f32
/// rounding of near-zero gradient elements shows in their updates) and the
/// running statistics (< 1e-4).
#[test]
fn device_step_matches_cpu_references() {
    let flat = |v: &[(String, Tensor)]| -> Vec<f32> {
        v.iter().flat_map(|(_, t)| t.data().to_vec()).collect()
    };
    let s = whole_network_seed(2);
    let model = ResNet18::random(4, s);
    let (x, t) = batch(4, 2, 45, 41, s + 10);
    for bn in [BnMode::Partial, BnMode::Train, BnMode::Frozen] {
        let cfg = config(bn, 1e-4, 1e-2);
        let mut cpu = Trainer::new(Backend::Cpu, &model, cfg.clone()).unwrap();
        let mut dev = Trainer::new(Backend::Gpu(gpu()), &model, cfg.clone()).unwrap();
        let (_, gc) = cpu.loss_and_gradients(&x, &t).unwrap();
        let (_, gg) = dev.loss_and_gradients(&x, &t).unwrap();
        assert_eq!(gc.len(), gg.len());
        check_gradients(&format!("{bn:?}"), &gg, &gc);
        let mut cpu = Trainer::new(Backend::Cpu, &model, cfg.clone()).unwrap();
        let mut dev = Trainer::new(Backend::Gpu(gpu()), &model, cfg).unwrap();
        for k in 0..2 {
            let (lc, lg) = (cpu.step(&x, &t).unwrap(), dev.step(&x, &t).unwrap());
            eprintln!("{bn:?} step {}: loss cpu {lc}, device {lg}", k + 1);
            assert!(((lc - lg) / lc).abs() < 1e-4, "{bn:?}: loss {lg} vs {lc}");
        }
        let (mc, mg) = (cpu.model().unwrap(), dev.model().unwrap());
        let trained = cpu.trained_names();
        let change = |m: &ResNet18| -> Vec<f32> {
            let start = model.named_tensors();
            m.named_tensors()
                .iter()
                .zip(&start)
                .filter(|((n, _), _)| trained.contains(n))
                .flat_map(|((_, a), (_, b))| {
                    a.data()
                        .iter()
                        .zip(b.data())
                        .map(|(p, q)| p - q)
                        .collect::<Vec<_>>()
                })
                .collect()
        };
        assert_close(
            &format!("{bn:?} weight change"),
            &change(&mg),
            &change(&mc),
            5e-3,
        );
        for ((name, a), (_, b)) in mg.named_tensors().iter().zip(mc.named_tensors()) {
            if name.contains("running") {
                assert_close(&format!("{bn:?} {name}"), a.data(), b.data(), 1e-4);
            }
        }
        let (sc, sg) = (cpu.adam_state().unwrap(), dev.adam_state().unwrap());
        assert_eq!((sc.step, sg.step), (2, 2));
        let names: Vec<&String> = sc.m.iter().map(|(n, _)| n).collect();
        assert_eq!(names, sg.m.iter().map(|(n, _)| n).collect::<Vec<_>>());
        assert_close(&format!("{bn:?} adam m"), &flat(&sg.m), &flat(&sc.m), 5e-3);
        assert_close(&format!("{bn:?} adam v"), &flat(&sg.v), &flat(&sc.v), 5e-3);
    }
}

/// A batch held on the device in slices (here 2 + 2 + 1 samples, as a
/// batch too large for one storage binding is) is still one batch: batch
/// statistics, gradients and the loss equal the CPU references'.
#[test]
fn sliced_batch_matches_cpu_references() {
    let s = whole_network_seed(7);
    let model = ResNet18::random(4, s);
    let (x, t) = batch(5, 2, 35, 31, s + 10);
    for bn in [BnMode::Train, BnMode::Partial] {
        let cfg = config(bn, 1e-4, 1e-2);
        let mut cpu = Trainer::new(Backend::Cpu, &model, cfg.clone()).unwrap();
        let mut dev = Trainer::new(Backend::Gpu(gpu()), &model, cfg).unwrap();
        dev.set_max_slice(2);
        let (lc, gc) = cpu.loss_and_gradients(&x, &t).unwrap();
        let (lg, gg) = dev.loss_and_gradients(&x, &t).unwrap();
        assert!(((lc - lg) / lc).abs() < 1e-4, "{bn:?}: loss {lg} vs {lc}");
        check_gradients(&format!("{bn:?} in slices"), &gg, &gc);
        // Running statistics saw the whole batch once, and eval-mode outputs
        // come back in the batch's order.
        let (mc, mg) = (cpu.model().unwrap(), dev.model().unwrap());
        for ((name, a), (_, b)) in mg.named_tensors().iter().zip(mc.named_tensors()) {
            if name.contains("running") {
                assert_close(&format!("{bn:?} {name}"), a.data(), b.data(), 1e-4);
            }
        }
        let (yc, yg) = (cpu.predict(&x).unwrap(), dev.predict(&x).unwrap());
        assert_eq!(yg.shape(), [5, 30]);
        assert_close(&format!("{bn:?} eval forward"), yg.data(), yc.data(), 1e-4);
    }
}

#[test]
fn trained_tensors_follow_the_batch_norm_mode() {
    let model = ResNet18::random(2, 3);
    let names = |bn| {
        Trainer::new(Backend::Cpu, &model, config(bn, 1e-5, 0.0))
            .unwrap()
            .trained_names()
    };
    let (partial, train, frozen) = (
        names(BnMode::Partial),
        names(BnMode::Train),
        names(BnMode::Frozen),
    );
    // 21 convolutions (conv1 with its bias), fc; 20 norms of two affine tensors each.
    assert_eq!(frozen.len(), 20 + 1 + 2);
    assert_eq!(partial.len(), frozen.len() + 2);
    assert_eq!(train.len(), frozen.len() + 40);
    assert!(partial.contains(&"bn1.weight".to_string()));
    assert!(!partial.contains(&"layer1.0.bn1.weight".to_string()));
    assert!(!frozen
        .iter()
        .any(|n| n.contains("bn") || n.contains("downsample.1")));
    assert!(train.iter().all(|n| !n.contains("running")));
}

/// Eight samples, fitted to under 1% of the starting loss on the device.
#[test]
fn overfits_eight_samples() {
    let s = seed(4);
    let model = ResNet18::random(18, s);
    let (x, t) = batch(8, 9, 32, 32, s + 10);
    let mut trainer = Trainer::new(
        Backend::Gpu(gpu()),
        &model,
        config(BnMode::Partial, 1e-3, 0.0),
    )
    .unwrap();
    let first = trainer.step(&x, &t).unwrap();
    let mut last = first;
    for k in 1..150 {
        last = trainer.step(&x, &t).unwrap();
        if k % 10 == 0 || last < 0.01 * first {
            eprintln!(
                "step {}: loss {last:.4e} ({:.2}% of the first)",
                k + 1,
                100.0 * last / first
            );
        }
        if last < 0.01 * first {
            break;
        }
    }
    assert!(
        last < 0.01 * first,
        "loss {last} after 150 steps, started at {first}"
    );
    // The eval-mode forecast of a training sample is close too.
    let y = trainer.predict(&x).unwrap();
    let mse = y
        .data()
        .iter()
        .zip(t.data())
        .map(|(a, b)| ((a - b) as f64).powi(2))
        .sum::<f64>()
        / y.len() as f64;
    eprintln!("eval-mode MSE {mse:.4e}, first training loss {first:.4e}");
    assert!(mse < 0.1 * first);
}

/// Saved weights and Adam state continue a run exactly: one step, save,
/// restore, another step equals two steps in a row (bit for bit).
#[test]
fn saved_state_resumes_bit_identically() {
    let s = seed(5);
    let model = ResNet18::random(2, s);
    let (x, t) = batch(2, 1, 33, 35, s + 10);
    for backend in [Backend::Cpu, Backend::Gpu(gpu())] {
        let cfg = config(BnMode::Partial, 1e-3, 1e-2);
        let mut straight = Trainer::new(backend, &model, cfg.clone()).unwrap();
        straight.step(&x, &t).unwrap();
        let l2 = straight.step(&x, &t).unwrap();
        let mut first = Trainer::new(backend, &model, cfg.clone()).unwrap();
        first.step(&x, &t).unwrap();
        let (saved, state) = (first.model().unwrap(), first.adam_state().unwrap());
        let mut resumed = Trainer::with_state(backend, &saved, state, cfg).unwrap();
        assert_eq!(resumed.steps(), 1);
        assert_eq!(
            resumed.step(&x, &t).unwrap(),
            l2,
            "{backend:?}: loss of step 2"
        );
        let (a, b) = (straight.model().unwrap(), resumed.model().unwrap());
        for ((name, u), (_, v)) in a.named_tensors().iter().zip(b.named_tensors()) {
            assert!(
                u.data() == v.data(),
                "{backend:?}: `{name}` differs after resuming"
            );
        }
        let (sa, sb) = (
            straight.adam_state().unwrap(),
            resumed.adam_state().unwrap(),
        );
        for ((name, u), (_, v)) in sa.v.iter().zip(&sb.v) {
            assert!(u.data() == v.data(), "{backend:?}: adam.v `{name}` differs");
        }
    }
}

#[test]
fn bad_batches_and_state_are_errors() {
    let model = ResNet18::random(4, 6);
    let mut tr = Trainer::new(Backend::Cpu, &model, config(BnMode::Train, 1e-5, 0.0)).unwrap();
    let (x, t) = batch(2, 2, 33, 33, 7);
    let err = |r: dtp::Result<f64>| r.unwrap_err().to_string();
    let wrong_c = Tensor::zeros(&[2, 3, 33, 33]);
    assert!(err(tr.step(&wrong_c, &t)).contains("[N, 4, H, W]"));
    let wrong_t = Tensor::zeros(&[2, 29]);
    assert!(err(tr.step(&x, &wrong_t)).contains("[2, 30]"));
    let mut nan = x.clone();
    nan.data_mut()[5] = f32::NAN;
    assert!(err(tr.step(&nan, &t)).contains("non-finite"));
    // Batch statistics need more than one value per channel (layer4 is 2x2 here, N = 1 ... 1x1).
    let (x1, t1) = batch(1, 2, 17, 17, 8);
    assert!(tr.step(&x1, &t1).is_err());
    // Adam state of another mode: moments for tensors this mode does not train.
    let mut full = Trainer::new(Backend::Cpu, &model, config(BnMode::Train, 1e-5, 0.0)).unwrap();
    full.step(&x, &t).unwrap();
    let state = full.adam_state().unwrap();
    let e = Trainer::with_state(
        Backend::Cpu,
        &model,
        state,
        config(BnMode::Frozen, 1e-5, 0.0),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("does not train"), "{e}");
}

#[test]
fn a_profiled_step_is_the_same_step_with_every_layer_and_phase_named() {
    let s = whole_network_seed(7);
    let model = ResNet18::random(4, s);
    let (x, t) = batch(2, 2, 37, 33, s + 1);
    let cfg = config(BnMode::Partial, 1e-3, 1e-4);
    let mut plain = Trainer::new(Backend::Gpu(gpu()), &model, cfg.clone()).unwrap();
    let mut profiled = Trainer::new(Backend::Gpu(gpu()), &model, cfg).unwrap();
    for _ in 0..2 {
        let a = plain.step(&x, &t).unwrap();
        let (b, times) = profiled.step_profiled(&x, &t).unwrap();
        // The same dispatches, only submitted one by one.
        assert_eq!(a.to_bits(), b.to_bits());
        let has = |label: &str| times.iter().any(|s| s.label == label && s.seconds >= 0.0);
        for conv in [
            "conv1",
            "layer1.0.conv1",
            "layer2.0.downsample.0",
            "layer4.1.conv2",
        ] {
            assert!(has(&format!("{conv} forward")), "{conv} forward");
            assert!(has(&format!("{conv} weight grad")), "{conv} weight grad");
            // The network input needs no gradient.
            assert_eq!(
                has(&format!("{conv} input grad")),
                conv != "conv1",
                "{conv}"
            );
        }
        for op in [
            "pack weights",
            "batch norm",
            "batch norm backward",
            "adam",
            "mse",
        ] {
            assert!(has(op), "{op}");
        }
        assert!(
            times.iter().all(|s| !s.label.is_empty()),
            "an unlabelled dispatch"
        );
        // Every convolution phase counts its FLOPs.
        let conv_flop: f64 = times
            .iter()
            .filter(|s| s.label.ends_with(" forward") || s.label.ends_with(" grad"))
            .map(|s| s.flop)
            .sum();
        assert!(conv_flop > 0.0);
    }
    let (a, b) = (plain.model().unwrap(), profiled.model().unwrap());
    for ((n, x), (_, y)) in a.named_tensors().iter().zip(b.named_tensors()) {
        assert!(
            x.data()
                .iter()
                .zip(y.data())
                .all(|(p, q)| p.to_bits() == q.to_bits()),
            "{n}"
        );
    }
    assert!(
        Trainer::new(Backend::Cpu, &model, config(BnMode::Partial, 1e-3, 0.0))
            .unwrap()
            .step_profiled(&x, &t)
            .is_err()
    );
}
