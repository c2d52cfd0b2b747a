//! Image and flow-field ops: HOG, Farneback flow, resizing, FlowNet's
//! normalisation, correlation and warping, and the flow crops the ResNet-18
//! stacks are made of.

pub(crate) mod border;
pub mod correlation;
pub mod crop;
pub mod farneback;
pub mod hog;
pub mod normalize;
pub mod resample;
pub mod warp;

use crate::engine::Kernel;

/// The family's kernels, shader by shader.
pub const KERNELS: &[&[Kernel]] = &[
    correlation::KERNELS,
    crop::KERNELS,
    farneback::KERNELS,
    hog::KERNELS,
    normalize::KERNELS,
    resample::KERNELS,
    warp::KERNELS,
];
