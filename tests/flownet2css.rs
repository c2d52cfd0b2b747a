//! The whole FlowNet2-CSS on the GPU against the CPU reference with random
//! weights initialised as the public code does, checkpoint loading and its
//! errors, bad inputs, and `dtp flow` end to end.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{assert_close, gpu, seed};
use dtp::data::flo::{read_flo, write_flo, write_flow_png};
use dtp::data::image_folder::read_rgb;
use dtp::flow::frame_pair;
use dtp::models::flownet2css::{architecture, macs, run_size, GpuFlowNet2Css};
use dtp::models::weights::{save, SaveDtype, Weights};
use dtp::models::FlowNet2Css;
use dtp::Tensor;

/// One random model per test binary: 116 M parameters take a while to draw.
fn model() -> &'static FlowNet2Css {
    static M: OnceLock<FlowNet2Css> = OnceLock::new();
    M.get_or_init(|| FlowNet2Css::random(seed(1)))
}

fn gpu_model() -> &'static GpuFlowNet2Css {
    static M: OnceLock<GpuFlowNet2Css> = OnceLock::new();
    M.get_or_init(|| GpuFlowNet2Css::new(gpu(), model()).unwrap())
}

/// Frame pairs 0..255 with some structure (a smooth pattern plus noise), so
/// correlation and warping see more than noise.
fn frames(n: usize, h: usize, w: usize, s: u64) -> Tensor {
    let noise = Tensor::random(&[n, 3, 2, h, w], s, -20.0, 20.0);
    Tensor::from_fn(&[n, 3, 2, h, w], |i| {
        let (x, y) = ((i % w) as f32, ((i / w) % h) as f32);
        let f = ((i / (h * w)) % 2) as f32;
        let c = ((i / (2 * h * w)) % 3) as f32;
        let base = 128.0 + 80.0 * ((x - 3.0 * f) * 0.21 + c).sin() * (y * 0.13).cos();
        (base + noise.data()[i]).clamp(0.0, 255.0)
    })
}

fn check_gpu_vs_cpu(n: usize, h: usize, w: usize, salt: u64) {
    let x = frames(n, h, w, seed(salt));
    let expect = model().forward_cpu(&x).unwrap();
    assert_eq!(expect.shape(), [n, 2, h, w]);
    assert!(expect.first_non_finite().is_none());
    let (got, mem) = gpu_model().forward_with_memory(gpu(), &x).unwrap();
    assert_eq!(got.shape(), [n, 2, h, w]);
    assert!(mem.peak_bytes > gpu_model().weight_bytes());
    let what = format!("flownet2css batch {n} {h}x{w}");
    eprintln!(
        "{what}: {}",
        dtp::tensor::compare(got.data(), expect.data())
    );
    assert_close(&what, got.data(), expect.data(), 1e-3);
    // What the pipeline crops from: the same flow, left on the device.
    let on_device = gpu_model().forward_on_device(gpu(), &x).unwrap();
    assert_eq!(on_device.shape, [n, 2, h, w]);
    let on_device = gpu().download(&on_device).unwrap();
    assert_eq!(on_device.data(), got.data(), "{what}: device-resident flow");
}

#[test]
fn gpu_matches_cpu_64x64() {
    check_gpu_vs_cpu(1, 64, 64, 10);
}

#[test]
fn gpu_matches_cpu_128x192() {
    check_gpu_vs_cpu(1, 128, 192, 11);
}

/// Batch 2 at a size that is not a multiple of 64: resized to 64x128 and
/// back, the flow rescaled.
#[test]
fn gpu_matches_cpu_batch2_resized() {
    check_gpu_vs_cpu(2, 70, 100, 12);
}

