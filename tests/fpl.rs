//! FPL (docs/fpl.md): the stream set's parsing, the weights file, the
//! initialisation, the device forward (batch norms folded) against the CPU
//! reference, the channel-copy kernel its fusion uses, the trainable
//! transposed convolution, training steps on the device against the CPU
//! references, and an exact resume; random inputs with fresh seeds, odd
//! sizes (N = 13), poisoned outputs.

mod common;

use dtp::models::fpl::{Fpl, FplStream, FplStreams, FplTarget, GpuFpl, FPL_OBS};
use dtp::ops::concat::{concat_channels, concat_channels_ref, slice_channels, slice_channels_ref};
use dtp::Tensor;

/// Random weights with batch norms away from the identity, so that folding
/// them is tested (`Fpl::random` starts BN at gamma 1, beta 0, mean 0, var 1).
pub fn perturbed(streams: &str, seed: u64) -> Fpl {
    let streams: FplStreams = streams.parse().unwrap();
    let fpl = Fpl::random(&streams, FplTarget::Correction, seed);
    let values: Vec<Tensor> = fpl
        .layer_tensors()
        .iter()
        .enumerate()
        .map(|(i, (name, t))| {
            let s = seed.wrapping_add(1000 + i as u64);
            let r = |lo, hi| Tensor::random(t.shape(), s, lo, hi);
            if name.ends_with("running_var") || name.ends_with("bn.weight") {
                r(0.5, 1.5)
            } else if name.ends_with(".bias") || name.ends_with("running_mean") {
                r(-0.1, 0.1)
            } else {
                (*t).clone()
            }
        })
        .collect();
    fpl.with_layer_tensors(values).unwrap()
}

fn inputs(streams: &FplStreams, n: usize, seed: u64) -> Vec<Tensor> {
    streams
        .iter()
        .enumerate()
        .map(|(i, s)| Tensor::random(&[n, s.dim(), FPL_OBS], seed + i as u64, -2.0, 2.0))
        .collect()
}

#[test]
fn streams_parse_in_fixed_order_and_refuse_bad_sets() {
    let s: FplStreams = "pose,loc".parse().unwrap();
    assert_eq!(s.as_slice(), &[FplStream::Loc, FplStream::Pose]);
    assert_eq!(s.to_string(), "loc,pose");
    assert_eq!(
        "loc,ego,pose".parse::<FplStreams>().unwrap(),
        FplStreams::all()
    );
    let e = "loc,speed".parse::<FplStreams>().unwrap_err();
    assert!(
        e.contains("`speed`") && e.contains("loc, ego or pose"),
        "{e}"
    );
    let e = "loc,loc".parse::<FplStreams>().unwrap_err();
    assert!(e.contains("twice"), "{e}");
    let e = "".parse::<FplStreams>().unwrap_err();
    assert!(e.contains("no FPL stream"), "{e}");
    let e = "loc,,ego".parse::<FplStreams>().unwrap_err();
    assert!(e.contains("empty FPL stream name"), "{e}");
    assert_eq!(
        [FplStream::Loc, FplStream::Ego, FplStream::Pose].map(|s| (s.dim(), s.name())),
        [(3, "loc"), (24, "ego"), (36, "pose")]
    );
    assert_eq!(
        "correction".parse::<FplTarget>().unwrap(),
        FplTarget::Correction
    );
    assert!("speed".parse::<FplTarget>().is_err());
}

