//! YOLOv3: the Darknet reader (counts, corrupt cfg and weights), the new ops
//! against their references, the whole network on the device against the
//! CPU reference, and hand-made cases of decoding, NMS and letterboxing.

mod common;

use std::path::Path;

use common::{assert_close, gpu, seed};
use dtp::detect::yolo::{candidates, nms, postprocess, Letterbox, YoloSettings};
use dtp::detect::Detection;
use dtp::models::darknet::{read_weights, Cfg, LayerKind};
use dtp::models::{GpuYoloV3, YoloV3};
use dtp::ops::channels::Channels;
use dtp::ops::detect::yolo::{yolo_decode, yolo_decode_ref, YoloHead};
use dtp::ops::image::resample::{resize_into, resize_ref, Filter, FlowScale};
use dtp::Tensor;

/// Every layer kind YOLOv3 has, a few channels wide: a route of one layer,
/// a route joining an upsampling and a convolution that another convolution
/// also reads, a shortcut whose residual is a convolution read twice, two
/// heads (one with a bias convolution at full resolution).
const TINY_CFG: &str = "[net]
channels=3
width=64
height=64

[convolutional]
batch_normalize=1
filters=8
size=3
stride=1
pad=1
activation=leaky

[convolutional]
batch_normalize=1
filters=16
size=3
stride=2
pad=1
activation=leaky

[convolutional]
batch_normalize=1
filters=8
size=1
stride=1
pad=1
activation=leaky

[convolutional]
batch_normalize=1
filters=16
size=3
stride=1
pad=1
activation=leaky

[shortcut]
from=-3
activation=linear

[convolutional]
size=1
stride=1
pad=1
filters=18
activation=linear

[yolo]
mask = 0,1
anchors = 10,13,  16,30,  33,23
classes=4
num=3

[route]
layers = -3

[convolutional]
batch_normalize=1
filters=8
size=1
stride=1
pad=1
activation=leaky

[upsample]
stride=2

[route]
layers = -1, 0

[convolutional]
size=1
stride=1
pad=1
filters=18
activation=linear

[yolo]
mask = 1,2
anchors = 10,13,  16,30,  33,23
classes=4
num=3
";

fn tiny() -> Cfg {
    Cfg::parse(Path::new("tiny.cfg"), TINY_CFG).unwrap()
}

fn tmp(name: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!("dtp-yolo-{}-{name}", std::process::id()))
}

#[test]
fn yolov3_cfg_has_darknets_layer_counts_and_flops() {
    let cfg = Cfg::yolov3();
    let count = |f: fn(&LayerKind) -> bool| cfg.layers.iter().filter(|l| f(&l.kind)).count();
    assert_eq!(cfg.layers.len(), 107);
    assert_eq!(count(|k| matches!(k, LayerKind::Conv { .. })), 75);
    assert_eq!(
        count(|k| matches!(
            k,
            LayerKind::Conv {
                batch_normalize: true,
                ..
            }
        )),
        72
    );
    assert_eq!(count(|k| matches!(k, LayerKind::Shortcut { .. })), 23);
    assert_eq!(count(|k| matches!(k, LayerKind::Route { .. })), 4);
    assert_eq!(count(|k| matches!(k, LayerKind::Upsample { .. })), 2);
    let heads: Vec<usize> = cfg.heads().iter().map(|(i, _)| *i).collect();
    assert_eq!(heads, [82, 94, 106]);
    assert_eq!(cfg.weight_floats(), 62_001_757);
    let model = YoloV3::random(Cfg::yolov3(), 1);
    assert_eq!(model.parameters(), 62_001_757);
    // Darknet prints 65.9 and 140.7 BFLOPs (2 per multiply-add).
    let gflop = |s| 2.0 * cfg.macs(s, s).unwrap() as f64 / 1e9;
    assert!((gflop(416) - 65.9).abs() < 0.05, "{}", gflop(416));
    assert!((gflop(608) - 140.7).abs() < 0.05, "{}", gflop(608));
    let shapes = cfg.shapes(416, 416).unwrap();
    assert_eq!(shapes[82], [255, 13, 13]);
    assert_eq!(shapes[94], [255, 26, 26]);
    assert_eq!(shapes[106], [255, 52, 52]);
}

