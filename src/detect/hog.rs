//! The built-in pedestrian detector: HOG + linear SVM (Dalal-Triggs) as
//! OpenCV's `HOGDescriptor` with `getDefaultPeopleDetector()` runs it in
//! `detectMultiScale(hitThreshold 0, winStride 8x8, padding 0, scale 1.05,
//! groupThreshold 2)`. Window 64x128, 8x8 cells, 16x16 blocks at stride 8,
//! 9 unsigned bins, sqrt gamma, Gaussian block weights (sigma 4), L2-Hys 0.2.
//!
//! Per frame, on the GPU, one submission: the pyramid levels are resized
//! from the frame (bit-exact INTER_LINEAR_EXACT), then gradients, block
//! histograms and window scores per level; only the scores come back. The
//! thresholding and grouping of windows are on the CPU. The CPU backend runs
//! the references of the same kernels.

use std::path::Path;
use std::sync::Mutex;

use image::RgbImage;

use super::{clip_to_image, cv_round, group_rectangles, Detection, Rect};
use crate::engine::{Gpu, GpuTensor};
use crate::error::{Error, Result};
use crate::ops::image::hog::{self as k, DESCRIPTOR_LEN, WIN_H, WIN_W};
use crate::ops::Backend;
use crate::tensor::Tensor;

/// OpenCV's default people detector (3780 weights, then the bias), shipped
/// in models/ (see models/README.md for origin and licence).
const DEFAULT_SVM: &[u8] = include_bytes!("../../models/hog_people_default.safetensors");

/// Detection settings; the defaults are OpenCV's usual `detectMultiScale` call.
#[derive(Clone, Debug, PartialEq)]
pub struct HogSettings {
    /// A window is a hit when its SVM score is at least this.
    pub hit_threshold: f64,
    /// Pyramid scale step.
    pub scale: f64,
    /// Keep groups of more than this many overlapping hits (0: no grouping).
    pub group_threshold: usize,
    /// Grouping tolerance (OpenCV's eps).
    pub group_eps: f64,
    /// At most this many pyramid levels (OpenCV's nlevels).
    pub max_levels: usize,
}

impl Default for HogSettings {
    fn default() -> Self {
        HogSettings {
            hit_threshold: 0.0,
            scale: 1.05,
            group_threshold: 2,
            group_eps: 0.2,
            max_levels: 64,
        }
    }
}

/// One pyramid level: its scale relative to the frame and its size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Level {
    pub scale: f64,
    pub width: usize,
    pub height: usize,
}

/// OpenCV's pyramid: scales 1, s, s^2, ... (repeated multiplication in f64)
/// while the rounded level still holds a window.
pub fn pyramid(width: usize, height: usize, params: &HogSettings) -> Vec<Level> {
    let mut levels = Vec::new();
    let mut scale = 1.0f64;
    for _ in 0..params.max_levels.max(1) {
        let w = cv_round(width as f64 / scale);
        let h = cv_round(height as f64 / scale);
        if w < WIN_W as i32 || h < WIN_H as i32 || params.scale <= 1.0 {
            break;
        }
        levels.push(Level {
            scale,
            width: w as usize,
            height: h as usize,
        });
        scale *= params.scale;
    }
    levels
}

/// The scores of every window of one level, row-major (x fastest).
#[derive(Clone, Debug)]
pub struct LevelScores {
    pub level: Level,
    pub cols: usize,
    pub rows: usize,
    pub scores: Vec<f64>,
}

/// Read a HOG SVM: a safetensors file with one F32 tensor `svm` of 3781
/// values (3780 weights, then the bias).
pub fn load_svm(bytes: &[u8], origin: &Path) -> Result<Vec<f32>> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| Error::file(origin, format!("not a safetensors file: {e}")))?;
    let t = st
        .tensor("svm")
        .map_err(|_| Error::tensor(origin, "svm", "missing"))?;
    if t.dtype() != safetensors::Dtype::F32 || t.shape() != [DESCRIPTOR_LEN + 1] {
        return Err(Error::tensor(
            origin,
            "svm",
            format!(
                "expected F32 [{}], found {:?} {:?}",
                DESCRIPTOR_LEN + 1,
                t.dtype(),
                t.shape()
            ),
        ));
    }
    let v: Vec<f32> = t
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(Error::tensor(
            origin,
            "svm",
            format!("value {i} is not finite"),
        ));
    }
    Ok(v)
}

/// Device buffers for one frame size, built on first use and kept.
struct Plan {
    width: usize,
    height: usize,
    frame: GpuTensor,
    levels: Vec<PlanLevel>,
    scores: GpuTensor,
}

struct PlanLevel {
    level: Level,
    /// Resize coefficients and the resized image; none for level 0.
    resize: Option<(GpuTensor, GpuTensor)>,
    grad: GpuTensor,
    hist: GpuTensor,
    dots: GpuTensor,
    offset: usize,
    cols: usize,
    rows: usize,
}

