//! `dtp bench`: latency and arithmetic rate on the chosen adapter. Every row
//! is read against the adapter's attainable rate, measured with the engine's
//! own register-tiled matmul at a large size.

use std::time::Instant;

use serde::Serialize;

use crate::cli::Global;
use crate::engine::Gpu;
use crate::error::Result;
use crate::models::{GpuResNet18, ResNet18};
use crate::ops::matmul::{macs, matmul_with, MatmulTile};
use crate::ops::{Activation, ConvAlgo, GpuConv2d};
use crate::Tensor;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    pub target: Target,
}

#[derive(clap::Subcommand, Debug)]
pub enum Target {
    /// The DTP ResNet-18 at 224x224 with 2m = 18 input channels.
    Resnet18(ResnetArgs),
    /// Only the attainable rate: a large matmul of the engine's own.
    Matmul(Common),
    /// FlowNet2-CSS on one frame pair per size.
    #[command(name = "flownet2css")]
    Flownet2css(FlowArgs),
    /// Machine annotation: YOLOv3 person detection on letterboxed frames
    /// plus DeepSORT tracking, frames per second.
    Annotate(AnnotateArgs),
    /// The main job at 1280x720: per-stage latency and end-to-end frames
    /// per second for some pedestrian counts (see src/cli/bench_pipeline.rs).
    Pipeline(super::bench_pipeline::PipelineArgs),
    /// Training steps of the DTP ResNet-18 (forward, backward, Adam): samples
    /// per second (see src/cli/bench_train.rs).
    Train(super::bench_train::TrainArgs),
}

#[derive(clap::Args, Debug)]
pub struct AnnotateArgs {
    /// Frame size, HEIGHTxWIDTH.
    #[arg(long, default_value = "720x1280")]
    pub size: FrameSize,
    /// Side of the letterboxed network input (416 or 608).
    #[arg(long, default_value_t = 416)]
    pub input_size: u32,
    /// YOLOv3 weights as safetensors; random weights (written to a temporary
    /// file) without it.
    #[arg(long)]
    pub weights: Option<std::path::PathBuf>,
    /// Frames detected and tracked (a sequence, after one warm-up frame).
    #[arg(long, default_value_t = 2)]
    pub frames: usize,
    /// Also time every layer of the network on its own (one submission each).
    #[arg(long)]
    pub profile: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args, Debug)]
pub struct FlowArgs {
    /// Frame sizes as HEIGHTxWIDTH (repeatable); each runs at the nearest
    /// multiples of 64.
    #[arg(long = "size", default_values_t = [FrameSize { h: 384, w: 512 }])]
    pub sizes: Vec<FrameSize>,
    /// Weights to use; random weights without it (speed does not depend on them).
    #[arg(long)]
    pub weights: Option<std::path::PathBuf>,
    /// Also time every layer on its own (one submission each) at each size.
    #[arg(long)]
    pub profile: bool,
    #[command(flatten)]
    pub common: Common,
}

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
        if h < crate::models::flownet2css::MIN_SIDE || w < crate::models::flownet2css::MIN_SIDE {
            return Err(format!("`{s}`: both sides must be at least 64"));
        }
        Ok(FrameSize { h, w })
    }
}

#[derive(clap::Args, Debug, Clone)]
pub struct Common {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Timed runs per row (at least 3; fewer when a row is slow).
    #[arg(long, default_value_t = 7)]
    pub iters: usize,
}

#[derive(clap::Args, Debug)]
pub struct ResnetArgs {
    /// Batch sizes (repeatable).
    #[arg(long = "batch", default_values_t = [1, 8, 32])]
    pub batches: Vec<usize>,
    /// Weights to use; random weights without it (speed does not depend on them).
    #[arg(long)]
    pub weights: Option<std::path::PathBuf>,
    #[command(flatten)]
    pub common: Common,
}

