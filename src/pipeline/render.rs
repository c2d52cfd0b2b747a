//! Drawing forecasts on frames: the box, the past track, and the DTP, CV and
//! CA forecasts in distinct colours, with a legend.

use glam::Vec2;
use image::{Rgb, RgbImage};

use super::Forecast;

pub const BOX: Rgb<u8> = Rgb([255, 255, 255]);
pub const PAST: Rgb<u8> = Rgb([255, 220, 0]);
pub const DTP: Rgb<u8> = Rgb([230, 40, 40]);
pub const CV: Rgb<u8> = Rgb([40, 200, 60]);
pub const CA: Rgb<u8> = Rgb([40, 120, 255]);

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// A line `thick` pixels wide, clipped to the image.
pub fn line(img: &mut RgbImage, a: Vec2, b: Vec2, c: Rgb<u8>, thick: i64) {
    let n = (b - a).abs().max_element().ceil().max(1.0) as i64;
    for i in 0..=n {
        let p = a + (b - a) * (i as f32 / n as f32);
        for dy in -(thick / 2)..=(thick / 2) {
            for dx in -(thick / 2)..=(thick / 2) {
                put(img, p.x.round() as i64 + dx, p.y.round() as i64 + dy, c);
            }
        }
    }
}

fn polyline(img: &mut RgbImage, pts: &[Vec2], c: Rgb<u8>, thick: i64) {
    for w in pts.windows(2) {
        line(img, w[0], w[1], c, thick);
    }
    if let Some(&last) = pts.last() {
        for d in [Vec2::new(-3.0, -3.0), Vec2::new(3.0, 3.0)] {
            line(img, last + d, last - d, c, thick);
        }
    }
}

/// 3x5 glyphs for the legend's letters.
fn glyph(ch: char) -> [u8; 5] {
    match ch {
        'D' => [0b110, 0b101, 0b101, 0b101, 0b110],
        'T' => [0b111, 0b010, 0b010, 0b010, 0b010],
        'P' => [0b110, 0b101, 0b110, 0b100, 0b100],
        'C' => [0b011, 0b100, 0b100, 0b100, 0b011],
        'V' => [0b101, 0b101, 0b101, 0b101, 0b010],
        'A' => [0b010, 0b101, 0b111, 0b101, 0b101],
        'S' => [0b011, 0b100, 0b010, 0b001, 0b110],
        _ => [0; 5],
    }
}

fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, c: Rgb<u8>, scale: i64) {
    for (i, ch) in s.chars().enumerate() {
        let g = glyph(ch);
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits & (0b100 >> col) != 0 {
                    for sy in 0..scale {
                        for sx in 0..scale {
                            put(
                                img,
                                x + (i as i64 * 4 + col) * scale + sx,
                                y + row as i64 * scale + sy,
                                c,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Draw every forecast of one step on its frame (coordinates in the
/// frame's own pixels: pass `scale` = frame size / 1280x720).
pub fn draw(img: &mut RgbImage, forecasts: &[Forecast], scale: Vec2) {
    let s = |p: Vec2| p * scale;
    let thick = if img.width() >= 960 { 3 } else { 1 };
    for f in forecasts {
        let b = f.bbox;
        let corners = [
            Vec2::new(b.x1, b.y1),
            Vec2::new(b.x2, b.y1),
            Vec2::new(b.x2, b.y2),
            Vec2::new(b.x1, b.y2),
            Vec2::new(b.x1, b.y1),
        ];
        for w in corners.windows(2) {
            line(img, s(w[0]), s(w[1]), BOX, 1);
        }
        let past: Vec<Vec2> = f.past.iter().map(|&p| s(p)).collect();
        polyline(img, &past, PAST, thick);
        let now = s(*f.past.last().expect("10 past points"));
        for (pts, c) in [(Some(f.ca), CA), (Some(f.cv), CV), (f.dtp, DTP)] {
            if let Some(pts) = pts {
                let mut v = vec![now];
                v.extend(pts.iter().map(|&p| s(p)));
                polyline(img, &v, c, thick);
            }
        }
    }
    // Legend, top left.
    let k = if img.width() >= 960 { 4 } else { 2 };
    let entries = [("PAST", PAST), ("DTP", DTP), ("CV", CV), ("CA", CA)];
    for (i, (name, c)) in entries.iter().enumerate() {
        let y = 6 + i as i64 * 8 * k;
        for dy in 0..5 * k {
            for dx in 0..6 * k {
                put(img, 6 + dx, y + dy, *c);
            }
        }
        text(img, 6 + 8 * k, y, name, *c, k);
    }
}
