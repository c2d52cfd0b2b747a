//! Training DTP: the ResNet-18 training step (forward with saved
//! activations, backward, Adam) on the device or the CPU references.

mod cpu;
mod gpu;
mod graph;
pub mod cache;
pub mod data;
pub mod init;
pub mod plot;
pub mod run;
pub mod step;

pub use step::{AdamState, BnMode, StepConfig, Trainer};