#[test]
fn weights_file_round_trips_and_names_the_other_model() {
    let dir = common::temp_dir("fpl", "weights");
    let mut fpl = perturbed("loc,ego", common::seed(1));
    fpl.norm.streams[1].1.std[3] = 2.5;
    fpl.norm.target.mean[0] = -0.5;
    let path = dir.join("fpl.safetensors");
    fpl.save(&path).unwrap();
    let back = Fpl::load(&path).unwrap();
    assert_eq!(back.streams().to_string(), "loc,ego");
    assert_eq!(back.target, FplTarget::Correction);
    assert_eq!(back.norm, fpl.norm);
    for ((n, a), (_, b)) in fpl.named_tensors().iter().zip(back.named_tensors().iter()) {
        assert_eq!(a.shape(), b.shape(), "{n}");
        assert_eq!(a.data(), b.data(), "{n}");
    }
    let names: Vec<String> = fpl.named_tensors().into_iter().map(|(n, _)| n).collect();
    for want in [
        "encoders.loc.0.conv.weight",
        "encoders.ego.3.bn.running_var",
        "fusion.1.conv.bias",
        "decoder.3.deconv.weight",
        "head.weight",
        "norm.ego.std",
        "norm.target.mean",
    ] {
        assert!(names.iter().any(|n| n == want), "no `{want}` in {names:?}");
    }

    // A DTP file read as FPL, and an FPL file read as DTP, say what they are.
    let dtp_path = dir.join("dtp.safetensors");
    let dtp = dtp::models::DtpModel::paper(dtp::models::ResNet18::random(4, 1)).unwrap();
    dtp.save(&dtp_path, dtp::models::weights::SaveDtype::F32, &[])
        .unwrap();
    let e = Fpl::load(&dtp_path).unwrap_err().to_string();
    assert!(e.contains("DTP weights file"), "{e}");
    let e = dtp::models::DtpModel::load(&path).unwrap_err().to_string();
    assert!(e.contains("FPL weights file"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn forward_shapes_and_bad_inputs() {
    let fpl = perturbed("loc,pose", common::seed(2));
    let xs = inputs(fpl.streams(), 3, 5);
    let y = fpl.forward(&xs).unwrap();
    assert_eq!(y.shape(), &[3, 2, 15]);
    let e = fpl.forward(&xs[..1]).unwrap_err().to_string();
    assert!(e.contains("2 input tensors"), "{e}");
    let e = fpl
        .forward(&[xs[1].clone(), xs[0].clone()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("`loc` must be [N, 3, 10]"), "{e}");
    let mut bad = xs.clone();
    bad[1].data_mut()[7] = f32::NAN;
    let e = fpl.forward(&bad).unwrap_err().to_string();
    assert!(e.contains("`pose`") && e.contains("non-finite"), "{e}");
}

#[test]
fn gpu_forward_matches_cpu_reference() {
    let gpu = common::gpu();
    for (k, streams) in ["loc,ego,pose", "loc", "ego"].into_iter().enumerate() {
        let seed = common::seed(10 + k as u64);
        let fpl = perturbed(streams, seed);
        let xs = inputs(fpl.streams(), 13, seed ^ 7);
        let want = fpl.forward(&xs).unwrap();
        let got = GpuFpl::new(gpu, &fpl).unwrap().forward(gpu, &xs).unwrap();
        assert_eq!(got.shape(), want.shape());
        common::assert_close(
            &format!("FPL {streams} forward"),
            got.data(),
            want.data(),
            1e-4,
        );
    }
}

#[test]
fn channel_copies_match_reference() {
    let gpu = common::gpu();
    let seed = common::seed(20);
    let a = Tensor::random(&[5, 3, 1, 7], seed, -1.0, 1.0);
    let b = Tensor::random(&[5, 13, 1, 7], seed + 1, -1.0, 1.0);
    let c = Tensor::random(&[5, 2, 1, 7], seed + 2, -1.0, 1.0);
    let want = concat_channels_ref(&[&a, &b, &c]).unwrap();
    let (ga, gb, gc) = (
        gpu.upload(&a).unwrap(),
        gpu.upload(&b).unwrap(),
        gpu.upload(&c).unwrap(),
    );
    let mut pass = gpu.pass();
    let cat = concat_channels(&mut pass, &[&ga, &gb, &gc]).unwrap();
    let mid = slice_channels(&mut pass, &cat, 4, 11).unwrap();
    let out = pass.finish(&[&cat, &mid]).unwrap();
    assert_eq!(out[0].shape(), want.shape());
    assert_eq!(out[0].data(), want.data(), "concat");
    let want_mid = slice_channels_ref(&want, 4, 11).unwrap();
    assert_eq!(out[1].data(), want_mid.data(), "slice");
    // Out of range is an error, not a wild write.
    let mut pass = gpu.pass();
    assert!(slice_channels(&mut pass, &ga, 2, 2).is_err());
}

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum()
}

/// The transposed convolution's gradients: the CPU twin against the
/// adjoint identities (exact in real arithmetic), the device against the
/// CPU twin, at odd sizes, with a stride and padding too.
#[test]
fn train_deconv_matches_reference_and_adjoint_identities() {
    use dtp::ops::conv::deconv2d::deconv2d_ref;
    use dtp::ops::conv::grad::{channel_sum_ref, deconv2d_backward_ref, TrainDeconv2d};
    use dtp::ops::conv::weight_grad::WeightGradScratch;
    let gpu = common::gpu();
    for (k, &([n, cin, h, w], [kh, kw], s, p)) in [
        ([5, 7, 1, 6], [1, 4], 1, 0),
        ([3, 9, 1, 2], [1, 5], 1, 0),
        ([2, 5, 3, 4], [3, 3], 2, 1),
    ]
    .iter()
    .enumerate()
    {
        let seed = common::seed(30 + k as u64);
        let cout = 11 + k;
        let x = Tensor::random(&[n, cin, h, w], seed, -1.0, 1.0);
        let weight = Tensor::random(&[cin, cout, kh, kw], seed + 1, -0.5, 0.5);
        let bias = Tensor::random(&[cout], seed + 2, -0.5, 0.5);
        let y = deconv2d_ref(&x, &weight, Some(&bias), (s, s), (p, p)).unwrap();
        let dy = Tensor::random(y.shape(), seed + 3, -1.0, 1.0);
        let (dx, dw) = deconv2d_backward_ref(&x, &dy, &weight, (s, s), (p, p)).unwrap();
        let db = channel_sum_ref(&dy).unwrap();
        // <deconv_W(x), dy> = <x, dx> = <W, dw>: the map is linear in x and in W.
        let y0 = deconv2d_ref(&x, &weight, None, (s, s), (p, p)).unwrap();
        let lhs = dot(y0.data(), dy.data());
        for (what, rhs) in [
            ("dx", dot(x.data(), dx.data())),
            ("dw", dot(weight.data(), dw.data())),
        ] {
            assert!(
                (lhs - rhs).abs() <= 1e-5 * lhs.abs().max(1.0),
                "case {k}: <y, dy> = {lhs} but <., {what}> = {rhs}"
            );
        }

        let layer = TrainDeconv2d::new(gpu, &weight, &bias, (s, s), (p, p)).unwrap();
        let (gx, gdy) = (gpu.upload(&x).unwrap(), gpu.upload(&dy).unwrap());
        let mut scratch = WeightGradScratch::default();
        let mut pass = gpu.pass();
        layer.record_pack(&mut pass).unwrap();
        let gy = layer.record_forward(&mut pass, &gx).unwrap();
        let gdx = layer.record_backward_input(&mut pass, &gx, &gdy).unwrap();
        let gdw = layer
            .record_backward_weight(&mut pass, &gx, &gdy, &mut scratch)
            .unwrap();
        let out = pass.finish(&[&gy, &gdx, &gdw]).unwrap();
        for ((what, got), want) in ["forward", "dx", "dw"].iter().zip(&out).zip([&y, &dx, &dw]) {
            assert_eq!(got.shape(), want.shape(), "case {k} {what}");
            common::assert_close(
                &format!("case {k}: deconv {what}"),
                got.data(),
                want.data(),
                1e-4,
            );
        }
        assert_eq!(db.shape(), &[cout]);
    }
}

fn model_values(fpl: &Fpl) -> Vec<f32> {
    fpl.named_tensors()
        .into_iter()
        .flat_map(|(_, t)| t.into_data())
        .collect()
}

/// One training step's outcome: the loss, the change of every tensor (the
/// weights' and the running statistics') and Adam's m after it.
struct StepOutcome {
    loss: f64,
    change: Vec<f32>,
    m: Vec<f32>,
}

fn outcome(trainer: &dtp::train::FplTrainer, loss: f64, before: &[f32]) -> StepOutcome {
    let after = model_values(&trainer.to_model().unwrap());
    let m = trainer.adam_state().unwrap().m;
    StepOutcome {
        loss,
        change: after.iter().zip(before).map(|(a, b)| a - b).collect(),
        m: m.iter().flat_map(|(_, t)| t.data().to_vec()).collect(),
    }
}

/// Three steps of the CPU reference from `fpl`, and beside each a step of
/// a trainer on `backend` on `other_xs`, restored from the reference's saved
/// state just before that step (weights, running statistics, moments, step
/// count): (reference, other) per step. Each comparison is then of one
/// step from one state, where Adam's moments and the running statistics
/// are no longer their initial zeros and ones.
fn steps_from_reference_states(
    backend: dtp::ops::Backend,
    fpl: &Fpl,
    adam: dtp::ops::train::adam::AdamConfig,
    (xs, other_xs, target): (&[Tensor], &[Tensor], &Tensor),
    state: &std::path::Path,
) -> Vec<(StepOutcome, StepOutcome)> {
    use dtp::ops::Backend;
    use dtp::train::FplTrainer;
    let mut cpu = FplTrainer::new(Backend::Cpu, fpl, adam).unwrap();
    (0..3)
        .map(|_| {
            cpu.save_state(state, &[]).unwrap();
            let before = model_values(&cpu.to_model().unwrap());
            let (mut other, _) = FplTrainer::restore(backend, state).unwrap();
            let a = cpu.step(xs, target).unwrap();
            let b = other.step(other_xs, target).unwrap();
            (outcome(&cpu, a, &before), outcome(&other, b, &before))
        })
        .collect()
}

/// `x` with every element moved by a relative `rel` (seeded): rounding as
/// large as the device's and a little larger.
fn nudged_tensor(x: &Tensor, rel: f32, seed: u64) -> Tensor {
    let r = Tensor::random(x.shape(), seed, -rel, rel);
    let data = x
        .data()
        .iter()
        .zip(r.data())
        .map(|(v, e)| v * (1.0 + e))
        .collect();
    Tensor::new(x.shape().to_vec(), data).unwrap()
}

/// Each of `xs` nudged (`nudged_tensor`, seeds `seed + i`).
fn nudged(xs: &[Tensor], rel: f32, seed: u64) -> Vec<Tensor> {
    xs.iter()
        .enumerate()
        .map(|(i, x)| nudged_tensor(x, rel, seed + i as u64))
        .collect()
}

/// `fpl` with every layer tensor nudged (seeds `seed + 7i`).
fn nudged_model(fpl: &Fpl, rel: f32, seed: u64) -> Fpl {
    let values = fpl
        .layer_tensors()
        .iter()
        .enumerate()
        .map(|(i, (_, t))| nudged_tensor(t, rel, seed + 7 * i as u64))
        .collect();
    fpl.with_layer_tensors(values).unwrap()
}

/// The worst of a step pair's relative L2 errors (change and m).
fn step_error(a: &StepOutcome, b: &StepOutcome) -> f64 {
    let rel = |x: &[f32], y: &[f32]| dtp::tensor::compare(x, y).rel_l2;
    rel(&b.change, &a.change).max(rel(&b.m, &a.m))
}

/// Three training steps on the device against the CPU references, each
/// from the same state (the reference's, saved and restored into a device
/// trainer before each step): the losses, each step's change of every
/// tensor (the weights' and the running statistics') and Adam's m after it.
/// Adam runs with eps 1, which makes its update nearly linear in the
/// gradient: with FPL's eps its first steps move each weight by about lr
/// times the sign of its gradient, and a gradient that is zero in exact
/// arithmetic (a bias before a training-mode norm: the batch mean removes
/// it; only the L2 term is left) flips sign with rounding.
///
/// The first step is the numerical check, within 1e-4. A ReLU input within
/// rounding of 0 (about one draw in ten puts one of the 75k of each step
/// there) flips its mask between two correct f32 computations, which moves
/// every gradient below it by up to 2%. Such a draw is ill-posed for a 1e-4
/// comparison, not a fault of either side, so the CPU first runs the same
/// step on inputs, and on inputs and every weight and statistic, nudged by
/// 2e-6 (relative): where a nudge alone moves a step past half its
/// tolerance, the draw is replaced (printed), up to 12 times (on GL about
/// a third of the draws are replaced). The later two check what a step carries over (the moments, the
/// step count in Adam's bias correction, the running statistics), which a
/// fault gets wrong by 10% or more, within 2e-2: on GL a mask flip the
/// input nudge does not reach reached 4.7e-3 there (1 run in 15), and
/// every step starts from the reference's state, so such flips do not
/// accumulate. tests/fpl_pytorch.rs checks FPL's own settings, and whole
/// 3-step runs, against float64.
#[test]
fn training_steps_on_gpu_match_cpu() {
    use dtp::ops::train::adam::AdamConfig;
    use dtp::ops::Backend;
    use dtp::train::{FplTrainer, FPL_ADAM};
    let gpu = common::gpu();
    let dir = common::temp_dir("fpl", "steps");
    let state = dir.join("state.safetensors");
    let adam = AdamConfig {
        lr: 0.01,
        eps: 1.0,
        ..FPL_ADAM
    };
    let tols = [1e-4, 2e-2, 2e-2];
    for (k, streams) in ["loc,ego,pose", "ego,pose"].into_iter().enumerate() {
        let mut seed = common::seed(40 + k as u64);
        let (fpl, xs, target) = (0..12)
            .find_map(|draw| {
                let fpl = perturbed(streams, seed);
                let xs = inputs(fpl.streams(), 13, seed ^ 3);
                let target = Tensor::random(&[13, 2, 15], seed ^ 4, -1.0, 1.0);
                let nudge = nudged(&xs, 2e-6, seed ^ 5);
                let probe = steps_from_reference_states(
                    Backend::Cpu,
                    &fpl,
                    adam,
                    (&xs, &nudge, &target),
                    &state,
                );
                // The first step again with every weight and statistic
                // nudged too: a device's rounding enters at every layer,
                // which an input nudge alone may not reach.
                let shaken = nudged_model(&fpl, 2e-6, seed ^ 6);
                let first = |model: &Fpl, xs: &[Tensor]| {
                    let mut t = FplTrainer::new(Backend::Cpu, model, adam).unwrap();
                    let before = model_values(model);
                    let loss = t.step(xs, &target).unwrap();
                    outcome(&t, loss, &before)
                };
                let everywhere = step_error(&first(&fpl, &xs), &first(&shaken, &nudge)) / tols[0];
                let worst = probe
                    .iter()
                    .zip(tols)
                    .map(|((a, b), tol)| step_error(a, b) / tol)
                    .fold(everywhere, f64::max);
                if worst < 0.5 {
                    return Some((fpl, xs, target));
                }
                eprintln!(
                    "{streams}: draw {draw} (seed {seed}) has a ReLU input within rounding of 0: \
                     a 2e-6 nudge moves a step by {worst:.2} of its tolerance; drawing again"
                );
                seed = seed.wrapping_add(0x9E37_79B9);
                None
            })
            .unwrap_or_else(|| panic!("{streams}: 12 draws all ill-conditioned"));
        common::assert_close(
            &format!("{streams}: the trainers' eval forward"),
            FplTrainer::new(Backend::Gpu(gpu), &fpl, adam)
                .unwrap()
                .predict(&xs)
                .unwrap()
                .data(),
            FplTrainer::new(Backend::Cpu, &fpl, adam)
                .unwrap()
                .predict(&xs)
                .unwrap()
                .data(),
            1e-4,
        );
        let steps =
            steps_from_reference_states(Backend::Gpu(gpu), &fpl, adam, (&xs, &xs, &target), &state);
        for (i, ((cpu, dev), tol)) in steps.iter().zip(tols).enumerate() {
            let step = i + 1;
            assert!(
                ((cpu.loss - dev.loss) / cpu.loss).abs() < tol / 10.0,
                "{streams} step {step}: loss CPU {}, GPU {}",
                cpu.loss,
                dev.loss
            );
            common::assert_close(
                &format!("{streams}: change of the model in step {step}"),
                &dev.change,
                &cpu.change,
                tol,
            );
            common::assert_close(
                &format!("{streams}: Adam m after step {step}"),
                &dev.m,
                &cpu.m,
                tol,
            );
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// 1 step, save, restore, 2 steps is bit-identical to 3 steps, on both
/// backends; the lr set before saving comes back.
#[test]
fn resumed_training_is_exact() {
    use dtp::ops::Backend;
    use dtp::train::{FplTrainer, FPL_ADAM};
    let dir = common::temp_dir("fpl", "resume");
    let seed = common::seed(50);
    let fpl = perturbed("loc,ego", seed);
    let xs = inputs(fpl.streams(), 7, seed ^ 5);
    let target = Tensor::random(&[7, 2, 15], seed ^ 6, -1.0, 1.0);
    for (name, backend) in [("cpu", Backend::Cpu), ("gpu", Backend::Gpu(common::gpu()))] {
        let mut straight = FplTrainer::new(backend, &fpl, FPL_ADAM).unwrap();
        straight.set_lr(5e-4);
        let mut resumed = FplTrainer::new(backend, &fpl, FPL_ADAM).unwrap();
        resumed.set_lr(5e-4);
        let mut losses = vec![straight.step(&xs, &target).unwrap()];
        let first = resumed.step(&xs, &target).unwrap();
        assert_eq!(first, losses[0]);
        let path = dir.join(format!("{name}.safetensors"));
        resumed
            .save_state(&path, &[("epoch", "4".to_string())])
            .unwrap();
        let (mut resumed, meta) = FplTrainer::restore(backend, &path).unwrap();
        assert_eq!(meta["epoch"], "4");
        assert_eq!(resumed.lr(), 5e-4);
        assert_eq!(resumed.steps(), 1);
        for _ in 0..2 {
            losses.push(straight.step(&xs, &target).unwrap());
            let l = resumed.step(&xs, &target).unwrap();
            assert_eq!(l, *losses.last().unwrap(), "{name}: resumed loss");
        }
        assert_eq!(
            model_values(&resumed.to_model().unwrap()),
            model_values(&straight.to_model().unwrap()),
            "{name}: resumed model differs"
        );
        let (a, b) = (
            straight.adam_state().unwrap(),
            resumed.adam_state().unwrap(),
        );
        assert_eq!(a.step, b.step);
        for ((na, ta), (nb, tb)) in a.m.iter().chain(&a.v).zip(b.m.iter().chain(&b.v)) {
            assert_eq!(na, nb);
            assert_eq!(ta.data(), tb.data(), "{name}: moment of `{na}`");
        }
    }
    // A plain weights file is not a training state; a bad target is named.
    let plain = dir.join("plain.safetensors");
    fpl.save(&plain).unwrap();
    let e = FplTrainer::restore(Backend::Cpu, &plain).err().unwrap();
    assert!(e.to_string().contains("not an FPL training state"), "{e}");
    let mut t = FplTrainer::new(Backend::Cpu, &fpl, FPL_ADAM).unwrap();
    let e = t.step(&xs, &Tensor::zeros(&[7, 3, 10])).unwrap_err();
    assert!(e.to_string().contains("[7, 2, 15]"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `Fpl::random` is Chainer's default init, the same for the same seed:
/// LeCun normal weights (std 1/sqrt(shape[1] * k)), zero biases, identity norms.
#[test]
fn random_init_is_seeded_lecun_normal() {
    let streams = FplStreams::all();
    let a = Fpl::random(&streams, FplTarget::Displacement, 7);
    let b = Fpl::random(&streams, FplTarget::Displacement, 7);
    let c = Fpl::random(&streams, FplTarget::Displacement, 8);
    assert_eq!(model_values(&a), model_values(&b));
    assert_ne!(model_values(&a), model_values(&c));
    for (name, t) in a.named_tensors() {
        let d = t.data();
        if name.ends_with("conv.weight") || name.ends_with("head.weight") {
            let s = t.shape();
            let want = 1.0 / ((s[1] * s[2]) as f64).sqrt();
            let n = d.len() as f64;
            let mean = d.iter().map(|v| *v as f64).sum::<f64>() / n;
            let std = (d.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
            // The sample std of n normals is within a few 1/sqrt(2n) of the truth.
            let slack = 5.0 / (2.0 * n).sqrt();
            assert!(
                (std / want - 1.0).abs() < slack && mean.abs() < 5.0 * want / n.sqrt(),
                "{name}: mean {mean}, std {std}, LeCun std {want}"
            );
        } else if name.ends_with("running_var") || name.ends_with("bn.weight") {
            assert!(d.iter().all(|v| *v == 1.0), "{name}");
        } else if !name.starts_with("norm.") {
            assert!(d.iter().all(|v| *v == 0.0), "{name}");
        }
    }
}