#[test]
fn architecture_matches_the_public_checkpoint() {
    let a = architecture();
    let names: Vec<String> = a.layers().into_iter().map(|(n, _)| n).collect();
    assert_eq!(names.len(), 24 + 23 + 23);
    for n in [
        "flownetc.conv1.0",
        "flownetc.conv_redir.0",
        "flownetc.conv3_1.0",
        "flownetc.upsampled_flow6_to_5",
        "flownets_1.deconv5.0",
        "flownets_2.predict_flow2",
    ] {
        assert!(names.iter().any(|x| x == n), "{n} missing");
    }
    // FlowNetC: 39,175,298 as in the public code's comment. FlowNetS: its
    // comment (38,676,504) is for 6 input channels; with 12, conv1 has
    // 6 * 64 * 49 = 18,816 more (and the comment is 2 short).
    let count = |l: Vec<(String, &dtp::models::flownet2css::LayerSpec)>| -> usize {
        l.iter().map(|(_, s)| s.parameters()).sum()
    };
    assert_eq!(count(a.flownetc.layers()), 39_175_298);
    assert_eq!(count(a.flownets_1.layers()), 38_676_504 + 18_816 + 2);
    assert_eq!(a.parameters(), 116_565_942);
    // Upsampled flows: bias in FlowNetC only.
    let keys: Vec<String> = model()
        .named_tensors()
        .into_iter()
        .map(|(n, _)| n)
        .collect();
    assert!(keys.contains(&"flownetc.upsampled_flow3_to_2.bias".to_string()));
    assert!(!keys.contains(&"flownets_1.upsampled_flow3_to_2.bias".to_string()));
    assert!(keys.contains(&"flownets_2.deconv2.0.bias".to_string()));
    assert_eq!(run_size(720, 1280), (704, 1280));
    assert_eq!(run_size(70, 100), (64, 128));
    assert!(macs(1, 384, 512).unwrap() > 50_000_000_000);
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dtp-flownet-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// The random model saved once as BF16 with the `module.` prefix (half the
/// size of F32), shared by the tests that need a checkpoint on disk.
fn bf16_checkpoint() -> &'static Path {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| {
        let p = tmp("module-bf16.safetensors");
        model().save(&p, "module.", SaveDtype::BF16).unwrap();
        p
    })
}

fn bf16(v: f32) -> f32 {
    half::bf16::from_f32(v).to_f32()
}

#[test]
fn loads_with_prefix_and_bf16_on_host_and_device() {
    let loaded = FlowNet2Css::load(bf16_checkpoint()).unwrap();
    for ((name, a), (_, b)) in model().named_tensors().iter().zip(loaded.named_tensors()) {
        let want: Vec<f32> = a.data().iter().map(|&v| bf16(v)).collect();
        assert_eq!(b.data(), &want[..], "{name}");
    }
    // The device model loaded straight from the file runs as the one
    // uploaded from the host (same BF16-rounded weights).
    let g = GpuFlowNet2Css::load(gpu(), bf16_checkpoint()).unwrap();
    assert_eq!(g.parameters(), 116_565_942);
    let x = frames(1, 64, 64, seed(20));
    let from_file = g.forward(gpu(), &x).unwrap();
    let from_host = GpuFlowNet2Css::new(gpu(), &loaded)
        .unwrap()
        .forward(gpu(), &x)
        .unwrap();
    assert_close("load vs upload", from_file.data(), from_host.data(), 1e-6);
}

/// A small checkpoint holding `tensors`, to provoke one loading error.
fn small_checkpoint(name: &str, tensors: &[(&str, Tensor)]) -> PathBuf {
    let p = tmp(name);
    let refs: Vec<(String, &Tensor)> = tensors.iter().map(|(n, t)| (n.to_string(), t)).collect();
    save(&p, &refs, SaveDtype::F32).unwrap();
    p
}