pub struct HogDetector<'g> {
    backend: Backend<'g>,
    params: HogSettings,
    svm: Vec<f32>,
    /// Constant tables and SVM on the device.
    device: Option<(GpuTensor, GpuTensor)>,
    plan: Mutex<Option<Plan>>,
}

impl<'g> HogDetector<'g> {
    /// The detector with OpenCV's default people SVM (embedded in the binary).
    pub fn new(backend: Backend<'g>, params: HogSettings) -> Result<Self> {
        let svm = load_svm(
            DEFAULT_SVM,
            Path::new("models/hog_people_default.safetensors"),
        )?;
        Self::with_svm(backend, params, svm)
    }

    /// The detector with another linear SVM over the same descriptor.
    pub fn with_svm(backend: Backend<'g>, params: HogSettings, svm: Vec<f32>) -> Result<Self> {
        if svm.len() != DESCRIPTOR_LEN + 1 {
            return Err(Error::Invalid(format!(
                "HOG SVM has {} coefficients, expected {} weights and a bias",
                svm.len(),
                DESCRIPTOR_LEN
            )));
        }
        if !params.scale.is_finite() || params.scale <= 1.0 {
            return Err(Error::Invalid(format!(
                "HOG pyramid scale must be above 1, got {}",
                params.scale
            )));
        }
        if !params.hit_threshold.is_finite() {
            return Err(Error::Invalid(format!(
                "HOG hit threshold must be a finite number, got {}",
                params.hit_threshold
            )));
        }
        if !(params.group_eps >= 0.0 && params.group_eps.is_finite()) {
            return Err(Error::Invalid(format!(
                "HOG group eps must be a finite number of at least 0, got {}",
                params.group_eps
            )));
        }
        let device = match backend {
            Backend::Gpu(gpu) => Some((
                gpu.upload_slice(&[k::TABLE_LEN], &k::tables())?,
                gpu.upload_slice(&[k::SVM_TABLE_LEN], &k::svm_table(&svm)?)?,
            )),
            Backend::Cpu => None,
        };
        Ok(HogDetector {
            backend,
            params,
            svm,
            device,
            plan: Mutex::new(None),
        })
    }

    pub fn params(&self) -> &HogSettings {
        &self.params
    }

    pub fn svm(&self) -> &[f32] {
        &self.svm
    }

    /// Grouped detections in frame pixels.
    pub fn detect(&self, frame: &RgbImage) -> Result<Vec<Detection>> {
        let hits = self.hits(frame)?;
        let (rects, scores): (Vec<Rect>, Vec<f64>) = hits.into_iter().unzip();
        let grouped = group_rectangles(
            &rects,
            &scores,
            self.params.group_threshold,
            self.params.group_eps,
        );
        Ok(clip_to_image(grouped, frame.width(), frame.height())
            .into_iter()
            .map(|(r, s)| Detection {
                x: r.x as f32,
                y: r.y as f32,
                w: r.w as f32,
                h: r.h as f32,
                score: s as f32,
            })
            .collect())
    }

    /// Every window at or above the hit threshold, before grouping, as a
    /// frame rectangle with its score.
    pub fn hits(&self, frame: &RgbImage) -> Result<Vec<(Rect, f64)>> {
        let mut hits = Vec::new();
        for ls in self.level_scores(frame)? {
            let s = ls.level.scale;
            let (ww, wh) = (cv_round(WIN_W as f64 * s), cv_round(WIN_H as f64 * s));
            for (i, &score) in ls.scores.iter().enumerate() {
                if score >= self.params.hit_threshold {
                    let (x, y) = ((i % ls.cols) * 8, (i / ls.cols) * 8);
                    hits.push((
                        Rect {
                            x: cv_round(x as f64 * s),
                            y: cv_round(y as f64 * s),
                            w: ww,
                            h: wh,
                        },
                        score,
                    ));
                }
            }
        }
        Ok(hits)
    }

    /// The SVM score of every window at every pyramid level.
    pub fn level_scores(&self, frame: &RgbImage) -> Result<Vec<LevelScores>> {
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        let levels = pyramid(w, h, &self.params);
        match self.backend {
            Backend::Cpu => levels
                .into_iter()
                .map(|level| {
                    let img = if level.width == w && level.height == h {
                        frame.clone()
                    } else {
                        k::resize_linear_exact_ref(frame, level.width, level.height)?
                    };
                    let hist = k::blocks_ref(&k::gradient_ref(&img)?)?;
                    let (cols, rows) = k::window_grid(hist.shape()[1], hist.shape()[0]);
                    Ok(LevelScores {
                        level,
                        cols,
                        rows,
                        scores: k::scores_ref(&hist, &self.svm)?,
                    })
                })
                .collect(),
            Backend::Gpu(gpu) => self.level_scores_gpu(gpu, frame, levels),
        }
    }

