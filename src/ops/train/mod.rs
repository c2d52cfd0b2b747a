//! Ops that only training runs and that have no inference forward: the
//! loss, the Adam step, and batch norm over the batch's own statistics with
//! its gradients.

pub mod adam;
pub mod batch_norm;
pub mod loss;

use crate::engine::Kernel;

/// The family's kernels, shader by shader.
pub const KERNELS: &[&[Kernel]] = &[adam::KERNELS, batch_norm::KERNELS, loss::KERNELS];