fn load_err(p: &Path) -> String {
    match FlowNet2Css::load(p) {
        Ok(_) => panic!("{} loaded", p.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_checkpoints_are_named() {
    let conv1 = || Tensor::zeros(&[64, 3, 7, 7]);
    let p = small_checkpoint(
        "wrong-shape.safetensors",
        &[("flownetc.conv1.0.weight", Tensor::zeros(&[64, 6, 7, 7]))],
    );
    let e = load_err(&p);
    assert!(
        e.contains("flownetc.conv1.0.weight")
            && e.contains("[64, 3, 7, 7]")
            && e.contains("[64, 6, 7, 7]"),
        "{e}"
    );
    let p = small_checkpoint(
        "missing.safetensors",
        &[("flownetc.conv1.0.weight", conv1())],
    );
    let e = load_err(&p);
    assert!(
        e.contains("flownetc.conv1.0.bias") && e.contains("missing"),
        "{e}"
    );
    // The GPU loader reports the same, before uploading anything else.
    let e = GpuFlowNet2Css::load(gpu(), &p).err().unwrap().to_string();
    assert!(e.contains("flownetc.conv1.0.bias"), "{e}");
    // A ResNet-18 checkpoint is not a FlowNet.
    let p = small_checkpoint(
        "resnet.safetensors",
        &[("conv1.weight", Tensor::zeros(&[64, 18, 7, 7]))],
    );
    let e = load_err(&p);
    assert!(
        e.contains("flownetc.conv1.0.weight") && e.contains("missing"),
        "{e}"
    );
    let mut bad = conv1();
    bad.data_mut()[5] = f32::NAN;
    let p = small_checkpoint("nan.safetensors", &[("flownetc.conv1.0.weight", bad)]);
    let e = load_err(&p);
    assert!(
        e.contains("flownetc.conv1.0.weight") && e.contains("non-finite"),
        "{e}"
    );
    let p = tmp("truncated.safetensors");
    let bytes = std::fs::read(small_checkpoint(
        "t.safetensors",
        &[("flownetc.conv1.0.weight", conv1())],
    ))
    .unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 100]).unwrap();
    let e = load_err(&p);
    assert!(
        e.contains("truncated.safetensors") && e.contains("truncated"),
        "{e}"
    );
    let e = load_err(&tmp("nope.safetensors"));
    assert!(e.contains("nope.safetensors"), "{e}");
}

#[test]
fn unused_tensors_are_an_error() {
    // The whole checkpoint plus the FlowNet2 fusion network's first layer:
    // a full FlowNet2 checkpoint, which must not load as FlowNet2-CSS.
    let w = Weights::open(bf16_checkpoint()).unwrap();
    let mut named: Vec<(String, Tensor)> = w
        .keys()
        .map(|k| (k.to_string(), w.tensor_any(k).unwrap()))
        .collect();
    named.push((
        "module.flownetfusion.conv0.0.weight".into(),
        Tensor::zeros(&[64, 11, 3, 3]),
    ));
    let p = tmp("flownet2.safetensors");
    let refs: Vec<(String, &Tensor)> = named.iter().map(|(n, t)| (n.clone(), t)).collect();
    save(&p, &refs, SaveDtype::BF16).unwrap();
    let e = load_err(&p);
    assert!(
        e.contains("flownetfusion.conv0.0.weight") && e.contains("not used"),
        "{e}"
    );
}

#[test]
fn bad_inputs_are_rejected() {
    let m = model();
    let e = m
        .forward_cpu(&Tensor::zeros(&[1, 6, 64, 64]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("[N, 3, 2, H, W]"), "{e}");
    let e = m
        .forward_cpu(&Tensor::zeros(&[1, 3, 2, 63, 80]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("at least 64"), "{e}");
    let mut x = Tensor::zeros(&[1, 3, 2, 64, 64]);
    x.data_mut()[2 * 4096 + 7] = f32::NAN;
    let e = gpu_model().forward(gpu(), &x).unwrap_err().to_string();
    assert!(
        e.contains("non-finite") && e.contains("[0, 1, 0, 0, 7]"),
        "{e}"
    );
    let e = gpu_model()
        .forward(gpu(), &Tensor::zeros(&[1, 3, 2, 32, 640]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("at least 64"), "{e}");
}

fn png(path: &Path, img: &image::RgbImage) {
    img.save(path).unwrap();
}

/// A textured image and the same image shifted right by `dx` pixels.
fn shifted_pair(w: u32, h: u32, dx: u32) -> (image::RgbImage, image::RgbImage) {
    let tex = |x: u32, y: u32| {
        let v = ((x as f32 * 0.37).sin() * (y as f32 * 0.23).cos() * 100.0 + 128.0) as u8;
        image::Rgb([v, v.wrapping_mul(3), 255 - v])
    };
    let a = image::RgbImage::from_fn(w, h, tex);
    let b = image::RgbImage::from_fn(w, h, |x, y| tex(x.saturating_sub(dx), y));
    (a, b)
}

/// `dtp flow` on a pair whose second frame is the first shifted by 3
/// pixels: with random weights the flow is meaningless, but it must be
/// finite, full size, and round-trip through .flo and the visualisation.
#[test]
fn flow_command_writes_flo_and_visualisation() {
    let (a, b) = shifted_pair(100, 72, 3);
    let (pa, pb) = (tmp("a.png"), tmp("b.png"));
    png(&pa, &a);
    png(&pb, &b);
    let (out, viz) = (tmp("out.flo"), tmp("out.png"));
    let status = common::dtp_command()
        .arg("flow")
        .arg("--weights")
        .arg(bf16_checkpoint())
        .args([&pa, &pb])
        .arg("-o")
        .arg(&out)
        .arg("--viz")
        .arg(&viz)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let flow = read_flo(&out).unwrap();
    assert_eq!(flow.shape(), [2, 72, 100]);
    assert!(flow.first_non_finite().is_none());
    let img = image::open(&viz).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (100, 72));
    // The command's flow is the library's on the same pair.
    let x = frame_pair(&read_rgb(&pa).unwrap(), &read_rgb(&pb).unwrap(), [&pa, &pb]).unwrap();
    let g = GpuFlowNet2Css::load(gpu(), bf16_checkpoint()).unwrap();
    let lib = g.forward(gpu(), &x).unwrap();
    assert_close("dtp flow vs library", flow.data(), lib.data(), 1e-6);
    // And .flo + PNG writers agree with the reader.
    let again = tmp("again.flo");
    write_flo(&again, &flow).unwrap();
    assert_eq!(read_flo(&again).unwrap(), flow);
    write_flow_png(tmp("again.png"), &flow).unwrap();
}

#[test]
fn flow_command_rejects_bad_images() {
    let run = |args: &[&Path]| {
        let out = common::dtp_command()
            .arg("flow")
            .arg("--weights")
            .arg(tmp("never-read.safetensors"))
            .args(args)
            .arg("-o")
            .arg(tmp("x.flo"))
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let (a, b) = shifted_pair(100, 72, 3);
    let (pa, pb) = (tmp("ok-a.png"), tmp("ok-b.png"));
    png(&pa, &a);
    png(&pb, &b);
    let (small, _) = shifted_pair(100, 40, 0);
    let ps = tmp("small.png");
    png(&ps, &small);
    let (other, _) = shifted_pair(120, 72, 0);
    let po = tmp("other.png");
    png(&po, &other);
    let junk = tmp("junk.png");
    std::fs::write(&junk, b"not an image at all").unwrap();

    let e = run(&[&pa, &po]);
    assert!(
        e.contains("differ in size") && e.contains("100x72") && e.contains("120x72"),
        "{e}"
    );
    let e = run(&[&ps, &ps]);
    assert!(e.contains("small.png") && e.contains("at least 64"), "{e}");
    let e = run(&[&pa, &junk]);
    assert!(
        e.contains("junk.png") && e.contains("cannot read the image"),
        "{e}"
    );
    let e = run(&[&pa, &tmp("missing.png")]);
    assert!(e.contains("missing.png"), "{e}");
    // Images fine: now the weights are read, and their absence named.
    let e = run(&[&pa, &pb]);
    assert!(e.contains("never-read.safetensors"), "{e}");
}