    fn level_scores_gpu(
        &self,
        gpu: &Gpu,
        frame: &RgbImage,
        levels: Vec<Level>,
    ) -> Result<Vec<LevelScores>> {
        if levels.is_empty() {
            return Ok(Vec::new());
        }
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        let (tables, svm) = self
            .device
            .as_ref()
            .expect("GPU backend has device buffers");
        let mut guard = self.plan.lock().unwrap_or_else(|e| e.into_inner());
        if !matches!(&*guard, Some(p) if p.width == w && p.height == h) {
            *guard = Some(Self::plan(gpu, w, h, levels)?);
        }
        let plan = guard.as_ref().expect("set above");
        let pixels = k::image_values(frame);
        gpu.queue
            .write_buffer(&plan.frame.buffer, 0, bytemuck::cast_slice(&pixels));
        let mut pass = gpu.pass();
        for l in &plan.levels {
            let img = match &l.resize {
                Some((table, img)) => {
                    k::resize_into(&mut pass, &plan.frame, table, img)?;
                    img
                }
                None => &plan.frame,
            };
            k::gradient_into(&mut pass, img, tables, &l.grad)?;
            k::blocks_into(&mut pass, &l.grad, tables, &l.hist)?;
            k::scores_into(&mut pass, &l.hist, svm, &l.dots, &plan.scores, l.offset)?;
        }
        let scores = pass.finish(&[&plan.scores])?.remove(0);
        Ok(plan
            .levels
            .iter()
            .map(|l| LevelScores {
                level: l.level,
                cols: l.cols,
                rows: l.rows,
                scores: scores.data()[l.offset..l.offset + l.cols * l.rows]
                    .iter()
                    .map(|&v| v as f64)
                    .collect(),
            })
            .collect())
    }

    fn plan(gpu: &Gpu, w: usize, h: usize, levels: Vec<Level>) -> Result<Plan> {
        let frame = gpu.alloc(&[h, w, k::PIXEL])?;
        let mut offset = 0;
        let mut out = Vec::with_capacity(levels.len());
        for level in levels {
            let (lw, lh) = (level.width, level.height);
            let resize = if lw == w && lh == h {
                None
            } else {
                Some((
                    gpu.upload_slice(&[lw + lh], &k::resize_table(w, h, lw, lh))?,
                    gpu.alloc(&[lh, lw, k::PIXEL])?,
                ))
            };
            let (nbx, nby) = k::block_grid(lw, lh)?;
            let (cols, rows) = k::window_grid(nbx, nby);
            out.push(PlanLevel {
                level,
                resize,
                grad: gpu.alloc(&[lh, lw, k::PIXEL])?,
                hist: gpu.alloc(&[nby, nbx, k::BLOCK_HIST])?,
                dots: gpu.alloc(&k::dots_shape(nbx, nby))?,
                offset,
                cols,
                rows,
            });
            offset += cols * rows;
        }
        Ok(Plan {
            width: w,
            height: h,
            frame,
            levels: out,
            scores: gpu.alloc(&[offset.max(1)])?,
        })
    }

    /// The normalised block histograms of `image` as it is (no pyramid),
    /// `[rows, cols, 36]`; with `ops::image::hog::window_descriptor` this gives the
    /// descriptor of any window on the 8-pixel grid.
    pub fn block_histograms(&self, image: &RgbImage) -> Result<Tensor> {
        match self.backend {
            Backend::Cpu => k::blocks_ref(&k::gradient_ref(image)?),
            Backend::Gpu(gpu) => {
                let (tables, _) = self
                    .device
                    .as_ref()
                    .expect("GPU backend has device buffers");
                let img = gpu.upload(&k::image_tensor(image))?;
                let mut pass = gpu.pass();
                let grad = k::gradient(&mut pass, &img, tables)?;
                let hist = k::blocks(&mut pass, &grad, tables)?;
                Ok(pass.finish(&[&hist])?.remove(0))
            }
        }
    }

    /// Descriptors (3780 values each) of the windows with top-left corners
    /// `locations` (multiples of 8) on `image` as it is.
    pub fn descriptors(
        &self,
        image: &RgbImage,
        locations: &[(usize, usize)],
    ) -> Result<Vec<Vec<f32>>> {
        let hist = self.block_histograms(image)?;
        locations
            .iter()
            .map(|&(x, y)| {
                if x % 8 != 0 || y % 8 != 0 {
                    return Err(Error::Invalid(format!(
                        "HOG window at ({x}, {y}) is not on the 8-pixel grid"
                    )));
                }
                k::window_descriptor(&hist, x / 8, y / 8)
            })
            .collect()
    }
}
