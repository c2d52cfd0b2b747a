//! Gaussian pre-blur and bilinear resize.

use super::{hw, FbParams};
use crate::engine::{GpuTensor, Pass};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::ops::image::border::reflect101;
use crate::tensor::Tensor;

// ---------------------------------------------------------------------------
// Gaussian pre-blur

/// `cv::getGaussianKernel(n, sigma, CV_32F)`: the fixed 3/5/7-tap kernels for
/// sigma <= 0, otherwise sampled and normalised in f64, stored as f32.
pub fn gaussian_kernel(n: usize, sigma: f64) -> Vec<f32> {
    const SMALL: [&[f32]; 4] = [
        &[1.0],
        &[0.25, 0.5, 0.25],
        &[0.0625, 0.25, 0.375, 0.25, 0.0625],
        &[
            0.03125, 0.109375, 0.21875, 0.28125, 0.21875, 0.109375, 0.03125,
        ],
    ];
    if n % 2 == 1 && n <= 7 && sigma <= 0.0 {
        return SMALL[n / 2].to_vec();
    }
    let sigma = if sigma > 0.0 {
        sigma
    } else {
        ((n as f64 - 1.0) * 0.5 - 1.0) * 0.3 + 0.8
    };
    let scale2 = -0.5 / (sigma * sigma);
    let mut k: Vec<f32> = (0..n)
        .map(|i| {
            let x = i as f64 - (n as f64 - 1.0) * 0.5;
            (scale2 * x * x).exp() as f32
        })
        .collect();
    let sum: f64 = k.iter().map(|&v| v as f64).sum();
    let inv = 1.0 / sum;
    for v in &mut k {
        *v = (*v as f64 * inv) as f32;
    }
    k
}

fn check_kernel(op: &'static str, taps: usize) -> Result<usize> {
    if taps.is_multiple_of(2) {
        return Err(Error::op(op, format!("kernel of {taps} taps must be odd")));
    }
    Ok(taps / 2)
}

/// CPU reference of `cv::GaussianBlur` (separable, rows then columns,
/// BORDER_REFLECT_101) with the taps of `gaussian_kernel`.
pub fn blur_ref(img: &Tensor, taps: &[f32]) -> Result<Tensor> {
    let (h, w) = hw("fb_blur", img.shape(), 1)?;
    let r = check_kernel("fb_blur", taps.len())? as isize;
    let src = img.data();
    let mut tmp = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let s: f64 = (-r..=r)
                .map(|k| {
                    src[y * w + reflect101(x as isize + k, w)] as f64
                        * taps[(k + r) as usize] as f64
                })
                .sum();
            tmp[y * w + x] = s as f32;
        }
    }
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let s: f64 = (-r..=r)
                .map(|k| {
                    tmp[reflect101(y as isize + k, h) * w + x] as f64
                        * taps[(k + r) as usize] as f64
                })
                .sum();
            out[y * w + x] = s as f32;
        }
    }
    Tensor::new(vec![h, w], out)
}

/// GPU Gaussian blur; `taps` is a tensor of `gaussian_kernel`. `tmp` and
/// `out` are `[H, W]` tensors the caller owns (so plans can reuse them).
pub fn blur_into(
    pass: &mut Pass,
    img: &GpuTensor,
    taps: &GpuTensor,
    tmp: &GpuTensor,
    out: &GpuTensor,
) -> Result<()> {
    let (h, w) = hw("fb_blur", &img.shape, 1)?;
    let radius = check_kernel("fb_blur", taps.len())? as u32;
    let params = FbParams {
        w: w as u32,
        h: h as u32,
        radius,
        ..Default::default()
    };
    dispatch_linear(pass, super::FB_BLUR_HORZ, &params, &[tmp, img, taps], w * h)?;
    dispatch_linear(pass, super::FB_BLUR_VERT, &params, &[out, tmp, taps], w * h)
}

/// GPU Gaussian blur and bilinear resize in one (what `blur_into` then
/// `resize_into` give, to the bit), computing only the blurred pixels the
/// resize reads: for the coarse levels, a small fraction of the frame.
/// `table` is `resize_table` for the two sizes, `tmp` is `[H, w, 2]`, `out`
/// is `[h, w]`.
pub fn blur_resize_into(
    pass: &mut Pass,
    img: &GpuTensor,
    taps: &GpuTensor,
    table: &GpuTensor,
    tmp: &GpuTensor,
    out: &GpuTensor,
) -> Result<()> {
    let (sh, sw) = hw("fb_blur_resize", &img.shape, 1)?;
    let (dh, dw) = hw("fb_blur_resize", &out.shape, 1)?;
    let radius = check_kernel("fb_blur_resize", taps.len())? as u32;
    if table.len() != (dw + dh) * 3 || tmp.shape != [sh, dw, 2] {
        return Err(Error::op(
            "fb_blur_resize",
            format!(
                "table of {} values and scratch {:?} for {sw}x{sh} to {dw}x{dh}",
                table.len(),
                tmp.shape
            ),
        ));
    }
    let params = FbParams {
        src_w: sw as u32,
        src_h: sh as u32,
        w: dw as u32,
        h: dh as u32,
        radius,
        ..Default::default()
    };
    dispatch_linear(
        pass,
        super::FB_BLUR_HORZ_COLS,
        &params,
        &[tmp, img, taps, table],
        dw * sh,
    )?;
    dispatch_linear(
        pass,
        super::FB_BLUR_VERT_RESIZE,
        &params,
        &[out, tmp, taps, table],
        dw * dh,
    )
}

