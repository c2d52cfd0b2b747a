//! HOG: each WGSL kernel against its CPU reference on small random images
//! (poisoned outputs), the grouping against hand-worked cases, and, when
//! `tools/opencv_reference.py` has been run, descriptors, scores and
//! detections against OpenCV's on real frames.

mod common;

use std::path::PathBuf;

use common::{assert_close, gpu, seed};
use dtp::detect::hog::{load_svm, pyramid};
use dtp::detect::{clip_to_image, group_rectangles, Detection, HogDetector, HogSettings, Rect};
use dtp::models::weights::Weights;
use dtp::ops::image::hog as k;
use dtp::ops::Backend;
use dtp::Tensor;
use image::RgbImage;
use rand::{Rng, SeedableRng};

fn random_image(w: u32, h: u32, seed: u64) -> RgbImage {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // Smooth structure plus noise, so gradients have real orientations and
    // some flat runs produce channel ties.
    let (fx, fy) = (rng.gen_range(0.05..0.3f32), rng.gen_range(0.05..0.3f32));
    RgbImage::from_fn(w, h, |x, y| {
        let base = 128.0 + 90.0 * ((x as f32 * fx).sin() * (y as f32 * fy).cos());
        let mut px = [0u8; 3];
        for (c, v) in px.iter_mut().enumerate() {
            let noise: f32 = if rng.gen_bool(0.2) {
                0.0
            } else {
                rng.gen_range(-30.0..30.0)
            };
            *v = (base + noise + c as f32 * 7.0).clamp(0.0, 255.0) as u8;
        }
        image::Rgb(px)
    })
}

/// Per pixel the 9-bin vote vector, continuous in the angle (a bin index
/// alone jumps where two backends round an angle to either side of a bin edge).
fn votes(grad: &Tensor) -> Vec<f32> {
    let g = grad.data();
    let mut v = vec![0f32; g.len() / 4 * 9];
    for (p, px) in g.chunks_exact(4).enumerate() {
        let b0 = px[2] as usize;
        assert!(b0 < 9, "bin {b0} out of range at pixel {p}");
        v[p * 9 + b0] += px[0];
        v[p * 9 + (b0 + 1) % 9] += px[1];
    }
    v
}

#[test]
fn resize_matches_reference_bit_exactly() {
    let gpu = gpu();
    let img = random_image(70, 130, seed(1));
    let src = gpu.upload(&k::image_tensor(&img)).unwrap();
    // Downscales like the pyramid's, an odd ratio, and an upscale (edges clamp).
    for (dw, dh) in [(67, 124), (37, 101), (64, 128), (90, 151), (70, 130)] {
        let table = gpu
            .upload_slice(&[dw + dh], &k::resize_table(70, 130, dw, dh))
            .unwrap();
        let mut pass = gpu.pass();
        let out = k::resize_linear_exact(&mut pass, &src, &table, dw, dh).unwrap();
        let got = pass.finish(&[&out]).unwrap().remove(0);
        let expect = k::image_tensor(&k::resize_linear_exact_ref(&img, dw, dh).unwrap());
        assert_eq!(got.shape(), expect.shape());
        let bad = got
            .data()
            .iter()
            .zip(expect.data())
            .position(|(a, b)| a != b);
        assert!(
            bad.is_none(),
            "resize to {dw}x{dh}: first difference at {bad:?}"
        );
    }
}

#[test]
fn resize_keeps_size_and_constant_images() {
    let img = random_image(33, 21, seed(2));
    assert_eq!(k::resize_linear_exact_ref(&img, 33, 21).unwrap(), img);
    let flat = RgbImage::from_pixel(50, 40, image::Rgb([7, 200, 93]));
    let small = k::resize_linear_exact_ref(&flat, 23, 17).unwrap();
    assert!(small.pixels().all(|p| p.0 == [7, 200, 93]));
    assert!(k::resize_linear_exact_ref(&img, 0, 5).is_err());
}

