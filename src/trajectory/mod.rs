//! Boxes, tracks and samples, and the maths on them (SPEC.md "Trajectory
//! maths"): the CV and CA predictors, the CV-correction head shared with the
//! GPU pipeline, and the paper's metrics. Everything here is in 1280x720
//! pixels at 15 fps once a track has been through `data::samples`.

pub mod head;
pub mod metrics;
pub mod predictors;
mod types;

pub use head::{apply_correction, correction_target, flatten, unflatten};
pub use metrics::{Metrics, MetricsAccumulator};
pub use predictors::{constant_acceleration, constant_velocity, CaParams, CaVelocity, CvParams};
pub use types::{BBox, Forecast, Sample, Track, TrackBox, CORRECTION_DIM, FUTURE, PAST, WINDOW};
