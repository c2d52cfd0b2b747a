//! Farneback's dense optical flow (two-frame motion estimation by polynomial
//! expansion), step for step as OpenCV's `calcOpticalFlowFarneback` with
//! flags 0: for each pyramid level, coarsest first, both frames are blurred
//! at full resolution with a Gaussian of sigma `(1/scale - 1)/2`, resized
//! bilinearly to the level, expanded into local quadratic polynomials; the
//! flow from the coarser level (upsampled, times 1/pyr_scale, zero at the
//! top) is refined by `iterations` rounds of box-window averaging of the
//! normal equations and a 2x2 solve per pixel.
//!
//! On the GPU a whole pair is one submission with one read-back, or none
//! when the flow stays on the device for the crops (`compute_on_device`).

use std::sync::Mutex;

use image::{GrayImage, RgbImage};

use super::FlowField;
use crate::engine::{Gpu, GpuTensor, Pass};
use crate::error::{Error, Result};
use crate::ops::image::farneback as k;
use crate::ops::Backend;
use crate::tensor::Tensor;

/// The parameters of `cv::calcOpticalFlowFarneback`, with its common
/// defaults (0.5, 3, 15, 3, 5, 1.2).
#[derive(Clone, Debug, PartialEq)]
pub struct FarnebackParams {
    /// Scale between pyramid levels, below 1.
    pub pyr_scale: f64,
    /// Pyramid levels above the original (OpenCV's `levels`; fewer when a
    /// level would be under 32 pixels).
    pub levels: usize,
    /// Side of the averaging window.
    pub winsize: usize,
    /// Refinement rounds per level.
    pub iterations: usize,
    /// Half-size of the polynomial expansion neighbourhood.
    pub poly_n: usize,
    /// Gaussian sigma of the polynomial expansion.
    pub poly_sigma: f64,
}

impl Default for FarnebackParams {
    fn default() -> Self {
        FarnebackParams {
            pyr_scale: 0.5,
            levels: 3,
            winsize: 15,
            iterations: 3,
            poly_n: 5,
            poly_sigma: 1.2,
        }
    }
}

impl FarnebackParams {
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Invalid(format!("farneback: {m}")));
        if !(self.pyr_scale > 0.0 && self.pyr_scale < 1.0) {
            return bad(format!(
                "pyr_scale must be in (0, 1), got {}",
                self.pyr_scale
            ));
        }
        if self.winsize == 0 || self.winsize > 255 {
            return bad(format!("winsize must be 1..=255, got {}", self.winsize));
        }
        if self.iterations == 0 {
            return bad("iterations must be at least 1".into());
        }
        if self.poly_n == 0 || self.poly_n > 15 {
            return bad(format!("poly_n must be 1..=15, got {}", self.poly_n));
        }
        if !(self.poly_sigma >= 0.0 && self.poly_sigma.is_finite()) {
            return bad(format!(
                "poly_sigma must be non-negative, got {}",
                self.poly_sigma
            ));
        }
        if self.levels > 32 {
            return bad(format!("levels must be at most 32, got {}", self.levels));
        }
        Ok(())
    }
}

/// One pyramid level of the flow computation.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowLevel {
    pub scale: f64,
    pub width: usize,
    pub height: usize,
    /// Gaussian pre-blur taps (applied at full resolution).
    pub taps: Vec<f32>,
}

/// The levels OpenCV uses, coarsest first.
pub fn flow_levels(width: usize, height: usize, p: &FarnebackParams) -> Vec<FlowLevel> {
    const MIN_SIZE: f64 = 32.0;
    let mut levels = 0;
    let mut scale = 1.0f64;
    while levels < p.levels {
        scale *= p.pyr_scale;
        if (width as f64) * scale < MIN_SIZE || (height as f64) * scale < MIN_SIZE {
            break;
        }
        levels += 1;
    }
    (0..=levels)
        .rev()
        .map(|l| {
            let scale = (0..l).fold(1.0f64, |s, _| s * p.pyr_scale);
            let sigma = (1.0 / scale - 1.0) * 0.5;
            let smooth = ((sigma * 5.0).round_ties_even() as usize | 1).max(3);
            FlowLevel {
                scale,
                width: (width as f64 * scale).round_ties_even() as usize,
                height: (height as f64 * scale).round_ties_even() as usize,
                taps: k::gaussian_kernel(smooth, sigma),
            }
        })
        .collect()
}

