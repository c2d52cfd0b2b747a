//! Mean squared error, PyTorch's `MSELoss(reduction="mean")`.

use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new("loss.wgsl", include_str!("../../../shaders/loss.wgsl"));
/// One workgroup reduces the squared errors in a fixed order.
pub const MSE_LOSS: Kernel = Kernel::new(&SHADER, "mse_loss");
pub const MSE_LOSS_GRAD: Kernel = Kernel::new(&SHADER, "mse_loss_grad");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[MSE_LOSS, MSE_LOSS_GRAD];

fn check(pred: &[usize], target: &[usize]) -> Result<usize> {
    if pred != target {
        return Err(Error::op(
            "mse_loss",
            format!("target shape {target:?} differs from pred shape {pred:?}"),
        ));
    }
    let numel: usize = pred.iter().product();
    if numel == 0 {
        return Err(Error::op(
            "mse_loss",
            format!("pred shape {pred:?} has no elements to average"),
        ));
    }
    Ok(numel)
}

/// PyTorch MSELoss(reduction="mean"): loss = mean over all elements of (p - t)^2,
/// returned in f64; grad = 2 (p - t) / numel, shaped like pred.
pub fn mse_loss_ref(pred: &Tensor, target: &Tensor) -> Result<(f64, Tensor)> {
    let numel = check(pred.shape(), target.shape())? as f64;
    let diffs = pred
        .data()
        .iter()
        .zip(target.data())
        .map(|(&p, &t)| p as f64 - t as f64);
    let loss = diffs.clone().map(|d| d * d).sum::<f64>() / numel;
    let grad = diffs.map(|d| (2.0 * d / numel) as f32).collect();
    Ok((loss, Tensor::new(pred.shape().to_vec(), grad)?))
}

/// Mirrors `LossParams` in shaders/loss.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct LossParams {
    pub len: u32,
    /// Elements the mean is over: `len`, or more when `pred` is one slice
    /// of a batch (`mse_loss_slice`).
    pub count: u32,
    pub _pad: [u32; 2],
}

/// loss as a [1] device tensor (one workgroup reduces, fixed order) and the gradient.
pub fn mse_loss(
    pass: &mut Pass,
    pred: &GpuTensor,
    target: &GpuTensor,
) -> Result<(GpuTensor, GpuTensor)> {
    let numel = check(&pred.shape, &target.shape)?;
    mse_loss_slice(pass, pred, target, numel)
}

/// The share of one slice of a batch of `count` elements: the slice's
/// squared errors over `count`, and `2 (p - t) / count`; the slices' losses
/// add up to the batch's.
pub fn mse_loss_slice(
    pass: &mut Pass,
    pred: &GpuTensor,
    target: &GpuTensor,
    count: usize,
) -> Result<(GpuTensor, GpuTensor)> {
    let numel = check(&pred.shape, &target.shape)?;
    if count < numel {
        return Err(Error::op(
            "mse_loss",
            format!("a slice of {numel} elements cannot belong to a batch of {count}"),
        ));
    }
    let loss = pass.gpu().alloc(&[1])?;
    let grad = pass.gpu().alloc(&pred.shape)?;
    let params = LossParams {
        len: numel as u32,
        count: count as u32,
        _pad: [0; 2],
    };
    pass.dispatch(MSE_LOSS, &params, &[&loss, pred, target], [1, 1, 1]);
    dispatch_linear(pass, MSE_LOSS_GRAD, &params, &[&grad, pred, target], numel)?;
    Ok((loss, grad))
}
