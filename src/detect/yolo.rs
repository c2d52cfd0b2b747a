//! YOLOv3 pedestrian detection as Darknet's `detector test` does it, for
//! one class (COCO's person, class 0): letterbox the frame into the square
//! network input (aspect kept, grey 0.5 padding), run the network and decode
//! the heads on the device (`ops::detect::yolo`), then on the CPU keep boxes whose
//! score objectness x class probability exceeds the threshold (0.6), suppress
//! overlaps above IoU 0.45 (greedy, best first) and map the boxes back to
//! the frame, clipped to it.

use std::path::Path;

use image::RgbImage;

use super::Detection;
use crate::engine::{Gpu, GpuTensor};
use crate::error::{Error, Result};
use crate::models::darknet::Cfg;
use crate::models::{GpuYoloV3, YoloV3};
use crate::ops::detect::yolo::{yolo_decode, YoloHead};
use crate::tensor::Tensor;

/// COCO's class index of a person.
pub const PERSON: usize = 0;

/// Detection settings; the defaults are the paper's.
#[derive(Clone, Debug, PartialEq)]
pub struct YoloSettings {
    /// Side of the square network input (a multiple of 32: 416 or 608).
    pub input_size: usize,
    /// The class kept.
    pub class: usize,
    /// A box is kept when objectness x class probability exceeds this.
    pub threshold: f32,
    /// Non-maximum suppression drops a box overlapping a better one by more than this.
    pub nms_iou: f32,
}

impl Default for YoloSettings {
    fn default() -> Self {
        YoloSettings {
            input_size: 416,
            class: PERSON,
            threshold: 0.6,
            nms_iou: 0.45,
        }
    }
}

/// Where a frame lies in the letterboxed network input (Darknet's
/// `letterbox_image`: scaled to fit, centred, integer sizes and offsets).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Letterbox {
    pub frame_w: usize,
    pub frame_h: usize,
    pub net: usize,
    /// Size of the scaled frame inside the input.
    pub new_w: usize,
    pub new_h: usize,
    /// Its top-left corner in the input.
    pub dx: usize,
    pub dy: usize,
}

impl Letterbox {
    pub fn new(frame_w: usize, frame_h: usize, net: usize) -> Result<Self> {
        if frame_w == 0 || frame_h == 0 || net == 0 {
            return Err(Error::Invalid(format!(
                "cannot letterbox a {frame_w}x{frame_h} frame into {net}x{net}"
            )));
        }
        let (new_w, new_h) = if (net as f32 / frame_w as f32) < (net as f32 / frame_h as f32) {
            (net, (frame_h * net / frame_w).max(1))
        } else {
            ((frame_w * net / frame_h).max(1), net)
        };
        Ok(Letterbox {
            frame_w,
            frame_h,
            net,
            new_w,
            new_h,
            dx: (net - new_w) / 2,
            dy: (net - new_h) / 2,
        })
    }

    /// A centre-size box in input pixels as `[x, y, w, h]` (top-left) in frame pixels.
    pub fn to_frame(&self, cx: f32, cy: f32, w: f32, h: f32) -> [f32; 4] {
        let sx = self.frame_w as f32 / self.new_w as f32;
        let sy = self.frame_h as f32 / self.new_h as f32;
        [
            (cx - 0.5 * w - self.dx as f32) * sx,
            (cy - 0.5 * h - self.dy as f32) * sy,
            w * sx,
            h * sy,
        ]
    }

    /// The inverse of `to_frame`: `[x, y, w, h]` in frame pixels to a
    /// centre-size box in input pixels.
    pub fn to_net(&self, b: [f32; 4]) -> [f32; 4] {
        let sx = self.new_w as f32 / self.frame_w as f32;
        let sy = self.new_h as f32 / self.frame_h as f32;
        let (w, h) = (b[2] * sx, b[3] * sy);
        [
            b[0] * sx + self.dx as f32 + 0.5 * w,
            b[1] * sy + self.dy as f32 + 0.5 * h,
            w,
            h,
        ]
    }

