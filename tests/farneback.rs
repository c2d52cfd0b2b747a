//! Farneback flow: each WGSL kernel against its CPU reference on small
//! images (poisoned outputs), the whole method on a synthetic translation,
//! .flo I/O, and, when `tools/opencv_reference.py` has been run, the flow of
//! real frame pairs against OpenCV's.

mod common;

use std::path::PathBuf;

use common::{assert_close, gpu, seed};
use dtp::data::flo::{read_flo, write_flo};
use dtp::flow::farneback::flow_levels;
use dtp::flow::{farneback, gray_from_rgb, Farneback, FarnebackParams, FlowBackend, FlowField};
use dtp::ops::image::farneback as k;
use dtp::ops::Backend;
use dtp::Tensor;
use image::GrayImage;
use rand::{Rng, SeedableRng};

/// A smooth random texture sampled at (x - dx, y - dy): frame b of a pair
/// moving by (dx, dy).
fn texture(w: u32, h: u32, seed: u64, dx: f32, dy: f32) -> GrayImage {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let waves: Vec<(f32, f32, f32, f32)> = (0..6)
        .map(|_| {
            (
                rng.gen_range(0.1..0.45),
                rng.gen_range(0.1..0.45),
                rng.gen_range(0.0..6.3),
                rng.gen_range(10.0..30.0),
            )
        })
        .collect();
    GrayImage::from_fn(w, h, |x, y| {
        let (x, y) = (x as f32 - dx, y as f32 - dy);
        let v: f32 = waves
            .iter()
            .map(|(fx, fy, ph, a)| a * (x * fx + ph).sin() * (y * fy - ph).cos())
            .sum();
        image::Luma([(128.0 + v).clamp(0.0, 255.0) as u8])
    })
}

fn tensor(img: &GrayImage) -> Tensor {
    let (w, h) = img.dimensions();
    Tensor::new(
        vec![h as usize, w as usize],
        img.as_raw().iter().map(|&v| v as f32).collect(),
    )
    .unwrap()
}

#[test]
fn blur_matches_reference() {
    let gpu = gpu();
    let img = tensor(&texture(64, 48, seed(1), 0.0, 0.0));
    // Radius 9 (the coarsest level's 19 taps) and the fixed 3-tap kernel.
    for taps in [
        k::gaussian_kernel(19, 3.5),
        k::gaussian_kernel(3, 0.0),
        k::gaussian_kernel(9, 1.5),
    ] {
        let expect = k::blur_ref(&img, &taps).unwrap();
        let (x, t) = (
            gpu.upload(&img).unwrap(),
            gpu.upload_slice(&[taps.len()], &taps).unwrap(),
        );
        let (tmp, out) = (gpu.alloc(&[48, 64]).unwrap(), gpu.alloc(&[48, 64]).unwrap());
        let mut pass = gpu.pass();
        k::blur_into(&mut pass, &x, &t, &tmp, &out).unwrap();
        let got = pass.finish(&[&out]).unwrap().remove(0);
        assert_close(
            &format!("blur {} taps", taps.len()),
            got.data(),
            expect.data(),
            1e-6,
        );
    }
}

#[test]
fn fused_blur_and_resize_matches_blur_then_resize() {
    let gpu = gpu();
    // 70x53 to 18x13 and 35x27: odd ratios, and reflection at both edges.
    let img = tensor(&texture(70, 53, seed(6), 0.0, 0.0));
    for (dw, dh, taps) in [
        (18, 13, k::gaussian_kernel(19, 3.5)),
        (35, 27, k::gaussian_kernel(3, 0.5)),
    ] {
        let expect = k::resize_ref(&k::blur_ref(&img, &taps).unwrap(), dw, dh, 1.0).unwrap();
        let table = gpu
            .upload_slice(&[(dw + dh) * 3], &k::resize_table(70, 53, dw, dh))
            .unwrap();
        let t = gpu.upload_slice(&[taps.len()], &taps).unwrap();
        let x = gpu.upload(&img).unwrap();
        let (tmp, out) = (
            gpu.alloc(&[53, dw, 2]).unwrap(),
            gpu.alloc(&[dh, dw]).unwrap(),
        );
        let mut pass = gpu.pass();
        k::blur_resize_into(&mut pass, &x, &t, &table, &tmp, &out).unwrap();
        let got = pass.finish(&[&out]).unwrap().remove(0);
        assert_close(
            &format!("blur + resize to {dw}x{dh}"),
            got.data(),
            expect.data(),
            1e-6,
        );
    }
}

