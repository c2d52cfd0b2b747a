//! Convolutions: the forward kernels (direct, blocked, GEMM, Winograd), the
//! transposed convolution, the gradients training needs, and the policy
//! that picks a kernel per layer.

pub mod conv2d;
pub mod deconv2d;
pub mod grad;
pub mod policy;
pub mod winograd;

use crate::engine::Kernel;

/// The family's kernels, shader by shader.
pub const KERNELS: &[&[Kernel]] = &[
    conv2d::KERNELS,
    deconv2d::KERNELS,
    winograd::KERNELS,
    grad::KERNELS,
];
