//! The loss curve (OUTDIR/loss.png): train MSE (blue) and validation MSE
//! (orange) per epoch, CV's validation MSE as a grey dashed horizontal line,
//! with a legend, the MSE at the top of the axis and the last epoch; the axes
//! start at epoch 1 and 0, and the numbers themselves are in log.jsonl.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::data::atomic::write_atomic;
use crate::error::{Error, Result};

const WIDTH: u32 = 640;
const HEIGHT: u32 = 400;
const MARGIN: u32 = 40;
const TRAIN: Rgb<u8> = Rgb([31, 119, 180]);
const VAL: Rgb<u8> = Rgb([255, 127, 14]);
const CV: Rgb<u8> = Rgb([150, 150, 150]);
const AXES: Rgb<u8> = Rgb([0, 0, 0]);

/// A thick line by dense sampling (lines are short: no need for Bresenham).
fn line(img: &mut RgbImage, (x0, y0): (f64, f64), (x1, y1): (f64, f64), colour: Rgb<u8>) {
    let n = ((x1 - x0).abs().max((y1 - y0).abs()) * 2.0).ceil().max(1.0) as usize;
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let (px, py) = (x.round() as i64 + dx, y.round() as i64 + dy);
            if (0..WIDTH as i64).contains(&px) && (0..HEIGHT as i64).contains(&py) {
                img.put_pixel(px as u32, py as u32, colour);
            }
        }
    }
}

/// The picture of per-epoch `train` and `val` MSE (val may be shorter or
/// empty) and CV's validation MSE.
pub fn draw_loss_curve(train: &[f64], val: &[f64], cv: Option<f64>) -> RgbImage {
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, Rgb([255, 255, 255]));
    let top = train
        .iter()
        .chain(val)
        .chain(cv.iter())
        .copied()
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max);
    let top = if top > 0.0 { top * 1.05 } else { 1.0 };
    let epochs = train.len().max(val.len()).max(2);
    let (x_lo, x_hi) = (MARGIN as f64, (WIDTH - MARGIN / 2) as f64);
    let (y_lo, y_hi) = ((HEIGHT - MARGIN) as f64, (MARGIN / 2) as f64);
    let x = |e: usize| x_lo + (x_hi - x_lo) * e as f64 / (epochs - 1) as f64;
    let y = |v: f64| y_lo + (y_hi - y_lo) * (v / top).clamp(0.0, 1.0);
    line(&mut img, (x_lo, y_lo), (x_hi, y_lo), AXES);
    line(&mut img, (x_lo, y_lo), (x_lo, y_hi), AXES);
    for (series, colour) in [(train, TRAIN), (val, VAL)] {
        let points: Vec<(f64, f64)> = series
            .iter()
            .enumerate()
            .filter(|(_, v)| v.is_finite())
            .map(|(e, &v)| (x(e), y(v)))
            .collect();
        for w in points.windows(2) {
            line(&mut img, w[0], w[1], colour);
        }
        // A small square on every epoch, so a one-epoch run shows too.
        for &(px, py) in &points {
            for d in -2..=2 {
                line(
                    &mut img,
                    (px - 2.0, py + d as f64),
                    (px + 2.0, py + d as f64),
                    colour,
                );
            }
        }
    }
    let label = |img: &mut RgbImage, x: f64, y: f64, s: &str, c: Rgb<u8>| {
        crate::pipeline::render::text(img, x as i64, y as i64, s, c, 2)
    };
    label(&mut img, 4.0, y_hi - 5.0, &format!("{top:.0}"), AXES);
    label(&mut img, 4.0, y_lo - 5.0, "0", AXES);
    label(&mut img, x_lo, y_lo + 8.0, "EPOCH 1", AXES);
    let last = format!("{epochs}");
    label(
        &mut img,
        x_hi - 8.0 * last.len() as f64,
        y_lo + 8.0,
        &last,
        AXES,
    );
    label(&mut img, x_lo + 8.0, 4.0, "MSE", AXES);
    let mut lx = x_hi - 150.0;
    for (name, colour) in [("TRAIN", TRAIN), ("VAL", VAL), ("CV", CV)] {
        label(&mut img, lx, 4.0, name, colour);
        lx += 8.0 * (name.len() + 2) as f64;
    }
    // Dashed and drawn last, so it shows where a curve runs along it.
    if let Some(cv) = cv.filter(|v| v.is_finite()) {
        let mut x0 = x_lo;
        while x0 < x_hi {
            line(&mut img, (x0, y(cv)), ((x0 + 8.0).min(x_hi), y(cv)), CV);
            x0 += 16.0;
        }
    }
    img
}

/// Draws and writes the curve as a PNG, atomically.
pub fn write_loss_curve(path: &Path, train: &[f64], val: &[f64], cv: Option<f64>) -> Result<()> {
    let img = draw_loss_curve(train, val, cv);
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| Error::file(path, format!("cannot encode the PNG: {e}")))?;
    write_atomic(path, &png)
}