/// `cv::cvtColor(BGR2GRAY)` on 8-bit pixels, OpenCV 4's 15-bit fixed point:
/// `(3735 B + 19235 G + 9798 R + 2^14) >> 15`, so both sides of a comparison
/// see the same grey levels (the weights sum to 2^15: grey stays grey).
pub fn gray_from_rgb(img: &RgbImage) -> GrayImage {
    let data = img
        .as_raw()
        .chunks_exact(3)
        .map(|p| {
            ((p[0] as u32 * 9798 + p[1] as u32 * 19235 + p[2] as u32 * 3735 + (1 << 14)) >> 15)
                as u8
        })
        .collect();
    GrayImage::from_raw(img.width(), img.height(), data).expect("w*h values")
}

fn gray_tensor(img: &GrayImage) -> Tensor {
    let (w, h) = img.dimensions();
    Tensor::new(
        vec![h as usize, w as usize],
        img.as_raw().iter().map(|&v| v as f32).collect(),
    )
    .expect("w*h values")
}

/// Device buffers for one frame size.
struct Plan {
    width: usize,
    height: usize,
    frames: [GpuTensor; 2],
    tmp: GpuTensor,
    blurred: GpuTensor,
    basis: GpuTensor,
    levels: Vec<PlanLevel>,
}

struct PlanLevel {
    taps: GpuTensor,
    /// Full resolution to this level, when they differ: the resize table,
    /// the row-pass scratch, the level image.
    down: Option<(GpuTensor, GpuTensor, GpuTensor)>,
    /// The coarser level's flow to this level's size.
    up: Option<GpuTensor>,
    rows: GpuTensor,
    r: [GpuTensor; 2],
    m: GpuTensor,
    vsum: GpuTensor,
    flow: GpuTensor,
    zeros: Vec<f32>,
}

/// A Farneback flow estimator; on the GPU it keeps its buffers for the last
/// frame size, so a video pays for allocation once.
pub struct Farneback<'g> {
    backend: Backend<'g>,
    params: FarnebackParams,
    basis: k::PolyBasis,
    plan: Mutex<Option<Plan>>,
}

/// The size of a frame pair, or why it cannot be used.
fn check_pair(a: &GrayImage, b: &GrayImage) -> Result<(usize, usize)> {
    if a.dimensions() != b.dimensions() {
        return Err(Error::Invalid(format!(
            "farneback: frames differ in size ({}x{} and {}x{})",
            a.width(),
            a.height(),
            b.width(),
            b.height()
        )));
    }
    let (w, h) = (a.width() as usize, a.height() as usize);
    if w < 2 || h < 2 {
        return Err(Error::Invalid(format!(
            "farneback: a {w}x{h} frame is too small"
        )));
    }
    Ok((w, h))
}

/// Flow from `a` to `b` (OpenCV's `calcOpticalFlowFarneback(a, b)`).
pub fn farneback(
    backend: Backend,
    a: &GrayImage,
    b: &GrayImage,
    params: &FarnebackParams,
) -> Result<FlowField> {
    Farneback::new(backend, params.clone())?.compute(a, b)
}

impl<'g> Farneback<'g> {
    pub fn new(backend: Backend<'g>, params: FarnebackParams) -> Result<Self> {
        params.validate()?;
        let basis = k::PolyBasis::new(params.poly_n, params.poly_sigma)?;
        Ok(Farneback {
            backend,
            params,
            basis,
            plan: Mutex::new(None),
        })
    }

