//! Time each HOG and Farneback kernel family on one frame (default: the
//! OpenCV reference's first vtest.avi frame, tools/out/opencv/frames), on the
//! default adapter: `cargo run --release --example kernel_times [PNG]`.
//! Each family is its own submission, so the times include one wait each.
use std::time::Instant;

use dtp::flow::farneback::flow_levels;
use dtp::flow::{gray_from_rgb, FarnebackParams};
use dtp::ops::image::farneback as fb;

use dtp::detect::hog::pyramid;
use dtp::detect::HogSettings;
use dtp::engine::{Gpu, GpuOptions};
use dtp::ops::image::hog as k;

/// CPU time of this process (all threads, so lavapipe's workers too) in ms:
/// steadier than wall time on a shared machine.
fn cpu_ms() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let fields: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    let ticks: f64 = fields.get(11..13).map_or(0.0, |f| {
        f.iter().filter_map(|v| v.parse::<f64>().ok()).sum()
    });
    ticks * 10.0
}

fn main() {
    let gpu = Gpu::new(&GpuOptions::default()).unwrap();
    let path = std::env::args()
        .nth(1)
        .unwrap_or("tools/out/opencv/frames/000001.png".into());
    let img = image::open(&path).unwrap().to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let tables = gpu.upload_slice(&[k::TABLE_LEN], &k::tables()).unwrap();
    let svm = gpu
        .upload_slice(
            &[k::SVM_TABLE_LEN],
            &k::svm_table(&vec![0.01; 3781]).unwrap(),
        )
        .unwrap();
    let frame = gpu.upload(&k::image_tensor(&img)).unwrap();
    let levels = pyramid(w, h, &HogSettings::default());
    let mut imgs = Vec::new();
    let mut grads = Vec::new();
    let mut hists = Vec::new();
    let mut dots = Vec::new();
    let mut total = 0;
    for l in &levels {
        let t = gpu
            .upload_slice(
                &[l.width + l.height],
                &k::resize_table(w, h, l.width, l.height),
            )
            .unwrap();
        imgs.push((t, gpu.alloc(&[l.height, l.width, 4]).unwrap()));
        grads.push(gpu.alloc(&[l.height, l.width, 4]).unwrap());
        let (nbx, nby) = k::block_grid(l.width, l.height).unwrap();
        hists.push(gpu.alloc(&[nby, nbx, 36]).unwrap());
        dots.push(gpu.alloc(&k::dots_shape(nbx, nby)).unwrap());
        let (c, r) = k::window_grid(nbx, nby);
        total += c * r;
    }
    let scores = gpu.alloc(&[total]).unwrap();
    for round in 0..3 {
        let mut times = Vec::new();
        for stage in 0..4 {
            let (t, c) = (Instant::now(), cpu_ms());
            let mut pass = gpu.pass();
            let mut off = 0;
            for (i, _) in levels.iter().enumerate() {
                match stage {
                    0 => k::resize_into(&mut pass, &frame, &imgs[i].0, &imgs[i].1).unwrap(),
                    1 => k::gradient_into(&mut pass, &imgs[i].1, &tables, &grads[i]).unwrap(),
                    2 => k::blocks_into(&mut pass, &grads[i], &tables, &hists[i]).unwrap(),
                    _ => {
                        off += k::scores_into(&mut pass, &hists[i], &svm, &dots[i], &scores, off)
                            .unwrap()
                    }
                }
            }
            pass.finish(&[&scores]).unwrap();
            times.push((t.elapsed().as_secs_f64() * 1e3, cpu_ms() - c));
        }
        println!(
            "HOG round {round} (wall/CPU ms): resize {:.0}/{:.0}, gradient {:.0}/{:.0}, blocks {:.0}/{:.0}, scores {:.0}/{:.0}",
            times[0].0, times[0].1, times[1].0, times[1].1, times[2].0, times[2].1, times[3].0, times[3].1
        );
    }
    farneback_times(&gpu, &img);
}