// ---------------------------------------------------------------------------
// Bilinear resize

/// `cv::resize(INTER_LINEAR)` coefficients along one axis: per output index
/// the two source indices and the weight of the second, the position
/// `(d + 0.5) * src/dst - 0.5` computed in f64 and rounded to f32 as OpenCV
/// does, clamped to the edge pixels.
pub fn linear_coeffs(src: usize, dst: usize) -> Vec<(usize, usize, f32)> {
    let scale = 1.0 / (dst as f64 / src as f64);
    (0..dst)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let s = f.floor();
            let (mut i, mut frac) = (s as isize, f - s);
            if i < 0 {
                i = 0;
                frac = 0.0;
            }
            if i >= src as isize - 1 {
                i = src as isize - 1;
                frac = 0.0;
            }
            let i = i as usize;
            (i, (i + 1).min(src - 1), frac)
        })
        .collect()
}

/// The table `fb_resize` reads: x entries, then y entries, (i0, i1, frac).
pub fn resize_table(src_w: usize, src_h: usize, dst_w: usize, dst_h: usize) -> Vec<f32> {
    linear_coeffs(src_w, dst_w)
        .into_iter()
        .chain(linear_coeffs(src_h, dst_h))
        .flat_map(|(a, b, f)| [a as f32, b as f32, f])
        .collect()
}

fn channels_of(shape: &[usize]) -> usize {
    if shape.len() == 3 {
        shape[2]
    } else {
        1
    }
}

/// CPU reference: bilinear resize of `[H, W]` or `[H, W, C]` to `dw` x `dh`
/// (horizontal then vertical, as OpenCV), each value then times `mul`.
pub fn resize_ref(t: &Tensor, dw: usize, dh: usize, mul: f32) -> Result<Tensor> {
    let c = channels_of(t.shape());
    let (h, w) = hw("fb_resize", t.shape(), c)?;
    if dw == 0 || dh == 0 || w == 0 || h == 0 {
        return Err(Error::op(
            "fb_resize",
            format!("cannot resize {w}x{h} to {dw}x{dh}"),
        ));
    }
    let cx = linear_coeffs(w, dw);
    let cy = linear_coeffs(h, dh);
    let s = t.data();
    let mut out = vec![0f32; dw * dh * c];
    for (y, &(y0, y1, fy)) in cy.iter().enumerate() {
        for (x, &(x0, x1, fx)) in cx.iter().enumerate() {
            for ch in 0..c {
                let h0 = s[(y0 * w + x0) * c + ch] * (1.0 - fx) + s[(y0 * w + x1) * c + ch] * fx;
                let h1 = s[(y1 * w + x0) * c + ch] * (1.0 - fx) + s[(y1 * w + x1) * c + ch] * fx;
                out[(y * dw + x) * c + ch] = (h0 * (1.0 - fy) + h1 * fy) * mul;
            }
        }
    }
    let shape = if c == 1 {
        vec![dh, dw]
    } else {
        vec![dh, dw, c]
    };
    Tensor::new(shape, out)
}

/// GPU resize of `src` into `out` (same channel count); `table` is
/// `resize_table` for the two sizes.
pub fn resize_into(
    pass: &mut Pass,
    src: &GpuTensor,
    table: &GpuTensor,
    out: &GpuTensor,
    mul: f32,
) -> Result<()> {
    let c = channels_of(&src.shape);
    let (h, w) = hw("fb_resize", &src.shape, c)?;
    let (dh, dw) = hw("fb_resize", &out.shape, c)?;
    if table.len() != (dw + dh) * 3 {
        return Err(Error::op(
            "fb_resize",
            format!(
                "table has {} values, {dw}x{dh} needs {}",
                table.len(),
                (dw + dh) * 3
            ),
        ));
    }
    let params = FbParams {
        src_w: w as u32,
        src_h: h as u32,
        w: dw as u32,
        h: dh as u32,
        channels: c as u32,
        mul,
        ..Default::default()
    };
    dispatch_linear(pass, super::FB_RESIZE, &params, &[out, src, table], dw * dh)
}
