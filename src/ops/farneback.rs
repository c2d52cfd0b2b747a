//! Kernels of Farneback's dense optical flow, as OpenCV's
//! `calcOpticalFlowFarneback` computes them on the CPU (box-filter window):
//! Gaussian pre-blur, bilinear resize, polynomial expansion, matrix update,
//! box filter and 2x2 solve. Each GPU launcher sits beside its CPU reference,
//! which accumulates in f64 where OpenCV does.
//!
//! Layouts: images `[H, W]`, flow `[H, W, 2]` (u, v), polynomial
//! coefficients `[H, W, 5]`, matrices `[H, W, 8]` (five values, three zeros,
//! so the box filter reads two vec4s per pixel), all f32.

use super::dispatch_linear;
use crate::engine::{GpuTensor, Kernel, Pass};
use crate::error::{Error, Result};
use crate::tensor::Tensor;

/// Mirrors `FbParams` in shaders/farneback.wgsl; one struct for all kernels.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FbParams {
    pub src_w: u32,
    pub src_h: u32,
    pub w: u32,
    pub h: u32,
    pub radius: u32,
    pub channels: u32,
    pub _pad0: [u32; 2],
    pub mul: f32,
    pub _pad1: [u32; 3],
}

fn hw(op: &'static str, shape: &[usize], c: usize) -> Result<(usize, usize)> {
    match (shape, c) {
        ([h, w], 1) => Ok((*h, *w)),
        ([h, w, cc], _) if *cc == c && c > 1 => Ok((*h, *w)),
        _ => Err(Error::op(
            op,
            format!(
                "expected an [H, W{}] tensor, got {shape:?}",
                if c > 1 {
                    format!(", {c}")
                } else {
                    String::new()
                }
            ),
        )),
    }
}

/// Mirrors `FbBoxParams` in shaders/farneback_box.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FbBoxParams {
    pub w: u32,
    pub h: u32,
    pub radius: u32,
    pub block: u32,
}

/// Channels of a matrix tensor.
pub const M_CH: usize = 8;

/// A flow tensor `[h, w, 2]` for `update_flow_into`, whose kernel writes
/// pixel pairs as vec4s: the buffer is padded to a whole vec4.
pub fn alloc_flow(gpu: &crate::engine::Gpu, w: usize, h: usize) -> Result<GpuTensor> {
    gpu.alloc(&[(w * h).div_ceil(2) * 4])?
        .leading_view(&[h, w, 2])
}

fn reflect101(i: isize, n: usize) -> usize {
    if n == 1 {
        return 0;
    }
    let n = n as isize;
    let mut i = i;
    while i < 0 || i >= n {
        i = if i < 0 { -i } else { 2 * n - 2 - i };
    }
    i as usize
}

fn clampi(i: isize, n: usize) -> usize {
    i.clamp(0, n as isize - 1) as usize
}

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
    dispatch_linear(pass, Kernel::FbBlurHorz, &params, &[tmp, img, taps], w * h)?;
    dispatch_linear(pass, Kernel::FbBlurVert, &params, &[out, tmp, taps], w * h)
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
        Kernel::FbBlurHorzCols,
        &params,
        &[tmp, img, taps, table],
        dw * sh,
    )?;
    dispatch_linear(
        pass,
        Kernel::FbBlurVertResize,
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
    dispatch_linear(pass, Kernel::FbResize, &params, &[out, src, table], dw * dh)
}

// ---------------------------------------------------------------------------
// Polynomial expansion

/// The Gaussian applicability of the polynomial expansion and the entries of
/// the inverse normal matrix it needs (OpenCV's FarnebackPrepareGaussian).
#[derive(Clone, Debug)]
pub struct PolyBasis {
    pub n: usize,
    /// g, x*g, x*x*g for offsets 0..=n (the kernel is symmetric).
    pub g: Vec<f32>,
    pub xg: Vec<f32>,
    pub xxg: Vec<f32>,
    pub ig11: f64,
    pub ig03: f64,
    pub ig33: f64,
    pub ig55: f64,
}

