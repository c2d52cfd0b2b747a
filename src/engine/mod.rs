//! The GPU engine: device creation, device-resident tensors, a cache of
//! compiled pipelines keyed by `Kernel` (and the driver's own cache kept on
//! disk between runs), and `Pass`, which records many
//! dispatches into one command submission. It knows no op: the op families
//! in `ops` declare their `Shader`s and `Kernel`s.

mod context;
mod kernels;
mod pass;
mod pipeline_cache;

pub use context::{
    list_adapters, quiet_vulkan_layers, AdapterChoice, Gpu, GpuOptions, GpuTensor, LimitsChoice,
    MemoryStats,
};
pub use kernels::{Kernel, Shader};
pub use pass::{grid_1d, grid_2d, Pass, StepTime};

/// Invocations per workgroup of every 1-D kernel; the WGSL files use the same.
pub const WORKGROUP: u32 = 64;
