//! The Farneback method of `dtp flow --method farneback A.png B.png -o
//! out.flo [--viz out.png]` (src/cli/flow.rs): its options and
//! `run_farneback`, which reads the frames, computes the flow and writes it.

use std::path::Path;
use std::time::Instant;

use crate::data::flo::write_flo_and_png;
use crate::error::{Error, Result};
use crate::flow::{gray_from_rgb, Farneback, FarnebackParams, FlowField};
use crate::ops::Backend;

/// The options of `cv::calcOpticalFlowFarneback`, with OpenCV's common defaults.
#[derive(clap::Args, Debug, Clone)]
pub struct FarnebackArgs {
    /// Farneback: scale between pyramid levels.
    #[arg(long, default_value_t = 0.5, value_parser = crate::cli::bounded::range(0.1_f64, 0.9_f64))]
    pub pyr_scale: f64,
    /// Farneback: pyramid levels above the original.
    #[arg(long, default_value_t = 3, value_parser = crate::cli::bounded::range(0_usize, 32_usize))]
    pub levels: usize,
    /// Farneback: side of the averaging window.
    #[arg(long, default_value_t = 15, value_parser = crate::cli::bounded::range(1_usize, 255_usize))]
    pub winsize: usize,
    /// Farneback: refinement rounds per level.
    #[arg(long, default_value_t = 3, value_parser = crate::cli::bounded::range(1_usize, 100_usize))]
    pub iterations: usize,
    /// Farneback: half-size of the polynomial expansion neighbourhood.
    #[arg(long, default_value_t = 5, value_parser = crate::cli::bounded::range(1_usize, 15_usize))]
    pub poly_n: usize,
    /// Farneback: Gaussian sigma of the polynomial expansion.
    #[arg(long, default_value_t = 1.2, value_parser = crate::cli::bounded::range(0.0_f64, 100.0_f64))]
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

/// Read both frames (colour becomes grey as OpenCV's cvtColor does),
/// compute the flow `repeat` times, write `out` (and `viz`); returns the
/// flow and the seconds each computation took.
pub fn run_farneback(
    backend: Backend,
    a: &Path,
    b: &Path,
    out: &Path,
    viz_path: Option<&Path>,
    params: &FarnebackParams,
    repeat: usize,
) -> Result<(FlowField, Vec<f64>)> {
    if repeat == 0 {
        return Err(Error::Invalid("--repeat must be at least 1".into()));
    }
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
    let mut times = Vec::with_capacity(repeat);
    let mut flow = None;
    for _ in 0..repeat {
        let t = Instant::now();
        flow = Some(fb.compute(&ga, &gb)?);
        times.push(t.elapsed().as_secs_f64());
    }
    let flow = flow.expect("computed at least once");
    let planar = flow.to_planar();
    write_flo_and_png(out, viz_path, &planar)?;
    Ok((flow, times))
}

/// "12.3 ms", or with repeats "12.3 ms first, 10.1 ms median of the next 4".
pub fn timing_summary(times: &[f64]) -> String {
    let mut rest = times.get(1..).unwrap_or_default().to_vec();
    rest.sort_by(f64::total_cmp);
    match (times.first(), rest.is_empty()) {
        (None, _) => "no runs".into(),
        (Some(t), true) => format!("{:.1} ms", t * 1e3),
        (Some(t), false) => format!(
            "{:.1} ms first, {:.1} ms median of the next {}",
            t * 1e3,
            rest[rest.len() / 2] * 1e3,
            rest.len()
        ),
    }
}
