//! `dtp bench`: latency and arithmetic rate on the chosen adapter, one file
//! per target. Every report goes out through `emit` (JSON with `--json`,
//! otherwise a table) and every measurement through `timing`.

mod annotate;
mod attainable;
mod compile;
mod flownet2css;
mod pipeline;
mod resnet18;
mod timing;
mod train;

use serde::Serialize;

use crate::cli::Global;
use crate::error::Result;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    pub target: Benchmark,
}

#[derive(clap::Subcommand, Debug)]
pub enum Benchmark {
    /// The DTP ResNet-18 at 224x224 with 2m = 18 input channels.
    Resnet18(resnet18::ResnetArgs),
    /// Only the attainable rate: a large matmul of the engine's own.
    Matmul(Common),
    /// FlowNet2-CSS on one frame pair per size.
    #[command(name = "flownet2css")]
    Flownet2css(flownet2css::FlowArgs),
    /// Machine annotation: YOLOv3 person detection on letterboxed frames
    /// plus DeepSORT tracking, frames per second.
    Annotate(annotate::AnnotateArgs),
    /// The main job at 1280x720: per-stage latency and end-to-end frames
    /// per second for some pedestrian counts (see src/cli/bench/pipeline.rs).
    Pipeline(pipeline::PipelineArgs),
    /// Pipeline compilation: seconds and resident memory per kernel (a
    /// cold start's cost, and where a driver's compiler struggles).
    Compile(compile::CompileArgs),
    /// Training steps of the DTP ResNet-18 (forward, backward, Adam): samples
    /// per second (see src/cli/bench/train.rs).
    Train(train::TrainArgs),
}

#[derive(clap::Args, Debug, Clone)]
pub struct Common {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Timed runs per row (at least 3; fewer when a row is slow).
    #[arg(long, default_value_t = 7, value_parser = crate::cli::bounded::range(1_usize, 10000_usize))]
    pub iters: usize,
}

/// The largest side a benchmark takes (4K is 3840).
const MAX_SIDE: usize = 8192;

/// `HEIGHTxWIDTH`, e.g. `384x512`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameSize {
    pub h: usize,
    pub w: usize,
}

impl std::fmt::Display for FrameSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}", self.h, self.w)
    }
}

impl std::str::FromStr for FrameSize {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad = || format!("`{s}` is not HEIGHTxWIDTH (e.g. 384x512)");
        let (h, w) = s.split_once(['x', 'X']).ok_or_else(bad)?;
        let (h, w) = (
            h.trim().parse().map_err(|_| bad())?,
            w.trim().parse().map_err(|_| bad())?,
        );
        let (min, max) = (crate::models::flownet2css::MIN_SIDE, MAX_SIDE);
        if !(min..=max).contains(&h) || !(min..=max).contains(&w) {
            return Err(format!(
                "`{s}` is out of range: both sides from {min} to {max}"
            ));
        }
        Ok(FrameSize { h, w })
    }
}

/// The epilogue of every target: the report as JSON with `--json`,
/// otherwise `table` prints it.
fn emit<R: Serialize>(json: bool, report: &R, table: impl FnOnce(&R)) -> Result<()> {
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(report).expect("serialisable")
        );
    } else {
        table(report);
    }
    Ok(())
}

pub fn run(args: Args, global: &Global) -> Result<()> {
    let gpu = global.gpu()?;
    match args.target {
        Benchmark::Resnet18(a) => resnet18::run(a, &gpu),
        Benchmark::Matmul(c) => attainable::run(c, &gpu),
        Benchmark::Flownet2css(a) => flownet2css::run(a, &gpu),
        Benchmark::Annotate(a) => annotate::run(a, &gpu),
        Benchmark::Pipeline(a) => pipeline::run(a, &gpu),
        Benchmark::Train(a) => train::run(a, &gpu),
        Benchmark::Compile(a) => compile::run(a, &gpu),
    }
}
