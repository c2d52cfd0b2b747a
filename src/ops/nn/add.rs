//! Elementwise addition (the residual add when it is not fused).

use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new("binary.wgsl", include_str!("../../../shaders/binary.wgsl"));
pub const ADD: Kernel = Kernel::new(&SHADER, "add");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[ADD];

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
    dispatch_linear(pass, ADD, &params, &[a, b, &out], a.len())?;
    Ok(out)
}
