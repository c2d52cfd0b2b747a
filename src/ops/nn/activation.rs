//! ReLU and LeakyReLU, as standalone kernels and as convolution epilogues.

use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new(
    "activation.wgsl",
    include_str!("../../../shaders/activation.wgsl"),
);
pub const RELU: Kernel = Kernel::new(&SHADER, "relu");
pub const LEAKY_RELU: Kernel = Kernel::new(&SHADER, "leaky_relu");
/// dx = dy where the ReLU output is positive.
pub const RELU_BACKWARD: Kernel = Kernel::new(&SHADER, "relu_backward");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[RELU, LEAKY_RELU, RELU_BACKWARD];

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Activation {
    None,
    Relu,
    LeakyRelu(f32),
}

impl Activation {
    /// The code and slope the WGSL epilogues read.
    pub(crate) fn code(self) -> (u32, f32) {
        match self {
            Activation::None => (0, 0.0),
            Activation::Relu => (1, 0.0),
            Activation::LeakyRelu(a) => (2, a),
        }
    }

    pub fn apply(self, v: f32) -> f32 {
        match self {
            Activation::None => v,
            Activation::Relu => v.max(0.0),
            Activation::LeakyRelu(a) => {
                if v >= 0.0 {
                    v
                } else {
                    v * a
                }
            }
        }
    }
}

/// CPU reference.
pub fn activation_ref(x: &Tensor, act: Activation) -> Tensor {
    let mut y = x.clone();
    y.data_mut().iter_mut().for_each(|v| *v = act.apply(*v));
    y
}

fn check_same_shape(op: &'static str, y: &[usize], dy: &[usize]) -> Result<()> {
    if y != dy {
        return Err(Error::op(
            op,
            format!("dy shape {dy:?} differs from the ReLU output shape {y:?}"),
        ));
    }
    Ok(())
}

/// dx = dy where y > 0, else 0 (y is the ReLU output; PyTorch's threshold_backward).
pub fn relu_backward_ref(y: &Tensor, dy: &Tensor) -> Result<Tensor> {
    check_same_shape("relu_backward", y.shape(), dy.shape())?;
    let data = y
        .data()
        .iter()
        .zip(dy.data())
        .map(|(&y, &g)| if y > 0.0 { g } else { 0.0 })
        .collect();
    Tensor::new(y.shape().to_vec(), data)
}

/// Mirrors `ActivationParams` in shaders/activation.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ActivationParams {
    pub len: u32,
    pub alpha: f32,
    pub _pad0: u32,
    pub _pad1: u32,
}

/// Apply `act` to `x` into a new tensor. `Activation::None` is a copy.
pub fn activation(pass: &mut Pass, x: &GpuTensor, act: Activation) -> Result<GpuTensor> {
    let y = pass.gpu().alloc(&x.shape)?;
    let (kernel, alpha) = match act {
        Activation::None => (LEAKY_RELU, 1.0),
        Activation::Relu => (RELU, 0.0),
        Activation::LeakyRelu(a) => (LEAKY_RELU, a),
    };
    let params = ActivationParams {
        len: x.len() as u32,
        alpha,
        _pad0: 0,
        _pad1: 0,
    };
    dispatch_linear(pass, kernel, &params, &[&y, x], x.len())?;
    Ok(y)
}

pub fn relu_backward(pass: &mut Pass, y: &GpuTensor, dy: &GpuTensor) -> Result<GpuTensor> {
    check_same_shape("relu_backward", &y.shape, &dy.shape)?;
    let dx = pass.gpu().alloc(&y.shape)?;
    let params = ActivationParams {
        len: y.len() as u32,
        alpha: 0.0,
        _pad0: 0,
        _pad1: 0,
    };
    dispatch_linear(pass, RELU_BACKWARD, &params, &[&dx, y, dy], y.len())?;
    Ok(dx)
}
