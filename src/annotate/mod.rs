//! Machine annotation: tracking detections into pedestrian tracks (DeepSORT),
//! the post-filters that turn tracks into training material, and the MOT
//! metrics that judge a tracker against ground truth. All CPU. `job` runs one
//! video through detection, tracking, post-filters and the sample builder;
//! `batch` the list form with shards, resume and merge.

pub mod assignment;
pub mod batch;
pub mod job;
pub mod kalman;
pub mod metrics;
pub mod postfilter;
pub mod tracker;

pub use job::{annotate_video, AnnotateParams, Annotation};
pub use metrics::{evaluate, MotAccumulator, MotMetrics};
pub use tracker::{track_mot, MotionCost, Tracker, TrackerDetection, TrackerParams};

/// Intersection over union of two `[x, y, w, h]` boxes (top-left corner);
/// 0 when either is empty.
pub fn iou_tlwh(a: [f64; 4], b: [f64; 4]) -> f64 {
    let ix = ((a[0] + a[2]).min(b[0] + b[2]) - a[0].max(b[0])).max(0.0);
    let iy = ((a[1] + a[3]).min(b[1] + b[3]) - a[1].max(b[1])).max(0.0);
    let inter = ix * iy;
    let union = a[2] * a[3] + b[2] * b[3] - inter;
    if union > 0.0 && inter.is_finite() {
        inter / union
    } else {
        0.0
    }
}