impl PolyBasis {
    pub fn new(n: usize, sigma: f64) -> Result<PolyBasis> {
        if n == 0 {
            return Err(Error::op("fb_poly", "poly_n must be at least 1"));
        }
        let sigma = if sigma < f32::EPSILON as f64 {
            n as f64 * 0.3
        } else {
            sigma
        };
        let ni = n as i64;
        let mut g: Vec<f32> = (-ni..=ni)
            .map(|x| (-(x * x) as f64 / (2.0 * sigma * sigma)).exp() as f32)
            .collect();
        let s: f64 = 1.0 / g.iter().map(|&v| v as f64).sum::<f64>();
        for v in &mut g {
            *v = (*v as f64 * s) as f32;
        }
        let at = |x: i64| g[(x + ni) as usize];
        // The 6x6 normal matrix of the basis {1, x, y, x^2, y^2, xy}.
        let (mut g00, mut g11, mut g33, mut g55) = (0f64, 0f64, 0f64, 0f64);
        // Products in f32 and sums in f64, as OpenCV's loop.
        for y in -ni..=ni {
            for x in -ni..=ni {
                let w = at(y) * at(x);
                let (xf, yf) = (x as f32, y as f32);
                g00 += w as f64;
                g11 += (w * xf * xf) as f64;
                g33 += (w * xf * xf * xf * xf) as f64;
                g55 += (w * xf * xf * yf * yf) as f64;
            }
        }
        // G has the block structure [[g00, g11, g11], [g11, g33, g55],
        // [g11, g55, g33]] on (1, x^2, y^2), diagonal g11 on x, y and g55 on
        // xy; invert that 3x3 block directly (OpenCV uses Cholesky on the 6x6,
        // which gives the same inverse to rounding).
        let m = [[g00, g11, g11], [g11, g33, g55], [g11, g55, g33]];
        let inv = invert3(m).ok_or_else(|| {
            Error::op(
                "fb_poly",
                format!("singular expansion basis for poly_n {n}, sigma {sigma}"),
            )
        })?;
        let half = |v: &dyn Fn(i64) -> f32| (0..=ni).map(v).collect::<Vec<f32>>();
        Ok(PolyBasis {
            n,
            xg: half(&|x| (x as f64 * at(x) as f64) as f32),
            xxg: half(&|x| ((x * x) as f64 * at(x) as f64) as f32),
            g: half(&|x| at(x)),
            ig11: 1.0 / g11,
            ig03: inv[0][1],
            ig33: inv[1][1],
            ig55: 1.0 / g55,
        })
    }

    /// The table `fb_poly_vert`/`fb_poly_horz` read.
    pub fn table(&self) -> Vec<f32> {
        let mut t = Vec::with_capacity(3 * (self.n + 1) + 4);
        t.extend_from_slice(&self.g);
        t.extend_from_slice(&self.xg);
        t.extend_from_slice(&self.xxg);
        t.extend([self.ig11, self.ig03, self.ig33, self.ig55].map(|v| v as f32));
        t
    }
}

