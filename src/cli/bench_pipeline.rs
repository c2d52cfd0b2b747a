//! `dtp bench pipeline`: the main job's per-frame latency at 1280x720, stage
//! by stage and end to end, for a few pedestrian counts, with random weights
//! (speed does not depend on them).
//!
//! - Input: a synthetic clip (a moving texture) encoded with
//!   `data::video_writer::VideoWriter` (H.264, or MPEG-4 Part 2 without
//!   libx264) to a temporary MP4, so the decode stage is a real decode of a
//!   1280x720 stream through `data::video::VideoReader`.
//! - Stages, each its own submission waited for (so they are serialised:
//!   the device does not overlap one stage with the next, and each pays one
//!   submit-and-wait): decode (plus the resize to 1280x720, a copy at this
//!   size), flow (frames to the device and the flow method, the result left
//!   there), crop/stack (every pedestrian's crop into the ring, the batch of
//!   stacks), ResNet-18 (batch = pedestrians), head (the past centroids up,
//!   the CV-corrected head), read-back (the forecasts to the host). The
//!   stages use the ops `pipeline::Forecaster::step` records.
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

use super::bench::Common;
use crate::data::video::VideoReader;
use crate::data::video_writer::VideoWriter;
use crate::engine::{Gpu, GpuTensor};
use crate::error::{Error, Result};
use crate::flow::{Farneback, FarnebackParams};
use crate::models::flownet2css::{run_size, GpuFlowNet2Css};
use crate::models::{DtpInput, DtpModel, DtpTarget, GpuResNet18, ResNet18};
use crate::ops::crop::{crop_region, CropJob, FlowRing, CROP};
use crate::ops::cv_head::cv_head;
use crate::ops::Backend;
use crate::pipeline::run::{resize_bilinear, FlowEngine};
use crate::pipeline::source::{Decoder, Event, Picture, SourceOptions, StepFrame};
use crate::pipeline::timebase::{WORK_H, WORK_W};
use crate::pipeline::{Forecaster, ForecasterConfig};
use crate::trajectory::{BBox, CvParams, PAST};
use crate::Tensor;

