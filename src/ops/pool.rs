//! Max pooling and global average pooling over NCHW.

use super::dispatch_linear;
use super::shape::{dims4, window_out};
use crate::engine::{GpuTensor, Kernel, Pass};
use crate::error::{Error, Result};
use crate::tensor::Tensor;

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

pub fn max_pool2d(
    pass: &mut Pass,
    x: &GpuTensor,
    kernel: usize,
    stride: usize,
    pad: usize,
) -> Result<GpuTensor> {
    let [n, c, ho, wo] = max_pool2d_shape(&x.shape, kernel, stride, pad)?;
    let y = pass.gpu().alloc(&[n, c, ho, wo])?;
    let params = PoolParams {
        n: n as u32,
        c: c as u32,
        h: x.shape[2] as u32,
        w: x.shape[3] as u32,
        ho: ho as u32,
        wo: wo as u32,
        kernel: kernel as u32,
        stride: stride as u32,
        pad: pad as u32,
        _pad: [0; 3],
    };
    dispatch_linear(pass, Kernel::MaxPool2d, &params, &[x, &y], y.len())?;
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
    dispatch_linear(pass, Kernel::GlobalAvgPool, &params, &[x, &y], n * c)?;
    Ok(y)
}
