//! Training DTP: the ResNet-18 training step (forward with saved
//! activations, backward, Adam) on the device or the CPU references; and
//! FPL's (fpl.rs), the baseline the paper compares with, on the same ops.

pub mod cache;
pub mod checkpoint;
mod cpu;
pub mod data;
pub mod egomotion;
mod flow_source;
pub mod fpl;
pub mod fpl_data;
pub mod fpl_pose;
pub mod fpl_run;
mod gpu;
mod graph;
pub mod init;
pub mod plot;
pub mod run;
pub mod score;
pub mod step;
pub mod summary;

pub use fpl::{FplTrainer, FPL_ADAM};
pub use graph::BnMode;
pub use step::{AdamState, StepConfig, Trainer};
