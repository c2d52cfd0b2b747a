//! Polynomial expansion.

use super::{hw, FbParams};
use crate::engine::{GpuTensor, Pass};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::ops::image::border::clampi;
use crate::tensor::Tensor;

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
        super::FB_POLY_VERT,
        &params,
        &[rows, img, table],
        w * h,
    )?;
    dispatch_linear(
        pass,
        super::FB_POLY_HORZ,
        &params,
        &[out, rows, table],
        w * h,
    )
}
