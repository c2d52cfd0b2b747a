//! Matrix update, box filter and 2x2 solve.

use super::{hw, FbBoxParams, FbParams, M_CH};
use crate::engine::{GpuTensor, Pass};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::ops::image::border::clampi;
use crate::tensor::Tensor;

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
        super::FB_UPDATE_MATRICES,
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
        super::FB_BOX_VERT,
        &params,
        &[vsum, m],
        w * h.div_ceil(8),
    )?;
    dispatch_linear(
        pass,
        super::FB_BOX_HORZ_SOLVE,
        &params,
        &[flow, vsum],
        w.div_ceil(8) * h,
    )
}
