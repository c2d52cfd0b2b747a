//! Time each HOG and Farneback kernel family on one 768x576 frame of the
//! OpenCV reference (tools/out/opencv/frames), on the default adapter.
use std::time::Instant;

use dtp::detect::hog::pyramid;
use dtp::detect::HogParams;
use dtp::engine::{Gpu, GpuOptions};
use dtp::ops::hog as k;

fn main() {
    let gpu = Gpu::new(&GpuOptions::default()).unwrap();
    let path = std::env::args().nth(1).unwrap_or("tools/out/opencv/frames/000001.png".into());
    let img = image::open(&path).unwrap().to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let tables = gpu.upload_slice(&[k::TABLE_LEN], &k::tables()).unwrap();
    let svm = gpu.upload_slice(&[k::SVM_TABLE_LEN], &k::svm_table(&vec![0.01; 3781]).unwrap()).unwrap();
    let frame = gpu.upload(&k::image_tensor(&img)).unwrap();
    let levels = pyramid(w, h, &HogParams::default());
    let mut imgs = Vec::new();
    let mut grads = Vec::new();
    let mut hists = Vec::new();
    let mut total = 0;
    for l in &levels {
        let t = gpu.upload_slice(&[l.width + l.height], &k::resize_table(w, h, l.width, l.height)).unwrap();
        imgs.push((t, gpu.alloc(&[l.height, l.width, 4]).unwrap()));
        grads.push(gpu.alloc(&[l.height, l.width, 4]).unwrap());
        let (nbx, nby) = k::block_grid(l.width, l.height).unwrap();
        hists.push(gpu.alloc(&[nby, nbx, 36]).unwrap());
        let (c, r) = k::window_grid(nbx, nby);
        total += c * r;
    }
    let scores = gpu.alloc(&[total]).unwrap();
    for round in 0..3 {
        let mut times = Vec::new();
        for stage in 0..4 {
            let t = Instant::now();
            let mut pass = gpu.pass();
            let mut off = 0;
            for (i, _) in levels.iter().enumerate() {
                match stage {
                    0 => k::resize_into(&mut pass, &frame, &imgs[i].0, &imgs[i].1).unwrap(),
                    1 => k::gradient_into(&mut pass, &imgs[i].1, &tables, &grads[i]).unwrap(),
                    2 => k::blocks_into(&mut pass, &grads[i], &tables, &hists[i]).unwrap(),
                    _ => off += k::scores_into(&mut pass, &hists[i], &svm, &scores, off).unwrap(),
                }
            }
            pass.finish(&[&scores]).unwrap();
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        println!("round {round}: resize {:.0} ms, gradient {:.0} ms, blocks {:.0} ms, scores {:.0} ms", times[0], times[1], times[2], times[3]);
    }
}
