//! Ops: each file holds the GPU launcher and, beside it, the plain-Rust CPU
//! reference it is tested against.

pub mod activation;
pub mod adam;
pub mod add;
pub mod batch_norm;
pub(crate) mod border;
pub mod boxes;
pub mod channels;
pub mod concat;
pub mod conv2d;
pub mod conv2d_grad;
pub mod correlation;
pub mod crop;
pub mod cv_head;
pub mod deconv2d;
pub mod farneback;
pub mod hog;
pub mod linear;
pub mod loss;
pub mod matmul;
pub mod nms;
pub mod normalize;
pub mod pool;
pub mod resample;
pub mod roi_align;
pub mod shape;
pub mod warp;
pub mod winograd;
pub mod yolo;

pub use activation::Activation;
pub use channels::Channels;
pub use conv2d::{ConvAlgo, GpuConv2d, Residual};
pub use deconv2d::{DeconvAlgo, GpuDeconv2d};

use crate::engine::{grid_1d, Gpu, GpuTensor, Kernel, Pass, WORKGROUP};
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
