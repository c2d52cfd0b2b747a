//! A synthetic scene for benchmarks (`dtp bench pipeline`, benches/): a
//! moving texture and pedestrian-shaped boxes on the 1280x720 frame.

use image::RgbImage;

use crate::data::timebase::{WORK_H, WORK_W};
use crate::trajectory::BBox;

/// Frame `i` of the synthetic clip: a separable texture of a few waves per
/// channel moving 3 px right and 1 px down per frame, plus fixed-pattern
/// noise so the encoder has detail to keep.
pub fn synthetic_frame(w: u32, h: u32, i: u32) -> RgbImage {
    let (dx, dy) = (3.0 * i as f32, i as f32);
    let cols: Vec<[f32; 3]> = (0..w)
        .map(|x| {
            let x = x as f32 - dx;
            [0.031, 0.017, 0.052].map(|f| (x * f).sin())
        })
        .collect();
    let rows: Vec<[f32; 3]> = (0..h)
        .map(|y| {
            let y = y as f32 - dy;
            [0.023, 0.041, 0.013].map(|f| (y * f + 1.0).cos())
        })
        .collect();
    RgbImage::from_fn(w, h, |x, y| {
        let (c, r) = (cols[x as usize], rows[y as usize]);
        let noise = ((x.wrapping_mul(73_856_093) ^ y.wrapping_mul(19_349_663)) % 17) as f32;
        image::Rgb(std::array::from_fn(|k| {
            (120.0 + 90.0 * c[k] * r[k] + noise).clamp(0.0, 255.0) as u8
        }))
    })
}

/// `n` pedestrian-shaped boxes (0.4 wide per 1 high) on a grid over the
/// 1280x720 frame, walking right 1.5 px per step.
pub fn synthetic_boxes(n: usize, step: u64) -> Vec<(i64, BBox)> {
    let cols = ((n as f32 * 16.0 / 9.0).sqrt().ceil() as usize).max(1);
    let rows = n.div_ceil(cols);
    let (cw, ch) = (WORK_W as f32 / cols as f32, WORK_H as f32 / rows as f32);
    let bh = (0.8 * ch).min(300.0);
    let bw = (0.4 * bh).min(0.8 * cw);
    (0..n)
        .map(|i| {
            let cx = ((i % cols) as f32 + 0.5) * cw + 1.5 * step as f32 - 15.0;
            let cy = ((i / cols) as f32 + 0.5) * ch;
            let b = BBox::new(cx - bw / 2.0, cy - bh / 2.0, cx + bw / 2.0, cy + bh / 2.0);
            (i as i64 + 1, b)
        })
        .collect()
}
