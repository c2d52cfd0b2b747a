//! Max pooling and global average pooling over NCHW.

use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::ops::shape::{dims4, window_out};
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new("pool.wgsl", include_str!("../../../shaders/pool.wgsl"));
pub const MAX_POOL2D: Kernel = Kernel::new(&SHADER, "max_pool2d");
pub const GLOBAL_AVG_POOL: Kernel = Kernel::new(&SHADER, "global_avg_pool");
/// Each window's argmax, for the backward.
pub const MAX_POOL2D_ARGMAX: Kernel = Kernel::new(&SHADER, "max_pool2d_argmax");
/// Gather form: each input element sums the dy of the windows it wins.
pub const MAX_POOL2D_BACKWARD: Kernel = Kernel::new(&SHADER, "max_pool2d_backward");
pub const GLOBAL_AVG_POOL_BACKWARD: Kernel = Kernel::new(&SHADER, "global_avg_pool_backward");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[
    MAX_POOL2D,
    GLOBAL_AVG_POOL,
    MAX_POOL2D_ARGMAX,
    MAX_POOL2D_BACKWARD,
    GLOBAL_AVG_POOL_BACKWARD,
];

/// Output shape of a square max pool.
pub fn max_pool2d_shape(
    input: &[usize],
    kernel: usize,
    stride: usize,
    pad: usize,
) -> Result<[usize; 4]> {
    let [n, c, h, w] = dims4("max_pool2d", input)?;
    if pad * 2 > kernel {
        return Err(Error::op(
            "max_pool2d",
            format!("padding {pad} must be at most half the kernel {kernel}"),
        ));
    }
    Ok([
        n,
        c,
        window_out("max_pool2d", h, kernel, stride, pad)?,
        window_out("max_pool2d", w, kernel, stride, pad)?,
    ])
}

/// CPU reference; padding never wins (PyTorch pads with -inf).
pub fn max_pool2d_ref(x: &Tensor, kernel: usize, stride: usize, pad: usize) -> Result<Tensor> {
    let [n, c, ho, wo] = max_pool2d_shape(x.shape(), kernel, stride, pad)?;
    let (h, w) = (x.shape()[2], x.shape()[3]);
    let mut y = Tensor::zeros(&[n, c, ho, wo]);
    for plane in 0..n * c {
        let src = &x.data()[plane * h * w..][..h * w];
        for oy in 0..ho {
            for ox in 0..wo {
                let mut m = f32::NEG_INFINITY;
                for ky in 0..kernel {
                    for kx in 0..kernel {
                        let iy = (oy * stride + ky) as isize - pad as isize;
                        let ix = (ox * stride + kx) as isize - pad as isize;
                        if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                            m = m.max(src[iy as usize * w + ix as usize]);
                        }
                    }
                }
                y.data_mut()[(plane * ho + oy) * wo + ox] = m;
            }
        }
    }
    Ok(y)
}

/// The flat index (within its plane) of the window's first maximum in scan
/// order, ky outer and kx inner; padding never wins. `max_pool2d_backward`
/// in shaders/pool.wgsl applies the same rule.
fn window_argmax(
    plane: &[f32],
    (h, w): (usize, usize),
    (oy, ox): (usize, usize),
    kernel: usize,
    stride: usize,
    pad: usize,
) -> usize {
    let mut best: Option<(usize, f32)> = None;
    for ky in 0..kernel {
        let iy = (oy * stride + ky) as isize - pad as isize;
        if iy < 0 || iy as usize >= h {
            continue;
        }
        for kx in 0..kernel {
            let ix = (ox * stride + kx) as isize - pad as isize;
            if ix < 0 || ix as usize >= w {
                continue;
            }
            let at = iy as usize * w + ix as usize;
            // Strictly greater: on ties the earlier element keeps the gradient.
            if best.is_none_or(|(_, m)| plane[at] > m) {
                best = Some((at, plane[at]));
            }
        }
    }
    // max_pool2d_shape keeps pad <= kernel / 2, so every window holds a real element.
    best.map_or(0, |(at, _)| at)
}

/// dx (shape of x): each dy element goes to its window's maximum; ties go to the
/// FIRST maximum in scan order (ky outer, kx inner, padding never wins), as
/// PyTorch's max_pool2d (ReLU outputs have many exact zeros, so ties are common
/// and parity with PyTorch depends on this rule). Overlapping windows add up.
pub fn max_pool2d_backward_ref(
    x: &Tensor,
    dy: &Tensor,
    kernel: usize,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    let out = check_pool_grad(x.shape(), dy.shape(), kernel, stride, pad)?;
    let [n, c, ho, wo] = out;
    let (h, w) = (x.shape()[2], x.shape()[3]);
    let mut dx = vec![0.0f64; x.len()];
    for p in 0..n * c {
        let plane = &x.data()[p * h * w..][..h * w];
        let grad = &mut dx[p * h * w..][..h * w];
        for oy in 0..ho {
            for ox in 0..wo {
                let at = window_argmax(plane, (h, w), (oy, ox), kernel, stride, pad);
                grad[at] += dy.data()[(p * ho + oy) * wo + ox] as f64;
            }
        }
    }
    Tensor::new(
        x.shape().to_vec(),
        dx.into_iter().map(|v| v as f32).collect(),
    )
}

/// The pool's output shape, when dy has it.
fn check_pool_grad(
    x: &[usize],
    dy: &[usize],
    kernel: usize,
    stride: usize,
    pad: usize,
) -> Result<[usize; 4]> {
    let out = max_pool2d_shape(x, kernel, stride, pad)?;
    if dy != out {
        return Err(Error::op(
            "max_pool2d_backward",
            format!("dy shape {dy:?} is not the pool's output shape {out:?} for input {x:?}"),
        ));
    }
    Ok(out)
}

