//! Kernels of Farneback's dense optical flow, as OpenCV's
//! `calcOpticalFlowFarneback` computes them on the CPU (box-filter window):
//! Gaussian pre-blur, bilinear resize, polynomial expansion, matrix update,
//! box filter and 2x2 solve. Each GPU launcher sits beside its CPU reference,
//! which accumulates in f64 where OpenCV does.
//!
//! Layouts: images `[H, W]`, flow `[H, W, 2]` (u, v), polynomial
//! coefficients `[H, W, 5]`, matrices `[H, W, 8]` (five values, three zeros,
//! so the box filter reads two vec4s per pixel), all f32.
//!
//! Files by stage: blur.rs (Gaussian pre-blur and bilinear resize),
//! poly.rs (polynomial expansion), update.rs (matrix update, box filter
//! and solve); the parameter structs and the crops' layout copy are here.

mod blur;
mod poly;
mod update;

pub use blur::{
    blur_into, blur_ref, blur_resize_into, gaussian_kernel, linear_coeffs, resize_into, resize_ref,
    resize_table,
};
pub use poly::{poly_exp_into, poly_exp_ref, PolyBasis};
pub use update::{update_flow_into, update_flow_ref, update_matrices_into, update_matrices_ref};

use super::dispatch_linear;
use crate::engine::{GpuTensor, Kernel, Pass};
use crate::error::{Error, Result};

/// Mirrors `FbParams` in shaders/farneback.wgsl; one struct for all kernels.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FbParams {
    pub src_w: u32,
    pub src_h: u32,
    pub w: u32,
    pub h: u32,
    pub radius: u32,
    pub channels: u32,
    pub _pad0: [u32; 2],
    pub mul: f32,
    pub _pad1: [u32; 3],
}

pub(super) fn hw(op: &'static str, shape: &[usize], c: usize) -> Result<(usize, usize)> {
    match (shape, c) {
        ([h, w], 1) => Ok((*h, *w)),
        ([h, w, cc], _) if *cc == c && c > 1 => Ok((*h, *w)),
        _ => Err(Error::op(
            op,
            format!(
                "expected an [H, W{}] tensor, got {shape:?}",
                if c > 1 {
                    format!(", {c}")
                } else {
                    String::new()
                }
            ),
        )),
    }
}

/// Mirrors `FbBoxParams` in shaders/farneback_box.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FbBoxParams {
    pub w: u32,
    pub h: u32,
    pub radius: u32,
    pub block: u32,
}

/// Channels of a matrix tensor.
pub const M_CH: usize = 8;

/// A flow tensor `[h, w, 2]` for `update_flow_into`, whose kernel writes
/// pixel pairs as vec4s: the buffer is padded to a whole vec4.
pub fn alloc_flow(gpu: &crate::engine::Gpu, w: usize, h: usize) -> Result<GpuTensor> {
    gpu.alloc(&[(w * h).div_ceil(2) * 4])?
        .leading_view(&[h, w, 2])
}

// ---------------------------------------------------------------------------
// Layout for the crops

/// GPU copy of an interleaved `[H, W, 2]` flow into planar `out` `[2, H, W]`
/// (u plane, then v), the layout `ops::crop` reads; the CPU reference is
/// `FlowField::to_planar`.
pub fn planar_into(pass: &mut Pass, flow: &GpuTensor, out: &GpuTensor) -> Result<()> {
    let (h, w) = hw("fb_planar", &flow.shape, 2)?;
    if out.shape != [2, h, w] {
        return Err(Error::op(
            "fb_planar",
            format!(
                "a {:?} flow goes into [2, {h}, {w}], got {:?}",
                flow.shape, out.shape
            ),
        ));
    }
    let params = FbParams {
        w: w as u32,
        h: h as u32,
        ..Default::default()
    };
    dispatch_linear(pass, Kernel::FbPlanar, &params, &[out, flow], w * h)
}
