//! `dtp bench annotate`: machine annotation's frame rate, YOLOv3 person
//! detection on letterboxed frames plus DeepSORT tracking.

use std::time::Instant;

use serde::Serialize;

use super::attainable::{attainable, print_attainable};
use super::timing::{median, print_profile};
use super::{emit, FrameSize};
use crate::annotate::{Detection as TrackDet, Tracker, TrackerParams};
use crate::detect::YoloV3Detector;
use crate::engine::Gpu;
use crate::error::Result;
use crate::models::darknet::Cfg;
use crate::models::{GpuYoloV3, YoloV3};
use crate::Tensor;

#[derive(clap::Args, Debug)]
pub struct AnnotateArgs {
    /// Frame size, HEIGHTxWIDTH.
    #[arg(long, default_value = "720x1280")]
    pub size: FrameSize,
    /// Side of the letterboxed network input (416 or 608).
    #[arg(long, default_value_t = 416, value_parser = crate::cli::bounded::range(32_u32, 1024_u32))]
    pub input_size: u32,
    /// YOLOv3 weights as safetensors; random weights (written to a temporary
    /// file) without it.
    #[arg(long)]
    pub weights: Option<std::path::PathBuf>,
    /// Frames detected and tracked (a sequence, after one warm-up frame).
    #[arg(long, default_value_t = 2, value_parser = crate::cli::bounded::range(1_usize, 10000_usize))]
    pub frames: usize,
    /// Also time every layer of the network on its own (one submission each).
    #[arg(long)]
    pub profile: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Report {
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

/// A file removed when dropped.
struct TempFile(std::path::PathBuf);

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

pub fn run(args: AnnotateArgs, gpu: &Gpu) -> Result<()> {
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
    // A sequence of frames: detection then tracking, timed separately (two
    // times per frame, so not through `timing::timed`); one more frame
    // first compiles the pipelines.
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
    let timed_frames = detect_t.len();
    let (detect_s, track_s) = (median(detect_t), median(track_t));
    if args.profile {
        let s = args.input_size as usize;
        let model = GpuYoloV3::new(gpu, &YoloV3::load(Cfg::yolov3(), &weights)?)?;
        let x = Tensor::random(&[1, 3, s, s], 5, 0.0, 1.0);
        let yardstick = attainable(gpu, 3)?;
        print_attainable(&yardstick);
        let times = model.forward_profiled(gpu, &x)?.1;
        print_profile(times, x.shape(), flop, Some(yardstick.gflops));
    }
    let report = Report {
        adapter: gpu.adapter_name(),
        frame: format!("{}x{}", args.size.w, args.size.h),
        input_size: args.input_size,
        gflop_per_frame: flop / 1e9,
        detect_s,
        detect_gflops: flop / detect_s / 1e9,
        track_s,
        detections_per_frame: count as f64 / timed_frames as f64,
        fps: 1.0 / (detect_s + track_s),
        conv_kernels: gpu.kernels.summary(),
    };
    emit(args.json, &report, |report| {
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
    })
}
