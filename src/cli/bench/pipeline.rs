//! `dtp bench pipeline`: the main job's per-frame latency at 1280x720, stage
//! by stage and end to end, for a few pedestrian counts, with random weights
//! (speed does not depend on them).
//!
//! - Input: a synthetic clip (a moving texture) encoded with
//!   `data::video_writer::VideoWriter` (H.264, or MPEG-4 Part 2 without
//!   libx264) to a temporary MP4, so the decode stage is a real decode of a
//!   1280x720 stream through `data::video::VideoReader`.
//! - Stages: decode (plus the resize to 1280x720, a copy at this size) and
//!   flow (frames to the device and the flow method, the result left
//!   there), each submitted and waited for alone; then `Forecaster::step`
//!   itself, profiled (`Forecaster::set_profile`): every dispatch its own
//!   submission, waited for, summed by stage (crop/stack: every
//!   pedestrian's crop into the ring and the batch of stacks; ResNet-18,
//!   batch = pedestrians; head: the CV-corrected head; read-back: the
//!   forecasts to the host). Serialised so: the device does not overlap one
//!   stage with the next, and each dispatch pays one submit-and-wait.
//! - End to end: the pipeline's decode thread (`pipeline::source`, which
//!   decodes ahead while the device works), `FlowEngine::flow` and
//!   `Forecaster::step` itself, frame after frame with no waits between
//!   stages (the step's read-back is the only wait), every pedestrian with a full 9-flow history so the
//!   ResNet-18 runs at batch = pedestrians. Peak device memory is the
//!   engine's over this part, weights and workspaces included.
//! - Warm-up, only to compile pipelines, never a full-size run: the flow
//!   method once at 120x200 (FlowNet2-CSS takes minutes per 1280x720 pair
//!   on lavapipe, an untimed full-size run would double that), the
//!   ResNet-18 and head once on one 32x32 stack. The first end-to-end frame
//!   is the first step with full histories, so no ResNet-18 run at full
//!   batch goes untimed either. Each measurement makes `--iters` runs,
//!   fewer (at least one) once 30 s have been spent on it; the medians are
//!   reported. Buffers of a new size are allocated inside the first run.

use std::path::Path;
use std::time::Instant;

use image::RgbImage;
use serde::Serialize;

use super::timing::{median, timed, Runs};
use super::{emit, Common};
use crate::data::timebase::{WORK_H, WORK_W};
use crate::data::video::VideoReader;
use crate::data::video_writer::VideoWriter;
use crate::engine::{Gpu, GpuTensor};
use crate::error::{Error, Result};
use crate::flow::{Farneback, FarnebackParams, FlowEngine};
use crate::models::flownet2css::{run_size, GpuFlowNet2Css};
use crate::models::{DtpInput, DtpModel, DtpTarget, GpuResNet18, ResNet18};
use crate::ops::image::crop::CROP;
use crate::ops::nn::cv_head::cv_head;
use crate::ops::Backend;
use crate::pipeline::source::{resize_bilinear, Decoder, Event, Picture, SourceOptions, StepFrame};
use crate::pipeline::synthetic::{synthetic_boxes, synthetic_frame};
use crate::pipeline::{Forecaster, ForecasterConfig};
use crate::trajectory::{CvParams, PAST};
use crate::Tensor;

#[derive(clap::Args, Debug)]
pub struct PipelineArgs {
    /// Pedestrian counts, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [1, 5, 20],
          value_parser = crate::cli::bounded::range(1_usize, 1000_usize))]
    pub pedestrians: Vec<usize>,
    /// Flow method (FlowNet2-CSS with random weights).
    #[arg(long, value_enum, default_value_t = BenchFlow::Flownet2css)]
    pub flow: BenchFlow,
    #[command(flatten)]
    pub common: Common,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum BenchFlow {
    Flownet2css,
    Farneback,
}

/// Flows per stack, as the DTP ResNet-18 takes them.
const M: usize = 9;
/// Seconds after which the flow and end-to-end measurements stop.
const SLOW_BUDGET_S: f64 = 30.0;

#[derive(Serialize)]
struct Row {
    pedestrians: usize,
    decode_s: f64,
    flow_s: f64,
    crop_stack_s: f64,
    resnet18_s: f64,
    head_s: f64,
    readback_s: f64,
    /// Sum of the stage medians.
    stages_s: f64,
    /// Median frame time without waits between stages.
    end_to_end_s: f64,
    fps: f64,
    /// flow_s / stages_s.
    flow_fraction: f64,
    /// End-to-end runs behind the median.
    end_to_end_runs: usize,
    peak_bytes: u64,
}

#[derive(Serialize)]
struct Report {
    bench: &'static str,
    adapter: String,
    flow: String,
    frame: String,
    /// The size the flow method runs at (FlowNet2-CSS: multiples of 64).
    flow_run_size: String,
    clip_codec: String,
    /// Flow runs behind flow_s.
    flow_runs: usize,
    rows: Vec<Row>,
}