/// Median seconds of `f` over up to `iters` runs after one warm-up, stopping
/// early (but after at least 3 runs) once 20 s have been spent.
pub fn median_time(iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut times = Vec::new();
    let start = Instant::now();
    while times.len() < iters.max(3) {
        let t = Instant::now();
        f()?;
        times.push(t.elapsed().as_secs_f64());
        if times.len() >= 3 && start.elapsed().as_secs_f64() > 20.0 {
            break;
        }
    }
    times.sort_by(|a, b| a.total_cmp(b));
    Ok(times[times.len() / 2])
}

#[derive(Serialize)]
pub struct Attainable {
    /// The fastest of the engine's GEMM kernels at this size.
    pub kernel: String,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub median_s: f64,
    pub gflops: f64,
    /// Every kernel tried, with its GFLOP/s.
    pub tried: Vec<(String, f64)>,
}

/// The attainable rate: the best GFLOP/s (2 FLOPs per multiply-add) among the
/// engine's GEMM kernels at m = n = k = 1024: both matmul tiles, and the
/// convolution kernel the models use, as a 1x1 convolution (the same GEMM).
pub fn attainable(gpu: &Gpu, iters: usize) -> Result<Attainable> {
    let (m, n, k) = (1020, 1020, 1020);
    let flop = 2.0 * macs(m, k, n) as f64;
    let at = gpu.upload(&Tensor::random(&[k, m], 1, -1.0, 1.0))?;
    let b = gpu.upload(&Tensor::random(&[k, n], 2, -1.0, 1.0))?;
    let mut tried = Vec::new();
    for tile in [MatmulTile::Large, MatmulTile::Small] {
        let t = median_time(iters, || {
            let mut pass = gpu.pass();
            let c = matmul_with(&mut pass, &at, &b, tile)?;
            pass.finish(&[&c]).map(|_| ())
        })?;
        tried.push((format!("matmul {tile:?} tile"), t));
    }
    // B as a [1, k, 30, 34] image, A as 1024 1x1 filters.
    let x = gpu.upload(&Tensor::random(&[1, k, 30, 34], 3, -1.0, 1.0))?;
    let w = Tensor::random(&[m, k, 1, 1], 4, -1.0, 1.0);
    let algo = ConvAlgo::for_adapter(gpu);
    let conv = GpuConv2d::new(gpu, &w, None, (1, 1), (0, 0))?;
    let t = median_time(iters, || {
        let mut pass = gpu.pass();
        let y = conv.record(&mut pass, &x, None, Activation::None, algo)?;
        pass.finish(&[&y]).map(|_| ())
    })?;
    tried.push((format!("conv2d 1x1 {algo:?}"), t));
    let (kernel, median_s) = tried
        .iter()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .cloned()
        .expect("three kernels were timed");
    Ok(Attainable {
        kernel,
        m,
        n,
        k,
        median_s,
        gflops: flop / median_s / 1e9,
        tried: tried
            .into_iter()
            .map(|(name, t)| (name, flop / t / 1e9))
            .collect(),
    })
}

#[derive(Serialize)]
struct ResnetRow {
    batch: usize,
    median_s: f64,
    gflops: f64,
    /// Fraction of the attainable matmul rate.
    of_attainable: f64,
    /// Bytes of weights read plus input uploaded and output read back per run.
    bytes: u64,
}

#[derive(Serialize)]
struct ResnetReport {
    model: &'static str,
    adapter: String,
    conv_kernel: String,
    gflop_per_stack: f64,
    attainable_gflops: f64,
    rows: Vec<ResnetRow>,
}