    pub fn params(&self) -> &FarnebackParams {
        &self.params
    }

    pub fn compute(&self, a: &GrayImage, b: &GrayImage) -> Result<FlowField> {
        let (w, h) = check_pair(a, b)?;
        let levels = flow_levels(w, h, &self.params);
        match self.backend {
            Backend::Cpu => self.compute_cpu(a, b, &levels),
            Backend::Gpu(gpu) => self.record_gpu(gpu, a, b, &levels, |pass, flow| {
                let flow = pass.finish(&[flow])?.remove(0);
                FlowField::new(w, h, flow.into_data())
            }),
        }
    }

    /// The flow from `a` to `b` left on the device as planar `[2, H, W]` (u
    /// plane, then v), what `pipeline::Forecaster::step` crops from: the
    /// work is submitted, not waited for, and nothing is read back. The same
    /// values as `compute(a, b).to_planar()`. GPU backend only.
    pub fn compute_on_device(&self, a: &GrayImage, b: &GrayImage) -> Result<GpuTensor> {
        let (w, h) = check_pair(a, b)?;
        let Backend::Gpu(gpu) = self.backend else {
            return Err(Error::Invalid(
                "farneback: flow on the device needs the GPU backend".into(),
            ));
        };
        let levels = flow_levels(w, h, &self.params);
        self.record_gpu(gpu, a, b, &levels, |mut pass, flow| {
            // A new buffer per pair: the plan's own is overwritten by the next.
            let out = gpu.alloc(&[2, h, w])?;
            k::planar_into(&mut pass, flow, &out)?;
            pass.submit()?;
            Ok(out)
        })
    }

    fn compute_cpu(&self, a: &GrayImage, b: &GrayImage, levels: &[FlowLevel]) -> Result<FlowField> {
        let frames = [gray_tensor(a), gray_tensor(b)];
        let (w, h) = (a.width() as usize, a.height() as usize);
        let mut prev: Option<Tensor> = None;
        for lv in levels {
            let flow = match &prev {
                None => Tensor::zeros(&[lv.height, lv.width, 2]),
                Some(f) => {
                    k::resize_ref(f, lv.width, lv.height, (1.0 / self.params.pyr_scale) as f32)?
                }
            };
            let mut r = Vec::with_capacity(2);
            for f in &frames {
                let blurred = k::blur_ref(f, &lv.taps)?;
                let img = if lv.width == w && lv.height == h {
                    blurred
                } else {
                    k::resize_ref(&blurred, lv.width, lv.height, 1.0)?
                };
                r.push(k::poly_exp_ref(&img, &self.basis)?);
            }
            let mut flow = flow;
            let mut m = k::update_matrices_ref(&r[0], &r[1], &flow)?;
            for it in 0..self.params.iterations {
                flow = k::update_flow_ref(&m, self.params.winsize)?;
                if it + 1 < self.params.iterations {
                    m = k::update_matrices_ref(&r[0], &r[1], &flow)?;
                }
            }
            prev = Some(flow);
        }
        let flow = prev.expect("at least the original level");
        FlowField::new(w, h, flow.into_data())
    }