#[test]
fn gaussian_kernels_follow_opencv() {
    assert_eq!(k::gaussian_kernel(3, 0.0), vec![0.25, 0.5, 0.25]);
    for (n, s) in [(19, 3.5), (9, 1.5), (3, 0.5)] {
        let g = k::gaussian_kernel(n, s);
        let sum: f32 = g.iter().sum();
        assert!((sum - 1.0).abs() < 1e-6, "{n} taps sum to {sum}");
        assert!(
            (g[0] / g[n / 2] - (-((n / 2) as f64).powi(2) / (2.0 * s * s)).exp() as f32).abs()
                < 1e-6
        );
    }
}

#[test]
fn resize_matches_reference() {
    let gpu = gpu();
    let s = seed(2);
    let img = Tensor::random(&[48, 64], s, 0.0, 255.0);
    let flow = Tensor::random(&[12, 16, 2], s + 1, -3.0, 3.0);
    // Downscale by 2 and 8 (the pyramid), upscale a flow by 4 times 2.
    for (src, dw, dh, mul) in [
        (&img, 32, 24, 1.0),
        (&img, 8, 6, 1.0),
        (&flow, 64, 48, 2.0),
        (&img, 37, 29, 1.0),
    ] {
        let c = if src.shape().len() == 3 { 2 } else { 1 };
        let expect = k::resize_ref(src, dw, dh, mul).unwrap();
        let (sh, sw) = (src.shape()[0], src.shape()[1]);
        let table = gpu
            .upload_slice(&[(dw + dh) * 3], &k::resize_table(sw, sh, dw, dh))
            .unwrap();
        let shape = if c == 1 {
            vec![dh, dw]
        } else {
            vec![dh, dw, c]
        };
        let (x, out) = (gpu.upload(src).unwrap(), gpu.alloc(&shape).unwrap());
        let mut pass = gpu.pass();
        k::resize_into(&mut pass, &x, &table, &out, mul).unwrap();
        let got = pass.finish(&[&out]).unwrap().remove(0);
        assert_close(
            &format!("resize to {dw}x{dh}"),
            got.data(),
            expect.data(),
            1e-6,
        );
    }
    // An exact 2x downscale averages 2x2 blocks; an upscale clamps at the edges.
    let small = k::resize_ref(&img, 32, 24, 1.0).unwrap();
    let d = img.data();
    let want = (d[0] + d[1] + d[64] + d[65]) / 4.0;
    assert!((small.data()[0] - want).abs() < 1e-3);
    let up = k::resize_ref(&small, 64, 48, 1.0).unwrap();
    assert_eq!(up.data()[0], small.data()[0]);
}

