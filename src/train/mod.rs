//! Training DTP: the ResNet-18 training step (forward with saved
//! activations, backward, Adam) on the device or the CPU references.

pub mod cache;
pub mod checkpoint;
mod cpu;
pub mod data;
pub mod egomotion;
mod flow_source;
pub mod fpl_data;
mod gpu;
mod graph;
pub mod init;
pub mod plot;
pub mod run;
pub mod score;
pub mod step;
pub mod summary;

pub use graph::BnMode;
pub use step::{AdamState, StepConfig, Trainer};
