//! FPL (docs/fpl.md): the stream set's parsing, the weights file, the
//! device forward (batch norms folded) against the CPU reference, and the
//! channel-copy kernel its fusion uses, on random inputs with fresh seeds,
//! N = 13, poisoned outputs.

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
    assert_eq!(y.shape(), &[3, 3, 15]);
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