#[test]
fn poly_exp_matches_reference_and_fits_quadratics() {
    let gpu = gpu();
    let basis = k::PolyBasis::new(5, 1.2).unwrap();
    let img = tensor(&texture(64, 48, seed(3), 0.0, 0.0));
    let expect = k::poly_exp_ref(&img, &basis).unwrap();
    let table = basis.table();
    let t = gpu.upload_slice(&[table.len()], &table).unwrap();
    let x = gpu.upload(&img).unwrap();
    let (rows, out) = (
        gpu.alloc(&[48, 64, 3]).unwrap(),
        gpu.alloc(&[48, 64, 5]).unwrap(),
    );
    let mut pass = gpu.pass();
    k::poly_exp_into(&mut pass, &x, &t, 5, &rows, &out).unwrap();
    let got = pass.finish(&[&out]).unwrap().remove(0);
    assert_close("poly exp", got.data(), expect.data(), 1e-5);
    // On an exact quadratic the fit returns its coefficients away from edges:
    // f = 3 + 2x - y + 0.5x^2 + 0.25y^2 - 0.1xy around (x0, y0).
    let (x0, y0) = (30.0f32, 20.0f32);
    let q = Tensor::from_fn(&[48, 64], |i| {
        let (x, y) = ((i % 64) as f32 - x0, (i / 64) as f32 - y0);
        3.0 + 2.0 * x - y + 0.5 * x * x + 0.25 * y * y - 0.1 * x * y
    });
    let r = k::poly_exp_ref(&q, &basis).unwrap();
    let c = &r.data()[(20 * 64 + 30) * 5..][..5];
    for (got, want) in c.iter().zip([-1.0, 2.0, 0.25, 0.5, -0.1]) {
        assert!((got - want).abs() < 1e-3, "coefficients {c:?}");
    }
}

#[test]
fn update_steps_match_reference() {
    let gpu = gpu();
    let s = seed(4);
    let basis = k::PolyBasis::new(5, 1.1).unwrap();
    // 63x47: an odd pixel count, so the flow's last vec4 is half padding.
    let (w, h) = (63usize, 47usize);
    let a = tensor(&texture(w as u32, h as u32, s, 0.0, 0.0));
    let b = tensor(&texture(w as u32, h as u32, s, 1.3, -0.6));
    let (r0, r1) = (
        k::poly_exp_ref(&a, &basis).unwrap(),
        k::poly_exp_ref(&b, &basis).unwrap(),
    );
    // Displacements that push some samples outside the image.
    let flow = Tensor::random(&[h, w, 2], s + 1, -4.0, 4.0);
    let m = k::update_matrices_ref(&r0, &r1, &flow).unwrap();
    let (g0, g1, gf) = (
        gpu.upload(&r0).unwrap(),
        gpu.upload(&r1).unwrap(),
        gpu.upload(&flow).unwrap(),
    );
    let gm = gpu.alloc(&[h, w, k::M_CH]).unwrap();
    let mut pass = gpu.pass();
    k::update_matrices_into(&mut pass, &g0, &g1, &gf, &gm).unwrap();
    let got = pass.finish(&[&gm]).unwrap().remove(0);
    assert_close("update matrices", got.data(), m.data(), 1e-5);
    for block in [15, 10] {
        let expect = k::update_flow_ref(&m, block).unwrap();
        let gm = gpu.upload(&m).unwrap();
        let (vsum, out) = (
            gpu.alloc(&[h, w, k::M_CH]).unwrap(),
            k::alloc_flow(gpu, w, h).unwrap(),
        );
        let mut pass = gpu.pass();
        k::update_flow_into(&mut pass, &gm, block, &vsum, &out).unwrap();
        let got = pass.finish(&[&out]).unwrap().remove(0);
        assert_close(
            &format!("update flow, window {block}"),
            got.data(),
            expect.data(),
            1e-5,
        );
    }
}

fn mean_flow(f: &FlowField, margin: usize) -> (f64, f64) {
    let (mut u, mut v, mut n) = (0f64, 0f64, 0f64);
    for y in margin..f.height - margin {
        for x in margin..f.width - margin {
            let (a, b) = f.at(x, y);
            u += a as f64;
            v += b as f64;
            n += 1.0;
        }
    }
    (u / n, v / n)
}