    /// The network input `[1, 3, net, net]`, RGB in 0..1: the frame resized
    /// as Darknet's `resize_image` does (separable linear, corners aligned),
    /// on a 0.5 grey canvas.
    pub fn apply(&self, frame: &RgbImage) -> Result<Tensor> {
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        if (w, h) != (self.frame_w, self.frame_h) {
            return Err(Error::Invalid(format!(
                "frame is {w}x{h}, the letterbox was made for {}x{}",
                self.frame_w, self.frame_h
            )));
        }
        let (nw, nh, net) = (self.new_w, self.new_h, self.net);
        let px = frame.as_raw();
        let scale = |from: usize, to: usize| {
            if to > 1 {
                (from - 1) as f32 / (to - 1) as f32
            } else {
                0.0
            }
        };
        let (ws, hs) = (scale(w, nw), scale(h, nh));
        // Horizontal pass: [h][nw][3].
        let mut part = vec![0f32; h * nw * 3];
        for r in 0..h {
            for c in 0..nw {
                for k in 0..3 {
                    let at = |x: usize| px[(r * w + x) * 3 + k] as f32 / 255.0;
                    part[(r * nw + c) * 3 + k] = if c == nw - 1 || w == 1 {
                        at(w - 1)
                    } else {
                        let sx = c as f32 * ws;
                        let ix = (sx as usize).min(w - 2);
                        let d = sx - ix as f32;
                        (1.0 - d) * at(ix) + d * at(ix + 1)
                    };
                }
            }
        }
        let mut out = Tensor::from_fn(&[1, 3, net, net], |_| 0.5);
        let data = out.data_mut();
        for r in 0..nh {
            let sy = r as f32 * hs;
            let iy = (sy as usize).min(h - 1);
            let d = sy - iy as f32;
            let last = r == nh - 1 || h == 1 || iy + 1 >= h;
            for c in 0..nw {
                for k in 0..3 {
                    let mut v = (1.0 - d) * part[(iy * nw + c) * 3 + k];
                    if !last {
                        v += d * part[((iy + 1) * nw + c) * 3 + k];
                    }
                    data[(k * net + r + self.dy) * net + c + self.dx] = v;
                }
            }
        }
        Ok(out)
    }
}

/// Boxes of one decoded head (`ops::detect::yolo` layout, image `img` of the batch)
/// whose score for `class` exceeds `threshold`: centre-size in input pixels
/// and the score.
pub fn candidates(
    decoded: &Tensor,
    head: &YoloHead,
    img: usize,
    class: usize,
    threshold: f32,
) -> Result<Vec<([f32; 4], f32)>> {
    let [n, c, h, w] = <[usize; 4]>::try_from(decoded.shape())
        .map_err(|_| Error::op("yolo", format!("head shape {:?}", decoded.shape())))?;
    if c != head.channels() || img >= n || class >= head.classes {
        return Err(Error::op(
            "yolo",
            format!(
                "head {:?}, image {img}, class {class}: expected {} channels and a class under {}",
                decoded.shape(),
                head.channels(),
                head.classes
            ),
        ));
    }
    let hw = h * w;
    let d = &decoded.data()[img * c * hw..][..c * hw];
    let per = 5 + head.classes;
    let mut out = Vec::new();
    for a in 0..head.anchors.len() {
        let plane = |k: usize| &d[(a * per + k) * hw..][..hw];
        let (obj, prob) = (plane(4), plane(5 + class));
        for i in 0..hw {
            let score = obj[i] * prob[i];
            if obj[i] > threshold && score > threshold {
                out.push(([plane(0)[i], plane(1)[i], plane(2)[i], plane(3)[i]], score));
            }
        }
    }
    Ok(out)
}

/// Greedy non-maximum suppression: best score first, a box is dropped when
/// its IoU with a kept one exceeds `iou` (Darknet's `do_nms_sort` for one
/// class). Ties keep the earlier box.
pub fn nms(mut dets: Vec<Detection>, iou: f32) -> Vec<Detection> {
    dets.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<Detection> = Vec::new();
    for d in dets {
        if kept.iter().all(|k| k.iou(&d) <= iou) {
            kept.push(d);
        }
    }
    kept
}