#[test]
fn linear_exact_coefficients_follow_opencv() {
    // 768 -> 731 (scale 1.05): position (d + 0.5) * 768/731 - 0.5.
    let c = k::linear_exact_coeffs(768, 731);
    assert_eq!(c.len(), 731);
    let f = (0.5 / (731.0 / 768.0)) - 0.5;
    assert_eq!(c[0], [0, 1, (f * 256.0f64).round_ties_even() as u32]);
    // The last output stays inside the image.
    let [a, b, _] = c[730];
    assert!(a < 768 && b < 768 && b == a + 1);
    // Upscaling clamps the first and last positions to the edge pixels.
    let up = k::linear_exact_coeffs(4, 9);
    assert_eq!(up[0], [0, 0, 0]);
    assert_eq!(up[8], [3, 3, 0]);
}

#[test]
fn gradient_matches_reference() {
    let gpu = gpu();
    // 70 wide: 70 % 4 = 2 columns fall in OpenCV's scalar tail.
    let img = random_image(70, 130, seed(3));
    let tables = gpu.upload_slice(&[k::TABLE_LEN], &k::tables()).unwrap();
    let x = gpu.upload(&k::image_tensor(&img)).unwrap();
    let mut pass = gpu.pass();
    let g = k::gradient(&mut pass, &x, &tables).unwrap();
    let got = pass.finish(&[&g]).unwrap().remove(0);
    let expect = k::gradient_ref(&img).unwrap();
    assert_eq!(got.shape(), expect.shape());
    assert_close("hog gradient votes", &votes(&got), &votes(&expect), 1e-5);
}

#[test]
fn gradient_picks_the_strongest_channel_and_reflects_edges() {
    // Only the blue channel varies: a horizontal ramp. At x = 0 the reflected
    // neighbour is x = 1, so dx = 0 there and the gradient vanishes.
    let img = RgbImage::from_fn(8, 4, |x, _| image::Rgb([50, 50, (x * 30) as u8]));
    let g = k::gradient_ref(&img).unwrap();
    let at = |x: usize, y: usize| &g.data()[(y * 8 + x) * 4..][..4];
    assert_eq!(at(0, 1)[0] + at(0, 1)[1], 0.0);
    let mid = at(3, 1);
    let expect = ((120f32).sqrt() - (60f32).sqrt()).abs();
    assert!((mid[0] + mid[1] - expect).abs() < 1e-5, "{mid:?}");
    // A horizontal gradient has angle 0: a = -0.5, bins 8 and 0 share it.
    assert_eq!(mid[2], 8.0);
    assert!((mid[0] - mid[1]).abs() < 1e-3 * expect, "{mid:?}");
}

#[test]
fn blocks_match_reference() {
    let gpu = gpu();
    let img = random_image(70, 130, seed(4));
    let grad = k::gradient_ref(&img).unwrap();
    let tables = gpu.upload_slice(&[k::TABLE_LEN], &k::tables()).unwrap();
    let g = gpu.upload(&grad).unwrap();
    let mut pass = gpu.pass();
    let h = k::blocks(&mut pass, &g, &tables).unwrap();
    let got = pass.finish(&[&h]).unwrap().remove(0);
    let expect = k::blocks_ref(&grad).unwrap();
    assert_eq!(got.shape(), &[15, 7, 36]);
    assert_close("hog blocks", got.data(), expect.data(), 1e-5);
    // L2-Hys ends with a renormalisation: every block has norm just under 1.
    for b in expect.data().chunks_exact(36) {
        let n: f32 = b.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!(n < 1.0 && n > 0.9, "block norm {n}");
        assert!(b.iter().all(|&v| (0.0..=1.0).contains(&v)));
    }
}