/// Wait for all submitted work, surfacing device errors.
fn wait(gpu: &Gpu) -> Result<()> {
    gpu.device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))?;
    gpu.check_errors()
}

/// The flow and the step's stages: a few runs, fewer once 30 s are spent.
fn slow_runs(iters: usize) -> Runs {
    Runs {
        warm: 0,
        min: 1,
        max: iters,
        budget_s: SLOW_BUDGET_S,
    }
}

/// What one pedestrian count measured.
struct Measured {
    /// End-to-end frame times.
    frames: Vec<f64>,
    /// The engine's peak device memory end to end.
    peak_bytes: u64,
    /// Median seconds of each of `forecaster::STAGES` in the profiled steps.
    stages: [f64; 4],
}

/// Decode, flow and `Forecaster::step` per frame, after a history warm-up
/// on `warm_flow`; then the same forecaster's steps profiled stage by stage
/// on `warm_flow`.
fn measure(
    gpu: &Gpu,
    engine: &FlowEngine,
    model: &ResNet18,
    clip: &Path,
    warm_flow: &GpuTensor,
    n: usize,
    iters: usize,
) -> Result<Measured> {
    let dtp = DtpModel {
        net: model.clone(),
        input: DtpInput::Flow(M),
        target: DtpTarget::Correction,
        input_size: CROP,
    };
    let mut fc = Forecaster::new(
        gpu,
        Some(&dtp),
        ForecasterConfig {
            initial_rows: n,
            ..Default::default()
        },
    )?;
    gpu.reset_peak();
    // Steps 0..M: 9 centroids and 8 flows each, so the first timed step is
    // the first with full histories (no untimed ResNet-18 run here).
    for step in 0..M as u64 {
        let flow = (step > 0).then_some(warm_flow);
        fc.step(step, flow, &synthetic_boxes(n, step))?;
    }
    // The pipeline's decode thread: 15 fps (every frame of this clip is a
    // step), resized to 1280x720, decoding ahead while the device works.
    let mut decoder = Decoder::spawn(SourceOptions::new(clip))?;
    let mut next_work = || -> Result<RgbImage> {
        while let Some(event) = decoder.next_event()? {
            if let Event::Step(StepFrame {
                picture: Picture::New {
                    work: Some(work), ..
                },
                ..
            }) = event
            {
                return Ok(work);
            }
        }
        Err(Error::file(clip, "the synthetic clip ended early"))
    };
    let mut prev = next_work()?;
    let mut step = M as u64;
    let frames = timed(slow_runs(iters), || {
        let work = next_work()?;
        let flow = engine.flow(&prev, &work)?;
        let out = fc.step(step, Some(&flow), &synthetic_boxes(n, step))?;
        let dtp = out.iter().filter(|f| f.dtp.is_some()).count();
        if dtp != n {
            return Err(Error::Invalid(format!(
                "bench: step {step} forecast DTP for {dtp} of {n} pedestrians"
            )));
        }
        prev = work;
        step += 1;
        Ok(())
    })?;
    let peak_bytes = gpu.memory().peak_bytes;
    fc.set_profile(true);
    let mut stages: [Vec<f64>; 4] = Default::default();
    timed(slow_runs(iters), || {
        fc.step(step, Some(warm_flow), &synthetic_boxes(n, step))?;
        step += 1;
        for (times, (_, s)) in stages.iter_mut().zip(fc.last_profile()) {
            times.push(*s);
        }
        Ok(())
    })?;
    if stages[0].is_empty() {
        return Err(Error::Invalid(format!(
            "bench: the profiled steps ran no ResNet-18 for {n} pedestrians"
        )));
    }
    Ok(Measured {
        frames,
        peak_bytes,
        stages: stages.map(median),
    })
}

