//! The whole ResNet-18 on the GPU against the CPU reference, and loading
//! checkpoints: prefixes, dtypes, and every kind of bad file.

mod common;

use common::{assert_close, gpu, seed};
use dtp::models::weights::{save, SaveDtype, Weights};
use dtp::models::{GpuResNet18, ResNet18};
use dtp::ops::ConvAlgo;
use dtp::ops::KernelPolicy;
use dtp::Tensor;

/// `algo` `None`: the default, each layer's kernel by `KernelPolicy::for_gpu`.
fn check_gpu_vs_cpu(batch: usize, h: usize, w: usize, algo: Option<ConvAlgo>, salt: u64) {
    let s = seed(salt);
    let model = ResNet18::random(18, s);
    let x = Tensor::random(&[batch, 18, h, w], s + 7, 0.0, 1.0);
    let expect = model.forward_cpu(&x).unwrap();
    assert_eq!(expect.shape(), [batch, 30]);
    let mut g = GpuResNet18::new(gpu(), &model).unwrap();
    if algo.is_some() {
        g.set_kernels(KernelPolicy {
            conv: algo,
            ..KernelPolicy::for_gpu(gpu()).unwrap()
        });
    }
    let got = g.forward(gpu(), &x).unwrap();
    assert_close(
        &format!("resnet18 {algo:?} batch {batch} {h}x{w}"),
        got.data(),
        expect.data(),
        1e-4,
    );
}

#[test]
fn gpu_matches_cpu_batch1_224() {
    check_gpu_vs_cpu(1, 224, 224, None, 1);
}

#[test]
fn gpu_matches_cpu_batch3_224() {
    check_gpu_vs_cpu(3, 224, 224, None, 2);
}

#[test]
fn gpu_matches_cpu_odd_sizes_every_kernel() {
    for (i, algo) in [
        ConvAlgo::Direct,
        ConvAlgo::RegisterTiled,
        ConvAlgo::WorkgroupTiled,
    ]
    .into_iter()
    .enumerate()
    {
        check_gpu_vs_cpu(1, 100, 60, Some(algo), 10 + i as u64);
    }
    // The default: the register-blocked kernels on CPU adapters.
    check_gpu_vs_cpu(3, 100, 60, None, 20);
}

fn tmp(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("dtp-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn loads_every_prefix_and_dtype() {
    let model = ResNet18::random(18, seed(30));
    let x = Tensor::random(&[1, 18, 40, 36], seed(31), 0.0, 1.0);
    let expect = model.forward_cpu(&x).unwrap();
    for prefix in ["", "module.resnet18.", "resnet18."] {
        for dtype in [SaveDtype::F32, SaveDtype::F16, SaveDtype::BF16] {
            let path = tmp(&format!("w{prefix}{dtype:?}.safetensors"));
            model.save(&path, prefix, dtype).unwrap();
            let loaded = ResNet18::load(&path).unwrap();
            assert_eq!(loaded.in_channels, 18);
            let got = loaded.forward_cpu(&x).unwrap();
            let tol = if dtype == SaveDtype::F32 { 1e-6 } else { 0.05 };
            assert_close(
                &format!("{prefix:?} {dtype:?}"),
                got.data(),
                expect.data(),
                tol,
            );
        }
    }
}

#[test]
fn reads_input_channels_from_conv1() {
    let path = tmp("m4.safetensors");
    ResNet18::random(8, 1)
        .save(&path, "", SaveDtype::F32)
        .unwrap();
    assert_eq!(ResNet18::load(&path).unwrap().in_channels, 8);
}

fn saved_with(edit: impl FnOnce(&mut Vec<(String, Tensor)>)) -> std::path::PathBuf {
    let model = ResNet18::random(18, 5);
    let mut named: Vec<(String, Tensor)> = model
        .named_tensors()
        .into_iter()
        .map(|(n, t)| (n, t.clone()))
        .collect();
    edit(&mut named);
    let path = tmp(&format!("edited{}.safetensors", rand_name()));
    let refs: Vec<(String, &Tensor)> = named.iter().map(|(n, t)| (n.clone(), t)).collect();
    save(&path, &refs, SaveDtype::F32).unwrap();
    path
}

fn rand_name() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    N.fetch_add(1, Ordering::Relaxed)
}

