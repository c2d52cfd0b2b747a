//! `roi_heads`: MultiScaleRoIAlign (7 x 7, 2 samples, levels 0..3), the
//! TwoMLPHead (`box_head.fc6`, `fc7`, ReLU each), the predictor
//! (`box_predictor.cls_score`, `bbox_pred`) and torchvision's
//! `postprocess_detections`: boxes decoded with weights (10, 10, 5, 5) and
//! clipped, softmax scores, background dropped, score > 0.05, boxes under
//! 1e-2 removed, NMS at 0.5 per class, the best 100.
//!
//! The fully connected layers run as convolutions. The CPU reference takes
//! fc6 as a 7x7 one over the pooled `[K, 256, 7, 7]`. On the device the boxes
//! are pooled channel-major, `[1, 12544, K, 1]`, so that every layer is a 1x1
//! convolution with the K boxes as its pixels: one GEMM each, tiled over the
//! boxes (as K maps of one pixel, fc6 ran 8x slower). The outputs come back
//! as `[1, 91, K, 1]` and `[1, 364, K, 1]` and are transposed on the host.

use super::{batched_nms, Conv};
use crate::engine::{GpuTensor, Pass};
use crate::error::Result;
use crate::models::Scope;
use crate::ops::detect::boxes::{decode_boxes_ref, remove_small_boxes, BoxCoder, DeltaLayout};
use crate::ops::detect::roi_align::{
    multiscale_roi_align, multiscale_roi_align_ref, RoiAlign, RoiLayout,
};
use crate::ops::nn::matmul::transpose;
use crate::ops::{Activation, Backend, GpuConv2d};
use crate::tensor::Tensor;

/// COCO classes with the background (index 0); person is 1. Keypoint
/// R-CNN's box head has 2: background and person.
pub const CLASSES: usize = 91;
const REPRESENTATION: usize = 1024;
const POOLED: usize = 7;
const SCORE_THRESH: f32 = 0.05;
const NMS_THRESH: f32 = 0.5;
const DETECTIONS: usize = 100;
const MIN_SIZE: f32 = 1e-2;

#[derive(Clone, Debug)]
pub struct RoiHeads {
    /// Classes of the predictor, the background included.
    pub classes: usize,
    pub fc6: Conv,
    pub fc7: Conv,
    pub cls_score: Conv,
    pub bbox_pred: Conv,
}

impl RoiHeads {
    /// From the scope `roi_heads` with a predictor of `classes` classes;
    /// linear weights become 1x1 (fc6: 7x7) convs.
    pub fn load(s: &Scope, classes: usize) -> Result<Self> {
        let fc = |path: &str, out: usize, cin: usize, k: usize| -> Result<Conv> {
            let s = s.pp(path);
            let weight = s.tensor("weight", &[out, cin * k * k])?;
            Ok(Conv {
                weight: weight.reshape(&[out, cin, k, k])?,
                bias: s.tensor("bias", &[out])?,
                stride: 1,
                pad: 0,
            })
        };
        Ok(RoiHeads {
            classes,
            fc6: fc("box_head.fc6", REPRESENTATION, 256, POOLED)?,
            fc7: fc("box_head.fc7", REPRESENTATION, REPRESENTATION, 1)?,
            cls_score: fc("box_predictor.cls_score", classes, REPRESENTATION, 1)?,
            bbox_pred: fc("box_predictor.bbox_pred", classes * 4, REPRESENTATION, 1)?,
        })
    }

    /// CPU reference: class logits `[K, classes]` and box deltas `[K, 4 classes]`.
    pub fn forward_cpu(
        &self,
        features: &[Tensor],
        proposals: &Tensor,
        resized: [usize; 2],
    ) -> Result<(Tensor, Tensor)> {
        let k = proposals.shape()[0];
        let levels: Vec<&Tensor> = features[..4].iter().collect();
        let pooled =
            multiscale_roi_align_ref(&levels, proposals, resized, &RoiAlign::fasterrcnn())?;
        let h = self.fc6.cpu(&pooled, Activation::Relu, None)?;
        let h = self.fc7.cpu(&h, Activation::Relu, None)?;
        Ok((
            self.cls_score
                .cpu(&h, Activation::None, None)?
                .reshape(&[k, self.classes])?,
            self.bbox_pred
                .cpu(&h, Activation::None, None)?
                .reshape(&[k, self.classes * 4])?,
        ))
    }

    pub fn macs(&self, k: usize) -> u64 {
        let mut total = 0;
        let s = self.fc6.count(&mut total, [k, 256, POOLED, POOLED]);
        let s = self.fc7.count(&mut total, s);
        self.cls_score.count(&mut total, s);
        self.bbox_pred.count(&mut total, s);
        total
    }
}