#[test]
fn scores_match_reference() {
    let gpu = gpu();
    let s = seed(5);
    // A 20x19 block grid holds 14x5 windows.
    let hist = Tensor::random(&[19, 20, 36], s, 0.0, 0.2);
    let svm = Tensor::random(&[3781], s + 1, -0.1, 0.1);
    let expect = k::scores_ref(&hist, svm.data()).unwrap();
    assert_eq!(expect.len(), 14 * 5);
    let table = k::svm_table(svm.data()).unwrap();
    let (gh, gs) = (
        gpu.upload(&hist).unwrap(),
        gpu.upload_slice(&[table.len()], &table).unwrap(),
    );
    let out = gpu.alloc(&[expect.len() + 3]).unwrap();
    let dots = gpu.alloc(&k::dots_shape(20, 19)).unwrap();
    let mut pass = gpu.pass();
    let n = k::scores_into(&mut pass, &gh, &gs, &dots, &out, 3).unwrap();
    let got = pass.finish(&[&out]).unwrap().remove(0);
    assert_eq!(n, expect.len());
    let expect32: Vec<f32> = expect.iter().map(|&v| v as f32).collect();
    assert_close("hog scores", &got.data()[3..], &expect32, 1e-5);
    // The descriptor order: score = bias + dot(svm, descriptor).
    let d = k::window_descriptor(&hist, 2, 1).unwrap();
    let dot: f64 = d
        .iter()
        .zip(svm.data())
        .map(|(a, b)| *a as f64 * *b as f64)
        .sum();
    assert!((dot + svm.data()[3780] as f64 - expect[14 + 2]).abs() < 1e-9);
}

#[test]
fn detector_backends_agree() {
    let gpu = gpu();
    let img = random_image(150, 200, seed(6));
    let params = HogSettings::default();
    let cpu = HogDetector::new(Backend::Cpu, params.clone()).unwrap();
    let dev = HogDetector::new(Backend::Gpu(gpu), params).unwrap();
    let (a, b) = (
        cpu.level_scores(&img).unwrap(),
        dev.level_scores(&img).unwrap(),
    );
    assert_eq!(a.len(), 10, "150x200 has 10 levels");
    assert_eq!(a.len(), b.len());
    for (la, lb) in a.iter().zip(&b) {
        assert_eq!((la.cols, la.rows, la.level), (lb.cols, lb.rows, lb.level));
        let worst = la
            .scores
            .iter()
            .zip(&lb.scores)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert!(
            worst < 1e-4,
            "level {:?}: scores differ by {worst}",
            la.level
        );
    }
    // The same detector twice (cached plan) and a second frame size.
    assert_eq!(dev.level_scores(&img).unwrap()[0].scores, b[0].scores);
    let other = random_image(130, 140, seed(7));
    assert_eq!(
        dev.level_scores(&other).unwrap().len(),
        pyramid(130, 140, dev.params()).len()
    );
}

#[test]
fn pyramid_matches_opencv_levels() {
    let levels = pyramid(768, 576, &HogSettings::default());
    assert_eq!(levels.len(), 31);
    let last = levels.last().unwrap();
    assert!((last.scale - 4.3219).abs() < 1e-4, "{}", last.scale);
    assert_eq!((levels[1].width, levels[1].height), (731, 549));
    assert!(pyramid(63, 500, &HogSettings::default()).is_empty());
}

fn r(x: i32, y: i32, w: i32, h: i32) -> Rect {
    Rect { x, y, w, h }
}

#[test]
fn grouping_averages_clusters_and_drops_weak_ones() {
    let rects = [
        // Cluster A: three near-identical windows.
        r(100, 50, 64, 128),
        r(104, 52, 64, 128),
        r(101, 49, 67, 134),
        // Cluster B: only two members, below the threshold of 2.
        r(300, 50, 64, 128),
        r(302, 50, 64, 128),
        // Cluster C: three small windows inside A (grown by 20%), fewer members
        // than A's... A has 3 = max(3, 3): not more, so C survives.
        r(110, 60, 50, 100),
        r(111, 60, 50, 100),
        r(110, 61, 50, 100),
    ];
    let scores = [0.5, 1.5, 0.2, 3.0, 3.0, 0.1, 0.3, 0.2];
    let g = group_rectangles(&rects, &scores, 2, 0.2);
    assert_eq!(g.len(), 2, "{g:?}");
    assert_eq!(g[0], (r(102, 50, 65, 130), 1.5));
    assert_eq!(g[1], (r(110, 60, 50, 100), 0.3));
    // With one more member, A (4 > max(3, 3)) swallows C.
    let mut rects2 = rects.to_vec();
    rects2.push(r(100, 50, 64, 128));
    let mut scores2 = scores.to_vec();
    scores2.push(0.0);
    let g = group_rectangles(&rects2, &scores2, 2, 0.2);
    assert_eq!(g.len(), 1, "{g:?}");
    // Threshold 0 keeps raw hits; clipping drops empty boxes.
    assert_eq!(group_rectangles(&rects, &scores, 0, 0.2).len(), rects.len());
    let clipped = clip_to_image(
        vec![(r(-10, -5, 30, 20), 1.0), (r(500, 0, 10, 10), 1.0)],
        400,
        300,
    );
    assert_eq!(clipped, vec![(r(0, 0, 20, 15), 1.0)]);
}