fn load_err(path: &std::path::Path) -> String {
    match ResNet18::load(path) {
        Ok(_) => panic!("{} loaded but should not", path.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn missing_tensor_is_named() {
    let p = saved_with(|v| v.retain(|(n, _)| n != "layer3.1.bn2.running_var"));
    let e = load_err(&p);
    assert!(
        e.contains("layer3.1.bn2.running_var") && e.contains("missing"),
        "{e}"
    );
}

#[test]
fn wrong_shape_is_named_with_both_shapes() {
    let p = saved_with(|v| {
        for (n, t) in v.iter_mut() {
            if n == "layer2.0.conv1.weight" {
                *t = Tensor::zeros(&[128, 64, 3, 1]);
            }
        }
    });
    let e = load_err(&p);
    assert!(
        e.contains("layer2.0.conv1.weight")
            && e.contains("[128, 64, 3, 3]")
            && e.contains("[128, 64, 3, 1]"),
        "{e}"
    );
}

#[test]
fn odd_conv1_channels_rejected() {
    // 3 (RGB) or 2m flows with m in 1..=9; anything else names conv1.
    let conv1 = |shape: &'static [usize]| {
        saved_with(move |v| {
            for (n, t) in v.iter_mut() {
                if n == "conv1.weight" {
                    *t = Tensor::zeros(shape);
                }
            }
        })
    };
    let p = conv1(&[64, 5, 7, 7]);
    let e = load_err(&p);
    assert!(
        e.contains("conv1.weight") && e.contains("2m flow channels"),
        "{e}"
    );
    let p = conv1(&[64, 20, 7, 7]);
    let e = load_err(&p);
    assert!(e.contains("conv1.weight") && e.contains("1..=9"), "{e}");
    let e = load_err(&conv1(&[64, 3, 7]));
    assert!(
        e.contains("conv1.weight") && e.contains("[64, C, 7, 7]"),
        "{e}"
    );
}

#[test]
fn unused_tensor_rejected_but_num_batches_tracked_ignored() {
    let p = saved_with(|v| {
        v.push(("bn1.num_batches_tracked".into(), Tensor::zeros(&[1])));
    });
    ResNet18::load(&p).unwrap();
    let p = saved_with(|v| v.push(("fc2.weight".into(), Tensor::zeros(&[3]))));
    let e = load_err(&p);
    assert!(e.contains("fc2.weight") && e.contains("not used"), "{e}");
}

#[test]
fn non_finite_weight_rejected() {
    let p = saved_with(|v| {
        for (n, t) in v.iter_mut() {
            if n == "fc.bias" {
                t.data_mut()[3] = f32::NAN;
            }
        }
    });
    let e = load_err(&p);
    assert!(e.contains("fc.bias") && e.contains("non-finite"), "{e}");
}

#[test]
fn unsupported_dtype_is_named() {
    let path = tmp("i32.safetensors");
    let data = vec![0u8; 64 * 18 * 49 * 4];
    let view =
        safetensors::tensor::TensorView::new(safetensors::Dtype::I32, vec![64, 18, 7, 7], &data)
            .unwrap();
    std::fs::write(
        &path,
        safetensors::serialize([("conv1.weight", view)], &None).unwrap(),
    )
    .unwrap();
    let e = load_err(&path);
    assert!(e.contains("conv1.weight") && e.contains("I32"), "{e}");
}

#[test]
fn truncated_and_foreign_files_rejected() {
    let good = tmp("good.safetensors");
    ResNet18::random(18, 3)
        .save(&good, "", SaveDtype::F32)
        .unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let truncated = tmp("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() - 1000]).unwrap();
    let e = load_err(&truncated);
    assert!(
        e.contains("truncated.safetensors") && e.contains("truncated"),
        "{e}"
    );
    let header_cut = tmp("headercut.safetensors");
    std::fs::write(&header_cut, &bytes[..40]).unwrap();
    let e = load_err(&header_cut);
    assert!(e.contains("headercut.safetensors"), "{e}");
    let foreign = tmp("foreign.safetensors");
    std::fs::write(
        &foreign,
        b"PK\x03\x04 this is a zip file, as a .pth checkpoint is",
    )
    .unwrap();
    // Read as a PyTorch zip checkpoint (by its first bytes, not its name).
    let e = load_err(&foreign);
    assert!(
        e.contains("foreign.safetensors") && e.contains("not a readable zip archive"),
        "{e}"
    );
    let e = load_err(&tmp("does-not-exist.safetensors"));
    assert!(e.contains("does-not-exist.safetensors"), "{e}");
}

#[test]
fn bad_inputs_rejected() {
    let model = ResNet18::random(18, 4);
    let e = model
        .forward_cpu(&Tensor::zeros(&[1, 3, 32, 32]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("[N, 18, H, W]"), "{e}");
    let mut x = Tensor::zeros(&[2, 18, 8, 8]);
    x.data_mut()[18 * 64 + 5] = f32::INFINITY;
    let e = model.forward_cpu(&x).unwrap_err().to_string();
    assert!(
        e.contains("non-finite") && e.contains("[1, 0, 0, 5]"),
        "{e}"
    );
    let g = GpuResNet18::new(gpu(), &model).unwrap();
    assert!(g.forward(gpu(), &x).is_err());
    let e = g
        .forward(gpu(), &Tensor::zeros(&[1, 18, 8]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("[N, 18, H, W]"), "{e}");
    let _ = Weights::open(tmp("nothing")).err().unwrap();
}
