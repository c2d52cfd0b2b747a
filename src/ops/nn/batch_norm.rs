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
    pub flags: u32,
    pub _pad0: u32,
    pub _pad1: u32,
    pub _pad2: u32,
}

/// What `batch_norm_fused` does around the norm (shaders/batch_norm.wgsl).
#[derive(Debug)]
pub struct BnEpilogue<'a, T> {
    /// Zero the input where this (a ReLU's output) is not positive: the
    /// ReLU backward in front of a frozen norm's input gradient.
    pub mask: Option<&'a T>,
    /// Added after the norm (a residual block's skip).
    pub residual: Option<&'a T>,
    /// ReLU last.
    pub relu: bool,
}

// By hand: derives would ask T for Clone and Default, which only the
// references need.
impl<T> Clone for BnEpilogue<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T> Copy for BnEpilogue<'_, T> {}

impl<T> Default for BnEpilogue<'_, T> {
    fn default() -> Self {
        BnEpilogue {
            mask: None,
            residual: None,
            relu: false,
        }
    }
}

impl<T> BnEpilogue<'_, T> {
    fn flags(&self) -> u32 {
        self.residual.is_some() as u32 | (self.relu as u32) << 1 | (self.mask.is_some() as u32) << 2
    }
}

/// CPU reference of `batch_norm_fused`: the same steps one after another.
pub fn batch_norm_fused_ref(x: &Tensor, bn: &BatchNorm, e: BnEpilogue<Tensor>) -> Result<Tensor> {
    const OP: &str = "batch_norm_fused";
    let mut v = x.clone();
    for (name, t) in [("mask", e.mask), ("residual", e.residual)] {
        if let Some(t) = t {
            if t.shape() != x.shape() {
                return Err(Error::op(
                    OP,
                    format!(
                        "{name} has shape {:?}, the input {:?}",
                        t.shape(),
                        x.shape()
                    ),
                ));
            }
        }
    }
    if let Some(m) = e.mask {
        for (v, &m) in v.data_mut().iter_mut().zip(m.data()) {
            if m <= 0.0 {
                *v = 0.0;
            }
        }
    }
    let mut y = batch_norm_ref(&v, bn)?;
    if let Some(r) = e.residual {
        for (y, &r) in y.data_mut().iter_mut().zip(r.data()) {
            *y += r;
        }
    }
    if e.relu {
        for y in y.data_mut() {
            *y = y.max(0.0);
        }
    }
    Ok(y)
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
    let stats = [mean, var, gamma, beta];
    batch_norm_fused(pass, x, stats, eps, BnEpilogue::default())
}

/// `batch_norm_apply` with a mask before it and a residual and ReLU after
/// it in the same pass over memory: `stats` are mean, variance, gamma, beta.
pub fn batch_norm_fused(
    pass: &mut Pass,
    x: &GpuTensor,
    stats: [&GpuTensor; 4],
    eps: f32,
    e: BnEpilogue<GpuTensor>,
) -> Result<GpuTensor> {
    const OP: &str = "batch_norm";
    let [_, c, h, w] = dims4(OP, &x.shape)?;
    for (what, t) in ["mean", "variance", "gamma", "beta"].iter().zip(stats) {
        expect_per_channel(OP, what, &t.shape, c)?;
    }
    for (what, t) in [("mask", e.mask), ("residual", e.residual)] {
        if let Some(t) = t {
            if t.shape != x.shape {
                return Err(Error::op(
                    OP,
                    format!("{what} has shape {:?}, the input {:?}", t.shape, x.shape),
                ));
            }
        }
    }
    let y = pass.gpu().alloc(&x.shape)?;
    let params = BatchNormParams {
        len: x.len() as u32,
        channels: c as u32,
        hw: (h * w) as u32,
        eps,
        flags: e.flags(),
        _pad0: 0,
        _pad1: 0,
        _pad2: 0,
    };
    let [mean, var, gamma, beta] = stats;
    dispatch_linear(
        pass,
        BATCH_NORM,
        &params,
        &[
            x,
            mean,
            var,
            gamma,
            beta,
            e.residual.unwrap_or(x),
            e.mask.unwrap_or(x),
            &y,
        ],
        x.len(),
    )?;
    Ok(y)
}

/// The frozen norm's input gradient `dy gamma / sqrt(running_var + eps)`:
/// the norm is that per-channel scaling plus a shift, so this is the
/// inference kernel applied to dy with mean and beta zero. With
/// `relu_output`, dy is first masked where that ReLU's output is not
/// positive: the ReLU's backward in the same pass.
pub fn batch_norm_frozen_backward(
    pass: &mut Pass,
    dy: &GpuTensor,
    gamma: &GpuTensor,
    running_var: &GpuTensor,
    eps: f32,
    relu_output: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    const OP: &str = "batch_norm_frozen_backward";
    let [_, c, _, _] = dims4(OP, &dy.shape)?;
    expect_per_channel(OP, "gamma", &gamma.shape, c)?;
    expect_per_channel(OP, "running variance", &running_var.shape, c)?;
    let zeros = pass.gpu().upload(&Tensor::zeros(&[c]))?;
    let e = BnEpilogue {
        mask: relu_output,
        ..BnEpilogue::default()
    };
    batch_norm_fused(pass, dy, [&zeros, running_var, gamma, &zeros], eps, e)
}