fn invert3(m: [[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    if det.abs() < 1e-300 || !det.is_finite() {
        return None;
    }
    let c =
        |r0: usize, r1: usize, c0: usize, c1: usize| m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0];
    let adj = [
        [c(1, 2, 1, 2), -c(0, 2, 1, 2), c(0, 1, 1, 2)],
        [-c(1, 2, 0, 2), c(0, 2, 0, 2), -c(0, 1, 0, 2)],
        [c(1, 2, 0, 1), -c(0, 2, 0, 1), c(0, 1, 0, 1)],
    ];
    Some(adj.map(|row| row.map(|v| v / det)))
}

/// CPU reference of FarnebackPolyExp: per pixel the coefficients
/// `[r_y, r_x, r_yy, r_xx, r_xy]` of the local quadratic fit, with edge
/// pixels replicated. Vertical sums in f32 and horizontal ones in f64, as
/// OpenCV does.
pub fn poly_exp_ref(img: &Tensor, basis: &PolyBasis) -> Result<Tensor> {
    let (h, w) = hw("fb_poly", img.shape(), 1)?;
    let n = basis.n as isize;
    let (g, xg, xxg) = (&basis.g, &basis.xg, &basis.xxg);
    let src = img.data();
    let mut out = vec![0f32; w * h * 5];
    let mut row = vec![0f32; w * 3];
    for y in 0..h {
        for x in 0..w {
            let mut t = [src[y * w + x] * g[0], 0.0, 0.0];
            for k in 1..=n {
                let up = src[clampi(y as isize - k, h) * w + x];
                let down = src[clampi(y as isize + k, h) * w + x];
                let k = k as usize;
                t[0] += g[k] * (up + down);
                t[1] += xg[k] * (down - up);
                t[2] += xxg[k] * (up + down);
            }
            row[x * 3..x * 3 + 3].copy_from_slice(&t);
        }
        for x in 0..w {
            let r = |dx: isize, c: usize| row[clampi(x as isize + dx, w) * 3 + c];
            let g0 = g[0] as f64;
            let (mut b1, mut b2, mut b3) = (r(0, 0) as f64 * g0, 0f64, r(0, 1) as f64 * g0);
            let (mut b4, mut b5, mut b6) = (0f64, r(0, 2) as f64 * g0, 0f64);
            for k in 1..=n {
                let ku = k as usize;
                let tg = (r(k, 0) + r(-k, 0)) as f64;
                b1 += tg * g[ku] as f64;
                b4 += tg * xxg[ku] as f64;
                b2 += (r(k, 0) - r(-k, 0)) as f64 * xg[ku] as f64;
                b3 += (r(k, 1) + r(-k, 1)) as f64 * g[ku] as f64;
                b6 += (r(k, 1) - r(-k, 1)) as f64 * xg[ku] as f64;
                b5 += (r(k, 2) + r(-k, 2)) as f64 * g[ku] as f64;
            }
            let o = (y * w + x) * 5;
            out[o] = (b3 * basis.ig11) as f32;
            out[o + 1] = (b2 * basis.ig11) as f32;
            out[o + 2] = (b1 * basis.ig03 + b5 * basis.ig33) as f32;
            out[o + 3] = (b1 * basis.ig03 + b4 * basis.ig33) as f32;
            out[o + 4] = (b6 * basis.ig55) as f32;
        }
    }
    Tensor::new(vec![h, w, 5], out)
}

/// GPU polynomial expansion of `img` into `out` (`[H, W, 5]`), through the
/// caller's `[H, W, 3]` scratch `rows`.
pub fn poly_exp_into(
    pass: &mut Pass,
    img: &GpuTensor,
    table: &GpuTensor,
    n: usize,
    rows: &GpuTensor,
    out: &GpuTensor,
) -> Result<()> {
    let (h, w) = hw("fb_poly", &img.shape, 1)?;
    if table.len() != 3 * (n + 1) + 4 {
        return Err(Error::op(
            "fb_poly",
            format!(
                "basis table has {} values, poly_n {n} needs {}",
                table.len(),
                3 * (n + 1) + 4
            ),
        ));
    }
    let params = FbParams {
        w: w as u32,
        h: h as u32,
        radius: n as u32,
        ..Default::default()
    };
    dispatch_linear(
        pass,
        Kernel::FbPolyVert,
        &params,
        &[rows, img, table],
        w * h,
    )?;
    dispatch_linear(
        pass,
        Kernel::FbPolyHorz,
        &params,
        &[out, rows, table],
        w * h,
    )
}

// ---------------------------------------------------------------------------
// Matrix update

const BORDER: [f32; 5] = [0.14, 0.14, 0.4472, 0.4472, 0.4472];

/// CPU reference of FarnebackUpdateMatrices: per pixel
/// `[G11, G12, G22, h1, h2, 0, 0, 0]` for the displacement `flow`.
pub fn update_matrices_ref(r0: &Tensor, r1: &Tensor, flow: &Tensor) -> Result<Tensor> {
    let (h, w) = hw("fb_update_matrices", r0.shape(), 5)?;
    if r1.shape() != r0.shape() || flow.shape() != [h, w, 2] {
        return Err(Error::op(
            "fb_update_matrices",
            format!(
                "R0 {:?}, R1 {:?} and flow {:?} do not fit together",
                r0.shape(),
                r1.shape(),
                flow.shape()
            ),
        ));
    }
    let (a, b, f) = (r0.data(), r1.data(), flow.data());
    let mut out = vec![0f32; w * h * M_CH];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let (dx, dy) = (f[i * 2], f[i * 2 + 1]);
            let (mut fx, mut fy) = (x as f32 + dx, y as f32 + dy);
            let (x1, y1) = (fx.floor() as i64, fy.floor() as i64);
            fx -= x1 as f32;
            fy -= y1 as f32;
            let r0 = &a[i * 5..i * 5 + 5];
            let (mut r2, mut r3, mut r4, mut r5, mut r6);
            if x1 >= 0 && y1 >= 0 && x1 < w as i64 - 1 && y1 < h as i64 - 1 {
                let (a00, a01) = ((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy));
                let (a10, a11) = ((1.0 - fx) * fy, fx * fy);
                let q = (y1 as usize * w + x1 as usize) * 5;
                let s = w * 5;
                let v = |k: usize| {
                    a00 * b[q + k]
                        + a01 * b[q + 5 + k]
                        + a10 * b[q + s + k]
                        + a11 * b[q + s + 5 + k]
                };
                r2 = v(0);
                r3 = v(1);
                r4 = (r0[2] + v(2)) * 0.5;
                r5 = (r0[3] + v(3)) * 0.5;
                r6 = (r0[4] + v(4)) * 0.25;
            } else {
                r2 = 0.0;
                r3 = 0.0;
                r4 = r0[2];
                r5 = r0[3];
                r6 = r0[4] * 0.5;
            }
            r2 = (r0[0] - r2) * 0.5;
            r3 = (r0[1] - r3) * 0.5;
            r2 += r4 * dy + r6 * dx;
            r3 += r6 * dy + r5 * dx;
            if x < 5 || y < 5 || x + 5 >= w || y + 5 >= h {
                let mut scale = 1.0f32;
                if x < 5 {
                    scale *= BORDER[x];
                }
                if x + 5 >= w {
                    scale *= BORDER[w - 1 - x];
                }
                if y < 5 {
                    scale *= BORDER[y];
                }
                if y + 5 >= h {
                    scale *= BORDER[h - 1 - y];
                }
                r2 *= scale;
                r3 *= scale;
                r4 *= scale;
                r5 *= scale;
                r6 *= scale;
            }
            let o = i * M_CH;
            out[o] = r4 * r4 + r6 * r6;
            out[o + 1] = (r4 + r5) * r6;
            out[o + 2] = r5 * r5 + r6 * r6;
            out[o + 3] = r4 * r2 + r6 * r3;
            out[o + 4] = r6 * r2 + r5 * r3;
        }
    }
    Tensor::new(vec![h, w, M_CH], out)
}

