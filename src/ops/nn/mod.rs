//! The other layers of the networks: activations, the residual add, batch
//! norm with running statistics, pooling, fully connected layers, the
//! trajectory head, and the dense matmul that measures an adapter.

pub mod activation;
pub mod add;
pub mod batch_norm;
pub mod cv_head;
pub mod linear;
pub mod matmul;
pub mod pool;

use crate::engine::Kernel;

/// The family's kernels, shader by shader.
pub const KERNELS: &[&[Kernel]] = &[
    activation::KERNELS,
    add::KERNELS,
    batch_norm::KERNELS,
    cv_head::KERNELS,
    linear::KERNELS,
    matmul::KERNELS,
    pool::KERNELS,
];
