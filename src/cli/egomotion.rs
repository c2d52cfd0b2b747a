//! `dtp egomotion --video V -o ego.csv`: FPL's ego-motion feature, the
//! 4x3 grid flow of every step of a video (docs/fpl.md, "Ego-motion"; the
//! file format is in `train::egomotion`).

use std::path::PathBuf;

use crate::cli::options::BackendChoice;
use crate::cli::Global;
use crate::data::atomic::check_outputs;
use crate::error::Result;
use crate::flow::FlowBackend;
use crate::train::egomotion::compute_ego;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The video (any FFmpeg input), decoded on the 15 fps time base at 1280x720.
    #[arg(long)]
    pub video: PathBuf,
    /// `farneback` (built in) or `flownet2css:W`.
    #[arg(long, default_value = "farneback")]
    pub flow: FlowBackend,
    /// Stop after this 15 fps step.
    #[arg(long)]
    pub last_step: Option<u64>,
    /// `gpu` runs the WGSL kernels; `cpu` the plain-Rust references (slow).
    #[arg(long, value_enum, default_value = "gpu")]
    pub backend: BackendChoice,
    /// The CSV to write (atomically).
    #[arg(short, long)]
    pub output: PathBuf,
}

pub fn run(args: Args, global: &Global) -> Result<()> {
    let mut inputs = vec![("--video", args.video.as_path())];
    if let Some(w) = args.flow.weights() {
        inputs.push(("--flow", w));
    }
    check_outputs(&[("-o", &args.output)], &inputs)?;
    let gpu = match args.backend {
        BackendChoice::Gpu => Some(global.gpu()?),
        BackendChoice::Cpu => None,
    };
    let table = compute_ego(&args.video, &args.flow, gpu.as_ref(), args.last_step)?;
    table.write(&args.output)?;
    eprintln!(
        "{}: {} steps with ego-motion",
        args.output.display(),
        table.rows.len()
    );
    Ok(())
}
