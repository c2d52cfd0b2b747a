//! Elementwise addition (the residual add when it is not fused).

use super::dispatch_linear;
use crate::engine::{GpuTensor, Kernel, Pass};
use crate::error::{Error, Result};
use crate::tensor::Tensor;

pub fn add_ref(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if a.shape() != b.shape() {
        return Err(Error::op(
            "add",
            format!("shapes {:?} and {:?} differ", a.shape(), b.shape()),
        ));
    }
    let data = a.data().iter().zip(b.data()).map(|(x, y)| x + y).collect();
    Tensor::new(a.shape().to_vec(), data)
}

/// Mirrors `BinaryParams` in shaders/binary.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BinaryParams {
    pub len: u32,
    pub _pad: [u32; 3],
}

pub fn add(pass: &mut Pass, a: &GpuTensor, b: &GpuTensor) -> Result<GpuTensor> {
    if a.shape != b.shape {
        return Err(Error::op(
            "add",
            format!("shapes {:?} and {:?} differ", a.shape, b.shape),
        ));
    }
    let out = pass.gpu().alloc(&a.shape)?;
    let params = BinaryParams {
        len: a.len() as u32,
        _pad: [0; 3],
    };
    dispatch_linear(pass, Kernel::Add, &params, &[a, b, &out], a.len())?;
    Ok(out)
}
