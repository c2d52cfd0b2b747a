//! Convolutions: the forward kernels (direct, blocked, GEMM, Winograd), the
//! transposed convolution, the gradients training needs, and the policy
//! that picks a kernel per layer.

pub mod conv2d;
pub mod deconv2d;
pub mod grad;
pub mod policy;
pub mod winograd;

use crate::engine::Kernel;
use crate::ops::shape::ConvGeom;

/// The family's kernels, shader by shader.
pub const KERNELS: &[&[Kernel]] = &[
    conv2d::KERNELS,
    deconv2d::KERNELS,
    winograd::KERNELS,
    grad::KERNELS,
];

/// A convolution's geometry as the convolution shaders read it: the leading
/// members of `ConvParams`, `ConvGradParams` and `WinogradParams`, whose
/// WGSL text tools/unrolled_wgsl.rs writes from one list (`GEOMETRY`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GeomParams {
    pub n: u32,
    pub cin: u32,
    pub h: u32,
    pub w: u32,
    pub cout: u32,
    pub ho: u32,
    pub wo: u32,
    pub kh: u32,
    pub kw: u32,
    pub stride_h: u32,
    pub stride_w: u32,
    pub pad_h: u32,
    pub pad_w: u32,
}

impl GeomParams {
    pub fn new(g: &ConvGeom) -> Self {
        GeomParams {
            n: g.n as u32,
            cin: g.cin as u32,
            h: g.h as u32,
            w: g.w as u32,
            cout: g.cout as u32,
            ho: g.ho as u32,
            wo: g.wo as u32,
            kh: g.kh as u32,
            kw: g.kw as u32,
            stride_h: g.stride.0 as u32,
            stride_w: g.stride.1 as u32,
            pad_h: g.pad.0 as u32,
            pad_w: g.pad.1 as u32,
        }
    }
}