#[derive(clap::Args, Debug)]
pub struct PipelineArgs {
    /// Pedestrian counts, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [1, 5, 20])]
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

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Frame `i` of the synthetic clip: a separable texture of a few waves per
/// channel moving 3 px right and 1 px down per frame, plus fixed-pattern
/// noise so the encoder has detail to keep.
pub fn synthetic_frame(w: u32, h: u32, i: u32) -> RgbImage {
    let (dx, dy) = (3.0 * i as f32, i as f32);
    let cols: Vec<[f32; 3]> = (0..w)
        .map(|x| {
            let x = x as f32 - dx;
            [0.031, 0.017, 0.052].map(|f| (x * f).sin())
        })
        .collect();
    let rows: Vec<[f32; 3]> = (0..h)
        .map(|y| {
            let y = y as f32 - dy;
            [0.023, 0.041, 0.013].map(|f| (y * f + 1.0).cos())
        })
        .collect();
    RgbImage::from_fn(w, h, |x, y| {
        let (c, r) = (cols[x as usize], rows[y as usize]);
        let noise = ((x.wrapping_mul(73_856_093) ^ y.wrapping_mul(19_349_663)) % 17) as f32;
        image::Rgb(std::array::from_fn(|k| {
            (120.0 + 90.0 * c[k] * r[k] + noise).clamp(0.0, 255.0) as u8
        }))
    })
}

/// `n` pedestrian-shaped boxes (0.4 wide per 1 high) on a grid over the
/// 1280x720 frame, walking right 1.5 px per step.
pub fn synthetic_boxes(n: usize, step: u64) -> Vec<(i64, BBox)> {
    let cols = ((n as f32 * 16.0 / 9.0).sqrt().ceil() as usize).max(1);
    let rows = n.div_ceil(cols);
    let (cw, ch) = (WORK_W as f32 / cols as f32, WORK_H as f32 / rows as f32);
    let bh = (0.8 * ch).min(300.0);
    let bw = (0.4 * bh).min(0.8 * cw);
    (0..n)
        .map(|i| {
            let cx = ((i % cols) as f32 + 0.5) * cw + 1.5 * step as f32 - 15.0;
            let cy = ((i / cols) as f32 + 0.5) * ch;
            let b = BBox::new(cx - bw / 2.0, cy - bh / 2.0, cx + bw / 2.0, cy + bh / 2.0);
            (i as i64 + 1, b)
        })
        .collect()
}

/// Timed runs of `f` (after `warm` untimed ones): at least `min` and at most
/// `max`, stopping once `budget_s` has been spent.
fn timed(
    warm: usize,
    min: usize,
    max: usize,
    budget_s: f64,
    mut f: impl FnMut() -> Result<()>,
) -> Result<Vec<f64>> {
    for _ in 0..warm {
        f()?;
    }
    let start = Instant::now();
    let mut times = Vec::new();
    while times.len() < max.max(min) {
        let t = Instant::now();
        f()?;
        times.push(t.elapsed().as_secs_f64());
        if times.len() >= min && start.elapsed().as_secs_f64() > budget_s {
            break;
        }
    }
    Ok(times)
}

struct StageTimes {
    crop_stack: f64,
    resnet18: f64,
    head: f64,
    readback: f64,
}

/// The stages after the flow for `n` pedestrians, each submitted and waited
/// for alone, from the device flow `flow`.
fn stages(
    gpu: &Gpu,
    model: &ResNet18,
    flow: &GpuTensor,
    n: usize,
    iters: usize,
) -> Result<StageTimes> {
    let net = GpuResNet18::new(gpu, model)?;
    let ring = FlowRing::new(gpu, n, M, CROP)?;
    let boxes = synthetic_boxes(n, 0);
    let jobs = |slot: usize| -> Vec<CropJob> {
        boxes
            .iter()
            .enumerate()
            .filter_map(|(row, (_, b))| {
                crop_region([b.x1, b.y1, b.x2, b.y2], WORK_W as usize, WORK_H as usize)
                    .map(|region| CropJob { row, slot, region })
            })
            .collect()
    };
    // Fill every slot, so the stacks read crops, not uninitialised memory.
    let mut pass = gpu.pass();
    for slot in 0..M {
        ring.record_crops(&mut pass, flow, &jobs(slot))?;
    }
    pass.submit()?;
    wait(gpu)?;
    let stacks: Vec<(usize, usize)> = (0..n).map(|row| (row, M - 1)).collect();
    let past: Vec<f32> = (0..n)
        .flat_map(|i| {
            (0..PAST as u64).flat_map(move |s| {
                let c = synthetic_boxes(n, s)[i].1.centroid();
                [c.x, c.y]
            })
        })
        .collect();
    let cv_steps = CvParams::default().steps();
    let mut times: [Vec<f64>; 4] = Default::default();
    let mut slot = 0;
    timed(0, 1, iters, SLOW_BUDGET_S, || {
        let mut t = Instant::now();
        let mut lap = |times: &mut [Vec<f64>; 4], i: usize| {
            times[i].push(t.elapsed().as_secs_f64());
            t = Instant::now();
        };
        let mut pass = gpu.pass();
        ring.record_crops(&mut pass, flow, &jobs(slot))?;
        slot = (slot + 1) % M;
        let batch = ring.record_stacks(&mut pass, &stacks, M)?;
        pass.submit()?;
        wait(gpu)?;
        lap(&mut times, 0);
        let mut pass = gpu.pass();
        let corrections = net.record(&mut pass, &batch)?;
        pass.submit()?;
        wait(gpu)?;
        lap(&mut times, 1);
        let mut pass = gpu.pass();
        let past = gpu.upload_slice(&[n, PAST, 2], &past)?;
        let out = cv_head(&mut pass, &past, &corrections, cv_steps)?;
        pass.submit()?;
        wait(gpu)?;
        lap(&mut times, 2);
        gpu.download(&out)?;
        lap(&mut times, 3);
        Ok(())
    })?;
    let [c, r, h, b] = times.map(median);
    Ok(StageTimes {
        crop_stack: c,
        resnet18: r,
        head: h,
        readback: b,
    })
}

/// Decode, flow and `Forecaster::step` per frame, after a history warm-up
/// on `warm_flow`; returns the frame times and the peak device memory.
fn end_to_end(
    gpu: &Gpu,
    engine: &FlowEngine,
    model: &ResNet18,
    clip: &Path,
    warm_flow: &GpuTensor,
    n: usize,
    iters: usize,
) -> Result<(Vec<f64>, u64)> {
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
    let times = timed(0, 1, iters, SLOW_BUDGET_S, || {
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
    Ok((times, gpu.memory().peak_bytes))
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
    let flow_times = timed(0, 1, iters, SLOW_BUDGET_S, || {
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
        eprintln!("bench pipeline: {n} pedestrians, end to end");
        let (e2e, peak) = end_to_end(gpu, &engine, &model, &clip, &flow, n, iters)?;
        eprintln!("bench pipeline: {n} pedestrians, stage by stage");
        let st = stages(gpu, &model, &flow, n, iters)?;
        let stages_s = decode_s + flow_s + st.crop_stack + st.resnet18 + st.head + st.readback;
        let end_to_end_runs = e2e.len();
        let end_to_end_s = median(e2e);
        rows.push(Row {
            pedestrians: n,
            decode_s,
            flow_s,
            crop_stack_s: st.crop_stack,
            resnet18_s: st.resnet18,
            head_s: st.head,
            readback_s: st.readback,
            stages_s,
            end_to_end_s,
            fps: 1.0 / end_to_end_s,
            flow_fraction: flow_s / stages_s,
            end_to_end_runs,
            peak_bytes: peak,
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
    if args.common.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).expect("serialisable")
        );
        return Ok(());
    }
    println!("adapter: {}", report.adapter);
    println!(
        "pipeline at {}: flow {} (runs at {}, median of {} runs), clip {}; stages submitted and waited for one by one, end to end without waits",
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
    Ok(())
}