pub fn update_matrices_into(
    pass: &mut Pass,
    r0: &GpuTensor,
    r1: &GpuTensor,
    flow: &GpuTensor,
    out: &GpuTensor,
) -> Result<()> {
    let (h, w) = hw("fb_update_matrices", &r0.shape, 5)?;
    if r1.shape != r0.shape || flow.shape != [h, w, 2] || out.shape != [h, w, M_CH] {
        return Err(Error::op(
            "fb_update_matrices",
            format!(
                "R0 {:?}, R1 {:?}, flow {:?} and output {:?} do not fit together",
                r0.shape, r1.shape, flow.shape, out.shape
            ),
        ));
    }
    let params = FbParams {
        w: w as u32,
        h: h as u32,
        ..Default::default()
    };
    dispatch_linear(
        pass,
        Kernel::FbUpdateMatrices,
        &params,
        &[out, r0, r1, flow],
        w * h,
    )
}

// ---------------------------------------------------------------------------
// Box filter and solve

/// CPU reference of FarnebackUpdateFlow_Blur's flow estimate: the five
/// matrix channels (of `M_CH`) summed over a `(2*(block/2)+1)`-square window with edge
/// pixels replicated, divided by `block^2`, then the regularised 2x2 solve.
/// In f64, as OpenCV's running sums.
pub fn update_flow_ref(m: &Tensor, block: usize) -> Result<Tensor> {
    let (h, w) = hw("fb_update_flow", m.shape(), M_CH)?;
    if block == 0 {
        return Err(Error::op("fb_update_flow", "winsize must be positive"));
    }
    let r = (block / 2) as isize;
    let d = m.data();
    let mut vsum = vec![0f64; w * h * 5];
    for y in 0..h {
        for x in 0..w {
            for k in -r..=r {
                let o = (clampi(y as isize + k, h) * w + x) * M_CH;
                for c in 0..5 {
                    vsum[(y * w + x) * 5 + c] += d[o + c] as f64;
                }
            }
        }
    }
    let scale = 1.0 / (block * block) as f64;
    let mut out = vec![0f32; w * h * 2];
    for y in 0..h {
        for x in 0..w {
            let mut s = [0f64; 5];
            for k in -r..=r {
                let o = (y * w + clampi(x as isize + k, w)) * 5;
                for (c, v) in s.iter_mut().enumerate() {
                    *v += vsum[o + c];
                }
            }
            let [g11, g12, g22, h1, h2] = s.map(|v| v * scale);
            let idet = 1.0 / (g11 * g22 - g12 * g12 + 1e-3);
            out[(y * w + x) * 2] = ((g11 * h2 - g12 * h1) * idet) as f32;
            out[(y * w + x) * 2 + 1] = ((g22 * h1 - g12 * h2) * idet) as f32;
        }
    }
    Tensor::new(vec![h, w, 2], out)
}

