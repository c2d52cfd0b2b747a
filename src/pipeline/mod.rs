//! Video to forecasts: frames at the 15 fps time base and 1280x720, flow once
//! per frame, crops into the device ring, one batched ResNet-18 pass and the
//! CV-corrected head.

pub mod forecaster;
pub mod fpl;
pub mod handoff;
pub mod pose;
pub mod render;
pub mod run;
pub mod source;
pub mod stepper;
pub mod synthetic;

pub use forecaster::{Forecaster, ForecasterConfig};
