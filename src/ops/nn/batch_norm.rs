//! Batch norm with running statistics (inference, and the frozen norm of
//! fine-tuning with its input gradient), and its folding into a convolution.

use crate::engine::{Gpu, GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::ops::shape::dims4;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new(
    "batch_norm.wgsl",
    include_str!("../../../shaders/batch_norm.wgsl"),
);
pub const BATCH_NORM: Kernel = Kernel::new(&SHADER, "batch_norm");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[BATCH_NORM];

/// Running statistics and affine parameters of one BatchNorm2d.
#[derive(Clone, Debug)]
pub struct BatchNorm {
    pub mean: Tensor,
    pub var: Tensor,
    pub gamma: Tensor,
    pub beta: Tensor,
    pub eps: f32,
}

impl BatchNorm {
    pub fn channels(&self) -> usize {
        self.mean.len()
    }

    /// Fold into the convolution before it: `w' = w * s`, `b' = (b - mean) * s + beta`
    /// with `s = gamma / sqrt(var + eps)` per output channel.
    pub fn fold_into(&self, weight: &Tensor, bias: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
        let cout = weight.shape()[0];
        if cout != self.channels() {
            return Err(Error::op(
                "batch_norm",
                format!(
                    "{} channels cannot fold into a convolution with {cout} outputs",
                    self.channels()
                ),
            ));
        }
        let per = weight.len() / cout;
        let mut w = weight.clone();
        let mut b = Tensor::zeros(&[cout]);
        for c in 0..cout {
            let s =
                self.gamma.data()[c] as f64 / (self.var.data()[c] as f64 + self.eps as f64).sqrt();
            for v in &mut w.data_mut()[c * per..(c + 1) * per] {
                *v = (*v as f64 * s) as f32;
            }
            let b0 = bias.map_or(0.0, |b| b.data()[c] as f64);
            b.data_mut()[c] =
                ((b0 - self.mean.data()[c] as f64) * s + self.beta.data()[c] as f64) as f32;
        }
        Ok((w, b))
    }
}

/// CPU reference.
pub fn batch_norm_ref(x: &Tensor, bn: &BatchNorm) -> Result<Tensor> {
    let [n, c, h, w] = dims4("batch_norm", x.shape())?;
    if c != bn.channels() {
        return Err(Error::op(
            "batch_norm",
            format!("input has {c} channels, the norm {}", bn.channels()),
        ));
    }
    let mut y = x.clone();
    let hw = h * w;
    for img in 0..n {
        for ch in 0..c {
            let inv = 1.0 / (bn.var.data()[ch] as f64 + bn.eps as f64).sqrt();
            let (m, g, b) = (
                bn.mean.data()[ch] as f64,
                bn.gamma.data()[ch] as f64,
                bn.beta.data()[ch] as f64,
            );
            for v in &mut y.data_mut()[(img * c + ch) * hw..][..hw] {
                *v = ((*v as f64 - m) * inv * g + b) as f32;
            }
        }
    }
    Ok(y)
}

/// An error naming `op` unless `shape` is `[channels]`.
pub(crate) fn expect_per_channel(
    op: &'static str,
    what: &str,
    shape: &[usize],
    channels: usize,
) -> Result<()> {
    if shape != [channels] {
        return Err(Error::op(
            op,
            format!("{what} has shape {shape:?}, expected [{channels}]"),
        ));
    }
    Ok(())
}

/// CPU reference of the frozen norm's input gradient (running statistics,
/// affine not trained, so the norm is a per-channel scaling plus a shift):
/// `dx = dy gamma / sqrt(running_var + eps)`.
pub fn batch_norm_frozen_backward_ref(
    dy: &Tensor,
    gamma: &Tensor,
    running_var: &Tensor,
    eps: f32,
) -> Result<Tensor> {
    const OP: &str = "batch_norm_frozen_backward";
    let [_, c, h, w] = dims4(OP, dy.shape())?;
    expect_per_channel(OP, "gamma", gamma.shape(), c)?;
    expect_per_channel(OP, "running variance", running_var.shape(), c)?;
    let hw = h * w;
    let mut dx = dy.clone();
    for (i, d) in dx.data_mut().iter_mut().enumerate() {
        let ch = (i / hw) % c;
        let s = gamma.data()[ch] as f64 / (running_var.data()[ch] as f64 + eps as f64).sqrt();
        *d = (*d as f64 * s) as f32;
    }
    Ok(dx)
}

/// Mirrors `BatchNormParams` in shaders/batch_norm.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BatchNormParams {
    pub len: u32,
    pub channels: u32,
    pub hw: u32,
    pub eps: f32,
}

/// A batch norm with its statistics on the device.
pub struct GpuBatchNorm {
    mean: GpuTensor,
    var: GpuTensor,
    gamma: GpuTensor,
    beta: GpuTensor,
    eps: f32,
}

impl GpuBatchNorm {
    pub fn new(gpu: &Gpu, bn: &BatchNorm) -> Result<Self> {
        Ok(GpuBatchNorm {
            mean: gpu.upload(&bn.mean)?,
            var: gpu.upload(&bn.var)?,
            gamma: gpu.upload(&bn.gamma)?,
            beta: gpu.upload(&bn.beta)?,
            eps: bn.eps,
        })
    }

    pub fn record(&self, pass: &mut Pass, x: &GpuTensor) -> Result<GpuTensor> {
        batch_norm_apply(
            pass,
            x,
            &self.mean,
            &self.var,
            &self.gamma,
            &self.beta,
            self.eps,
        )
    }
}

/// `y = (x - mean) / sqrt(var + eps) * gamma + beta` with per-channel
/// statistics and affine parameters on the device (running statistics at
/// inference, the batch's own in training).
pub fn batch_norm_apply(
    pass: &mut Pass,
    x: &GpuTensor,
    mean: &GpuTensor,
    var: &GpuTensor,
    gamma: &GpuTensor,
    beta: &GpuTensor,
    eps: f32,
) -> Result<GpuTensor> {
    const OP: &str = "batch_norm";
    let [_, c, h, w] = dims4(OP, &x.shape)?;
    expect_per_channel(OP, "mean", &mean.shape, c)?;
    expect_per_channel(OP, "variance", &var.shape, c)?;
    expect_per_channel(OP, "gamma", &gamma.shape, c)?;
    expect_per_channel(OP, "beta", &beta.shape, c)?;
    let y = pass.gpu().alloc(&x.shape)?;
    let params = BatchNormParams {
        len: x.len() as u32,
        channels: c as u32,
        hw: (h * w) as u32,
        eps,
    };
    dispatch_linear(
        pass,
        BATCH_NORM,
        &params,
        &[x, mean, var, gamma, beta, &y],
        x.len(),
    )?;
    Ok(y)
}

/// The frozen norm's input gradient `dy gamma / sqrt(running_var + eps)`:
/// the norm is that per-channel scaling plus a shift, so this is the
/// inference kernel applied to dy with mean and beta zero.
pub fn batch_norm_frozen_backward(
    pass: &mut Pass,
    dy: &GpuTensor,
    gamma: &GpuTensor,
    running_var: &GpuTensor,
    eps: f32,
) -> Result<GpuTensor> {
    const OP: &str = "batch_norm_frozen_backward";
    let [_, c, _, _] = dims4(OP, &dy.shape)?;
    expect_per_channel(OP, "gamma", &gamma.shape, c)?;
    expect_per_channel(OP, "running variance", &running_var.shape, c)?;
    let zeros = pass.gpu().upload(&Tensor::zeros(&[c]))?;
    batch_norm_apply(pass, dy, &zeros, running_var, gamma, &zeros, eps)
}
