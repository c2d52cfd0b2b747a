//! `dtp detect --video V [--detector D] [--frames N] -o det.txt [--render DIR]`: pedestrian
//! detection on a video, written as MOTChallenge detections
//! (`frame,-1,x,y,w,h,score,-1,-1,-1`, frames 1-based).

use std::path::PathBuf;
use std::time::Instant;

use image::{Rgb, RgbImage};

use crate::cli::options::{BackendChoice, FasterRcnnResize};
use crate::cli::Global;
use crate::data::mot::{write_mot, MotRecord};
use crate::data::video::VideoReader;
use crate::detect::{
    fasterrcnn_detector, yolov3_detector, Detection, Detector, DetectorSpec, HogDetector,
    HogSettings,
};
use crate::error::{Error, Result};
use crate::ops::Backend;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Input video (anything FFmpeg decodes).
    #[arg(long)]
    pub video: PathBuf,
    /// Only the first N frames.
    #[arg(long, value_parser = crate::cli::bounded::range(1_usize, 100000000_usize))]
    pub frames: Option<usize>,
    /// Output detections, MOTChallenge format.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Also write each frame with its boxes drawn, as DIR/000001.png, ...
    #[arg(long)]
    pub render: Option<PathBuf>,
    /// `builtin` (also `hog`: HOG + linear SVM, OpenCV's default people
    /// detector, no weights), `yolov3:W.safetensors` or
    /// `fasterrcnn:W.safetensors`.
    #[arg(long, default_value = "builtin")]
    pub detector: DetectorSpec,
    /// `gpu` runs the WGSL kernels; `cpu` the plain-Rust reference.
    #[arg(long, value_enum, default_value = "gpu")]
    pub backend: BackendChoice,
    #[command(flatten)]
    pub resize: FasterRcnnResize,
    /// Faster R-CNN: the score a person needs (the paper's 0.6 without it).
    #[arg(long, value_parser = crate::cli::bounded::range(0.0_f32, 1.0_f32))]
    pub min_confidence: Option<f32>,
    /// HOG: SVM score a window needs to count as a hit.
    #[arg(long, default_value_t = 0.0, value_parser = crate::cli::bounded::range(-1000.0_f64, 1000.0_f64))]
    pub hit_threshold: f64,
    /// HOG: pyramid scale step.
    #[arg(long, default_value_t = 1.05, value_parser = crate::cli::bounded::range(1.01_f64, 4.0_f64))]
    pub scale: f64,
    /// HOG: keep groups of more than this many overlapping windows.
    #[arg(long, default_value_t = 2, value_parser = crate::cli::bounded::range(0_usize, 1000_usize))]
    pub group_threshold: usize,
}

/// Draw 2-pixel green boxes.
pub fn draw_detections(img: &mut RgbImage, dets: &[Detection]) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let green = Rgb([0u8, 255, 0]);
    let mut put = |x: i64, y: i64| {
        if x >= 0 && y >= 0 && x < w && y < h {
            img.put_pixel(x as u32, y as u32, green);
        }
    };
    for d in dets {
        let (x1, y1) = (d.x.round() as i64, d.y.round() as i64);
        let (x2, y2) = (
            (d.x + d.w).round() as i64 - 1,
            (d.y + d.h).round() as i64 - 1,
        );
        for t in 0..2 {
            for x in x1..=x2 {
                put(x, y1 + t);
                put(x, y2 - t);
            }
            for y in y1..=y2 {
                put(x1 + t, y);
                put(x2 - t, y);
            }
        }
    }
}

