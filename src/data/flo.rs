//! Middlebury `.flo` optical-flow files (magic 202021.25, width, height as
//! little-endian i32, then interleaved u, v f32, row-major), and the
//! Middlebury colour-wheel visualisation.

use std::path::Path;

use crate::data::atomic::{write_atomic, Outputs};
use crate::error::{Error, Result};
use crate::tensor::Tensor;

/// The float every `.flo` file starts with (the bytes spell "PIEH").
pub const MAGIC: f32 = 202021.25;
/// Largest side accepted when reading, so a corrupt header cannot ask for
/// an absurd allocation.
pub const MAX_SIDE: usize = 1 << 16;

/// Read a `.flo` file as a `[2, H, W]` tensor (u plane, then v).
pub fn read_flo(path: impl AsRef<Path>) -> Result<Tensor> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_flo(path, &bytes)
}

/// Decode `.flo` bytes; `path` is only used in messages.
pub fn decode_flo(path: &Path, bytes: &[u8]) -> Result<Tensor> {
    if bytes.len() < 12 {
        return Err(Error::file(
            path,
            format!(
                "truncated .flo file: {} bytes, the header alone is 12",
                bytes.len()
            ),
        ));
    }
    let word = |i: usize| [bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]];
    let magic = f32::from_le_bytes(word(0));
    if magic != MAGIC {
        return Err(Error::file(
            path,
            format!(
                "not a Middlebury .flo file: magic {magic} (bytes {:02x?}), expected {MAGIC} (\"PIEH\")",
                &bytes[..4]
            ),
        ));
    }
    let w = i32::from_le_bytes(word(4));
    let h = i32::from_le_bytes(word(8));
    if w <= 0 || h <= 0 || w as usize > MAX_SIDE || h as usize > MAX_SIDE {
        return Err(Error::file(
            path,
            format!("impossible .flo size {w}x{h} (each side must be 1..={MAX_SIDE})"),
        ));
    }
    let (w, h) = (w as usize, h as usize);
    let need = 12 + w * h * 8;
    if bytes.len() != need {
        let what = if bytes.len() < need {
            "truncated"
        } else {
            "oversized"
        };
        return Err(Error::file(
            path,
            format!(
                "{what} .flo file: a {w}x{h} flow needs {need} bytes, the file has {}",
                bytes.len()
            ),
        ));
    }
    let mut data = vec![0f32; 2 * w * h];
    for (i, c) in bytes[12..].chunks_exact(8).enumerate() {
        data[i] = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        data[w * h + i] = f32::from_le_bytes([c[4], c[5], c[6], c[7]]);
    }
    Tensor::new(vec![2, h, w], data)
}

/// The `.flo` bytes of a `[2, H, W]` flow.
pub fn encode_flo(flow: &Tensor) -> Result<Vec<u8>> {
    let (h, w) = flow_dims(flow)?;
    let mut out = Vec::with_capacity(12 + w * h * 8);
    out.extend_from_slice(&MAGIC.to_le_bytes());
    out.extend_from_slice(&(w as i32).to_le_bytes());
    out.extend_from_slice(&(h as i32).to_le_bytes());
    let (u, v) = flow.data().split_at(w * h);
    for (a, b) in u.iter().zip(v) {
        out.extend_from_slice(&a.to_le_bytes());
        out.extend_from_slice(&b.to_le_bytes());
    }
    Ok(out)
}

/// Write a `[2, H, W]` flow as `.flo`, atomically.
pub fn write_flo(path: impl AsRef<Path>, flow: &Tensor) -> Result<()> {
    write_atomic(path.as_ref(), &encode_flo(flow)?)
}

fn flow_dims(flow: &Tensor) -> Result<(usize, usize)> {
    match flow.shape() {
        [2, h, w] if *h > 0 && *w > 0 && *h <= MAX_SIDE && *w <= MAX_SIDE => Ok((*h, *w)),
        s => Err(Error::Invalid(format!(
            "a flow must be [2, H, W] with sides 1..={MAX_SIDE}, got {s:?}"
        ))),
    }
}

