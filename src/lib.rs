//! dtp: the Dynamic Trajectory Predictor on wgpu. See ARCHITECTURE.md.

pub mod cli;
pub mod data;
pub mod engine;
pub mod error;
pub mod models;
pub mod ops;
pub mod tensor;

pub use error::{Error, Result};
pub use tensor::Tensor;