/// CPU reference: `[N, C, H, W] -> [N, C]`.
pub fn global_avg_pool_ref(x: &Tensor) -> Result<Tensor> {
    let [n, c, h, w] = dims4("global_avg_pool", x.shape())?;
    let hw = h * w;
    let data = (0..n * c)
        .map(|p| {
            (x.data()[p * hw..][..hw]
                .iter()
                .map(|&v| v as f64)
                .sum::<f64>()
                / hw as f64) as f32
        })
        .collect();
    Tensor::new(vec![n, c], data)
}

fn check_avg_grad(dy: &[usize], h: usize, w: usize) -> Result<[usize; 4]> {
    match dy {
        [n, c] if h > 0 && w > 0 => Ok([*n, *c, h, w]),
        _ => Err(Error::op(
            "global_avg_pool_backward",
            format!(
                "dy shape {dy:?} with a {h} x {w} input: expected dy [N, C] and a non-empty input"
            ),
        )),
    }
}

/// dy [N, C] -> dx [N, C, h, w] = dy / (h * w).
pub fn global_avg_pool_backward_ref(dy: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let shape = check_avg_grad(dy.shape(), h, w)?;
    let hw = h * w;
    let data = dy
        .data()
        .iter()
        .flat_map(|&g| std::iter::repeat_n((g as f64 / hw as f64) as f32, hw))
        .collect();
    Tensor::new(shape.to_vec(), data)
}

/// Mirrors `PoolParams` in shaders/pool.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct PoolParams {
    pub n: u32,
    pub c: u32,
    pub h: u32,
    pub w: u32,
    pub ho: u32,
    pub wo: u32,
    pub kernel: u32,
    pub stride: u32,
    pub pad: u32,
    pub _pad: [u32; 3],
}

impl PoolParams {
    /// A max pooling of an `input`-shaped tensor to `[n, c, ho, wo]`.
    fn max_pool(
        input: &[usize],
        [n, c, ho, wo]: [usize; 4],
        kernel: usize,
        stride: usize,
        pad: usize,
    ) -> Self {
        PoolParams {
            n: n as u32,
            c: c as u32,
            h: input[2] as u32,
            w: input[3] as u32,
            ho: ho as u32,
            wo: wo as u32,
            kernel: kernel as u32,
            stride: stride as u32,
            pad: pad as u32,
            _pad: [0; 3],
        }
    }
}

pub fn max_pool2d(
    pass: &mut Pass,
    x: &GpuTensor,
    kernel: usize,
    stride: usize,
    pad: usize,
) -> Result<GpuTensor> {
    let [n, c, ho, wo] = max_pool2d_shape(&x.shape, kernel, stride, pad)?;
    let y = pass.gpu().alloc(&[n, c, ho, wo])?;
    let params = PoolParams::max_pool(&x.shape, [n, c, ho, wo], kernel, stride, pad);
    dispatch_linear(pass, MAX_POOL2D, &params, &[&y, x], y.len())?;
    Ok(y)
}

pub fn global_avg_pool(pass: &mut Pass, x: &GpuTensor) -> Result<GpuTensor> {
    let [n, c, h, w] = dims4("global_avg_pool", &x.shape)?;
    let y = pass.gpu().alloc(&[n, c])?;
    let params = PoolParams {
        n: n as u32,
        c: c as u32,
        h: h as u32,
        w: w as u32,
        ..Default::default()
    };
    dispatch_linear(pass, GLOBAL_AVG_POOL, &params, &[&y, x], n * c)?;
    Ok(y)
}

/// Gather form (each input element sums the dy of windows whose argmax it
/// is, the argmax found once per window first): no atomics, deterministic.
/// Before the argmax pass each input element recomputed the argmax of every
/// window over it: 0.55 s of a 13.6 s training step at batch 8 on lavapipe.
pub fn max_pool2d_backward(
    pass: &mut Pass,
    x: &GpuTensor,
    dy: &GpuTensor,
    kernel: usize,
    stride: usize,
    pad: usize,
) -> Result<GpuTensor> {
    let [n, c, ho, wo] = check_pool_grad(&x.shape, &dy.shape, kernel, stride, pad)?;
    let (h, w) = (x.shape[2], x.shape[3]);
    if h * w >= 1 << 24 {
        return Err(Error::op(
            "max_pool2d_backward",
            format!("a {h}x{w} plane: the argmax index would not be exact as an f32"),
        ));
    }
    let params = PoolParams::max_pool(&x.shape, [n, c, ho, wo], kernel, stride, pad);
    let argmax = pass.gpu().alloc(&dy.shape)?;
    dispatch_linear(
        pass,
        MAX_POOL2D_ARGMAX,
        &params,
        &[&argmax, x],
        argmax.len(),
    )?;
    let dx = pass.gpu().alloc(&x.shape)?;
    dispatch_linear(
        pass,
        MAX_POOL2D_BACKWARD,
        &params,
        &[&dx, &argmax, dy],
        x.len(),
    )?;
    Ok(dx)
}

pub fn global_avg_pool_backward(
    pass: &mut Pass,
    dy: &GpuTensor,
    h: usize,
    w: usize,
) -> Result<GpuTensor> {
    let shape = check_avg_grad(&dy.shape, h, w)?;
    let dx = pass.gpu().alloc(&shape)?;
    let params = PoolParams {
        n: shape[0] as u32,
        c: shape[1] as u32,
        h: h as u32,
        w: w as u32,
        ..Default::default()
    };
    dispatch_linear(
        pass,
        GLOBAL_AVG_POOL_BACKWARD,
        &params,
        &[&dx, dy],
        dx.len(),
    )?;
    Ok(dx)
}