#[test]
fn farneback_backends_agree_and_find_a_translation() {
    let gpu = gpu();
    let s = seed(5);
    let (dx, dy) = (1.6f32, -0.8f32);
    let a = texture(64, 48, s, 0.0, 0.0);
    let b = texture(64, 48, s, dx, dy);
    let p = FarnebackParams::default();
    let cpu = farneback(Backend::Cpu, &a, &b, &p).unwrap();
    let dev = farneback(Backend::Gpu(gpu), &a, &b, &p).unwrap();
    assert_eq!((dev.width, dev.height), (64, 48));
    assert_close("farneback GPU vs CPU", &dev.data, &cpu.data, 1e-4);
    let (u, v) = mean_flow(&cpu, 10);
    assert!(
        (u - dx as f64).abs() < 0.2 && (v - dy as f64).abs() < 0.2,
        "mean flow ({u:.3}, {v:.3}), true ({dx}, {dy})"
    );
    // Identical frames: no motion, except near the last row and column,
    // where OpenCV's update treats the second frame as zero; each of the 3
    // iterations spreads that by the 7-pixel window radius.
    let still = farneback(Backend::Gpu(gpu), &a, &a, &p).unwrap();
    let mut m = 0f32;
    for y in 0..48 - 22 {
        for x in 0..64 - 22 {
            let (u, v) = still.at(x, y);
            m = m.max(u.abs()).max(v.abs());
        }
    }
    assert!(m < 1e-4, "flow between identical frames up to {m}");
}

/// The flow the pipeline keeps on the device (planar, never read back) is
/// the read-back flow rearranged: the same values, exactly. Also the layout
/// kernel alone against `FlowField::to_planar` on a poisoned output.
#[test]
fn device_resident_flow_equals_the_read_back_one() {
    let gpu = gpu();
    let s = seed(11);
    // Odd sizes: not multiples of the workgroup or of a vec4 pixel pair.
    let a = texture(67, 45, s, 0.0, 0.0);
    let b = texture(67, 45, s, 1.3, 0.7);
    let fb = Farneback::new(Backend::Gpu(gpu), FarnebackParams::default()).unwrap();
    let read_back = fb.compute(&a, &b).unwrap().to_planar();
    // Twice: the second pair reuses the plan, and must not touch the first result.
    let first = fb.compute_on_device(&a, &b).unwrap();
    let second = fb.compute_on_device(&b, &a).unwrap();
    assert_eq!(first.shape, [2, 45, 67]);
    let first = gpu.download(&first).unwrap();
    assert_eq!(
        first.data(),
        read_back.data(),
        "device-resident flow differs"
    );
    let reverse = fb.compute(&b, &a).unwrap().to_planar();
    assert_eq!(gpu.download(&second).unwrap().data(), reverse.data());

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(s);
    let field = FlowField::new(
        13,
        7,
        (0..13 * 7 * 2).map(|_| rng.gen_range(-9.0..9.0)).collect(),
    )
    .unwrap();
    let src = gpu.upload_slice(&[7, 13, 2], &field.data).unwrap();
    let out = gpu.alloc(&[2, 7, 13]).unwrap();
    let mut pass = gpu.pass();
    k::planar_into(&mut pass, &src, &out).unwrap();
    let got = pass.finish(&[&out]).unwrap().remove(0);
    assert_eq!(got.data(), field.to_planar().data(), "planar layout");
    let wrong = gpu.alloc(&[2, 13, 7]).unwrap();
    assert!(k::planar_into(&mut gpu.pass(), &src, &wrong).is_err());
    let cpu = Farneback::new(Backend::Cpu, FarnebackParams::default()).unwrap();
    let e = cpu.compute_on_device(&a, &b).unwrap_err().to_string();
    assert!(e.contains("GPU"), "{e}");
}