fn farneback_times(gpu: &Gpu, img: &image::RgbImage) {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let p = FarnebackParams::default();
    let levels = flow_levels(w, h, &p);
    let gray = gray_from_rgb(img);
    let frame = gpu
        .upload_slice(
            &[h, w],
            &gray.as_raw().iter().map(|&v| v as f32).collect::<Vec<_>>(),
        )
        .unwrap();
    let (tmp, blurred) = (gpu.alloc(&[h, w]).unwrap(), gpu.alloc(&[h, w]).unwrap());
    let basis = fb::PolyBasis::new(p.poly_n, p.poly_sigma).unwrap();
    let table = basis.table();
    let bt = gpu.upload_slice(&[table.len()], &table).unwrap();
    struct L {
        taps: dtp::engine::GpuTensor,
        down: Option<(
            dtp::engine::GpuTensor,
            dtp::engine::GpuTensor,
            dtp::engine::GpuTensor,
        )>,
        rows: dtp::engine::GpuTensor,
        r: dtp::engine::GpuTensor,
        m: dtp::engine::GpuTensor,
        vsum: dtp::engine::GpuTensor,
        flow: dtp::engine::GpuTensor,
    }
    let ls: Vec<L> = levels
        .iter()
        .map(|l| {
            let (lw, lh) = (l.width, l.height);
            L {
                taps: gpu.upload_slice(&[l.taps.len()], &l.taps).unwrap(),
                down: (lw != w).then(|| {
                    (
                        gpu.upload_slice(&[(lw + lh) * 3], &fb::resize_table(w, h, lw, lh))
                            .unwrap(),
                        gpu.alloc(&[h, lw, 2]).unwrap(),
                        gpu.alloc(&[lh, lw]).unwrap(),
                    )
                }),
                rows: gpu.alloc(&[lh, lw, 3]).unwrap(),
                r: gpu.alloc(&[lh, lw, 5]).unwrap(),
                m: gpu.alloc(&[lh, lw, fb::M_CH]).unwrap(),
                vsum: gpu.alloc(&[lh, lw, fb::M_CH]).unwrap(),
                flow: fb::alloc_flow(gpu, lw, lh).unwrap(),
            }
        })
        .collect();
    for round in 0..3 {
        let mut times = Vec::new();
        // Both frames' work, as in one flow computation.
        for stage in 0..4 {
            let (t, c) = (Instant::now(), cpu_ms());
            let mut pass = gpu.pass();
            for l in &ls {
                let img = l.down.as_ref().map_or(&blurred, |d| &d.2);
                for _ in 0..2 {
                    match stage {
                        0 => match &l.down {
                            Some((t, scratch, small)) => {
                                fb::blur_resize_into(&mut pass, &frame, &l.taps, t, scratch, small)
                                    .unwrap()
                            }
                            None => {
                                fb::blur_into(&mut pass, &frame, &l.taps, &tmp, &blurred).unwrap()
                            }
                        },
                        1 => {}
                        2 => {
                            fb::poly_exp_into(&mut pass, img, &bt, p.poly_n, &l.rows, &l.r).unwrap()
                        }
                        _ => {}
                    }
                }
                if stage == 3 {
                    fb::update_matrices_into(&mut pass, &l.r, &l.r, &l.flow, &l.m).unwrap();
                    for it in 0..p.iterations {
                        fb::update_flow_into(&mut pass, &l.m, p.winsize, &l.vsum, &l.flow).unwrap();
                        if it + 1 < p.iterations {
                            fb::update_matrices_into(&mut pass, &l.r, &l.r, &l.flow, &l.m).unwrap();
                        }
                    }
                }
            }
            pass.finish(&[&ls.last().unwrap().flow]).unwrap();
            times.push((t.elapsed().as_secs_f64() * 1e3, cpu_ms() - c));
        }
        println!(
            "Farneback round {round} (wall/CPU ms): blur+resize {:.0}/{:.0}, poly {:.0}/{:.0}, matrices+solve {:.0}/{:.0}",
            times[0].0, times[0].1, times[2].0, times[2].1, times[3].0, times[3].1
        );
    }
}
