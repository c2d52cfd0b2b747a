//! The main job: a video and its pedestrian tracks to per-step forecasts.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::RgbImage;

use super::timebase::{TimeBase, WORK_H, WORK_W};
use super::{Forecast, Forecaster, ForecasterConfig};
use crate::data::video::VideoReader;
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::flow::{gray_from_rgb, Farneback, FarnebackParams, FlowBackend};
use crate::models::flownet2css::GpuFlowNet2Css;
use crate::models::ResNet18;
use crate::ops::Backend;
use crate::tensor::Tensor;
use crate::trajectory::BBox;

/// Boxes per source frame (0-based), in source pixels.
pub type FrameBoxes = BTreeMap<u64, Vec<(i64, BBox)>>;

/// Tracks from a MOTChallenge file (frames 1-based) or a JAAD XML file.
/// Returns the boxes and, for JAAD, the size they are in.
pub fn read_tracks(path: &Path) -> Result<(FrameBoxes, Option<(u32, u32)>)> {
    let mut out = FrameBoxes::new();
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("xml"))
    {
        let video = crate::data::jaad::read_jaad_file(path)?;
        for (i, t) in video.tracks.iter().enumerate() {
            for b in t.track.boxes.iter().filter(|b| !b.outside) {
                out.entry(b.frame as u64)
                    .or_default()
                    .push((i as i64 + 1, b.bbox));
            }
        }
        return Ok((out, Some((video.width, video.height))));
    }
    for r in crate::data::mot::read_mot(path)? {
        out.entry(r.frame as u64 - 1)
            .or_default()
            .push((r.id, BBox::from_xywh(r.x, r.y, r.w, r.h)));
    }
    Ok((out, None))
}

/// Bilinear resize with half-pixel centres (no antialiasing), as SPEC.md
/// resizes frames to 1280x720.
pub fn resize_bilinear(img: &RgbImage, w: u32, h: u32) -> RgbImage {
    if img.dimensions() == (w, h) {
        return img.clone();
    }
    let (sw, sh) = (img.width() as f32, img.height() as f32);
    let (fx, fy) = (sw / w as f32, sh / h as f32);
    let mut out = RgbImage::new(w, h);
    for y in 0..h {
        let sy = ((y as f32 + 0.5) * fy - 0.5).max(0.0);
        let y0 = (sy.floor() as u32).min(img.height() - 1);
        let y1 = (y0 + 1).min(img.height() - 1);
        let ly = sy - y0 as f32;
        for x in 0..w {
            let sx = ((x as f32 + 0.5) * fx - 0.5).max(0.0);
            let x0 = (sx.floor() as u32).min(img.width() - 1);
            let x1 = (x0 + 1).min(img.width() - 1);
            let lx = sx - x0 as f32;
            let mut px = [0u8; 3];
            for (c, v) in px.iter_mut().enumerate() {
                let p = |x: u32, y: u32| img.get_pixel(x, y)[c] as f32;
                let top = p(x0, y0) * (1.0 - lx) + p(x1, y0) * lx;
                let bottom = p(x0, y1) * (1.0 - lx) + p(x1, y1) * lx;
                *v = (top * (1.0 - ly) + bottom * ly).round().clamp(0.0, 255.0) as u8;
            }
            out.put_pixel(x, y, image::Rgb(px));
        }
    }
    out
}

