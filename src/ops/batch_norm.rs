//! Batch norm in inference form, and its folding into a convolution.

use super::dispatch_linear;
use super::shape::dims4;
use crate::engine::{Gpu, GpuTensor, Kernel, Pass};
use crate::error::{Error, Result};
use crate::tensor::Tensor;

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
        let [_, c, h, w] = dims4("batch_norm", &x.shape)?;
        if c != self.mean.len() {
            return Err(Error::op(
                "batch_norm",
                format!("input has {c} channels, the norm {}", self.mean.len()),
            ));
        }
        let y = pass.gpu().alloc(&x.shape)?;
        let params = BatchNormParams {
            len: x.len() as u32,
            channels: c as u32,
            hw: (h * w) as u32,
            eps: self.eps,
        };
        dispatch_linear(
            pass,
            Kernel::BatchNorm,
            &params,
            &[x, &self.mean, &self.var, &self.gamma, &self.beta, &y],
            x.len(),
        )?;
        Ok(y)
    }
}