fn resnet18(args: ResnetArgs, gpu: &Gpu) -> Result<()> {
    let model = match &args.weights {
        Some(p) => ResNet18::load(p)?,
        None => ResNet18::random(18, 42),
    };
    let g = GpuResNet18::new(gpu, &model)?;
    let flop = 2.0 * model.macs(224, 224) as f64;
    let weight_bytes: u64 = model
        .named_tensors()
        .iter()
        .map(|(_, t)| t.len() as u64 * 4)
        .sum();
    let att = attainable(gpu, args.common.iters)?;
    let mut rows = Vec::new();
    for &batch in &args.batches {
        let x = Tensor::random(&[batch, model.in_channels, 224, 224], 7, 0.0, 1.0);
        let median_s = median_time(args.common.iters, || g.forward(gpu, &x).map(|_| ()))?;
        let gflops = flop * batch as f64 / median_s / 1e9;
        rows.push(ResnetRow {
            batch,
            median_s,
            gflops,
            of_attainable: gflops / att.gflops,
            bytes: weight_bytes + (x.len() as u64 + 30 * batch as u64) * 4,
        });
    }
    let report = ResnetReport {
        model: "resnet18",
        adapter: gpu.adapter_name(),
        conv_kernel: format!(
            "per layer: {:?} on rows of 32+, {:?} on narrower ones",
            ConvAlgo::for_layer(gpu, 64, 64),
            ConvAlgo::for_layer(gpu, 64, 8)
        ),
        gflop_per_stack: flop / 1e9,
        attainable_gflops: att.gflops,
        rows,
    };
    if args.common.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).expect("serialisable")
        );
        return Ok(());
    }
    println!("adapter: {}", report.adapter);
    println!("conv kernel: {}", report.conv_kernel);
    print_attainable(&att);
    println!(
        "resnet18 (2m = {}, 224x224): {:.3} GFLOP per stack",
        model.in_channels,
        report.gflop_per_stack
    );
    println!(
        "{:>6} {:>12} {:>10} {:>14} {:>12}",
        "batch", "median_s", "GFLOP/s", "of attainable", "stacks/s"
    );
    for r in &report.rows {
        println!(
            "{:>6} {:>12.4} {:>10.2} {:>13.0}% {:>12.1}",
            r.batch,
            r.median_s,
            r.gflops,
            100.0 * r.of_attainable,
            r.batch as f64 / r.median_s
        );
    }
    Ok(())
}

#[derive(Serialize)]
struct FlowRow {
    /// HEIGHTxWIDTH of the frames.
    size: String,
    /// HEIGHTxWIDTH the network ran at.
    run_size: String,
    median_s: f64,
    /// 2 FLOPs per multiply-add of the convolutions, deconvolutions and
    /// the correlation.
    gflop: f64,
    gflops: f64,
    /// The engine's peak device memory during a run, weights included.
    peak_bytes: u64,
}

#[derive(Serialize)]
struct FlowReport {
    model: &'static str,
    adapter: String,
    conv_kernel: String,
    parameters: usize,
    weight_bytes: u64,
    rows: Vec<FlowRow>,
}

fn flownet2css(args: FlowArgs, gpu: &Gpu) -> Result<()> {
    use crate::models::flownet2css::{macs, run_size, GpuFlowNet2Css};
    let model = match &args.weights {
        Some(p) => GpuFlowNet2Css::load(gpu, p)?,
        None => GpuFlowNet2Css::random(gpu, 42)?,
    };
    let mut rows = Vec::new();
    for size in &args.sizes {
        let (h64, w64) = run_size(size.h, size.w);
        let flop = 2.0 * macs(1, h64, w64)? as f64;
        let x = Tensor::random(&[1, 3, 2, size.h, size.w], 9, 0.0, 255.0);
        let mut peak = 0;
        let median_s = median_time(args.common.iters, || {
            let (_, mem) = model.forward_with_memory(gpu, &x)?;
            peak = peak.max(mem.peak_bytes);
            Ok(())
        })?;
        if args.profile {
            print_profile(model.forward_profiled(gpu, &x)?.1, x.shape(), flop);
        }
        rows.push(FlowRow {
            size: size.to_string(),
            run_size: format!("{h64}x{w64}"),
            median_s,
            gflop: flop / 1e9,
            gflops: flop / median_s / 1e9,
            peak_bytes: peak,
        });
    }
    let report = FlowReport {
        model: "flownet2css",
        adapter: gpu.adapter_name(),
        conv_kernel: format!(
            "{:?} on rows of 32+, {:?} on narrower ones, {:?} where cout < 32; deconv {:?}",
            ConvAlgo::for_layer(gpu, 64, 64),
            ConvAlgo::for_layer(gpu, 64, 8),
            ConvAlgo::for_layer(gpu, 2, 64),
            crate::ops::DeconvAlgo::for_adapter(gpu)
        ),
        parameters: model.parameters(),
        weight_bytes: model.weight_bytes(),
        rows,
    };
    if args.common.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).expect("serialisable")
        );
        return Ok(());
    }
    println!("adapter: {}", report.adapter);
    println!(
        "flownet2css: {} parameters, {:.1} MiB of weights on the device, conv kernel {}",
        report.parameters,
        report.weight_bytes as f64 / (1 << 20) as f64,
        report.conv_kernel
    );
    println!(
        "{:>10} {:>10} {:>10} {:>10} {:>10} {:>12}",
        "size", "run at", "median_s", "GFLOP", "GFLOP/s", "peak MiB"
    );
    for r in &report.rows {
        println!(
            "{:>10} {:>10} {:>10.3} {:>10.1} {:>10.2} {:>12.1}",
            r.size,
            r.run_size,
            r.median_s,
            r.gflop,
            r.gflops,
            r.peak_bytes as f64 / (1 << 20) as f64
        );
    }
    Ok(())
}

