//! `dtp bench annotate`: machine annotation's frame rate, person detection
//! (YOLOv3 on letterboxed frames by default, `--detector` for Faster R-CNN
//! or HOG) plus DeepSORT tracking.

use std::time::Instant;

use serde::Serialize;

use super::attainable::{attainable, print_attainable};
use super::timing::{median, print_profile};
use super::{emit, FrameSize};
use crate::annotate::{Tracker, TrackerDetection, TrackerParams};
use crate::detect::{
    fasterrcnn_detector, Detector, DetectorSpec, FasterRcnnSettings, HogDetector, HogSettings,
    YoloV3Detector,
};
use crate::engine::Gpu;
use crate::error::Result;
use crate::models::darknet::Cfg;
use crate::models::{GpuYoloV3, YoloV3};
use crate::ops::KernelPolicy;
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
    /// `yolov3:W` (as --weights), `fasterrcnn:W` (torchvision's state dict;
    /// short side resized to --min-size) or `builtin` (HOG); YOLOv3 with
    /// --weights or random weights without it.
    #[arg(long, conflicts_with = "weights")]
    pub detector: Option<DetectorSpec>,
    /// Faster R-CNN: the resized frame's short side (torchvision's min_size).
    #[arg(long, default_value_t = 800, value_parser = crate::cli::bounded::range(32_usize, 4096_usize))]
    pub min_size: usize,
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
    detector: String,
    /// The network's input: YOLOv3's letterboxed side, Faster R-CNN's
    /// resized and padded frame (HxW).
    input_size: String,
    /// 2 FLOPs per multiply-add of the convolutions and linear layers (0 for
    /// HOG, whose work is not counted).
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
    /// The detector's stages, seconds (median over the frames), where it
    /// splits them.
    stages: Vec<(String, f64)>,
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
    let spec = match (&args.detector, &args.weights) {
        (Some(d), _) => d.clone(),
        (None, Some(p)) => DetectorSpec::YoloV3(p.clone()),
        (None, None) => {
            tmp = TempFile(std::env::temp_dir().join(format!(
                "dtp-bench-yolov3-{}.safetensors",
                std::process::id()
            )));
            YoloV3::random(Cfg::yolov3(), 42).save(&tmp.0)?;
            DetectorSpec::YoloV3(tmp.0.clone())
        }
    };
    let (h, w) = (args.size.h, args.size.w);
    let (mut det, flop, input_size): (Box<dyn Detector>, f64, String) = match &spec {
        DetectorSpec::YoloV3(weights) => {
            let d = YoloV3Detector::new(gpu, weights, args.input_size)?;
            let flop = 2.0 * d.macs()? as f64;
            let side = args.input_size;
            (Box::new(d), flop, format!("{side}x{side}"))
        }
        DetectorSpec::FasterRcnn(weights, _) => {
            let mut s = FasterRcnnSettings::default();
            s.transform.min_size = args.min_size;
            let model = crate::models::fasterrcnn::FasterRcnn::load(weights)?;
            // The RoI heads' share with the test-time 1000 proposals.
            let flop = 2.0 * model.macs(h, w, &s.transform, 1000) as f64;
            let [rh, rw] = s.transform.resized_size(h, w);
            let d = crate::models::fasterrcnn::transform::DIVISIBLE;
            let size = format!("{}x{}", rh.div_ceil(d) * d, rw.div_ceil(d) * d);
            drop(model);
            let det = fasterrcnn_detector(weights, s, crate::ops::Backend::Gpu(gpu))?;
            (det, flop, size)
        }
        DetectorSpec::Builtin => {
            let det = HogDetector::new(crate::ops::Backend::Gpu(gpu), HogSettings::default())?;
            (Box::new(det), 0.0, format!("{h}x{w} pyramid"))
        }
        DetectorSpec::File(p) => {
            return Err(crate::error::Error::Invalid(format!(
                "bench annotate: --detector file:{} replays detections; nothing to time",
                p.display()
            )))
        }
    };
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
    let mut stage_t: Vec<(&'static str, Vec<f64>)> = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let t = Instant::now();
        let dets = det.detect(f)?;
        let dt = t.elapsed().as_secs_f64();
        let boxes: Vec<TrackerDetection> = dets
            .iter()
            .map(|d| {
                TrackerDetection::new([d.x as f64, d.y as f64, d.w as f64, d.h as f64], d.score)
            })
            .collect();
        let t = Instant::now();
        tracker.step(&boxes)?;
        let tt = t.elapsed().as_secs_f64();
        if i > 0 {
            for (k, (name, t)) in det.stages().into_iter().enumerate() {
                if stage_t.len() <= k {
                    stage_t.push((name, Vec::new()));
                }
                stage_t[k].1.push(t);
            }
            detect_t.push(dt);
            track_t.push(tt);
            count += dets.len();
        }
    }
    let timed_frames = detect_t.len();
    let (detect_s, track_s) = (median(detect_t), median(track_t));
    if args.profile {
        let DetectorSpec::YoloV3(weights) = &spec else {
            return Err(crate::error::Error::Invalid(format!(
                "bench annotate --profile times YOLOv3's layers; the detector is {spec}"
            )));
        };
        let s = args.input_size as usize;
        let model = GpuYoloV3::new(gpu, &YoloV3::load(Cfg::yolov3(), weights)?)?;
        let x = Tensor::random(&[1, 3, s, s], 5, 0.0, 1.0);
        let yardstick = attainable(gpu, 3)?;
        print_attainable(&yardstick);
        let times = model.forward_profiled(gpu, &x)?.1;
        print_profile(times, x.shape(), flop, Some(yardstick.matmul_gflops));
    }
    let report = Report {
        adapter: gpu.adapter_name(),
        frame: format!("{}x{}", args.size.w, args.size.h),
        detector: match &spec {
            DetectorSpec::YoloV3(_) => "yolov3".into(),
            DetectorSpec::FasterRcnn(..) => "fasterrcnn".into(),
            _ => "hog".into(),
        },
        input_size,
        gflop_per_frame: flop / 1e9,
        detect_s,
        detect_gflops: flop / detect_s / 1e9,
        track_s,
        detections_per_frame: count as f64 / timed_frames as f64,
        fps: 1.0 / (detect_s + track_s),
        conv_kernels: KernelPolicy::for_gpu(gpu)?.summary(),
        stages: stage_t
            .into_iter()
            .map(|(name, t)| (name.to_string(), median(t)))
            .collect(),
    };
    emit(args.json, &report, |report| {
        println!("adapter: {}", report.adapter);
        println!(
            "{} at {} from {}: {:.1} GFLOP per frame, conv kernels {}",
            report.detector,
            report.input_size,
            report.frame,
            report.gflop_per_frame,
            report.conv_kernels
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
        for (name, t) in &report.stages {
            println!("  {name:<24} {t:>8.3} s");
        }
    })
}
