//! Dense optical flow. `farneback` is the built-in, weights-free method
//! (OpenCV's calcOpticalFlowFarneback in WGSL); FlowNet2-CSS (weights,
//! models/flownet2css.rs) is the learned one. `FlowBackend` is the `--flow`
//! choice the commands share. Files: `data::flo`.

pub mod egomotion;
pub mod farneback;

use std::path::{Path, PathBuf};
use std::str::FromStr;

use image::RgbImage;

use crate::engine::{Gpu, GpuTensor};
use crate::error::{Error, Result};
use crate::models::flownet2css::{GpuFlowNet2Css, MIN_SIDE};
use crate::ops::Backend;
use crate::tensor::Tensor;

pub use farneback::{farneback, gray_from_rgb, Farneback, FarnebackParams};

/// A dense flow field: per pixel (u, v), row-major, interleaved.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowField {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl FlowField {
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Result<FlowField> {
        if data.len() != width * height * 2 {
            return Err(Error::Invalid(format!(
                "a {width}x{height} flow field needs {} values, got {}",
                width * height * 2,
                data.len()
            )));
        }
        Ok(FlowField {
            width,
            height,
            data,
        })
    }

    pub fn zeros(width: usize, height: usize) -> FlowField {
        FlowField {
            width,
            height,
            data: vec![0.0; width * height * 2],
        }
    }

    /// (u, v) at pixel (x, y).
    pub fn at(&self, x: usize, y: usize) -> (f32, f32) {
        let i = (y * self.width + x) * 2;
        (self.data[i], self.data[i + 1])
    }

    /// As the `[2, H, W]` tensor (u plane, then v) of `data::flo`.
    pub fn to_planar(&self) -> Tensor {
        let n = self.width * self.height;
        let mut d = vec![0f32; 2 * n];
        for (i, uv) in self.data.chunks_exact(2).enumerate() {
            d[i] = uv[0];
            d[n + i] = uv[1];
        }
        Tensor::new(vec![2, self.height, self.width], d).expect("2*H*W values")
    }

    /// From a `[2, H, W]` tensor (what `data::flo::read_flo` returns).
    pub fn from_planar(t: &Tensor) -> Result<FlowField> {
        let [2, h, w] = *t.shape() else {
            return Err(Error::Invalid(format!(
                "a planar flow must be [2, H, W], got {:?}",
                t.shape()
            )));
        };
        let (u, v) = t.data().split_at(h * w);
        FlowField::new(w, h, u.iter().zip(v).flat_map(|(a, b)| [*a, *b]).collect())
    }
}

/// Which flow method a command uses: `farneback` (built in, no weights) or
/// `flownet2css:W` (the learned network and its weights).
#[derive(Clone, Debug, PartialEq)]
pub enum FlowBackend {
    Farneback,
    FlowNet2Css { weights: PathBuf },
}

impl FlowBackend {
    /// The weights file it reads, if any.
    pub fn weights(&self) -> Option<&Path> {
        match self {
            FlowBackend::Farneback => None,
            FlowBackend::FlowNet2Css { weights } => Some(weights),
        }
    }
}

impl FromStr for FlowBackend {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.split_once(':') {
            None if s.eq_ignore_ascii_case("farneback") => Ok(FlowBackend::Farneback),
            Some((m, w)) if m.eq_ignore_ascii_case("flownet2css") && !w.is_empty() => {
                Ok(FlowBackend::FlowNet2Css {
                    weights: PathBuf::from(w),
                })
            }
            Some((m, _)) if m.eq_ignore_ascii_case("flownet2css") => Err(Error::Invalid(
                "flownet2css needs its weights: --flow flownet2css:W".into(),
            )),
            _ => Err(Error::Invalid(format!(
                "unknown flow method `{s}`: expected farneback or flownet2css:W"
            ))),
        }
    }
}

impl std::fmt::Display for FlowBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FlowBackend::Farneback => write!(f, "farneback"),
            FlowBackend::FlowNet2Css { weights } => write!(f, "flownet2css:{}", weights.display()),
        }
    }
}

/// Flow between consecutive working frames, left on the device as `[2, H, W]`
/// for `Forecaster::step`: submitted, never read back.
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

    pub fn flow(&self, a: &RgbImage, b: &RgbImage) -> Result<GpuTensor> {
        let (w, h) = (a.width() as usize, a.height() as usize);
        match self {
            FlowEngine::Farneback(fb) => fb.compute_on_device(&gray_from_rgb(a), &gray_from_rgb(b)),
            FlowEngine::FlowNet2Css(net, gpu) => {
                let x = frame_pair(a, b, [Path::new("frame t-1"), Path::new("frame t")])?;
                net.forward_on_device(gpu, &x)?.view(&[2, h, w])
            }
        }
    }
}

/// Two frames as the network's `[1, 3, 2, H, W]` input; they must have one
/// size, at least 64 pixels each side.
pub fn frame_pair(
    a: &image::RgbImage,
    b: &image::RgbImage,
    names: [&std::path::Path; 2],
) -> Result<Tensor> {
    let (w, h) = a.dimensions();
    if b.dimensions() != (w, h) {
        return Err(Error::Invalid(format!(
            "the frames differ in size: {} is {w}x{h}, {} is {}x{}",
            names[0].display(),
            names[1].display(),
            b.width(),
            b.height()
        )));
    }
    for (img, name) in [a, b].iter().zip(names) {
        if (img.width() as usize) < MIN_SIDE || (img.height() as usize) < MIN_SIDE {
            return Err(Error::file(
                name,
                format!(
                    "the image is {}x{}; FlowNet2-CSS needs at least {MIN_SIDE}x{MIN_SIDE}",
                    img.width(),
                    img.height()
                ),
            ));
        }
    }
    let (w, h) = (w as usize, h as usize);
    let hw = w * h;
    let mut data = vec![0f32; 6 * hw];
    for (f, img) in [a, b].iter().enumerate() {
        for (i, px) in img.pixels().enumerate() {
            for c in 0..3 {
                data[(c * 2 + f) * hw + i] = px[c] as f32;
            }
        }
    }
    Tensor::new(vec![1, 3, 2, h, w], data)
}
