//! `dtp flow --method farneback A.png B.png -o out.flo [--viz out.png]`:
//! Farneback flow from A to B, written as Middlebury .flo. `run_farneback`
//! is what a combined `dtp flow` (with the FlowNet2-CSS method) calls.

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::cli::detect::BackendArg;
use crate::cli::Global;
use crate::error::{Error, Result};
use crate::flow::{flo_io, gray_from_rgb, viz, Farneback, FarnebackParams, FlowField};
use crate::ops::Backend;

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// Farneback polynomial expansion (OpenCV's calcOpticalFlowFarneback), no weights.
    Farneback,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// First frame (any image format; colour is converted to grey as OpenCV does).
    pub a: PathBuf,
    /// Second frame.
    pub b: PathBuf,
    #[arg(long, value_enum, default_value = "farneback")]
    pub method: Method,
    /// Output flow, Middlebury .flo.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Also write a colour-wheel picture of the flow.
    #[arg(long)]
    pub viz: Option<PathBuf>,
    /// `gpu` runs the WGSL kernels; `cpu` the plain-Rust reference.
    #[arg(long, value_enum, default_value = "gpu")]
    pub backend: BackendArg,
    /// Compute the flow this many times and report the timings (the first
    /// run also compiles the GPU pipelines).
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
    #[command(flatten)]
    pub farneback: FarnebackArgs,
}

/// The options of `cv::calcOpticalFlowFarneback`, with OpenCV's common defaults.
#[derive(clap::Args, Debug, Clone)]
pub struct FarnebackArgs {
    #[arg(long, default_value_t = 0.5)]
    pub pyr_scale: f64,
    #[arg(long, default_value_t = 3)]
    pub levels: usize,
    #[arg(long, default_value_t = 15)]
    pub winsize: usize,
    #[arg(long, default_value_t = 3)]
    pub iterations: usize,
    #[arg(long, default_value_t = 5)]
    pub poly_n: usize,
    #[arg(long, default_value_t = 1.2)]
    pub poly_sigma: f64,
}

impl FarnebackArgs {
    pub fn params(&self) -> FarnebackParams {
        FarnebackParams {
            pyr_scale: self.pyr_scale,
            levels: self.levels,
            winsize: self.winsize,
            iterations: self.iterations,
            poly_n: self.poly_n,
            poly_sigma: self.poly_sigma,
        }
    }
}

fn load_gray(path: &Path) -> Result<image::GrayImage> {
    let img = image::open(path).map_err(|e| match e {
        image::ImageError::IoError(io) => Error::io(path, io),
        e => Error::file(path, format!("cannot read image: {e}")),
    })?;
    Ok(gray_from_rgb(&img.to_rgb8()))
}

/// Read both frames, compute the flow `repeat` times, write `out` (and
/// `viz`); returns the flow and the seconds each computation took.
pub fn run_farneback(
    backend: Backend,
    a: &Path,
    b: &Path,
    out: &Path,
    viz_path: Option<&Path>,
    params: &FarnebackParams,
    repeat: usize,
) -> Result<(FlowField, Vec<f64>)> {
    let (ga, gb) = (load_gray(a)?, load_gray(b)?);
    if ga.dimensions() != gb.dimensions() {
        return Err(Error::Invalid(format!(
            "{} is {}x{} but {} is {}x{}",
            a.display(),
            ga.width(),
            ga.height(),
            b.display(),
            gb.width(),
            gb.height()
        )));
    }
    let fb = Farneback::new(backend, params.clone())?;
    let mut times = Vec::with_capacity(repeat.max(1));
    let mut flow = None;
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        flow = Some(fb.compute(&ga, &gb)?);
        times.push(t.elapsed().as_secs_f64());
    }
    let flow = flow.expect("computed at least once");
    flo_io::write_flo(out, &flow)?;
    if let Some(p) = viz_path {
        viz::flow_to_rgb(&flow, None)
            .save(p)
            .map_err(|e| Error::file(p, format!("cannot write image: {e}")))?;
    }
    Ok((flow, times))
}

pub fn run(args: Args, global: &Global) -> Result<()> {
    let Method::Farneback = args.method;
    let gpu = match args.backend {
        BackendArg::Gpu => Some(global.gpu()?),
        BackendArg::Cpu => None,
    };
    let backend = gpu.as_ref().map_or(Backend::Cpu, Backend::Gpu);
    if args.repeat == 0 {
        return Err(Error::Invalid("--repeat must be at least 1".into()));
    }
    let (flow, times) = run_farneback(
        backend,
        &args.a,
        &args.b,
        &args.output,
        args.viz.as_deref(),
        &args.farneback.params(),
        args.repeat,
    )?;
    let mut rest = times[1..].to_vec();
    rest.sort_by(f64::total_cmp);
    let timing = if rest.is_empty() {
        format!("{:.1} ms", times[0] * 1e3)
    } else {
        format!(
            "{:.1} ms first, {:.1} ms median of the next {}",
            times[0] * 1e3,
            rest[rest.len() / 2] * 1e3,
            rest.len()
        )
    };
    let mean_mag = flow
        .data
        .chunks_exact(2)
        .map(|p| p[0].hypot(p[1]) as f64)
        .sum::<f64>()
        / (flow.width * flow.height) as f64;
    eprintln!(
        "{}x{} flow in {timing} on {} (mean magnitude {mean_mag:.3} px); wrote {}",
        flow.width,
        flow.height,
        gpu.as_ref()
            .map_or("the CPU reference".to_string(), |g| g.adapter_name()),
        args.output.display()
    );
    Ok(())
}
