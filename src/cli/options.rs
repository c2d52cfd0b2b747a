//! Options that more than one subcommand takes, defined once so that their
//! names, defaults, bounds and help read the same everywhere.

use crate::annotate::job::AnnotateParams;
use crate::annotate::tracker::{MotionCost, TrackerParams};
use crate::detect::{DetectorSpec, FasterRcnnSettings};
use crate::error::{Error, Result};
use crate::models::fasterrcnn::transform::Transform;

/// `--backend`: where a model or algorithm runs. `gpu`: the WGSL kernels on
/// the chosen adapter; `cpu`: the plain-Rust reference.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendChoice {
    Gpu,
    Cpu,
}

/// The options given with values other than their defaults, by name.
fn given(options: &[(&'static str, bool)]) -> Vec<&'static str> {
    options
        .iter()
        .filter_map(|&(name, changed)| changed.then_some(name))
        .collect()
}

/// The DeepSORT settings `dtp track`, `dtp annotate` and `dtp forecast
/// --detector` share. Durations are in frames at 30 fps, DeepSORT's
/// reference rate, and scaled to the video's rate by `TrackerParams::at_fps`.
#[derive(clap::Args, Clone, Copy, Debug, PartialEq)]
pub struct TrackerArgs {
    /// Frames (at 30 fps) a confirmed track survives unmatched; cascade depth.
    #[arg(long, default_value_t = TrackerParams::default().max_age, value_parser = crate::cli::bounded::range(1_u32, 1000_u32))]
    pub max_age: u32,
    /// Consecutive hits (at 30 fps) that confirm a new track.
    #[arg(long, default_value_t = TrackerParams::default().n_init, value_parser = crate::cli::bounded::range(1_u32, 100_u32))]
    pub n_init: u32,
    /// IoU matching rejects pairs with 1 - IoU above this.
    #[arg(long, default_value_t = TrackerParams::default().max_iou_distance, value_parser = crate::cli::bounded::range(0.0_f64, 1.0_f64))]
    pub max_iou_distance: f64,
    /// Cascade cost between gated pairs: `gate` (squared Mahalanobis),
    /// `iou`, or `constant` (ties broken by solver order, as DeepSORT
    /// without appearance features).
    #[arg(long, value_enum, default_value_t = TrackerParams::default().motion_cost)]
    pub motion_cost: MotionCost,
}

impl TrackerArgs {
    /// The tracker's parameters at 30 fps; every number was bounded when it
    /// was parsed (cli::bounded).
    pub fn params(&self) -> TrackerParams {
        TrackerParams {
            max_age: self.max_age,
            n_init: self.n_init,
            max_iou_distance: self.max_iou_distance,
            motion_cost: self.motion_cost,
            ..TrackerParams::default()
        }
    }

    /// The options given with values other than their defaults (the
    /// defaults are `TrackerParams`').
    pub fn changed(&self) -> Vec<&'static str> {
        let d = TrackerParams::default();
        given(&[
            ("--max-age", self.max_age != d.max_age),
            ("--n-init", self.n_init != d.n_init),
            (
                "--max-iou-distance",
                self.max_iou_distance != d.max_iou_distance,
            ),
            ("--motion-cost", self.motion_cost != d.motion_cost),
        ])
    }
}

/// Faster R-CNN's resize options (torchvision's `min_size`, `max_size`),
/// shared by `dtp detect`, `dtp annotate` and `dtp forecast --detector`.
#[derive(clap::Args, Clone, Copy, Debug)]
pub struct FasterRcnnResize {
    /// Faster R-CNN: the resized frame's short side (torchvision's min_size).
    #[arg(long, default_value_t = Transform::default().min_size, value_parser = crate::cli::bounded::range(32_usize, 4096_usize))]
    pub min_size: usize,
    /// Faster R-CNN: the resized frame's long side at most (max_size).
    #[arg(long, default_value_t = Transform::default().max_size, value_parser = crate::cli::bounded::range(32_usize, 8192_usize))]
    pub max_size: usize,
}

impl FasterRcnnResize {
    /// The options given with values other than torchvision's defaults.
    pub fn changed(&self) -> Vec<&'static str> {
        let d = Transform::default();
        given(&[
            ("--min-size", self.min_size != d.min_size),
            ("--max-size", self.max_size != d.max_size),
        ])
    }

    /// The detector's settings: this resize, and `threshold` instead of the
    /// paper's 0.6 where given.
    pub fn settings(&self, threshold: Option<f32>) -> FasterRcnnSettings {
        let mut s = FasterRcnnSettings::default();
        s.transform.min_size = self.min_size;
        s.transform.max_size = self.max_size;
        s.threshold = threshold.unwrap_or(s.threshold);
        s
    }
}

/// The annotation chain's detector backend, tracker and post-filter
/// settings: `dtp annotate` and `dtp forecast --detector` share them.
#[derive(clap::Args, Debug)]
pub struct ChainArgs {
    /// Where the built-in, YOLOv3 and Faster R-CNN detectors run.
    #[arg(long, value_enum, default_value = "gpu")]
    pub backend: BackendChoice,
    /// Drop detections scoring below this before tracking (default: keep all).
    #[arg(long, value_parser = crate::cli::bounded::range(-1e9_f32, 1e9_f32))]
    pub min_confidence: Option<f32>,
    #[command(flatten)]
    pub tracker: TrackerArgs,
    /// Post-filter: boxes at most this high at 1280x720 are dropped.
    #[arg(long, default_value_t = 50.0, value_parser = crate::cli::bounded::range(0.0_f64, 720.0_f64))]
    pub min_height: f64,
    /// Post-filter: tracks with fewer 15 fps steps are dropped.
    #[arg(long, default_value_t = 25, value_parser = crate::cli::bounded::range(1_usize, 100000_usize))]
    pub min_steps: usize,
    #[command(flatten)]
    pub resize: FasterRcnnResize,
}

impl ChainArgs {
    /// The options given with values other than their defaults, by name
    /// (for `dtp forecast --tracks`, where they would have no effect).
    pub fn changed(&self) -> Vec<&'static str> {
        use clap::{Args, FromArgMatches};
        let cmd = ChainArgs::augment_args(clap::Command::new("defaults"));
        let d = ChainArgs::from_arg_matches(&cmd.get_matches_from(["defaults"]))
            .expect("the defaults parse");
        let mut names = given(&[
            ("--backend", self.backend != d.backend),
            ("--min-confidence", self.min_confidence != d.min_confidence),
        ]);
        names.extend(self.tracker.changed());
        names.extend(given(&[
            ("--min-height", self.min_height != d.min_height),
            ("--min-steps", self.min_steps != d.min_steps),
        ]));
        names.extend(self.resize.changed());
        names
    }

    /// `spec` with this chain's Faster R-CNN settings: the resize, and
    /// `--min-confidence` as its score threshold (the paper's 0.6 without
    /// it). The resize options are refused with another detector.
    pub fn detector(&self, spec: &DetectorSpec) -> Result<DetectorSpec> {
        if let DetectorSpec::FasterRcnn(w, _) = spec {
            let s = self.resize.settings(self.min_confidence);
            return Ok(DetectorSpec::FasterRcnn(w.clone(), s));
        }
        let sizes = self.resize.changed();
        if !sizes.is_empty() {
            return Err(Error::Invalid(format!(
                "{} resize frames for Faster R-CNN; the detector is {spec}",
                sizes.join(" and ")
            )));
        }
        Ok(spec.clone())
    }

    /// The chain's parameters; `fps` overrides the container's rate.
    pub fn params(&self, fps: Option<f64>) -> AnnotateParams {
        AnnotateParams {
            tracker: self.tracker.params(),
            min_confidence: self.min_confidence,
            fps,
            min_height: self.min_height,
            min_steps: self.min_steps,
        }
    }
}
