//! `dtp flow --weights W A.png B.png -o out.flo [--viz out.png]`: the
//! FlowNet2-CSS flow from image A to image B (any size: it runs at the
//! nearest multiples of 64 and is resized back), as a Middlebury .flo file
//! and optionally a colour-wheel visualisation.

use std::path::PathBuf;
use std::time::Instant;

use crate::cli::options::BackendChoice;
use crate::cli::Global;
use crate::data::atomic::check_outputs;
use crate::data::flo::write_flo_and_png;
use crate::data::image_folder::read_rgb;
use crate::error::{Error, Result};
use crate::models::flownet2css::run_size;
use crate::models::{FlowNet2Css, GpuFlowNet2Css};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// `flownet2css` (needs --weights) or `farneback` (no weights); the
    /// default is flownet2css when weights are given, else farneback.
    #[arg(long, value_enum)]
    pub method: Option<FlowMethod>,
    /// FlowNet2-CSS weights, safetensors or the public .pth checkpoint (its names).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    #[command(flatten)]
    pub farneback: crate::cli::flow_farneback::FarnebackArgs,
    /// The first frame.
    pub first: PathBuf,
    /// The second frame, the same size as the first.
    pub second: PathBuf,
    /// Where to write the flow (.flo).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Also write a colour-coded PNG (hue = direction, saturation = magnitude).
    #[arg(long)]
    pub viz: Option<PathBuf>,
    /// `gpu` runs the WGSL kernels; `cpu` the plain-Rust reference (slow).
    #[arg(long, value_enum, default_value = "gpu")]
    pub backend: BackendChoice,
    /// Farneback: compute the flow this many times and report the timings
    /// (the first run also compiles the GPU pipelines).
    #[arg(long, default_value_t = 1, value_parser = crate::cli::bounded::range(1_usize, 1000_usize))]
    pub repeat: usize,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum FlowMethod {
    Flownet2css,
    Farneback,
}

pub fn run(args: Args, global: &Global) -> Result<()> {
    let mut outputs = vec![("-o", args.output.as_path())];
    outputs.extend(args.viz.as_deref().map(|v| ("--viz", v)));
    let mut inputs = vec![("FIRST", args.first.as_path()), ("SECOND", &args.second)];
    inputs.extend(args.weights.as_deref().map(|w| ("--weights", w)));
    check_outputs(&outputs, &inputs)?;
    let method = args.method.unwrap_or(if args.weights.is_some() {
        FlowMethod::Flownet2css
    } else {
        FlowMethod::Farneback
    });
    if let (FlowMethod::Farneback, Some(w)) = (method, &args.weights) {
        return Err(Error::Invalid(format!(
            "--weights {} has no effect with --method farneback (it has no weights): \
             drop --weights, or use --method flownet2css",
            w.display()
        )));
    }
    let weights =
        match (method, &args.weights) {
            (FlowMethod::Farneback, _) => {
                let gpu = match args.backend {
                    BackendChoice::Gpu => Some(global.gpu()?),
                    BackendChoice::Cpu => None,
                };
                let backend = gpu
                    .as_ref()
                    .map_or(crate::ops::Backend::Cpu, crate::ops::Backend::Gpu);
                let (flow, times) = crate::cli::flow_farneback::run_farneback(
                    backend,
                    &args.first,
                    &args.second,
                    &args.output,
                    args.viz.as_deref(),
                    &args.farneback.params(),
                    args.repeat,
                )?;
                eprintln!(
                    "wrote {} (Farneback, {}x{} in {} on {})",
                    args.output.display(),
                    flow.width,
                    flow.height,
                    crate::cli::flow_farneback::timing_summary(&times),
                    gpu.as_ref()
                        .map_or("the CPU reference".to_string(), |g| g.adapter_name())
                );
                return Ok(());
            }
            (FlowMethod::Flownet2css, Some(w)) => w.clone(),
            (FlowMethod::Flownet2css, None) => return Err(Error::Invalid(
                "--method flownet2css needs --weights W.safetensors (or use --method farneback)"
                    .into(),
            )),
        };
    // Everything about the images is checked before the weights are read.
    let a = read_rgb(&args.first)?;
    let b = read_rgb(&args.second)?;
    let x = crate::flow::frame_pair(&a, &b, [&args.first, &args.second])?;
    let (h, w) = (x.shape()[3], x.shape()[4]);
    let (h64, w64) = run_size(h, w);
    let start = Instant::now();
    let flow = match args.backend {
        BackendChoice::Cpu => FlowNet2Css::load(&weights)?.forward_cpu(&x)?,
        BackendChoice::Gpu => {
            let gpu = global.gpu()?;
            let model = GpuFlowNet2Css::load(&gpu, &weights)?;
            let loaded = start.elapsed().as_secs_f64();
            let t = Instant::now();
            let (flow, mem) = model.forward_with_memory(&gpu, &x)?;
            eprintln!(
                "{} : loaded in {loaded:.1} s, ran in {:.2} s, peak device memory {:.1} MiB",
                gpu.adapter_name(),
                t.elapsed().as_secs_f64(),
                mem.peak_bytes as f64 / (1 << 20) as f64
            );
            flow
        }
    };
    let flow = flow.reshape(&[2, h, w])?;
    write_flo_and_png(&args.output, args.viz.as_deref(), &flow)?;
    let (u, v) = flow.data().split_at(w * h);
    let max = u
        .iter()
        .zip(v)
        .map(|(a, b)| (a * a + b * b).sqrt())
        .fold(0.0f32, f32::max);
    let mean = |p: &[f32]| p.iter().map(|&x| x as f64).sum::<f64>() / p.len() as f64;
    eprintln!(
        "wrote {}: {w}x{h} flow (ran at {w64}x{h64}), mean ({:.3}, {:.3}) px, largest {max:.3} px",
        args.output.display(),
        mean(u),
        mean(v)
    );
    if let Some(viz) = &args.viz {
        eprintln!("wrote {}", viz.display());
    }
    Ok(())
}
