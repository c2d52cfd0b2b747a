//! Ops, in families (one folder each): each file holds its GPU launchers
//! and, beside them, the plain-Rust CPU references they are tested against,
//! and declares its WGSL shader and kernels, which `all_kernels` collects.
//! The engine knows none of them.
//!
//! - `conv`: convolutions, transposed convolutions, their gradients and the
//!   kernel-choice policy;
//! - `nn`: the other layers (activation, add, batch norm, pooling, linear);
//! - `detect`: boxes, NMS, RoIAlign, YOLO decoding;
//! - `image`: HOG, Farneback, resizing, FlowNet's correlation and warp, crops;
//! - `train`: what only training runs.
//!
//! A backward op sits beside its forward, in the forward's family (the
//! convolution gradients in `conv`, pooling's and ReLU's in `nn`); `train`
//! holds the ops that have no inference forward: the loss, the optimiser
//! step and batch norm over batch statistics. `channels`, `shape` and
//! `concat` are the parts several families share.
//!
//! A new op: write its shader under shaders/; in the op's file declare
//! `SHADER` (`Shader::new` over `include_str!`), a `Kernel` const per entry
//! point and `KERNELS` listing them, beside the launcher, its params struct
//! and the CPU reference; add `KERNELS` to its family's list in the family's
//! mod.rs, and the params struct's layout to tests/shaders.rs.

pub mod channels;
pub mod concat;
pub mod conv;
pub mod detect;
pub mod image;
pub mod nn;
pub mod shape;
pub mod train;

pub use channels::Channels;
pub use conv::conv2d::{GpuConv2d, Residual};
pub use conv::deconv2d::GpuDeconv2d;
pub use conv::policy::{ConvAlgo, DeconvAlgo, KernelPolicy};
pub use nn::activation::Activation;

use crate::engine::{grid_1d, Gpu, GpuTensor, Kernel, Pass, Shader, WORKGROUP};
use crate::error::Result;

/// Where a whole algorithm (HOG detection, Farneback flow) runs: the WGSL
/// kernels on a device, or their plain-Rust references.
#[derive(Clone, Copy)]
pub enum Backend<'g> {
    Gpu(&'g Gpu),
    Cpu,
}

impl std::fmt::Debug for Backend<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Backend::Gpu(g) => write!(f, "Gpu({})", g.adapter_name()),
            Backend::Cpu => write!(f, "Cpu"),
        }
    }
}

/// Record a one-invocation-per-element kernel over `n` elements.
pub(crate) fn dispatch_linear<P: bytemuck::Pod>(
    pass: &mut Pass,
    kernel: Kernel,
    params: &P,
    buffers: &[&GpuTensor],
    n: usize,
) -> Result<()> {
    let groups = grid_1d(pass.gpu(), n, WORKGROUP)?;
    pass.dispatch(kernel, params, buffers, groups);
    Ok(())
}

/// A small buffer bound where a kernel's optional input is absent.
pub(crate) fn placeholder(gpu: &Gpu) -> Result<GpuTensor> {
    gpu.upload_slice(&[4], &[0.0; 4])
}

/// Every kernel of every family (`Gpu::prepare`, `dtp bench compile`, the
/// shader tests), in family order.
pub fn all_kernels() -> Vec<Kernel> {
    [
        &[concat::KERNELS][..],
        conv::KERNELS,
        nn::KERNELS,
        detect::KERNELS,
        image::KERNELS,
        train::KERNELS,
    ]
    .concat()
    .concat()
}

/// Every shader the kernels come from, each once.
pub fn shaders() -> Vec<&'static Shader> {
    let mut out: Vec<&'static Shader> = Vec::new();
    for k in all_kernels() {
        if !out.contains(&k.shader) {
            out.push(k.shader);
        }
    }
    out
}