/// GPU flow estimate from `m`, through the caller's `[H, W, 8]` scratch,
/// into `flow` (from `alloc_flow`, or any `[H, W, 2]` buffer of whole vec4s).
pub fn update_flow_into(
    pass: &mut Pass,
    m: &GpuTensor,
    block: usize,
    vsum: &GpuTensor,
    flow: &GpuTensor,
) -> Result<()> {
    let (h, w) = hw("fb_update_flow", &m.shape, M_CH)?;
    if block == 0 {
        return Err(Error::op("fb_update_flow", "winsize must be positive"));
    }
    if flow.shape != [h, w, 2] || vsum.shape != m.shape {
        return Err(Error::op(
            "fb_update_flow",
            format!(
                "matrices {:?}, scratch {:?} and flow {:?} do not fit together",
                m.shape, vsum.shape, flow.shape
            ),
        ));
    }
    if flow.buffer.size() < ((w * h).div_ceil(2) * 16) as u64 {
        return Err(Error::op(
            "fb_update_flow",
            format!("the flow buffer of a {w}x{h} field needs a whole last vec4 (use alloc_flow)"),
        ));
    }
    let params = FbBoxParams {
        w: w as u32,
        h: h as u32,
        radius: (block / 2) as u32,
        block: block as u32,
    };
    // The vertical pass runs one invocation per column and 8 rows (RUN).
    dispatch_linear(
        pass,
        Kernel::FbBoxVert,
        &params,
        &[vsum, m],
        w * h.div_ceil(8),
    )?;
    dispatch_linear(
        pass,
        Kernel::FbBoxHorzSolve,
        &params,
        &[flow, vsum],
        w.div_ceil(8) * h,
    )
}

// ---------------------------------------------------------------------------
// Layout for the crops

/// GPU copy of an interleaved `[H, W, 2]` flow into planar `out` `[2, H, W]`
/// (u plane, then v), the layout `ops::crop` reads; the CPU reference is
/// `FlowField::to_planar`.
pub fn planar_into(pass: &mut Pass, flow: &GpuTensor, out: &GpuTensor) -> Result<()> {
    let (h, w) = hw("fb_planar", &flow.shape, 2)?;
    if out.shape != [2, h, w] {
        return Err(Error::op(
            "fb_planar",
            format!(
                "a {:?} flow goes into [2, {h}, {w}], got {:?}",
                flow.shape, out.shape
            ),
        ));
    }
    let params = FbParams {
        w: w as u32,
        h: h as u32,
        ..Default::default()
    };
    dispatch_linear(pass, Kernel::FbPlanar, &params, &[out, flow], w * h)
}
