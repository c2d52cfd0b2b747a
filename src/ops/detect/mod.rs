//! Detection heads' ops: box decoding, non-maximum suppression, RoIAlign
//! and the YOLO head's decoding.

pub mod boxes;
pub mod nms;
pub mod roi_align;
pub mod yolo;

use crate::engine::Kernel;

/// The family's kernels, shader by shader.
pub const KERNELS: &[&[Kernel]] = &[
    boxes::KERNELS,
    nms::KERNELS,
    roi_align::KERNELS,
    yolo::KERNELS,
];