pub struct GpuRoiHeads {
    fc6: GpuConv2d,
    fc7: GpuConv2d,
    cls_score: GpuConv2d,
    bbox_pred: GpuConv2d,
}

impl GpuRoiHeads {
    pub fn new(gpu: &crate::engine::Gpu, r: &RoiHeads) -> Result<Self> {
        // fc6 over the channel-major pooled boxes: a 1x1 conv of 12544 inputs.
        let w = r.fc6.weight.shape();
        let fc6 = Conv {
            weight: r
                .fc6
                .weight
                .clone()
                .reshape(&[w[0], w[1] * w[2] * w[3], 1, 1])?,
            bias: r.fc6.bias.clone(),
            stride: 1,
            pad: 0,
        };
        Ok(GpuRoiHeads {
            fc6: fc6.gpu(gpu)?,
            fc7: r.fc7.gpu(gpu)?,
            cls_score: r.cls_score.gpu(gpu)?,
            bbox_pred: r.bbox_pred.gpu(gpu)?,
        })
    }

    /// Record the pooling and the head for `proposals` (K > 0): logits
    /// `[1, 91, K, 1]` and deltas `[1, 364, K, 1]` (`boxes_last` reads them
    /// back as rows).
    pub fn record(
        &self,
        pass: &mut Pass,
        features: &[GpuTensor],
        proposals: &Tensor,
        resized: [usize; 2],
    ) -> Result<(GpuTensor, GpuTensor)> {
        let levels: Vec<&GpuTensor> = features[..4].iter().collect();
        let cfg = RoiAlign::fasterrcnn();
        let layout = RoiLayout::ChannelMajor;
        let pooled = multiscale_roi_align(pass, &levels, proposals, resized, &cfg, layout)?;
        let rec = super::record_conv;
        let h = rec(pass, &self.fc6, &pooled, Activation::Relu, None)?;
        let h = rec(pass, &self.fc7, &h, Activation::Relu, None)?;
        Ok((
            rec(pass, &self.cls_score, &h, Activation::None, None)?,
            rec(pass, &self.bbox_pred, &h, Activation::None, None)?,
        ))
    }
}

/// A head output read back as `[1, N, K, 1]`, as rows `[K, N]`.
pub fn boxes_last(t: Tensor) -> Result<Tensor> {
    match *t.shape() {
        [1, n, k, 1] => transpose(&t.reshape(&[n, k])?),
        ref s => Err(crate::error::Error::op(
            "roi_heads",
            format!("head output of shape {s:?}, expected [1, N, K, 1]"),
        )),
    }
}

/// Final detections in the resized image's pixels.
#[derive(Clone, Debug)]
pub struct Detections {
    /// `[D, 4]`, best first.
    pub boxes: Tensor,
    pub scores: Vec<f32>,
    /// COCO category ids (person = 1).
    pub labels: Vec<usize>,
}

/// `postprocess_detections` for one image: `logits` `[K, classes]`,
/// `deltas` `[K, 4 classes]` against `proposals` `[K, 4]`.
pub fn postprocess(
    backend: Backend,
    logits: &Tensor,
    deltas: &Tensor,
    proposals: &Tensor,
    resized: [usize; 2],
) -> Result<Detections> {
    let k = proposals.shape()[0];
    let classes = logits.shape()[1];
    let layout = DeltaLayout::Rows { classes };
    let decoded = decode_boxes_ref(
        deltas,
        proposals,
        layout,
        &BoxCoder::roi_heads(),
        Some(resized),
    )?;
    let (mut boxes, mut scores, mut labels) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..k {
        let row = &logits.data()[i * classes..(i + 1) * classes];
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
        let sum: f64 = row.iter().map(|&v| (v as f64 - max).exp()).sum();
        // Class 0 is the background: dropped before thresholding.
        for (j, &v) in row.iter().enumerate().skip(1) {
            let p = ((v as f64 - max).exp() / sum) as f32;
            if p > SCORE_THRESH {
                let b = (i * classes + j) * 4;
                boxes.extend_from_slice(&decoded.data()[b..b + 4]);
                scores.push(p);
                labels.push(j);
            }
        }
    }
    let boxes = Tensor::new(vec![scores.len(), 4], boxes)?;
    let keep = remove_small_boxes(&boxes, MIN_SIZE)?;
    let (boxes, scores, labels) = super::select(&boxes, &scores, &labels, &keep)?;
    let mut kept = batched_nms(backend, &boxes, &scores, &labels, NMS_THRESH)?;
    kept.truncate(DETECTIONS);
    let (boxes, scores, labels) = super::select(&boxes, &scores, &labels, &kept)?;
    Ok(Detections {
        boxes,
        scores,
        labels,
    })
}
