//! The `dtp` command line. Each subcommand lives in its own file with an
//! `Args` struct and a `run` function.

use clap::{Parser, Subcommand};

use crate::engine::{Gpu, GpuOptions, LimitsChoice};
use crate::error::Result;

#[derive(Parser, Debug)]
#[command(
    name = "dtp",
    version,
    about = "Dynamic Trajectory Predictor: pedestrian trajectory forecasting on wgpu"
)]
pub struct Cli {
    /// Adapter to use: a case-insensitive part of its name (see `dtp adapters`).
    /// Without it WGPU_ADAPTER_NAME, WGPU_BACKEND and WGPU_POWER_PREF apply.
    #[arg(long, global = true)]
    pub adapter: Option<String>,

    /// Device limits to request: `adapter`, all it offers, or `webgpu`,
    /// exactly what every WebGPU implementation guarantees. Without it
    /// DTP_LIMITS, else adapter.
    #[arg(long, global = true, value_enum)]
    pub limits: Option<LimitsChoice>,

    /// More on stderr: dtp's debug messages and FFmpeg's own log lines
    /// (without it FFmpeg's errors are folded into dtp's). `-vv`: every
    /// library's debug messages too.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,

    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// List the adapters wgpu can see.
    Adapters,
    /// Run one model on a safetensors input tensor and write the output tensor.
    Infer(infer::Args),
    /// Convert weights from another framework's format to safetensors.
    Convert(convert::Args),
    /// Measure latency and throughput on the chosen adapter.
    Bench(bench::Args),
    /// Forecast every tracked pedestrian of a video (DTP, CV, CA) as CSV.
    Forecast(forecast::Args),
    /// The main job on the embedded clip, offline (see README).
    Demo(demo::Args),
    /// Run the pipeline over JAAD videos and score CV, CA and DTP against the annotations.
    Eval(eval::Args),
    /// Evaluate the constant-velocity and constant-acceleration baselines on JAAD.
    Baselines(baselines::Args),
    /// Write the JAAD samples (past, future, CV forecast, target) as CSV.
    Dataset(dataset::Args),
    /// Track MOTChallenge detections with DeepSORT and write the tracks.
    Track(track::Args),
    /// MOTA, IDF1 and ID switches of a track file against ground truth.
    MotEval(moteval::Args),
    /// Detect pedestrians in a video (built-in HOG detector), MOT output.
    Detect(detect::Args),
    /// Machine annotation: detect, track, post-filter, samples; batch, shards, merge.
    Annotate(annotate::Args),
    /// Optical flow between two images, as a .flo file (FlowNet2-CSS or Farneback).
    Flow(flow::Args),
    /// FPL's ego-motion feature: the 4x3 grid flow of every step of a video, as CSV.
    Egomotion(egomotion::Args),
    /// Train the DTP ResNet-18 on samples and their videos; `train step` for parity checks.
    Train(Box<train::Args>),
    /// Keypoint R-CNN poses (OpenPose-18 keypoints) of each track and frame, as CSV.
    Pose(pose::Args),
}

pub mod annotate;
pub mod baselines;
pub mod bench;
pub mod bounded;
pub mod convert;
pub mod dataset;
pub mod demo;
pub mod detect;
pub mod egomotion;
pub mod eval;
pub mod flow;
pub mod flow_farneback;
pub mod forecast;
pub mod infer;
pub mod moteval;
pub mod options;
pub mod pose;
pub mod protocol;
pub mod track;
pub mod train;
pub mod train_step;

pub struct Global {
    pub adapter: Option<String>,
    pub limits: Option<LimitsChoice>,
}

impl Global {
    pub fn gpu(&self) -> Result<Gpu> {
        Gpu::new(&GpuOptions {
            adapter: self.adapter.clone(),
            poison: false,
            limits: self.limits,
        })
    }
}

pub fn run(cli: Cli) -> Result<()> {
    // Ctrl-C or a kill leaves no temporary output files behind.
    crate::data::atomic::remove_temporaries_on_signal();
    let global = Global {
        adapter: cli.adapter,
        limits: cli.limits,
    };
    match cli.command {
        Command::Adapters => {
            for line in crate::engine::list_adapters() {
                println!("{line}");
            }
            Ok(())
        }
        Command::Infer(args) => infer::run(args, &global),
        Command::Bench(args) => bench::run(args, &global),
        Command::Convert(args) => convert::run(args, &global),
        Command::Forecast(args) => forecast::run_cli(args, &global),
        Command::Demo(args) => demo::run_cli(args, &global),
        Command::Eval(args) => eval::run(args, &global),
        Command::Baselines(args) => baselines::run(args, &global),
        Command::Dataset(args) => dataset::run(args, &global),
        Command::Track(args) => track::run(args, &global),
        Command::MotEval(args) => moteval::run(args, &global),
        Command::Detect(args) => detect::run(args, &global),
        Command::Flow(args) => flow::run(args, &global),
        Command::Egomotion(args) => egomotion::run(args, &global),
        Command::Annotate(args) => annotate::run(args, &global),
        Command::Train(args) => train::run(*args, &global),
        Command::Pose(args) => pose::run(args, &global),
    }
}