#[test]
fn levels_follow_opencv() {
    let l = flow_levels(768, 576, &FarnebackParams::default());
    let sizes: Vec<_> = l
        .iter()
        .map(|l| (l.width, l.height, l.taps.len()))
        .collect();
    assert_eq!(
        sizes,
        [(96, 72, 19), (192, 144, 9), (384, 288, 3), (768, 576, 3)]
    );
    assert_eq!(l[3].taps, [0.25, 0.5, 0.25]);
    // A 64x48 pair stops where a level would be under 32 pixels.
    let small: Vec<_> = flow_levels(64, 48, &FarnebackParams::default())
        .iter()
        .map(|l| (l.width, l.height))
        .collect();
    assert_eq!(small, [(64, 48)]);
    assert_eq!(flow_levels(130, 70, &FarnebackParams::default()).len(), 2);
}

#[test]
fn bad_parameters_and_inputs_are_errors() {
    let a = texture(40, 40, 1, 0.0, 0.0);
    let b = texture(41, 40, 1, 0.0, 0.0);
    assert!(farneback(Backend::Cpu, &a, &b, &FarnebackParams::default()).is_err());
    for p in [
        FarnebackParams {
            pyr_scale: 1.0,
            ..Default::default()
        },
        FarnebackParams {
            winsize: 0,
            ..Default::default()
        },
        FarnebackParams {
            iterations: 0,
            ..Default::default()
        },
        FarnebackParams {
            poly_n: 0,
            ..Default::default()
        },
        FarnebackParams {
            poly_sigma: f64::NAN,
            ..Default::default()
        },
    ] {
        assert!(
            farneback(Backend::Cpu, &a, &a, &p).is_err(),
            "{p:?} accepted"
        );
    }
    let tiny = GrayImage::new(1, 5);
    assert!(farneback(Backend::Cpu, &tiny, &tiny, &FarnebackParams::default()).is_err());
}