#[test]
fn corrupt_cfg_names_the_line() {
    let cases = [
        ("filters=16", "filters=sixteen", 16, "not a valid number"),
        ("[upsample]", "[maxpool]", 66, "[maxpool] is not supported"),
        ("layers = -3", "layers = -30", 56, "not an earlier layer"),
        ("stride=2\npad=1", "stride=2\npad=1\ngroups=2", 20, "groups"),
        (
            "activation=leaky\n\n[shortcut]",
            "activation=mish\n\n[shortcut]",
            36,
            "mish",
        ),
        (
            "classes=4\nnum=3\n\n[route]",
            "classes=5\nnum=3\n\n[route]",
            49,
            "input channels",
        ),
        (
            "[route]\nlayers = -1, 0",
            "[route]\nlayers = -1, 0\noops",
            71,
            "neither",
        ),
    ];
    for (from, to, line, what) in cases {
        assert!(TINY_CFG.contains(from), "{from}");
        let text = TINY_CFG.replacen(from, to, 1);
        let err = Cfg::parse(Path::new("bad.cfg"), &text)
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with(&format!("bad.cfg:{line}:")) && err.contains(what),
            "{to}: {err}"
        );
    }
    // A route of differently sized maps is found when the sizes are known.
    let text = TINY_CFG.replacen("layers = -1, 0", "layers = -1, 1", 1);
    let err = Cfg::parse(Path::new("bad.cfg"), &text)
        .unwrap()
        .shapes(32, 32)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("bad.cfg:69:") && err.contains("differently sized"),
        "{err}"
    );
}

