//! `dtp pose --video V --tracks T --weights W -o poses.csv`: the keypoints
//! of every tracked pedestrian in every frame it has a box in, from
//! Keypoint R-CNN's keypoint head on the tracked boxes
//! (pipeline/pose.rs), written as docs/keypointrcnn.md's poses.csv.

use std::path::PathBuf;

use crate::cli::options::BackendChoice;
use crate::cli::Global;
use crate::data::poses::{poses_csv, DEFAULT_MIN_SCORE};
use crate::error::Result;
use crate::models::fasterrcnn::transform::Transform;
use crate::models::keypointrcnn::{GpuKeypointRcnn, KeypointRcnn};
use crate::pipeline::pose::{run_poses, PoseModel, PoseOptions};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The video (any container and codec FFmpeg reads).
    #[arg(long)]
    pub video: PathBuf,
    /// Pedestrian tracks: MOTChallenge text (frame 1-based) or JAAD XML.
    #[arg(long)]
    pub tracks: PathBuf,
    /// torchvision keypointrcnn_resnet50_fpn weights: safetensors or a
    /// PyTorch checkpoint, torchvision's names.
    #[arg(long)]
    pub weights: PathBuf,
    /// The poses CSV (written atomically).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Keypoints whose score (a heatmap logit) is below this are written
    /// with found = 0.
    #[arg(long, default_value_t = DEFAULT_MIN_SCORE,
          value_parser = crate::cli::bounded::range(-1000.0_f32, 1000.0_f32))]
    pub min_score: f32,
    /// The resized frame's short side (torchvision's default 800).
    #[arg(long, default_value_t = 800, value_parser = clap::value_parser!(u32).range(32..=4096))]
    pub min_size: u32,
    /// The resized frame's long side at most (torchvision's default 1333).
    #[arg(long, default_value_t = 1333, value_parser = clap::value_parser!(u32).range(32..=8192))]
    pub max_size: u32,
    /// `gpu` runs the WGSL kernels; `cpu` the plain-Rust reference.
    #[arg(long, value_enum, default_value = "gpu")]
    pub backend: BackendChoice,
}

pub fn run(args: Args, global: &Global) -> Result<()> {
    crate::data::atomic::check_outputs(
        &[("-o", &args.output)],
        &[
            ("--video", &args.video),
            ("--tracks", &args.tracks),
            ("--weights", &args.weights),
        ],
    )?;
    let opts = PoseOptions {
        video: args.video.clone(),
        tracks: args.tracks.clone(),
        transform: Transform {
            min_size: args.min_size as usize,
            max_size: args.max_size as usize,
        },
        min_score: args.min_score,
    };
    let model = KeypointRcnn::load(&args.weights)?;
    let start = std::time::Instant::now();
    let poses = match args.backend {
        BackendChoice::Cpu => run_poses(&PoseModel::Cpu(&model), &opts)?,
        BackendChoice::Gpu => {
            let gpu = global.gpu()?;
            let dev = GpuKeypointRcnn::new(&gpu, &model)?;
            run_poses(&PoseModel::Gpu(&gpu, &dev), &opts)?
        }
    };
    crate::data::atomic::write_atomic(&args.output, poses_csv(&poses).as_bytes())?;
    eprintln!(
        "wrote {} poses to {} in {:.1} s",
        poses.len(),
        args.output.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