/// Clip to the frame; `None` when nothing is left.
fn clip(b: [f32; 4], score: f32, fw: usize, fh: usize) -> Option<Detection> {
    let x1 = b[0].max(0.0);
    let y1 = b[1].max(0.0);
    let x2 = (b[0] + b[2]).min(fw as f32);
    let y2 = (b[1] + b[3]).min(fh as f32);
    (x2 > x1 && y2 > y1).then_some(Detection {
        x: x1,
        y: y1,
        w: x2 - x1,
        h: y2 - y1,
        score,
    })
}

/// Candidates of all heads of one image, mapped to the frame, suppressed and clipped.
pub fn postprocess(
    decoded: &[Tensor],
    heads: &[YoloHead],
    lb: &Letterbox,
    params: &YoloSettings,
) -> Result<Vec<Detection>> {
    let mut dets = Vec::new();
    for (d, head) in decoded.iter().zip(heads) {
        for (b, score) in candidates(d, head, 0, params.class, params.threshold)? {
            let [x, y, w, h] = lb.to_frame(b[0], b[1], b[2], b[3]);
            dets.push(Detection { x, y, w, h, score });
        }
    }
    Ok(nms(dets, params.nms_iou)
        .into_iter()
        .filter_map(|d| clip([d.x, d.y, d.w, d.h], d.score, lb.frame_w, lb.frame_h))
        .collect())
}

/// YOLOv3 on the engine, one frame at a time.
pub struct YoloV3Detector<'g> {
    gpu: &'g Gpu,
    model: GpuYoloV3,
    heads: Vec<YoloHead>,
    params: YoloSettings,
}

impl<'g> YoloV3Detector<'g> {
    /// The embedded yolov3.cfg with safetensors weights (`dtp convert
    /// darknet`), letterboxing into `input_size` squared (416 or 608).
    pub fn new(gpu: &'g Gpu, weights: &Path, input_size: u32) -> Result<Self> {
        let params = YoloSettings {
            input_size: input_size as usize,
            ..YoloSettings::default()
        };
        Self::from_model(gpu, &YoloV3::load(Cfg::yolov3(), weights)?, params)
    }

    pub fn from_model(gpu: &'g Gpu, model: &YoloV3, params: YoloSettings) -> Result<Self> {
        let s = params.input_size;
        if s == 0 || !s.is_multiple_of(crate::models::yolov3::STRIDE) {
            return Err(Error::Invalid(format!(
                "YOLOv3 input size {s} must be a positive multiple of 32 (416 or 608)"
            )));
        }
        let heads: Vec<YoloHead> = model
            .cfg
            .heads()
            .into_iter()
            .map(|(_, h)| h.clone())
            .collect();
        if let Some(h) = heads.iter().find(|h| params.class >= h.classes) {
            return Err(Error::Invalid(format!(
                "class {} is not one of the {} classes of the network",
                params.class, h.classes
            )));
        }
        Ok(YoloV3Detector {
            gpu,
            model: GpuYoloV3::new(gpu, model)?,
            heads,
            params,
        })
    }

    pub fn params(&self) -> &YoloSettings {
        &self.params
    }

    /// Multiply-adds of one frame's network pass.
    pub fn macs(&self) -> Result<u64> {
        let s = self.params.input_size;
        self.model.cfg.macs(s, s)
    }

    /// Persons in `frame`, boxes in frame pixels, best first.
    pub fn detect(&mut self, frame: &RgbImage) -> Result<Vec<Detection>> {
        let s = self.params.input_size;
        let lb = Letterbox::new(frame.width() as usize, frame.height() as usize, s)?;
        let x = self.gpu.upload(&lb.apply(frame)?)?;
        let mut pass = self.gpu.pass();
        let raw = self.model.record(&mut pass, &x)?;
        let decoded = raw
            .iter()
            .zip(&self.heads)
            .map(|(r, h)| yolo_decode(&mut pass, r, h, s, s))
            .collect::<Result<Vec<GpuTensor>>>()?;
        let refs: Vec<&GpuTensor> = decoded.iter().collect();
        let decoded = pass.finish(&refs)?;
        postprocess(&decoded, &self.heads, &lb, &self.params)
    }
}