#[test]
fn weights_of_the_wrong_length_say_how_many_floats() {
    let cfg = tiny();
    let n = cfg.weight_floats();
    let header: Vec<u8> = [0i32, 2, 0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .chain(5i64.to_le_bytes())
        .collect();
    let path = tmp("short.weights");
    for floats in [n - 1, n + 3] {
        let mut bytes = header.clone();
        bytes.extend((0..floats).flat_map(|i| (i as f32 * 1e-3).to_le_bytes()));
        std::fs::write(&path, &bytes).unwrap();
        let err = read_weights(&path, &cfg).unwrap_err().to_string();
        let want = format!("expected {n} floats after the 20-byte header");
        assert!(
            err.contains(&want) && err.contains(&format!("found {floats}")),
            "{err}"
        );
    }
    // The right length reads; an old (v0.1, int32 `seen`) header is 16 bytes.
    let mut bytes: Vec<u8> = [0i32, 1, 0, 7]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    bytes.extend((0..n).flat_map(|i| ((i % 7) as f32 * 0.1 + 0.5).to_le_bytes()));
    std::fs::write(&path, &bytes).unwrap();
    let convs = read_weights(&path, &cfg).unwrap();
    assert_eq!(convs.len(), 7);
    // Order: beta, gamma, mean, var, weights (conv 0 has 8 filters).
    let bn = convs[0].1.bn.as_ref().unwrap();
    assert_eq!(bn.beta.data()[0], 0.5);
    assert_eq!(bn.gamma.data()[0], (8 % 7) as f32 * 0.1 + 0.5);
    assert_eq!(convs[0].1.weight.data()[0], (32 % 7) as f32 * 0.1 + 0.5);
    bytes.truncate(10);
    std::fs::write(&path, &bytes).unwrap();
    let err = read_weights(&path, &cfg).unwrap_err().to_string();
    assert!(err.contains("too short"), "{err}");
    std::fs::remove_file(&path).unwrap();
}

#[test]
fn safetensors_missing_unused_and_misshapen_tensors_are_named() {
    let model = YoloV3::random(tiny(), 3);
    let path = tmp("tiny.safetensors");
    model.save(&path).unwrap();
    let back = YoloV3::load(tiny(), &path).unwrap();
    assert_eq!(back.named_tensors().len(), model.named_tensors().len());
    let named = model.named_tensors();
    let extra = Tensor::zeros(&[2]);
    let mut with_extra = named.clone();
    with_extra.push(("module_list.99.conv_99.weight".into(), &extra));
    dtp::models::weights::save(&path, &with_extra, dtp::models::weights::SaveDtype::F32).unwrap();
    let err = YoloV3::load(tiny(), &path).unwrap_err().to_string();
    assert!(
        err.contains("not used") && err.contains("module_list.99"),
        "{err}"
    );
    let without: Vec<_> = named
        .iter()
        .filter(|(n, _)| n != "module_list.11.conv_11.bias")
        .cloned()
        .collect();
    dtp::models::weights::save(&path, &without, dtp::models::weights::SaveDtype::F32).unwrap();
    let err = YoloV3::load(tiny(), &path).unwrap_err().to_string();
    assert!(
        err.contains("module_list.11.conv_11.bias") && err.contains("missing"),
        "{err}"
    );
    let wrong = Tensor::zeros(&[17]);
    let misshapen: Vec<_> = named
        .iter()
        .map(|(n, t)| {
            if n == "module_list.11.conv_11.bias" {
                (n.clone(), &wrong)
            } else {
                (n.clone(), *t)
            }
        })
        .collect();
    dtp::models::weights::save(&path, &misshapen, dtp::models::weights::SaveDtype::F32).unwrap();
    let err = YoloV3::load(tiny(), &path).unwrap_err().to_string();
    assert!(err.contains("expected shape [18], found [17]"), "{err}");
    std::fs::remove_file(&path).unwrap();
}

#[test]
fn yolo_decode_matches_reference() {
    let gpu = gpu();
    let head = YoloHead {
        anchors: vec![(10.0, 13.0), (62.0, 45.0), (373.0, 326.0)],
        classes: 4,
    };
    for (i, (n, h, w, net_h, net_w)) in [(2, 5, 7, 80, 112), (1, 1, 1, 32, 32)]
        .into_iter()
        .enumerate()
    {
        let x = Tensor::random(&[n, head.channels(), h, w], seed(700 + i as u64), -4.0, 4.0);
        let expect = yolo_decode_ref(&x, &head, net_h, net_w).unwrap();
        let gx = gpu.upload(&x).unwrap();
        let mut pass = gpu.pass();
        let y = yolo_decode(&mut pass, &gx, &head, net_h, net_w).unwrap();
        let got = pass.finish(&[&y]).unwrap().remove(0);
        assert_close(
            &format!("yolo_decode {:?}", x.shape()),
            got.data(),
            expect.data(),
            1e-4,
        );
    }
    let bad = gpu.upload(&Tensor::zeros(&[1, 26, 2, 2])).unwrap();
    let err = yolo_decode(&mut gpu.pass(), &bad, &head, 64, 64).unwrap_err();
    assert!(err.to_string().contains("27 channels"), "{err}");
}

#[test]
fn nearest_x2_upsampling_into_a_route_slice() {
    let gpu = gpu();
    let x = Tensor::random(&[2, 5, 3, 7], seed(710), -1.0, 1.0);
    let expect = resize_ref(&x, 6, 14, Filter::Nearest, FlowScale::NONE).unwrap();
    // Every output is the input at half its coordinates.
    for (i, v) in expect.data().iter().enumerate() {
        let (ox, oy, p) = (i % 14, (i / 14) % 6, i / 84);
        assert_eq!(*v, x.data()[p * 21 + (oy / 2) * 7 + ox / 2]);
    }
    let gx = gpu.upload(&x).unwrap();
    let out = gpu.alloc(&[2, 9, 6, 14]).unwrap();
    let mut pass = gpu.pass();
    resize_into(
        &mut pass,
        Channels::all(&gx),
        Channels::range(&out, 1, 5),
        Filter::Nearest,
        FlowScale::NONE,
    )
    .unwrap();
    let got = pass.finish(&[&out]).unwrap().remove(0);
    let slice = dtp::ops::concat::slice_channels_ref(&got, 1, 5).unwrap();
    assert_close("upsample x2 slice", slice.data(), expect.data(), 1e-6);
    assert!(
        got.data()[..84].iter().all(|v| v.is_nan()),
        "wrote channel 0"
    );
}

fn gpu_vs_cpu(cfg: Cfg, shape: [usize; 4], salt: u64) {
    let gpu = gpu();
    let s = seed(salt);
    let model = YoloV3::random(cfg, s);
    let x = Tensor::random(&shape, s + 1, 0.0, 1.0);
    let expect = model.forward_cpu(&x).unwrap();
    let got = GpuYoloV3::new(gpu, &model)
        .unwrap()
        .forward(gpu, &x)
        .unwrap();
    assert_eq!(got.len(), expect.len());
    for (i, (g, e)) in got.iter().zip(&expect).enumerate() {
        assert_eq!(g.shape(), e.shape());
        assert_close(&format!("head{i} of {shape:?}"), g.data(), e.data(), 1e-4);
    }
}

#[test]
fn tiny_network_on_the_device_matches_the_reference() {
    gpu_vs_cpu(tiny(), [2, 3, 32, 96], 720);
}

#[test]
fn yolov3_on_the_device_matches_the_reference() {
    gpu_vs_cpu(Cfg::yolov3(), [1, 3, 32, 64], 730);
}

#[test]
fn input_must_be_multiples_of_32() {
    let model = YoloV3::random(tiny(), 1);
    let err = model
        .forward_cpu(&Tensor::zeros(&[1, 3, 40, 64]))
        .unwrap_err();
    assert!(err.to_string().contains("multiples of 32"), "{err}");
    let g = GpuYoloV3::new(gpu(), &model).unwrap();
    let err = g
        .forward(gpu(), &Tensor::zeros(&[1, 4, 32, 32]))
        .unwrap_err();
    assert!(err.to_string().contains("[N, 3, H, W]"), "{err}");
}

/// One anchor (10 x 20), one class, a 2 x 2 grid at stride 32: the cell
/// (x 1, y 0) has tx 0, ty ln 3, tw ln 2, th 0, objectness ln 9, class ln 4.
#[test]
fn decode_of_a_known_cell_and_anchor() {
    let head = YoloHead {
        anchors: vec![(10.0, 20.0)],
        classes: 1,
    };
    let mut t = Tensor::from_fn(&[1, 6, 2, 2], |_| -10.0);
    let cell = 1; // y 0, x 1
    for (k, v) in [0.0f32, 3f32.ln(), 2f32.ln(), 0.0, 9f32.ln(), 4f32.ln()]
        .into_iter()
        .enumerate()
    {
        t.data_mut()[k * 4 + cell] = v;
    }
    let d = yolo_decode_ref(&t, &head, 64, 64).unwrap();
    let at = |k: usize| d.data()[k * 4 + cell];
    let expect = [48.0, 24.0, 20.0, 20.0, 0.9, 0.8];
    for (k, e) in expect.iter().enumerate() {
        assert!((at(k) - e).abs() < 1e-5, "channel {k}: {} vs {e}", at(k));
    }
    let c = candidates(&d, &head, 0, 0, 0.6).unwrap();
    assert_eq!(c.len(), 1);
    let (b, score) = c[0];
    assert!((score - 0.72).abs() < 1e-5);
    assert!(b
        .iter()
        .zip([48.0, 24.0, 20.0, 20.0])
        .all(|(a, e)| (a - e).abs() < 1e-4));
    // At threshold 0.75 the 0.72 box goes; objectness alone does not count.
    assert!(candidates(&d, &head, 0, 0, 0.75).unwrap().is_empty());
    // Through a letterbox of a 128 x 64 frame into 64 x 64 (scale 0.5, 16 px bars).
    let lb = Letterbox::new(128, 64, 64).unwrap();
    assert_eq!((lb.new_w, lb.new_h, lb.dx, lb.dy), (64, 32, 0, 16));
    let dets = postprocess(&[d], &[head], &lb, &YoloSettings::default()).unwrap();
    assert_eq!(dets.len(), 1);
    let want = [76.0, 28.0, 40.0, 40.0]; // (48 - 10) * 2, (24 - 10 - 16) * 2 clipped at 0
    let got = dets[0];
    assert!((got.x - want[0]).abs() < 1e-3 && got.y == 0.0, "{got:?}");
    assert!(
        (got.w - want[2]).abs() < 1e-3 && (got.h - 36.0).abs() < 1e-3,
        "{got:?}"
    );
}

fn det(x: f32, y: f32, w: f32, h: f32, score: f32) -> Detection {
    Detection { x, y, w, h, score }
}

#[test]
fn nms_suppresses_overlaps_above_045_and_keeps_the_rest() {
    let a = det(0.0, 0.0, 10.0, 10.0, 0.9);
    let b = det(0.0, 0.0, 10.0, 5.0, 0.8); // IoU with a 0.5: suppressed
    let c = det(0.0, 0.0, 10.0, 4.0, 0.7); // IoU with a 0.4: kept
    let d = det(50.0, 50.0, 10.0, 10.0, 0.65); // far: kept
    let e = det(0.0, 0.0, 10.0, 4.5, 0.95); // IoU 0.45 with a: not above, both kept
    for order in [vec![a, b, c, d], vec![d, c, b, a], vec![b, d, a, c]] {
        let kept = nms(order, 0.45);
        assert_eq!(kept, vec![a, c, d]);
    }
    // A suppressed box does not suppress others: h overlaps g (0.54, gone
    // under a at 0.54) but a only at 0.25.
    let g = det(3.0, 0.0, 10.0, 10.0, 0.8);
    let h = det(6.0, 0.0, 10.0, 10.0, 0.7);
    assert_eq!(nms(vec![h, g, a], 0.45), vec![a, h]);
    let kept = nms(vec![a, e], 0.45);
    assert_eq!(kept, vec![e, a]);
}

#[test]
fn letterbox_maps_boxes_both_ways() {
    for (fw, fh, net) in [
        (1280, 720, 416),
        (720, 1280, 608),
        (640, 640, 416),
        (1241, 376, 416),
    ] {
        let lb = Letterbox::new(fw, fh, net).unwrap();
        assert!(lb.new_w == net || lb.new_h == net);
        assert!(lb.dx * 2 + lb.new_w <= net && lb.dy * 2 + lb.new_h <= net);
        for b in [[0.0, 0.0, fw as f32, fh as f32], [100.5, 50.25, 30.0, 80.0]] {
            let n = lb.to_net(b);
            let back = lb.to_frame(n[0], n[1], n[2], n[3]);
            for (x, y) in back.iter().zip(b) {
                assert!(
                    (x - y).abs() < 1e-3 * fw.max(fh) as f32,
                    "{fw}x{fh}: {back:?} vs {b:?}"
                );
            }
        }
    }
    let lb = Letterbox::new(1280, 720, 416).unwrap();
    assert_eq!((lb.new_w, lb.new_h, lb.dx, lb.dy), (416, 234, 0, 91));
    // The whole frame spans the image rows of the input.
    let n = lb.to_net([0.0, 0.0, 1280.0, 720.0]);
    for (x, y) in n.iter().zip([208.0, 91.0 + 117.0, 416.0, 234.0]) {
        assert!((x - y).abs() < 1e-3, "{n:?}");
    }
}

#[test]
fn letterbox_pads_with_grey_and_keeps_corners() {
    // 4 x 2 frame into 8: scaled to 8 x 4, bars of 2 rows above and below.
    let mut img = image::RgbImage::new(4, 2);
    for (x, y, p) in img.enumerate_pixels_mut() {
        *p = image::Rgb([(x * 60) as u8, (y * 200) as u8, 51]);
    }
    let lb = Letterbox::new(4, 2, 8).unwrap();
    assert_eq!((lb.new_w, lb.new_h, lb.dx, lb.dy), (8, 4, 0, 2));
    let t = lb.apply(&img).unwrap();
    let at = |c: usize, y: usize, x: usize| t.data()[(c * 8 + y) * 8 + x];
    for c in 0..3 {
        for x in 0..8 {
            for y in [0, 1, 6, 7] {
                assert_eq!(at(c, y, x), 0.5);
            }
            // Blue is uniform.
            for y in 2..6 {
                assert!((at(2, y, x) - 0.2).abs() < 1e-6);
            }
        }
    }
    // Corners aligned: the first and last resized pixels are the frame's.
    assert_eq!(at(0, 2, 0), 0.0);
    assert!((at(0, 5, 7) - 180.0 / 255.0).abs() < 1e-6);
    assert!((at(1, 5, 7) - 200.0 / 255.0).abs() < 1e-6);
    // Red rises linearly along a row: x = 7 * 3/7 * ... sample x = c * 3 / 7.
    for c in 0..8 {
        let want = c as f32 * 3.0 / 7.0 * 60.0 / 255.0;
        assert!((at(0, 3, c) - want).abs() < 1e-5, "column {c}");
    }
}

/// The detector's device path (letterbox, network, decoding, NMS) gives the
/// boxes of the same steps on the CPU references. The heads' objectness and
/// person biases are raised so that many boxes pass and NMS has work.
#[test]
fn detector_matches_the_cpu_pipeline() {
    use dtp::detect::YoloV3Detector;
    let s = seed(740);
    let mut model = YoloV3::random(tiny(), s);
    for (i, _) in model.cfg.heads() {
        let b = model.convs[i - 1].as_mut().unwrap().bias.as_mut().unwrap();
        for a in 0..2 {
            b.data_mut()[a * 9 + 4] = 3.0;
            b.data_mut()[a * 9 + 5] = 3.0;
        }
    }
    let params = YoloSettings {
        input_size: 64,
        ..YoloSettings::default()
    };
    let px = Tensor::random(&[100 * 60 * 3], s + 1, 0.0, 255.0);
    let frame =
        image::RgbImage::from_raw(100, 60, px.data().iter().map(|v| *v as u8).collect()).unwrap();
    let mut det = YoloV3Detector::from_model(gpu(), &model, params.clone()).unwrap();
    let got = det.detect(&frame).unwrap();
    let lb = Letterbox::new(100, 60, 64).unwrap();
    let raw = model.forward_cpu(&lb.apply(&frame).unwrap()).unwrap();
    let heads: Vec<YoloHead> = model
        .cfg
        .heads()
        .iter()
        .map(|(_, h)| (*h).clone())
        .collect();
    let decoded: Vec<Tensor> = raw
        .iter()
        .zip(&heads)
        .map(|(r, h)| yolo_decode_ref(r, h, 64, 64).unwrap())
        .collect();
    let want = postprocess(&decoded, &heads, &lb, &params).unwrap();
    assert!(want.len() > 1, "only {} boxes", want.len());
    assert_eq!(got.len(), want.len());
    // Matched as sets: two boxes whose scores agree to f32 rounding may sort
    // either way round on the two paths.
    let mut unused: Vec<&_> = want.iter().collect();
    for g in &got {
        let close = |w: &&Detection| {
            [
                g.x - w.x,
                g.y - w.y,
                g.w - w.w,
                g.h - w.h,
                100.0 * (g.score - w.score),
            ]
            .iter()
            .all(|d| d.abs() < 1e-3)
        };
        let i = unused
            .iter()
            .position(close)
            .unwrap_or_else(|| panic!("{g:?} has no match among {unused:?}"));
        unused.remove(i);
        assert!(g.x >= 0.0 && g.y >= 0.0 && g.x + g.w <= 100.0 && g.y + g.h <= 60.0);
    }
}

/// `Cfg::parse` error for TINY_CFG with `from` replaced by `to`, and the line
/// `to` starts on.
fn bad_cfg(from: &str, to: &str) -> (String, usize) {
    let at = TINY_CFG.find(from).unwrap_or_else(|| panic!("{from}"));
    let line = TINY_CFG[..at].matches('\n').count() + 1;
    let text = TINY_CFG.replacen(from, to, 1);
    match Cfg::parse(Path::new("bad.cfg"), &text) {
        Ok(_) => ("parsed".to_string(), line),
        Err(e) => (e.to_string(), line),
    }
}

#[test]
fn huge_zero_and_non_finite_cfg_numbers_are_refused_with_the_line() {
    let cases = [
        ("filters=8", "filters=8680820740569200761", "1 to 65536"),
        ("filters=8", "filters=0", "1 to 65536"),
        ("size=3", "size=4294967297", "1 to 64"),
        ("stride=2", "stride=99999999999", "1 to 64"),
        ("channels=3", "channels=0", "1 to 65536"),
        ("classes=4", "classes=9223372036854775807", "1 to 65536"),
        ("anchors = 10,13", "anchors = nan,13", "greater than 0"),
        ("anchors = 10,13", "anchors = 1e308,13", "at most 65536"),
        ("anchors = 10,13", "anchors = -10,13", "greater than 0"),
        ("mask = 1,2", "mask = -1,2", "not a valid number"),
        ("mask = 1,2", "mask = 1.5,2", "not a valid number"),
    ];
    for (from, to, what) in cases {
        let (err, line) = bad_cfg(from, to);
        assert!(
            err.contains(&format!("bad.cfg:{line}:")) && err.contains(what),
            "{to}: {err}"
        );
    }
    // 65536 x 65536 1x1 weights: past 2^30, named at the section.
    let text = "[net]\nchannels=65536\n\n[convolutional]\nfilters=65536\n";
    let err = Cfg::parse(Path::new("bad.cfg"), text)
        .unwrap_err()
        .to_string();
    assert!(
        err.starts_with("bad.cfg:4:") && err.contains("weights"),
        "{err}"
    );
    // Routes that double the channels: refused before any sum overflows.
    let text = format!(
        "{TINY_CFG}\n[convolutional]\nfilters=8\nactivation=linear\n{}",
        "\n[route]\nlayers = -1, -1\n".repeat(70)
    );
    let err = Cfg::parse(Path::new("bad.cfg"), &text)
        .unwrap_err()
        .to_string();
    assert!(err.contains("more than 65536"), "{err}");
    // Upsamplings that grow the map past any size: an error from `shapes`.
    let text = format!("{TINY_CFG}{}", "\n[upsample]\nstride=64\n".repeat(12));
    let cfg = Cfg::parse(Path::new("big.cfg"), &text).unwrap();
    let err = cfg.shapes(64, 64).unwrap_err().to_string();
    assert!(err.contains("largest map side"), "{err}");
    assert!(cfg.macs(64, 64).is_err());
    assert!(cfg.shapes(usize::MAX, 64).is_err());
}

/// A Darknet header (v0.2: 20 bytes) and `floats` deterministic values.
fn weights_bytes(floats: usize) -> Vec<u8> {
    let mut b: Vec<u8> = [0i32, 2, 0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .chain(5i64.to_le_bytes())
        .collect();
    b.extend((0..floats).flat_map(|i| ((i % 7) as f32 * 0.1 + 0.5).to_le_bytes()));
    b
}

#[test]
fn non_finite_weight_names_its_byte_offset() {
    let cfg = tiny();
    let mut bytes = weights_bytes(cfg.weight_floats());
    bytes[20 + 4 * 3..20 + 4 * 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let path = Path::new("nan.weights");
    let err = dtp::models::darknet::parse_weights(path, &bytes, &cfg)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("nan.weights") && err.contains("byte 32"),
        "{err}"
    );
}

#[test]
fn random_cfg_and_weights_mutations_never_panic() {
    // A bounded stand-in for `cargo fuzz run darknet_cfg / darknet_weights`
    // that CI runs: token insertions, deletions, byte flips and truncations of
    // the tiny cfg, and, for each cfg that parses, of its .weights bytes; what
    // parses is sized, loaded and, when small, run on the CPU.
    let tokens: [&[u8]; 16] = [
        b"=8680820740569200761",
        b"=-1",
        b"=0",
        b"=nan",
        b"=1e308",
        b"=64",
        b",",
        b"-1",
        b"\n[route]\nlayers=-1,-1\n",
        b"\n[upsample]\nstride=64\n",
        b"\n[shortcut]\nfrom=-2\n",
        b"\n[yolo]\nmask=0\nanchors=1,1\nclasses=1\n",
        b"\n[convolutional]\nfilters=6\nsize=1\n",
        b"\npad=1\n",
        b"\nbatch_normalize=1\n",
        b"\n#",
    ];
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        // xorshift64*: deterministic, no dependency.
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        state.wrapping_mul(0x2545_f491_4f6c_dd1d)
    };
    let mutate = |b: &mut Vec<u8>, next: &mut dyn FnMut() -> u64, tokens: &[&[u8]]| {
        for _ in 0..1 + next() % 3 {
            if b.is_empty() {
                return;
            }
            let at = (next() as usize) % b.len();
            match next() % 5 {
                0 => b[at] = next() as u8,
                4 => {
                    // A number of the cfg replaced by one of the file-controlled
                    // values that broke readers: huge, zero, negative, NaN.
                    let nums = [
                        "8680820740569200761",
                        "0",
                        "-1",
                        "nan",
                        "1e308",
                        "65536",
                        "4294967297",
                        "64",
                    ];
                    if let Some(d) = b[at..].iter().position(u8::is_ascii_digit) {
                        let start = at + d;
                        let len = b[start..].iter().take_while(|c| c.is_ascii_digit()).count();
                        let n = nums[(next() as usize) % nums.len()];
                        b.splice(start..start + len, n.bytes());
                    }
                }
                1 => {
                    let n = (1 + next() % 16) as usize;
                    b.drain(at..(at + n).min(b.len()));
                }
                2 => {
                    let t = tokens[(next() as usize) % tokens.len()];
                    b.splice(at..at, t.iter().copied());
                }
                _ => b.truncate(at),
            }
        }
    };
    let path = Path::new("fuzz.cfg");
    let start = std::time::Instant::now();
    let (mut runs, mut parsed, mut loaded) = (0u32, 0u32, 0u32);
    while start.elapsed().as_secs_f64() < 2.0 && runs < 20_000 {
        runs += 1;
        let mut b = TINY_CFG.as_bytes().to_vec();
        mutate(&mut b, &mut next, &tokens);
        let Ok(text) = std::str::from_utf8(&b) else {
            continue;
        };
        let Ok(cfg) = Cfg::parse(path, text) else {
            continue;
        };
        parsed += 1;
        // No size may overflow: the weights count, in u128, is the same.
        let exact: u128 = cfg
            .convs()
            .iter()
            .map(|(_, s, bn)| {
                let s = s.map(|d| d as u128);
                s[0] * s[1] * s[2] * s[3] + s[0] * if *bn { 4 } else { 1 }
            })
            .sum();
        assert_eq!(cfg.weight_floats() as u128, exact, "{text}");
        let _ = cfg.shapes(64, 64);
        let _ = cfg.macs(416, 416);
        let n = cfg.weight_floats();
        if n > 200_000 {
            continue;
        }
        let mut w = weights_bytes(n);
        if next() % 2 == 0 {
            mutate(&mut w, &mut next, &tokens);
        }
        let Ok(convs) = dtp::models::darknet::parse_weights(Path::new("fuzz.weights"), &w, &cfg)
        else {
            continue;
        };
        loaded += 1;
        if cfg.macs(32, 32).is_ok_and(|m| m < 2_000_000) {
            let model = YoloV3::from_darknet(cfg.clone(), convs);
            let x = Tensor::zeros(&[1, cfg.channels, 32, 32]);
            let _ = model.forward_cpu(&x);
        }
    }
    eprintln!(
        "random mutations: {runs} cfgs, {parsed} parsed, {loaded} with weights loaded, {:.1?}",
        start.elapsed()
    );
    assert!(
        runs > 100 && parsed > 10 && loaded > 0,
        "{runs} {parsed} {loaded}"
    );
}