#[test]
fn svm_loading_checks_shape_and_finiteness() {
    let det = HogDetector::new(Backend::Cpu, HogSettings::default()).unwrap();
    assert_eq!(det.svm().len(), 3781);
    assert!(
        (det.svm()[3780] + 6.6657915).abs() < 1e-6,
        "bias {}",
        det.svm()[3780]
    );
    let p = std::path::Path::new("x.safetensors");
    assert!(load_svm(b"not a file", p).is_err());
    let dir = common::temp_dir("hog", "svm");
    let f = dir.join("short.safetensors");
    let t = Tensor::zeros(&[10]);
    dtp::models::weights::save(
        &f,
        &[("svm".to_string(), &t)],
        dtp::models::weights::SaveDtype::F32,
    )
    .unwrap();
    let err = load_svm(&std::fs::read(&f).unwrap(), &f)
        .unwrap_err()
        .to_string();
    assert!(err.contains("svm") && err.contains("3781"), "{err}");
    assert!(HogDetector::with_svm(Backend::Cpu, HogSettings::default(), vec![0.0; 5]).is_err());
    let bad = HogSettings {
        scale: 1.0,
        ..HogSettings::default()
    };
    assert!(HogDetector::new(Backend::Cpu, bad).is_err());
    std::fs::remove_dir_all(&dir).ok();
}

// ---------------------------------------------------------------------------
// Against OpenCV (tools/opencv_reference.py)

fn reference_dir() -> Option<PathBuf> {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tools/out/opencv");
    if d.join("hog_frame1.safetensors").exists() && d.join("frames/000003.png").exists() {
        Some(d)
    } else {
        common::missing_fixture(&format!(
            "no OpenCV reference in {} (run tools/opencv_reference.py)",
            d.display()
        ));
        None
    }
}

fn frame(dir: &std::path::Path, i: usize) -> RgbImage {
    image::open(dir.join(format!("frames/{i:06}.png")))
        .unwrap()
        .to_rgb8()
}

fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
        .sum();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (num / den.max(1e-30)).sqrt()
}

fn check_descriptors(det: &HogDetector, img: &RgbImage, w: &Weights, level: &str) {
    let loc = w.tensor_any(&format!("loc_{level}")).unwrap();
    let want = w.tensor_any(&format!("desc_{level}")).unwrap();
    let locs: Vec<(usize, usize)> = loc
        .data()
        .chunks_exact(2)
        .map(|p| (p[0] as usize, p[1] as usize))
        .collect();
    let got = det.descriptors(img, &locs).unwrap();
    let mut worst: f64 = 0.0;
    for (i, d) in got.iter().enumerate() {
        let e = rel_l2(d, &want.data()[i * 3780..(i + 1) * 3780]);
        worst = worst.max(e);
    }
    eprintln!(
        "{level}: {} windows, worst descriptor rel L2 {worst:.2e}",
        locs.len()
    );
    assert!(worst < 1e-3, "{level}: descriptor rel L2 {worst}");
}