/// The Middlebury colour wheel (Baker et al., 2007): 55 hues through red,
/// yellow, green, cyan, blue and magenta, with more steps where the eye
/// tells hues apart better.
fn colour_wheel() -> Vec<[f32; 3]> {
    const SEGMENTS: [(usize, [usize; 3]); 6] = [
        // (steps, which channel rises (1), falls (2), or stays full (3) / empty (0))
        (15, [3, 1, 0]), // red -> yellow
        (6, [2, 3, 0]),  // yellow -> green
        (4, [0, 3, 1]),  // green -> cyan
        (11, [0, 2, 3]), // cyan -> blue
        (13, [1, 0, 3]), // blue -> magenta
        (6, [3, 0, 2]),  // magenta -> red
    ];
    let mut wheel = Vec::new();
    for (steps, rule) in SEGMENTS {
        for i in 0..steps {
            let t = (255 * i / steps) as f32;
            let c = rule.map(|r| match r {
                0 => 0.0,
                1 => t,
                2 => 255.0 - t,
                _ => 255.0,
            });
            wheel.push(c.map(|v| v / 255.0));
        }
    }
    wheel
}

/// RGB visualisation of a `[2, H, W]` flow: hue is the direction, saturation
/// the magnitude relative to the largest in the image (white = no motion).
/// Non-finite or larger than 1e9 vectors (Middlebury's "unknown") are black.
pub fn flow_to_rgb(flow: &Tensor) -> Result<image::RgbImage> {
    let (h, w) = flow_dims(flow)?;
    let (u, v) = flow.data().split_at(w * h);
    let known = |a: f32, b: f32| a.is_finite() && b.is_finite() && a.abs() < 1e9 && b.abs() < 1e9;
    let max_rad = u
        .iter()
        .zip(v)
        .filter(|(a, b)| known(**a, **b))
        .map(|(a, b)| (a * a + b * b).sqrt())
        .fold(0.0f32, f32::max)
        .max(f32::EPSILON);
    let wheel = colour_wheel();
    let n = wheel.len();
    let mut img = image::RgbImage::new(w as u32, h as u32);
    for (i, px) in img.pixels_mut().enumerate() {
        let (a, b) = (u[i], v[i]);
        if !known(a, b) {
            *px = image::Rgb([0, 0, 0]);
            continue;
        }
        let (fu, fv) = (a / max_rad, b / max_rad);
        let rad = (fu * fu + fv * fv).sqrt();
        let angle = (-fv).atan2(-fu) / std::f32::consts::PI;
        let fk = (angle + 1.0) / 2.0 * (n - 1) as f32;
        let k0 = (fk.floor() as usize).min(n - 1);
        let k1 = (k0 + 1) % n;
        let f = fk - k0 as f32;
        let mut rgb = [0u8; 3];
        for (ch, out) in rgb.iter_mut().enumerate() {
            let col = (1.0 - f) * wheel[k0][ch] + f * wheel[k1][ch];
            let col = if rad <= 1.0 {
                1.0 - rad * (1.0 - col)
            } else {
                col * 0.75
            };
            *out = (255.0 * col).floor().clamp(0.0, 255.0) as u8;
        }
        *px = image::Rgb(rgb);
    }
    Ok(img)
}

/// Write the visualisation as PNG, atomically.
pub fn write_flow_png(path: impl AsRef<Path>, flow: &Tensor) -> Result<()> {
    let path = path.as_ref();
    write_atomic(path, &encode_flow_png(path, flow)?)
}

fn encode_flow_png(path: &Path, flow: &Tensor) -> Result<Vec<u8>> {
    let img = flow_to_rgb(flow)?;
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| Error::file(path, format!("encoding PNG: {e}")))?;
    Ok(bytes)
}

/// The .flo and, with `viz`, its PNG: both or neither.
pub fn write_flo_and_png(flo: &Path, viz: Option<&Path>, flow: &Tensor) -> Result<()> {
    let mut out = Outputs::new();
    out.add(flo, &encode_flo(flow)?)?;
    if let Some(p) = viz {
        out.add(p, &encode_flow_png(p, flow)?)?;
    }
    out.commit()
}