    fn plan(&self, gpu: &Gpu, w: usize, h: usize, levels: &[FlowLevel]) -> Result<Plan> {
        let mut out: Vec<PlanLevel> = Vec::with_capacity(levels.len());
        let mut prev_size: Option<(usize, usize)> = None;
        for lv in levels {
            let (lw, lh) = (lv.width, lv.height);
            let down = if lw == w && lh == h {
                None
            } else {
                Some((
                    gpu.upload_slice(&[(lw + lh) * 3], &k::resize_table(w, h, lw, lh))?,
                    gpu.alloc(&[h, lw, 2])?,
                    gpu.alloc(&[lh, lw])?,
                ))
            };
            let up = match prev_size {
                Some((pw, ph)) => {
                    Some(gpu.upload_slice(&[(lw + lh) * 3], &k::resize_table(pw, ph, lw, lh))?)
                }
                None => None,
            };
            out.push(PlanLevel {
                taps: gpu.upload_slice(&[lv.taps.len()], &lv.taps)?,
                down,
                up,
                rows: gpu.alloc(&[lh, lw, 3])?,
                r: [gpu.alloc(&[lh, lw, 5])?, gpu.alloc(&[lh, lw, 5])?],
                m: gpu.alloc(&[lh, lw, k::M_CH])?,
                vsum: gpu.alloc(&[lh, lw, k::M_CH])?,
                flow: k::alloc_flow(gpu, lw, lh)?,
                zeros: if prev_size.is_none() {
                    vec![0.0; lw * lh * 2]
                } else {
                    Vec::new()
                },
            });
            prev_size = Some((lw, lh));
        }
        let table = self.basis.table();
        Ok(Plan {
            width: w,
            height: h,
            frames: [gpu.alloc(&[h, w])?, gpu.alloc(&[h, w])?],
            tmp: gpu.alloc(&[h, w])?,
            blurred: gpu.alloc(&[h, w])?,
            basis: gpu.upload_slice(&[table.len()], &table)?,
            levels: out,
        })
    }

    /// Record the whole pyramid for `a` to `b` into one pass and hand it,
    /// with the finest level's `[H, W, 2]` flow, to `finish`.
    fn record_gpu<T>(
        &self,
        gpu: &Gpu,
        a: &GrayImage,
        b: &GrayImage,
        levels: &[FlowLevel],
        finish: impl FnOnce(Pass, &GpuTensor) -> Result<T>,
    ) -> Result<T> {
        let (w, h) = (a.width() as usize, a.height() as usize);
        let mut guard = self.plan.lock().unwrap_or_else(|e| e.into_inner());
        if !matches!(&*guard, Some(p) if p.width == w && p.height == h) {
            *guard = Some(self.plan(gpu, w, h, levels)?);
        }
        let plan = guard.as_ref().expect("set above");
        for (t, img) in plan.frames.iter().zip([a, b]) {
            let v: Vec<f32> = img.as_raw().iter().map(|&p| p as f32).collect();
            gpu.queue
                .write_buffer(&t.buffer, 0, bytemuck::cast_slice(&v));
        }
        let top = &plan.levels[0];
        gpu.queue
            .write_buffer(&top.flow.buffer, 0, bytemuck::cast_slice(&top.zeros));
        let mut pass = gpu.pass();
        let up_mul = (1.0 / self.params.pyr_scale) as f32;
        for (i, l) in plan.levels.iter().enumerate() {
            if let Some(table) = &l.up {
                k::resize_into(&mut pass, &plan.levels[i - 1].flow, table, &l.flow, up_mul)?;
            }
            for (frame, r) in plan.frames.iter().zip(&l.r) {
                let img = match &l.down {
                    Some((table, tmp, small)) => {
                        k::blur_resize_into(&mut pass, frame, &l.taps, table, tmp, small)?;
                        small
                    }
                    None => {
                        k::blur_into(&mut pass, frame, &l.taps, &plan.tmp, &plan.blurred)?;
                        &plan.blurred
                    }
                };
                k::poly_exp_into(&mut pass, img, &plan.basis, self.basis.n, &l.rows, r)?;
            }
            k::update_matrices_into(&mut pass, &l.r[0], &l.r[1], &l.flow, &l.m)?;
            for it in 0..self.params.iterations {
                k::update_flow_into(&mut pass, &l.m, self.params.winsize, &l.vsum, &l.flow)?;
                if it + 1 < self.params.iterations {
                    k::update_matrices_into(&mut pass, &l.r[0], &l.r[1], &l.flow, &l.m)?;
                }
            }
        }
        let last = plan.levels.last().expect("at least the original level");
        finish(pass, &last.flow)
    }
}