/// Flow between consecutive working frames, as `[2, H, W]` on the host.
pub enum FlowEngine<'g> {
    // Both boxed: the network is some 26 KB of layer structs, Farneback's
    // buffer plan half a KB.
    Farneback(Box<Farneback<'g>>),
    FlowNet2Css(Box<GpuFlowNet2Css>, &'g Gpu),
}

impl<'g> FlowEngine<'g> {
    pub fn new(gpu: &'g Gpu, backend: &FlowBackend) -> Result<Self> {
        Ok(match backend {
            FlowBackend::Farneback => FlowEngine::Farneback(Box::new(Farneback::new(
                Backend::Gpu(gpu),
                FarnebackParams::default(),
            )?)),
            FlowBackend::FlowNet2Css { weights } => {
                FlowEngine::FlowNet2Css(Box::new(GpuFlowNet2Css::load(gpu, weights)?), gpu)
            }
        })
    }

    pub fn flow(&self, a: &RgbImage, b: &RgbImage) -> Result<Tensor> {
        let (w, h) = (a.width() as usize, a.height() as usize);
        match self {
            FlowEngine::Farneback(fb) => Ok(fb
                .compute(&gray_from_rgb(a), &gray_from_rgb(b))?
                .to_planar()),
            FlowEngine::FlowNet2Css(net, gpu) => {
                let x = crate::cli::flow::frame_pair(
                    a,
                    b,
                    [Path::new("frame t-1"), Path::new("frame t")],
                )?;
                net.forward(gpu, &x)?.reshape(&[2, h, w])
            }
        }
    }
}

pub struct RunOptions {
    pub video: PathBuf,
    pub tracks: PathBuf,
    pub flow: FlowBackend,
    pub dtp_weights: Option<PathBuf>,
    /// Stop after this many source frames.
    pub max_frames: Option<u64>,
    /// Draw each step's forecasts on its frame and save them here as PNGs.
    pub render: Option<PathBuf>,
}

pub struct RunSummary {
    pub steps: u64,
    pub forecasts: Vec<Forecast>,
    pub seconds: f64,
}

pub fn run(gpu: &Gpu, opts: &RunOptions) -> Result<RunSummary> {
    let start = std::time::Instant::now();
    let model = opts.dtp_weights.as_ref().map(ResNet18::load).transpose()?;
    let (tracks, track_size) = read_tracks(&opts.tracks)?;
    let mut reader = VideoReader::open(&opts.video)?;
    let info = reader.info().clone();
    let fps = info
        .frame_rate
        .ok_or_else(|| Error::file(&opts.video, "the video has no frame rate"))?;
    let tb = TimeBase::new(fps)
        .ok_or_else(|| Error::file(&opts.video, format!("unusable frame rate {fps}")))?;
    let (bw, bh) = track_size.unwrap_or((info.width, info.height));
    let (sx, sy) = (WORK_W as f64 / bw as f64, WORK_H as f64 / bh as f64);
    if let Some(&last) = tracks.keys().next_back() {
        if let Some(n) = info.frames {
            if last >= n {
                eprintln!(
                    "warning: {} has boxes up to frame {} but the video has {n} frames; the rest are ignored",
                    opts.tracks.display(),
                    last + 1
                );
            }
        }
    }
    let flow_engine = FlowEngine::new(gpu, &opts.flow)?;
    let mut fc = Forecaster::new(gpu, model.as_ref(), ForecasterConfig::default())?;
    if let Some(dir) = &opts.render {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let mut prev: Option<RgbImage> = None;
    let mut prev_frame: Option<u64> = None;
    let mut all = Vec::new();
    let mut steps = 0u64;
    while let Some(frame) = reader.next_frame()? {
        let f = frame.index as u64;
        if opts.max_frames.is_some_and(|m| f >= m) {
            break;
        }
        for step in tb.steps_of_frame(f) {
            let work = resize_bilinear(&frame.image, WORK_W, WORK_H);
            let flow = match &prev {
                // A source slower than 15 fps repeats frames: the flow between
                // a frame and itself is zero, no need to compute it.
                Some(_) if prev_frame == Some(f) => {
                    Some(gpu.upload(&Tensor::zeros(&[2, WORK_H as usize, WORK_W as usize]))?)
                }
                Some(p) => Some(gpu.upload(&flow_engine.flow(p, &work)?)?),
                None => None,
            };
            prev_frame = Some(f);
            let boxes: Vec<(i64, BBox)> = tracks
                .get(&f)
                .map(|v| v.iter().map(|(id, b)| (*id, b.scaled(sx, sy))).collect())
                .unwrap_or_default();
            let out = fc.step(step, flow.as_ref(), &boxes)?;
            if let Some(dir) = &opts.render {
                let mut img = frame.image.clone();
                let scale = glam::Vec2::new(
                    img.width() as f32 / WORK_W as f32,
                    img.height() as f32 / WORK_H as f32,
                );
                super::render::draw(&mut img, &out, scale);
                let p = dir.join(format!("step_{step:05}.png"));
                img.save(&p)
                    .map_err(|e| Error::file(&p, format!("cannot write: {e}")))?;
            }
            all.extend(out);
            prev = Some(work);
            steps += 1;
            eprint!(
                "\rstep {steps} (frame {}), {:.2} steps/s   ",
                f + 1,
                steps as f64 / start.elapsed().as_secs_f64()
            );
        }
    }
    eprintln!();
    Ok(RunSummary {
        steps,
        forecasts: all,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The forecasts CSV: one row per pedestrian per step.
pub fn forecasts_csv(forecasts: &[Forecast]) -> String {
    let mut s = String::from("step,id,x,y");
    for m in ["dtp", "cv", "ca"] {
        for k in 1..=15 {
            s.push_str(&format!(",{m}_x{k},{m}_y{k}"));
        }
    }
    s.push('\n');
    for f in forecasts {
        let now = f.past[f.past.len() - 1];
        s.push_str(&format!("{},{},{:.3},{:.3}", f.step, f.id, now.x, now.y));
        match &f.dtp {
            Some(p) => p
                .iter()
                .for_each(|q| s.push_str(&format!(",{:.3},{:.3}", q.x, q.y))),
            None => (0..15).for_each(|_| s.push_str(",,")),
        }
        for pts in [&f.cv, &f.ca] {
            pts.iter()
                .for_each(|q| s.push_str(&format!(",{:.3},{:.3}", q.x, q.y)));
        }
        s.push('\n');
    }
    s
}