#[test]
fn flow_fields_go_through_flo_files() {
    // Interleaved (u, v) per pixel here, planar [2, H, W] in data::flo.
    let dir = common::temp_dir("farneback", "flo");
    let f = FlowField::new(
        3,
        2,
        vec![
            0.5, -1.0, 2.0, 3.0, -4.5, 0.0, 1e-3, 7.0, 8.0, -9.0, 0.25, 11.0,
        ],
    )
    .unwrap();
    let planar = f.to_planar();
    assert_eq!(planar.shape(), &[2, 2, 3]);
    assert_eq!(&planar.data()[..3], &[0.5, 2.0, -4.5]);
    let p = dir.join("a.flo");
    write_flo(&p, &planar).unwrap();
    // The file interleaves u and v again: pixel 1 is (2, 3).
    let bytes = std::fs::read(&p).unwrap();
    assert_eq!(f32::from_le_bytes(bytes[20..24].try_into().unwrap()), 2.0);
    assert_eq!(FlowField::from_planar(&read_flo(&p).unwrap()).unwrap(), f);
    assert!(FlowField::from_planar(&Tensor::zeros(&[3, 2, 2])).is_err());
    assert!(FlowField::new(3, 2, vec![0.0; 5]).is_err());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn flow_backend_choice_parses() {
    assert_eq!(
        "farneback".parse::<FlowBackend>().unwrap(),
        FlowBackend::Farneback
    );
    assert_eq!(
        "flownet2css:w/css.safetensors"
            .parse::<FlowBackend>()
            .unwrap(),
        FlowBackend::FlowNet2Css {
            weights: "w/css.safetensors".into()
        }
    );
    assert!("flownet2css:".parse::<FlowBackend>().is_err());
    assert!("flownet2css".parse::<FlowBackend>().is_err());
    assert!("lucas-kanade".parse::<FlowBackend>().is_err());
    assert_eq!(FlowBackend::Farneback.to_string(), "farneback");
}

// ---------------------------------------------------------------------------
// Against OpenCV (tools/opencv_reference.py)

fn reference(a: usize, b: usize) -> Option<(PathBuf, PathBuf)> {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tools/out/opencv");
    let flo = d.join(format!("farneback_{a:06}_{b:06}.flo"));
    if flo.exists() && d.join(format!("gray_{a:06}.png")).exists() {
        Some((d, flo))
    } else {
        common::missing_fixture(&format!(
            "no OpenCV Farneback reference in {} (run tools/opencv_reference.py)",
            d.display()
        ));
        None
    }
}

/// Relative L2, mean endpoint difference over all pixels, and over pixels
/// where OpenCV's flow exceeds 1 px (with their count).
fn flow_errors(ours: &FlowField, cv: &FlowField) -> (f64, f64, f64, usize) {
    let (mut num, mut den, mut epe, mut epe_big, mut n_big) = (0f64, 0f64, 0f64, 0f64, 0usize);
    for (o, c) in ours.data.chunks_exact(2).zip(cv.data.chunks_exact(2)) {
        let (du, dv) = ((o[0] - c[0]) as f64, (o[1] - c[1]) as f64);
        num += du * du + dv * dv;
        den += (c[0] as f64).powi(2) + (c[1] as f64).powi(2);
        let e = du.hypot(dv);
        epe += e;
        if (c[0] as f64).hypot(c[1] as f64) > 1.0 {
            epe_big += e;
            n_big += 1;
        }
    }
    let n = (ours.width * ours.height) as f64;
    (
        (num / den).sqrt(),
        epe / n,
        epe_big / n_big.max(1) as f64,
        n_big,
    )
}

fn check_pair(a: usize, b: usize, backends: &[Backend]) -> Vec<FlowField> {
    let Some((dir, flo)) = reference(a, b) else {
        return Vec::new();
    };
    let frame = |i: usize| {
        image::open(dir.join(format!("frames/{i:06}.png")))
            .unwrap()
            .to_rgb8()
    };
    let (ga, gb) = (gray_from_rgb(&frame(a)), gray_from_rgb(&frame(b)));
    // Our grey conversion is OpenCV's.
    let cv_gray = image::open(dir.join(format!("gray_{a:06}.png")))
        .unwrap()
        .to_luma8();
    assert!(ga == cv_gray, "grey conversion differs from cv2.cvtColor");
    let cv = FlowField::from_planar(&read_flo(&flo).unwrap()).unwrap();
    let zero = flow_errors(&FlowField::zeros(cv.width, cv.height), &cv);
    let mut flows = Vec::new();
    for &backend in backends {
        let ours = farneback(backend, &ga, &gb, &FarnebackParams::default()).unwrap();
        let (rel, epe, epe_big, n_big) = flow_errors(&ours, &cv);
        eprintln!(
            "pair {a}-{b} {backend:?}: rel L2 {rel:.2e}, mean endpoint difference {epe:.2e} px, \
             {epe_big:.2e} px over the {n_big} pixels where OpenCV's flow exceeds 1 px \
             (a zero field: rel L2 {:.3}, {:.3} px, {:.3} px)",
            zero.0, zero.1, zero.2
        );
        assert!(rel < 0.05, "pair {a}-{b} {backend:?}: rel L2 {rel}");
        assert!(
            epe_big < 0.1 * zero.2,
            "pair {a}-{b}: endpoint difference {epe_big} on moving pixels"
        );
        flows.push(ours);
    }
    flows
}

#[test]
fn flow_matches_opencv_on_frames_1_2() {
    let f = check_pair(1, 2, &[Backend::Gpu(gpu()), Backend::Cpu]);
    if let [g, c] = &f[..] {
        let cmp = dtp::tensor::compare(&g.data, &c.data);
        eprintln!("pair 1-2 GPU vs CPU reference at 768x576: {cmp}");
        assert_close("farneback 768x576 GPU vs CPU", &g.data, &c.data, 1e-4);
    }
}

#[test]
fn flow_matches_opencv_on_frames_50_51() {
    check_pair(50, 51, &[Backend::Gpu(gpu())]);
}