#[test]
fn descriptors_and_scores_match_opencv() {
    let Some(dir) = reference_dir() else { return };
    let w = Weights::open(dir.join("hog_frame1.safetensors")).unwrap();
    let img = frame(&dir, 1);
    let s = 1.05f64.powi(5);
    let small = k::resize_linear_exact_ref(
        &img,
        (768.0 / s).round_ties_even() as usize,
        (576.0 / s).round_ties_even() as usize,
    )
    .unwrap();
    let gpu = gpu();
    // Level 0 only: the pyramid is covered by the detection test.
    let params = HogSettings {
        max_levels: 1,
        ..HogSettings::default()
    };
    for backend in [Backend::Cpu, Backend::Gpu(gpu)] {
        let det = HogDetector::new(backend, params.clone()).unwrap();
        check_descriptors(&det, &img, &w, "l0");
        check_descriptors(&det, &small, &w, "l5");
        // Level-0 scores of every window, and the raw hits.
        let want = w.tensor_any("scores_l0").unwrap();
        let ls = &det.level_scores(&img).unwrap()[0];
        assert_eq!([ls.rows, ls.cols], [want.shape()[0], want.shape()[1]]);
        let worst = ls
            .scores
            .iter()
            .zip(want.data())
            .map(|(a, b)| (a - *b as f64).abs())
            .fold(0.0, f64::max);
        eprintln!("{backend:?}: level-0 scores, worst difference {worst:.2e}");
        assert!(
            worst < 1e-3,
            "{backend:?}: level-0 score differs by {worst}"
        );
        let hits = w.tensor_any("hits_l0").unwrap();
        let ours: Vec<(f32, f32)> = ls
            .scores
            .iter()
            .enumerate()
            .filter(|(_, &v)| v >= 0.0)
            .map(|(i, _)| (((i % ls.cols) * 8) as f32, ((i / ls.cols) * 8) as f32))
            .collect();
        let theirs: Vec<(f32, f32)> = hits.data().chunks_exact(2).map(|p| (p[0], p[1])).collect();
        for h in &theirs {
            let i = (h.1 as usize / 8) * ls.cols + h.0 as usize / 8;
            assert!(
                ours.contains(h) || ls.scores[i].abs() < 1e-3,
                "OpenCV hit {h:?} missing (our score {})",
                ls.scores[i]
            );
        }
        for h in &ours {
            let i = (h.1 as usize / 8) * ls.cols + h.0 as usize / 8;
            assert!(
                theirs.contains(h) || ls.scores[i].abs() < 1e-3,
                "extra hit {h:?}"
            );
        }
    }
}

/// OpenCV's detections of frame `f` from hog_det.txt.
fn opencv_detections(dir: &std::path::Path, f: usize) -> Vec<Detection> {
    let text = std::fs::read_to_string(dir.join("hog_det.txt")).unwrap();
    text.lines()
        .filter_map(|l| {
            let v: Vec<f32> = l.split(',').map(|s| s.parse().unwrap()).collect();
            (v[0] as usize == f).then_some(Detection {
                x: v[2],
                y: v[3],
                w: v[4],
                h: v[5],
                score: v[6],
            })
        })
        .collect()
}

#[test]
fn detections_match_opencv_on_real_frames() {
    let Some(dir) = reference_dir() else { return };
    let det = HogDetector::new(Backend::Gpu(gpu()), HogSettings::default()).unwrap();
    let (mut matched, mut ours_total, mut theirs_total) = (0, 0, 0);
    for f in 1..=3 {
        let ours = det.detect(&frame(&dir, f)).unwrap();
        let theirs = opencv_detections(&dir, f);
        ours_total += ours.len();
        theirs_total += theirs.len();
        matched += theirs
            .iter()
            .filter(|t| ours.iter().any(|o| o.iou(t) >= 0.5))
            .count();
        eprintln!("frame {f}: ours {ours:?}\n  opencv {theirs:?}");
    }
    assert!(theirs_total > 0, "OpenCV found nobody in frames 1-3");
    assert!(
        matched * 10 >= theirs_total * 9 && matched * 10 >= ours_total * 9,
        "{matched} matches of {theirs_total} OpenCV and {ours_total} own detections"
    );
}