pub fn run(args: PipelineArgs, gpu: &Gpu) -> Result<()> {
    if args.pedestrians.is_empty() || args.pedestrians.contains(&0) {
        return Err(Error::Invalid(
            "--pedestrians needs counts of at least 1, e.g. 1,5,20".into(),
        ));
    }
    let iters = args.common.iters.max(1);
    let (w, h) = (WORK_W, WORK_H);
    let (engine, flow_name, run_at) = match args.flow {
        BenchFlow::Flownet2css => {
            let (h64, w64) = run_size(h as usize, w as usize);
            (
                FlowEngine::FlowNet2Css(Box::new(GpuFlowNet2Css::random(gpu, 42)?), gpu),
                "flownet2css (random weights)",
                format!("{w64}x{h64}"),
            )
        }
        BenchFlow::Farneback => (
            FlowEngine::Farneback(Box::new(Farneback::new(
                Backend::Gpu(gpu),
                FarnebackParams::default(),
            )?)),
            "farneback (OpenCV defaults)",
            format!("{w}x{h}"),
        ),
    };
    let model = ResNet18::random(2 * M, 42);
    // Compile the ResNet-18 and head pipelines on one small stack.
    {
        let net = GpuResNet18::new(gpu, &model)?;
        let x = gpu.upload(&Tensor::random(&[1, 2 * M, 32, 32], 1, 0.0, 1.0))?;
        let mut pass = gpu.pass();
        let c = net.record(&mut pass, &x)?;
        let past = gpu.upload_slice(&[1, PAST, 2], &[0.0; 2 * PAST])?;
        let out = cv_head(&mut pass, &past, &c, CvParams::default().steps())?;
        pass.finish(&[&out])?;
    }

    // The clip: enough frames for every end-to-end run of every count.
    let frames = iters + 2;
    let dir = std::env::temp_dir().join(format!("dtp-bench-pipeline-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let clip = dir.join("clip.mp4");
    eprintln!("bench pipeline: encoding a {w}x{h} clip of {frames} frames");
    let mut writer = VideoWriter::create(&clip, w, h, 15)?;
    for i in 0..frames as u32 {
        writer.write(&synthetic_frame(w, h, i))?;
    }
    let codec = writer.encoder().to_string();
    writer.finish()?;

    // Decode: every frame of the clip, each timed with its resize.
    let mut reader = VideoReader::open(&clip)?;
    let mut decoded = Vec::new();
    let mut decode_times = Vec::new();
    loop {
        let t = Instant::now();
        let Some(f) = reader.next_frame()? else { break };
        decoded.push(resize_bilinear(&f.image, w, h));
        decode_times.push(t.elapsed().as_secs_f64());
    }
    if decoded.len() != frames {
        return Err(Error::file(
            &clip,
            format!("decoded {} of the {frames} frames written", decoded.len()),
        ));
    }
    let decode_s = median(decode_times);

    // Flow: warm up at a small size, then the pair of the first two frames.
    eprintln!("bench pipeline: {flow_name}, warm-up at 120x200");
    let (a, b) = (synthetic_frame(200, 120, 0), synthetic_frame(200, 120, 1));
    engine.flow(&a, &b)?;
    wait(gpu)?;
    let mut flow = None;
    let mut runs = 0;
    let flow_times = timed(slow_runs(iters), || {
        runs += 1;
        eprintln!("bench pipeline: flow at {w}x{h}, run {runs}");
        let f = engine.flow(&decoded[0], &decoded[1])?;
        wait(gpu)?;
        flow = Some(f);
        Ok(())
    })?;
    let flow_runs = flow_times.len();
    let flow_s = median(flow_times);
    let flow = flow.expect("at least one run");
    drop(decoded);

    let mut rows = Vec::new();
    for &n in &args.pedestrians {
        eprintln!("bench pipeline: {n} pedestrians, end to end, then stage by stage");
        let m = measure(gpu, &engine, &model, &clip, &flow, n, iters)?;
        let [crop_stack_s, resnet18_s, head_s, readback_s] = m.stages;
        let stages_s = decode_s + flow_s + crop_stack_s + resnet18_s + head_s + readback_s;
        let end_to_end_runs = m.frames.len();
        let end_to_end_s = median(m.frames);
        rows.push(Row {
            pedestrians: n,
            decode_s,
            flow_s,
            crop_stack_s,
            resnet18_s,
            head_s,
            readback_s,
            stages_s,
            end_to_end_s,
            fps: 1.0 / end_to_end_s,
            flow_fraction: flow_s / stages_s,
            end_to_end_runs,
            peak_bytes: m.peak_bytes,
        });
    }
    std::fs::remove_dir_all(&dir).ok();

    let report = Report {
        bench: "pipeline",
        adapter: gpu.adapter_name(),
        flow: flow_name.into(),
        frame: format!("{w}x{h}"),
        flow_run_size: run_at,
        clip_codec: codec,
        flow_runs,
        rows,
    };
    emit(args.common.json, &report, |report| {
        println!("adapter: {}", report.adapter);
        println!(
        "pipeline at {}: flow {} (runs at {}, median of {} runs), clip {}; stages submitted and waited for one by one (the step dispatch by dispatch), end to end without waits",
        report.frame, report.flow, report.flow_run_size, report.flow_runs, report.clip_codec
    );
        println!(
            "{:>5} {:>9} {:>10} {:>10} {:>10} {:>8} {:>9} {:>10} {:>10} {:>7} {:>6} {:>9}",
            "peds",
            "decode ms",
            "flow ms",
            "crop ms",
            "resnet ms",
            "head ms",
            "read ms",
            "sum ms",
            "e2e ms",
            "fps",
            "flow%",
            "peak MiB"
        );
        for r in &report.rows {
            println!(
            "{:>5} {:>9.1} {:>10.1} {:>10.1} {:>10.1} {:>8.2} {:>9.2} {:>10.1} {:>10.1} {:>7.3} {:>5.1}% {:>9.1}",
            r.pedestrians,
            1e3 * r.decode_s,
            1e3 * r.flow_s,
            1e3 * r.crop_stack_s,
            1e3 * r.resnet18_s,
            1e3 * r.head_s,
            1e3 * r.readback_s,
            1e3 * r.stages_s,
            1e3 * r.end_to_end_s,
            r.fps,
            100.0 * r.flow_fraction,
            r.peak_bytes as f64 / (1 << 20) as f64
        );
        }
    })
}
