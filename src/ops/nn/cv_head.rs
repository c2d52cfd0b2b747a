//! The CV-corrected head on the device, so that only the final coordinates
//! are read back. The CPU reference is `trajectory::head`.

use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;

pub const SHADER: Shader = Shader::new("head.wgsl", include_str!("../../../shaders/head.wgsl"));
pub const CV_HEAD: Kernel = Kernel::new(&SHADER, "cv_head");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[CV_HEAD];

/// Mirrors `HeadParams` in shaders/head.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct HeadParams {
    pub n: u32,
    pub cv_steps: u32,
    /// 1: the outputs correct the CV forecast; 0: they are displacements from L[t].
    pub add_cv: u32,
    pub _pad: u32,
}

/// `past` `[n, 10, 2]` and `corrections` `[n, 30]` to forecasts `[n, 15, 2]`;
/// `cv_steps` is the K of the constant-velocity estimate (1..=9).
pub fn cv_head(
    pass: &mut Pass,
    past: &GpuTensor,
    corrections: &GpuTensor,
    cv_steps: usize,
) -> Result<GpuTensor> {
    head(pass, past, corrections, cv_steps, true)
}

/// `past` `[n, 10, 2]` and displacements `[n, 30]` to forecasts `[n, 15, 2]`:
/// `Lhat[t+k] = L[t] + D_k` (the displacement target of `dtp train`).
pub fn displacement_head(
    pass: &mut Pass,
    past: &GpuTensor,
    displacements: &GpuTensor,
) -> Result<GpuTensor> {
    head(pass, past, displacements, 1, false)
}

fn head(
    pass: &mut Pass,
    past: &GpuTensor,
    corrections: &GpuTensor,
    cv_steps: usize,
    add_cv: bool,
) -> Result<GpuTensor> {
    let n = match (past.shape.as_slice(), corrections.shape.as_slice()) {
        ([n, 10, 2], [n2, 30]) if n == n2 => *n,
        (a, b) => {
            return Err(Error::op(
                "cv_head",
                format!("past {a:?} and corrections {b:?}: need [N, 10, 2] and [N, 30]"),
            ))
        }
    };
    if !(1..=9).contains(&cv_steps) {
        return Err(Error::op(
            "cv_head",
            format!("cv steps {cv_steps} outside 1..=9"),
        ));
    }
    let out = pass.gpu().alloc(&[n, 15, 2])?;
    let params = HeadParams {
        n: n as u32,
        cv_steps: cv_steps as u32,
        add_cv: add_cv as u32,
        _pad: 0,
    };
    dispatch_linear(pass, CV_HEAD, &params, &[past, corrections, &out], n * 15)?;
    Ok(out)
}