/// Per-layer wall times of one run, slowest first, to stderr.
fn print_profile(times: Vec<crate::engine::StepTime>, shape: &[usize], flop: f64) {
    let mut by_label: Vec<(String, f64, usize)> = Vec::new();
    for t in times {
        match by_label.iter_mut().find(|(l, _, _)| *l == t.label) {
            Some(e) => {
                e.1 += t.seconds;
                e.2 += 1;
            }
            None => by_label.push((t.label, t.seconds, 1)),
        }
    }
    let total: f64 = by_label.iter().map(|e| e.1).sum();
    by_label.sort_by(|a, b| b.1.total_cmp(&a.1));
    eprintln!(
        "profile of {shape:?} ({total:.3} s dispatch by dispatch, {:.2} GFLOP/s):",
        flop / total / 1e9
    );
    for (label, s, n) in by_label {
        eprintln!(
            "  {label:<28} {s:>9.4} s {:>5.1}% ({n} dispatches)",
            100.0 * s / total
        );
    }
}

pub fn print_attainable(att: &Attainable) {
    let tried: Vec<String> = att
        .tried
        .iter()
        .map(|(k, g)| format!("{k} {g:.1}"))
        .collect();
    println!(
        "attainable: {:.1} GFLOP/s ({}, {}x{}x{}; tried: {})",
        att.gflops,
        att.kernel,
        att.m,
        att.k,
        att.n,
        tried.join(", ")
    );
}

pub fn run(args: Args, global: &Global) -> Result<()> {
    let gpu = global.gpu()?;
    match args.target {
        Target::Resnet18(a) => resnet18(a, &gpu),
        Target::Flownet2css(a) => flownet2css(a, &gpu),
        Target::Annotate(a) => annotate(a, &gpu),
        Target::Pipeline(a) => super::bench_pipeline::run(a, &gpu),
        Target::Train(a) => super::bench_train::run(a, &gpu),
        Target::Matmul(c) => {
            let att = attainable(&gpu, c.iters)?;
            if c.json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&att).expect("serialisable")
                );
            } else {
                println!("adapter: {}", gpu.adapter_name());
                print_attainable(&att);
            }
            Ok(())
        }
    }
}

#[derive(Serialize)]
struct AnnotateReport {
    adapter: String,
    frame: String,
    input_size: u32,
    /// 2 FLOPs per multiply-add of the convolutions (Darknet's count).
    gflop_per_frame: f64,
    /// Letterbox, network, decoding, thresholds and NMS, per frame (median).
    detect_s: f64,
    /// The network's FLOPs over all of detection's time.
    detect_gflops: f64,
    /// DeepSORT (motion and IoU) per frame (median).
    track_s: f64,
    detections_per_frame: f64,
    fps: f64,
    conv_kernels: String,
}

