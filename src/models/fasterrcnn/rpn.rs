//! The region proposal network: the shared head (`rpn.head`: a 3x3 conv
//! with ReLU, then the objectness and box-delta 1x1 convs) on every FPN
//! level, and torchvision's `filter_proposals` at test time: per level the
//! top 1000 anchors by objectness, decoded with weights (1, 1, 1, 1),
//! clipped to the resized image, small boxes (< 1e-3) removed, NMS at 0.7
//! per level, the best 1000 kept by score.

use super::{batched_nms, Conv};
use crate::engine::{GpuTensor, Pass};
use crate::error::{Error, Result};
use crate::models::Scope;
use crate::ops::detect::boxes::{
    anchors, decode_boxes_ref, remove_small_boxes, AnchorSpec, BoxCoder, DeltaLayout,
};
use crate::ops::{Activation, Backend, GpuConv2d};
use crate::tensor::Tensor;

/// Anchors per location (three aspect ratios, one size per level).
pub const ANCHORS: usize = 3;
const PRE_NMS_TOP_N: usize = 1000;
const POST_NMS_TOP_N: usize = 1000;
const NMS_THRESH: f32 = 0.7;
const MIN_SIZE: f32 = 1e-3;

#[derive(Clone, Debug)]
pub struct RpnHead {
    pub conv: Conv,
    pub cls_logits: Conv,
    pub bbox_pred: Conv,
}

impl RpnHead {
    /// From the scope `rpn.head`. The 3x3 conv is `conv.0.0` since
    /// torchvision 0.13 and `conv` before (its own loader maps the old name).
    pub fn load(s: &Scope) -> Result<Self> {
        let conv = if s.contains("conv.weight") {
            s.pp("conv")
        } else {
            s.pp("conv.0.0")
        };
        Ok(RpnHead {
            conv: Conv::load(&conv, [256, 256, 3, 3], 1, 1)?,
            cls_logits: Conv::load(&s.pp("cls_logits"), [ANCHORS, 256, 1, 1], 1, 0)?,
            bbox_pred: Conv::load(&s.pp("bbox_pred"), [ANCHORS * 4, 256, 1, 1], 1, 0)?,
        })
    }

    /// CPU reference: per level, `(objectness [1, A, H, W], deltas [1, 4A, H, W])`.
    pub fn forward_cpu(&self, features: &[Tensor]) -> Result<Vec<(Tensor, Tensor)>> {
        features
            .iter()
            .map(|f| {
                let t = self.conv.cpu(f, Activation::Relu, None)?;
                Ok((
                    self.cls_logits.cpu(&t, Activation::None, None)?,
                    self.bbox_pred.cpu(&t, Activation::None, None)?,
                ))
            })
            .collect()
    }

    pub fn macs(&self, shapes: &[[usize; 4]]) -> u64 {
        let mut total = 0;
        for &s in shapes {
            let s = self.conv.count(&mut total, s);
            self.cls_logits.count(&mut total, s);
            self.bbox_pred.count(&mut total, s);
        }
        total
    }
}

pub struct GpuRpnHead {
    conv: GpuConv2d,
    cls_logits: GpuConv2d,
    bbox_pred: GpuConv2d,
}

impl GpuRpnHead {
    pub fn new(gpu: &crate::engine::Gpu, h: &RpnHead) -> Result<Self> {
        Ok(GpuRpnHead {
            conv: h.conv.gpu(gpu)?,
            cls_logits: h.cls_logits.gpu(gpu)?,
            bbox_pred: h.bbox_pred.gpu(gpu)?,
        })
    }

    pub fn record(
        &self,
        pass: &mut Pass,
        features: &[GpuTensor],
    ) -> Result<Vec<(GpuTensor, GpuTensor)>> {
        let rec = super::record_conv;
        features
            .iter()
            .map(|f| {
                let t = rec(pass, &self.conv, f, Activation::Relu, None)?;
                Ok((
                    rec(pass, &self.cls_logits, &t, Activation::None, None)?,
                    rec(pass, &self.bbox_pred, &t, Activation::None, None)?,
                ))
            })
            .collect()
    }
}

/// `filter_proposals` for one image: `head` holds per level the objectness
/// `[1, A, H, W]` and deltas `[1, 4A, H, W]`; `padded` is the network
/// input's `[h, w]` (the anchors' strides come from it) and `resized` the
/// image's size inside it. Returns the proposals `[K, 4]`, best first.
pub fn proposals(
    backend: Backend,
    head: &[(Tensor, Tensor)],
    padded: [usize; 2],
    resized: [usize; 2],
) -> Result<Tensor> {
    let sizes: Vec<[usize; 2]> = head
        .iter()
        .map(|(o, _)| [o.shape()[2], o.shape()[3]])
        .collect();
    let levels = anchors(&AnchorSpec::fasterrcnn(), padded, &sizes)?;
    let (mut boxes, mut scores, mut level_of) = (Vec::new(), Vec::new(), Vec::new());
    for (l, ((obj, deltas), anchors)) in head.iter().zip(&levels).enumerate() {
        let [_, a, h, w] = [
            obj.shape()[0],
            obj.shape()[1],
            obj.shape()[2],
            obj.shape()[3],
        ];
        if a != ANCHORS {
            return Err(Error::op(
                "rpn",
                format!("objectness of shape {:?}", obj.shape()),
            ));
        }
        // permute_and_flatten: anchor (y * W + x) * A + a.
        let logits: Vec<f32> = (0..h * w * a)
            .map(|i| obj.data()[(i % a) * h * w + i / a])
            .collect();
        let mut order: Vec<usize> = (0..logits.len()).collect();
        order.sort_by(|&i, &j| logits[j].total_cmp(&logits[i]));
        order.truncate(PRE_NMS_TOP_N);
        let layout = DeltaLayout::ConvHead { anchors: a, h, w };
        let decoded = decode_boxes_ref(deltas, anchors, layout, &BoxCoder::rpn(), Some(resized))?;
        for &i in &order {
            boxes.extend_from_slice(&decoded.data()[i * 4..i * 4 + 4]);
            scores.push(1.0 / (1.0 + (-logits[i]).exp()));
            level_of.push(l);
        }
    }
    let boxes = Tensor::new(vec![scores.len(), 4], boxes)?;
    let keep = remove_small_boxes(&boxes, MIN_SIZE)?;
    // score_thresh is 0: every sigmoid passes.
    let (boxes, scores, level_of) = super::select(&boxes, &scores, &level_of, &keep)?;
    let mut kept = batched_nms(backend, &boxes, &scores, &level_of, NMS_THRESH)?;
    kept.truncate(POST_NMS_TOP_N);
    Ok(super::select(&boxes, &scores, &level_of, &kept)?.0)
}