pub fn run(args: Args, global: &Global) -> Result<()> {
    let mut inputs = vec![("--video", args.video.as_path())];
    inputs.extend(args.detector.path().map(|p| ("--detector", p)));
    crate::data::atomic::check_outputs(&[("-o", &args.output)], &inputs)?;
    if let Some(dir) = &args.render {
        crate::data::atomic::check_folder_keeps_inputs("--render", dir, &is_frame_png, &inputs)?;
    }
    let params = HogSettings {
        hit_threshold: args.hit_threshold,
        scale: args.scale,
        group_threshold: args.group_threshold,
        ..HogSettings::default()
    };
    let gpu = match args.backend {
        BackendChoice::Gpu => Some(global.gpu()?),
        BackendChoice::Cpu => None,
    };
    let backend = gpu.as_ref().map_or(Backend::Cpu, Backend::Gpu);
    let mut detector = match &args.detector {
        DetectorSpec::Builtin => {
            refuse_given(&args, &["--min-size", "--max-size", "--min-confidence"])?;
            Box::new(HogDetector::new(backend, params)?) as Box<dyn Detector>
        }
        DetectorSpec::YoloV3(w) => {
            refuse_given(&args, &["--hit-threshold", "--scale", "--group-threshold"])?;
            refuse_given(&args, &["--min-size", "--max-size", "--min-confidence"])?;
            yolov3_detector(w, backend)?
        }
        DetectorSpec::FasterRcnn(w, _) => {
            refuse_given(&args, &["--hit-threshold", "--scale", "--group-threshold"])?;
            let s = args.resize.settings(args.min_confidence);
            fasterrcnn_detector(w, s, backend)?
        }
        DetectorSpec::File(p) => {
            return Err(Error::Invalid(format!(
                "--detector file:{} replays detections; dtp detect makes them (use \
                 builtin, yolov3:W or fasterrcnn:W)",
                p.display()
            )))
        }
    };
    // The frames replace an earlier render's only when the run succeeds.
    let render = args
        .render
        .as_deref()
        .map(|dir| crate::data::atomic::PngFolder::create(dir, is_frame_png))
        .transpose()?;
    let mut video = VideoReader::open(&args.video)?;
    let limit = args.frames.unwrap_or(usize::MAX);
    let mut records = Vec::new();
    let mut times = Vec::new();
    let mut count = 0usize;
    while times.len() < limit {
        let Some(frame) = video.next_frame()? else {
            break;
        };
        let t = Instant::now();
        let dets = detector.detect(&frame.image).map_err(|e| {
            Error::video(
                &args.video,
                Some(frame.index),
                format!("detection failed: {e}"),
            )
        })?;
        times.push(t.elapsed().as_secs_f64());
        count += dets.len();
        records.extend(dets.iter().map(|d| MotRecord {
            frame: frame.index as u32 + 1,
            id: -1,
            x: d.x,
            y: d.y,
            w: d.w,
            h: d.h,
            conf: d.score,
        }));
        if let Some(folder) = &render {
            let mut img = frame.image;
            draw_detections(&mut img, &dets);
            folder.save(&format!("{:06}.png", frame.index + 1), &img)?;
        }
    }
    if times.is_empty() {
        return Err(Error::video(&args.video, None, "the video has no frames"));
    }
    write_mot(&args.output, &records)?;
    if let Some(folder) = render {
        folder.commit()?;
    }
    let mean = times.iter().sum::<f64>() / times.len() as f64;
    // The first frame also compiles pipelines and allocates; report the rest
    // separately when there are any.
    let steady = if times.len() > 1 {
        times[1..].iter().sum::<f64>() / (times.len() - 1) as f64
    } else {
        mean
    };
    eprintln!(
        "{} frames, {count} detections, {:.1} ms/frame ({:.1} ms/frame after the first) on {}; wrote {}",
        times.len(),
        mean * 1e3,
        steady * 1e3,
        gpu.as_ref().map_or("the CPU reference".to_string(), |g| g.adapter_name()),
        args.output.display()
    );
    Ok(())
}

/// Refuse `options` given with values other than their defaults: they set
/// another detector than `--detector`'s.
fn refuse_given(args: &Args, options: &[&str]) -> Result<()> {
    let given: Vec<&str> = options
        .iter()
        .copied()
        .filter(|o| match *o {
            "--min-size" | "--max-size" => args.resize.changed().contains(o),
            "--min-confidence" => args.min_confidence.is_some(),
            "--hit-threshold" => args.hit_threshold != 0.0,
            "--scale" => args.scale != 1.05,
            "--group-threshold" => args.group_threshold != 2,
            _ => false,
        })
        .collect();
    if given.is_empty() {
        return Ok(());
    }
    Err(Error::Invalid(format!(
        "{} {} not apply to --detector {}",
        given.join(", "),
        if given.len() == 1 { "does" } else { "do" },
        args.detector
    )))
}

/// `NNNNNN.png`: the files `--render` writes (1-based frame numbers).
fn is_frame_png(name: &str) -> bool {
    name.strip_suffix(".png")
        .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
}