fn annotate(args: AnnotateArgs, gpu: &Gpu) -> Result<()> {
    use crate::annotate::{Detection as TrackDet, Tracker, TrackerParams};
    use crate::detect::YoloV3Detector;
    use crate::models::darknet::Cfg;
    use crate::models::{GpuYoloV3, YoloV3};

    let tmp;
    let weights = match &args.weights {
        Some(p) => p.clone(),
        None => {
            tmp = TempFile(std::env::temp_dir().join(format!(
                "dtp-bench-yolov3-{}.safetensors",
                std::process::id()
            )));
            YoloV3::random(Cfg::yolov3(), 42).save(&tmp.0)?;
            tmp.0.clone()
        }
    };
    let mut det = YoloV3Detector::new(gpu, &weights, args.input_size)?;
    let flop = 2.0 * det.macs()? as f64;
    // A sequence of frames: detection then tracking, timed separately; one
    // more frame first compiles the pipelines.
    let frames: Vec<image::RgbImage> = (0..args.frames.max(1) + 1)
        .map(|i| {
            let t = Tensor::random(&[args.size.h * args.size.w * 3], 100 + i as u64, 0.0, 255.0);
            let px = t.data().iter().map(|v| *v as u8).collect();
            image::RgbImage::from_raw(args.size.w as u32, args.size.h as u32, px)
                .expect("sized buffer")
        })
        .collect();
    let mut tracker = Tracker::new(TrackerParams::default().at_fps(15.0))?;
    let (mut detect_t, mut track_t, mut count) = (Vec::new(), Vec::new(), 0usize);
    for (i, f) in frames.iter().enumerate() {
        let t = Instant::now();
        let dets = det.detect(f)?;
        let dt = t.elapsed().as_secs_f64();
        let boxes: Vec<TrackDet> = dets
            .iter()
            .map(|d| TrackDet::new([d.x as f64, d.y as f64, d.w as f64, d.h as f64], d.score))
            .collect();
        let t = Instant::now();
        tracker.step(&boxes)?;
        let tt = t.elapsed().as_secs_f64();
        if i > 0 {
            detect_t.push(dt);
            track_t.push(tt);
            count += dets.len();
        }
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    let (detect_s, track_s) = (median(detect_t.clone()), median(track_t.clone()));
    if args.profile {
        let s = args.input_size as usize;
        let model = GpuYoloV3::new(gpu, &YoloV3::load(Cfg::yolov3(), &weights)?)?;
        let x = Tensor::random(&[1, 3, s, s], 5, 0.0, 1.0);
        print_profile(model.forward_profiled(gpu, &x)?.1, x.shape(), flop);
    }
    let report = AnnotateReport {
        adapter: gpu.adapter_name(),
        frame: format!("{}x{}", args.size.w, args.size.h),
        input_size: args.input_size,
        gflop_per_frame: flop / 1e9,
        detect_s,
        detect_gflops: flop / detect_s / 1e9,
        track_s,
        detections_per_frame: count as f64 / detect_t.len() as f64,
        fps: 1.0 / (detect_s + track_s),
        // Every YOLOv3 convolution has 32 or more output channels.
        conv_kernels: format!(
            "{:?} on rows of 32+ pixels, {:?} on narrower ones",
            ConvAlgo::for_layer(gpu, 64, 64),
            ConvAlgo::for_layer(gpu, 64, 8),
        ),
    };
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).expect("serialisable")
        );
        return Ok(());
    }
    println!("adapter: {}", report.adapter);
    println!(
        "yolov3 at {0}x{0} letterboxed from {1}: {2:.1} GFLOP per frame, conv kernels {3}",
        report.input_size, report.frame, report.gflop_per_frame, report.conv_kernels
    );
    println!(
        "{:>10} {:>10} {:>10} {:>12} {:>8}",
        "detect_s", "GFLOP/s", "track_s", "dets/frame", "fps"
    );
    println!(
        "{:>10.3} {:>10.2} {:>10.5} {:>12.1} {:>8.3}",
        report.detect_s,
        report.detect_gflops,
        report.track_s,
        report.detections_per_frame,
        report.fps
    );
    Ok(())
}

/// A file removed when dropped.
struct TempFile(std::path::PathBuf);

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}
