//! Adam with L2 weight decay, as PyTorch's `torch.optim.Adam` (not AdamW).

use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new("adam.wgsl", include_str!("../../../shaders/adam.wgsl"));
/// One Adam step, in place on the parameter and both moments.
pub const ADAM: Kernel = Kernel::new(&SHADER, "adam");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[ADAM];

/// Adam's hyper-parameters; the defaults are PyTorch's, with the paper's lr.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// L2 penalty added to the gradient: `g + weight_decay * w`.
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-5,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

fn check(param: &[usize], grad: &[usize], m: &[usize], v: &[usize]) -> Result<()> {
    if grad != param || m != param || v != param {
        return Err(Error::op(
            "adam",
            format!("grad {grad:?}, m {m:?} and v {v:?} must all have the param shape {param:?}"),
        ));
    }
    Ok(())
}

/// `(lr / bc1, sqrt(bc2))` for this step, in f64 as PyTorch computes them
/// from Python floats; the kernel gets them rounded to f32 once.
fn bias_corrections(step: u64, cfg: &AdamConfig) -> Result<(f64, f64)> {
    if step == 0 {
        return Err(Error::op(
            "adam",
            "step must count from 1 (the number after incrementing)",
        ));
    }
    // Python's float `**` is C's pow, as powf.
    let bc1 = 1.0 - cfg.beta1.powf(step as f64);
    let bc2 = 1.0 - cfg.beta2.powf(step as f64);
    Ok((cfg.lr / bc1, bc2.sqrt()))
}

/// torch.optim.Adam for one tensor, in place; `step` is the step number
/// after incrementing (1 on the first step). Exactly PyTorch's order:
///   g = grad + weight_decay * param            (L2 decay, not AdamW)
///   m = beta1 * m + (1 - beta1) * g
///   v = beta2 * v + (1 - beta2) * g * g
///   bc1 = 1 - beta1^step; bc2 = 1 - beta2^step
///   denom = sqrt(v) / sqrt(bc2) + eps
///   param = param - (lr / bc1) * m / denom
pub fn adam_ref(
    param: &mut Tensor,
    grad: &Tensor,
    m: &mut Tensor,
    v: &mut Tensor,
    step: u64,
    cfg: &AdamConfig,
) -> Result<()> {
    check(param.shape(), grad.shape(), m.shape(), v.shape())?;
    let (step_size, bc2_sqrt) = bias_corrections(step, cfg)?;
    let elements = param
        .data_mut()
        .iter_mut()
        .zip(grad.data())
        .zip(m.data_mut().iter_mut().zip(v.data_mut()));
    for ((p, &g), (m, v)) in elements {
        let g = g as f64 + cfg.weight_decay * *p as f64;
        *m = (cfg.beta1 * *m as f64 + (1.0 - cfg.beta1) * g) as f32;
        *v = (cfg.beta2 * *v as f64 + (1.0 - cfg.beta2) * g * g) as f32;
        let denom = (*v as f64).sqrt() / bc2_sqrt + cfg.eps;
        *p = (*p as f64 - step_size * *m as f64 / denom) as f32;
    }
    Ok(())
}

/// Mirrors `AdamParams` in shaders/adam.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct AdamParams {
    pub len: u32,
    pub beta1: f32,
    pub beta2: f32,
    pub one_minus_beta1: f32,
    pub one_minus_beta2: f32,
    pub weight_decay: f32,
    pub eps: f32,
    pub step_size: f32,
    pub bc2_sqrt: f32,
    pub _pad: [u32; 3],
}

/// Records one Adam step that updates `param`, `m` and `v` in place.
pub fn adam(
    pass: &mut Pass,
    param: &GpuTensor,
    grad: &GpuTensor,
    m: &GpuTensor,
    v: &GpuTensor,
    step: u64,
    cfg: &AdamConfig,
) -> Result<()> {
    check(&param.shape, &grad.shape, &m.shape, &v.shape)?;
    let (step_size, bc2_sqrt) = bias_corrections(step, cfg)?;
    let params = AdamParams {
        len: param.len() as u32,
        beta1: cfg.beta1 as f32,
        beta2: cfg.beta2 as f32,
        one_minus_beta1: (1.0 - cfg.beta1) as f32,
        one_minus_beta2: (1.0 - cfg.beta2) as f32,
        weight_decay: cfg.weight_decay as f32,
        eps: cfg.eps as f32,
        step_size: step_size as f32,
        bc2_sqrt: bc2_sqrt as f32,
        _pad: [0; 3],
    };
    dispatch_linear(pass, ADAM, &params, &[param, grad, m, v], param.len())
}
