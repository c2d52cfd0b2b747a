//! Fully connected layer, PyTorch layout: weight `[out, in]`, bias `[out]`.

use super::{dispatch_linear, placeholder};
use crate::engine::{Gpu, GpuTensor, Kernel, Pass};
use crate::error::{Error, Result};
use crate::tensor::Tensor;

fn check(x: &[usize], w: &[usize]) -> Result<(usize, usize, usize)> {
    match (x, w) {
        ([n, k], [o, wk]) if k == wk => Ok((*n, *k, *o)),
        _ => Err(Error::op(
            "linear",
            format!("input {x:?} does not fit weight {w:?} ([out, in])"),
        )),
    }
}

/// CPU reference with f64 accumulation: `[N, in] -> [N, out]`.
pub fn linear_ref(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (n, k, o) = check(x.shape(), weight.shape())?;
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

/// Mirrors `LinearParams` in shaders/linear.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct LinearParams {
    pub n: u32,
    pub in_features: u32,
    pub out_features: u32,
    pub has_bias: u32,
}

pub struct GpuLinear {
    weight: GpuTensor,
    bias: Option<GpuTensor>,
    placeholder: GpuTensor,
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
            placeholder: placeholder(gpu)?,
        })
    }

    pub fn record(&self, pass: &mut Pass, x: &GpuTensor) -> Result<GpuTensor> {
        let (n, k, o) = check(&x.shape, &self.weight.shape)?;
        let y = pass.gpu().alloc(&[n, o])?;
        let params = LinearParams {
            n: n as u32,
            in_features: k as u32,
            out_features: o as u32,
            has_bias: self.bias.is_some() as u32,
        };
        let b = self.bias.as_ref().unwrap_or(&self.placeholder);
        dispatch_linear(
            pass,
            Kernel::Linear,
            &params,
            &[x, &self.weight, b, &y],
            n * o,
        )?;
        Ok(y)
    }
}
