//! dtp: the Dynamic Trajectory Predictor on wgpu. See ARCHITECTURE.md.

pub mod annotate;
pub mod cli;
pub mod data;
pub mod detect;
pub mod engine;
pub mod error;
pub mod flow;
pub mod models;
pub mod online;
pub mod ops;
pub mod pipeline;
pub mod tensor;
pub mod train;
pub mod trajectory;

pub use error::{Error, Result};
pub use online::{OnlineConfig, OnlinePipeline};
pub use tensor::Tensor;
