//! Fully connected layer, PyTorch layout: weight `[out, in]`, bias `[out]`.

use crate::engine::{Gpu, GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::{dispatch_linear, placeholder};
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new("linear.wgsl", include_str!("../../../shaders/linear.wgsl"));
pub const LINEAR: Kernel = Kernel::new(&SHADER, "linear");
pub const LINEAR_BACKWARD_INPUT: Kernel = Kernel::new(&SHADER, "linear_backward_input");
pub const LINEAR_BACKWARD_WEIGHT: Kernel = Kernel::new(&SHADER, "linear_backward_weight");
pub const LINEAR_BACKWARD_BIAS: Kernel = Kernel::new(&SHADER, "linear_backward_bias");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[
    LINEAR,
    LINEAR_BACKWARD_INPUT,
    LINEAR_BACKWARD_WEIGHT,
    LINEAR_BACKWARD_BIAS,
];

fn check(op: &'static str, x: &[usize], w: &[usize]) -> Result<(usize, usize, usize)> {
    match (x, w) {
        ([n, k], [o, wk]) if k == wk => Ok((*n, *k, *o)),
        _ => Err(Error::op(
            op,
            format!("input {x:?} does not fit weight {w:?} ([out, in])"),
        )),
    }
}

/// CPU reference with f64 accumulation: `[N, in] -> [N, out]`.
pub fn linear_ref(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (n, k, o) = check("linear", x.shape(), weight.shape())?;
    let mut y = Tensor::zeros(&[n, o]);
    for r in 0..n {
        for j in 0..o {
            let mut s = bias.map_or(0.0, |b| b.data()[j] as f64);
            for i in 0..k {
                s += x.data()[r * k + i] as f64 * weight.data()[j * k + i] as f64;
            }
            y.data_mut()[r * o + j] = s as f32;
        }
    }
    Ok(y)
}

/// The gradients of one fully connected layer.
pub struct LinearGrads<T> {
    pub dx: T,
    pub dw: T,
    pub db: T,
}

/// `(n, in, out)` when dy is the layer's output shape `[N, out]`.
fn check_grad(x: &[usize], w: &[usize], dy: &[usize]) -> Result<(usize, usize, usize)> {
    let (n, k, o) = check("linear_backward", x, w)?;
    if dy != [n, o] {
        return Err(Error::op(
            "linear_backward",
            format!("dy shape {dy:?} is not the output shape [{n}, {o}] of input {x:?} and weight {w:?}"),
        ));
    }
    Ok((n, k, o))
}

/// x [N, in], weight [out, in] (PyTorch layout), dy [N, out]:
/// dx = dy W [N, in], dw = dy^T x [out, in], db = sum_n dy [out].
pub fn linear_backward_ref(
    x: &Tensor,
    weight: &Tensor,
    dy: &Tensor,
) -> Result<LinearGrads<Tensor>> {
    let (n, k, o) = check_grad(x.shape(), weight.shape(), dy.shape())?;
    let (x, w, g) = (x.data(), weight.data(), dy.data());
    let dx = Tensor::from_fn(&[n, k], |at| {
        let (r, i) = (at / k, at % k);
        (0..o)
            .map(|j| g[r * o + j] as f64 * w[j * k + i] as f64)
            .sum::<f64>() as f32
    });
    let dw = Tensor::from_fn(&[o, k], |at| {
        let (j, i) = (at / k, at % k);
        (0..n)
            .map(|r| g[r * o + j] as f64 * x[r * k + i] as f64)
            .sum::<f64>() as f32
    });
    let db = Tensor::from_fn(&[o], |j| {
        (0..n).map(|r| g[r * o + j] as f64).sum::<f64>() as f32
    });
    Ok(LinearGrads { dx, dw, db })
}

/// Mirrors `LinearParams` in shaders/linear.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct LinearParams {
    pub n: u32,
    pub in_features: u32,
    pub out_features: u32,
    pub has_bias: u32,
}

/// A layer whose weight and bias stay on the device.
pub struct GpuLinear {
    weight: GpuTensor,
    bias: Option<GpuTensor>,
}

impl GpuLinear {
    pub fn new(gpu: &Gpu, weight: &Tensor, bias: Option<&Tensor>) -> Result<Self> {
        if weight.shape().len() != 2 {
            return Err(Error::op(
                "linear",
                format!("weight shape {:?}, expected [out, in]", weight.shape()),
            ));
        }
        Ok(GpuLinear {
            weight: gpu.upload(weight)?,
            bias: bias.map(|b| gpu.upload(b)).transpose()?,
        })
    }

    pub fn record(&self, pass: &mut Pass, x: &GpuTensor) -> Result<GpuTensor> {
        linear(pass, x, &self.weight, self.bias.as_ref())
    }
}

/// Forward with device weights (training updates them in place every step).
pub fn linear(
    pass: &mut Pass,
    x: &GpuTensor,
    weight: &GpuTensor,
    bias: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    let (n, k, o) = check("linear", &x.shape, &weight.shape)?;
    if let Some(b) = bias.filter(|b| b.shape != [o]) {
        return Err(Error::op(
            "linear",
            format!(
                "bias shape {:?} does not fit weight {:?}",
                b.shape, weight.shape
            ),
        ));
    }
    let y = pass.gpu().alloc(&[n, o])?;
    let params = LinearParams {
        n: n as u32,
        in_features: k as u32,
        out_features: o as u32,
        has_bias: bias.is_some() as u32,
    };
    // The kernel binds a bias either way; it reads it only when has_bias is set.
    let absent;
    let b = match bias {
        Some(b) => b,
        None => {
            absent = placeholder(pass.gpu())?;
            &absent
        }
    };
    dispatch_linear(pass, LINEAR, &params, &[&y, x, weight, b], n * o)?;
    Ok(y)
}

pub fn linear_backward(
    pass: &mut Pass,
    x: &GpuTensor,
    weight: &GpuTensor,
    dy: &GpuTensor,
) -> Result<LinearGrads<GpuTensor>> {
    let (n, k, o) = check_grad(&x.shape, &weight.shape, &dy.shape)?;
    let gpu = pass.gpu();
    let grads = LinearGrads {
        dx: gpu.alloc(&[n, k])?,
        dw: gpu.alloc(&[o, k])?,
        db: gpu.alloc(&[o])?,
    };
    let params = LinearParams {
        n: n as u32,
        in_features: k as u32,
        out_features: o as u32,
        has_bias: 0,
    };
    let kernel = LINEAR_BACKWARD_INPUT;
    dispatch_linear(pass, kernel, &params, &[&grads.dx, dy, weight], n * k)?;
    let kernel = LINEAR_BACKWARD_WEIGHT;
    dispatch_linear(pass, kernel, &params, &[&grads.dw, dy, x], o * k)?;
    let kernel = LINEAR_BACKWARD_BIAS;
    dispatch_linear(pass, kernel, &params, &[&grads.db, dy], o)?;
    Ok(grads)
}
