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

use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;

pub const SHADER: Shader = Shader::new(
    "farneback.wgsl",
    include_str!("../../../../shaders/farneback.wgsl"),
);
pub const FB_BLUR_HORZ: Kernel = Kernel::new(&SHADER, "fb_blur_horz");
pub const FB_BLUR_VERT: Kernel = Kernel::new(&SHADER, "fb_blur_vert");
pub const FB_BLUR_HORZ_COLS: Kernel = Kernel::new(&SHADER, "fb_blur_horz_cols");
pub const FB_BLUR_VERT_RESIZE: Kernel = Kernel::new(&SHADER, "fb_blur_vert_resize");
pub const FB_RESIZE: Kernel = Kernel::new(&SHADER, "fb_resize");
pub const FB_POLY_VERT: Kernel = Kernel::new(&SHADER, "fb_poly_vert");
pub const FB_POLY_HORZ: Kernel = Kernel::new(&SHADER, "fb_poly_horz");
pub const FB_UPDATE_MATRICES: Kernel = Kernel::new(&SHADER, "fb_update_matrices");
pub const FB_PLANAR: Kernel = Kernel::new(&SHADER, "fb_planar");
pub const BOX_SHADER: Shader = Shader::new(
    "farneback_box.wgsl",
    include_str!("../../../../shaders/farneback_box.wgsl"),
);
pub const FB_BOX_VERT: Kernel = Kernel::new(&BOX_SHADER, "fb_box_vert");
pub const FB_BOX_HORZ_SOLVE: Kernel = Kernel::new(&BOX_SHADER, "fb_box_horz_solve");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[
    FB_BLUR_HORZ,
    FB_BLUR_VERT,
    FB_BLUR_HORZ_COLS,
    FB_BLUR_VERT_RESIZE,
    FB_RESIZE,
    FB_POLY_VERT,
    FB_POLY_HORZ,
    FB_UPDATE_MATRICES,
    FB_PLANAR,
    FB_BOX_VERT,
    FB_BOX_HORZ_SOLVE,
];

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
/// (u plane, then v), the layout `ops::image::crop` reads; the CPU reference is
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
    dispatch_linear(pass, FB_PLANAR, &params, &[out, flow], w * h)
}
