//! Faster R-CNN as torchvision's `fasterrcnn_resnet50_fpn` (v1, COCO), from
//! its state dict in safetensors under torchvision's names
//! (`backbone.body.*`, `backbone.fpn.*`, `rpn.head.*`, `roi_heads.*`).
//!
//! One stage per file: `transform` (normalise, resize, pad; CPU), `backbone`
//! (ResNet-50, batch norms folded at load), `fpn`, `rpn` (head and
//! proposals) and `roi_heads` (pooling, box head, detections). The
//! convolutions run on the device; top-k, sorting and the NMS sweep stay on
//! the CPU after the objectness and the class scores are read back.

pub mod backbone;
pub mod fpn;
pub mod roi_heads;
pub mod rpn;
pub mod transform;

use std::path::Path;

use self::backbone::{Backbone, GpuBackbone};
use self::fpn::{Fpn, GpuFpn};
use self::roi_heads::{Detections, GpuRoiHeads, RoiHeads};
use self::rpn::{GpuRpnHead, RpnHead};
use self::transform::{Prepared, Transform};
use super::weights::Weights;
use super::Scope;
use crate::engine::{Gpu, GpuTensor, Pass};
use crate::error::{Error, Result};
use crate::ops::conv::conv2d::conv2d_ref;
use crate::ops::detect::nms;
use crate::ops::nn::activation::activation_ref;
use crate::ops::nn::add::add_ref;
use crate::ops::shape::ConvGeom;
use crate::ops::{Activation, Backend, GpuConv2d, KernelPolicy};
use crate::tensor::Tensor;

/// FrozenBatchNorm2d's epsilon.
const BN_EPS: f32 = 1e-5;
/// Prefixes stripped on load (a checkpoint saved from a DataParallel model).
pub const PREFIXES: [&str; 1] = ["module."];

/// A convolution with its bias (a folded batch norm's, where it had one).
#[derive(Clone, Debug)]
pub struct Conv {
    pub weight: Tensor,
    pub bias: Tensor,
    pub stride: usize,
    pub pad: usize,
}

impl Conv {
    /// `weight` and `bias` in scope `s`.
    fn load(s: &Scope, shape: [usize; 4], stride: usize, pad: usize) -> Result<Conv> {
        Ok(Conv {
            weight: s.tensor("weight", &shape)?,
            bias: s.tensor("bias", &[shape[0]])?,
            stride,
            pad,
        })
    }

    /// The bias-free conv `conv` of scope `s` with the batch norm `bn` folded in.
    fn load_bn(
        s: &Scope,
        conv: &str,
        bn: &str,
        shape: [usize; 4],
        stride: usize,
        pad: usize,
    ) -> Result<Conv> {
        let weight = s.pp(conv).tensor("weight", &shape)?;
        let bn = super::load_batch_norm(&s.pp(bn), shape[0], BN_EPS)?;
        let (weight, bias) = bn.fold_into(&weight, None)?;
        Ok(Conv {
            weight,
            bias,
            stride,
            pad,
        })
    }

    /// CPU reference: conv, `residual` added, then `act`.
    pub(crate) fn cpu(
        &self,
        x: &Tensor,
        act: Activation,
        residual: Option<&Tensor>,
    ) -> Result<Tensor> {
        let s = (self.stride, self.stride);
        let p = (self.pad, self.pad);
        let mut y = conv2d_ref(x, &self.weight, Some(&self.bias), s, p)?;
        if let Some(r) = residual {
            y = add_ref(&y, r)?;
        }
        Ok(activation_ref(&y, act))
    }

    pub(crate) fn gpu(&self, gpu: &Gpu) -> Result<GpuConv2d> {
        let s = (self.stride, self.stride);
        GpuConv2d::new(gpu, &self.weight, Some(&self.bias), s, (self.pad, self.pad))
    }

    /// Add this conv's multiply-adds on `input` to `total`; the output shape.
    fn count(&self, total: &mut u64, input: [usize; 4]) -> [usize; 4] {
        let w = self.weight.shape();
        let g = ConvGeom::new(
            input,
            [w[0], w[1], w[2], w[3]],
            (self.stride, self.stride),
            (self.pad, self.pad),
        )
        .expect("valid geometry");
        *total += g.macs();
        g.output_shape()
    }
}

/// A device conv with the kernel the policy picks for it.
pub(crate) fn record_conv(
    pass: &mut Pass,
    conv: &GpuConv2d,
    x: &GpuTensor,
    act: Activation,
    residual: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    let algo = conv.choose(&KernelPolicy::for_gpu(pass.gpu())?, &x.shape)?;
    conv.record(pass, x, residual, act, algo)
}

/// The rows `keep` of boxes `[N, 4]` and their scores and categories.
fn select(
    boxes: &Tensor,
    scores: &[f32],
    idxs: &[usize],
    keep: &[usize],
) -> Result<(Tensor, Vec<f32>, Vec<usize>)> {
    let b: Vec<f32> = keep
        .iter()
        .flat_map(|&i| boxes.data()[i * 4..i * 4 + 4].to_vec())
        .collect();
    Ok((
        Tensor::new(vec![keep.len(), 4], b)?,
        keep.iter().map(|&i| scores[i]).collect(),
        keep.iter().map(|&i| idxs[i]).collect(),
    ))
}

/// torchvision's `batched_nms` on the CPU: the coordinate trick up to 4000
/// coordinates, per-category NMS above (their kept sets can differ by the
/// rounding the offset adds, so the same choice is made here).
fn batched_nms(
    backend: Backend,
    boxes: &Tensor,
    scores: &[f32],
    idxs: &[usize],
    iou: f32,
) -> Result<Vec<usize>> {
    if boxes.len() > 4000 {
        // Per-category NMS has no device path; each category's sweep is short.
        return nms::batched_nms_per_category(boxes, scores, idxs, iou);
    }
    match backend {
        Backend::Gpu(gpu) => nms::batched_nms_gpu(gpu, boxes, scores, idxs, iou),
        Backend::Cpu => nms::batched_nms(boxes, scores, idxs, iou),
    }
}

/// The host weights of the whole detector.
#[derive(Clone, Debug)]
pub struct FasterRcnn {
    pub backbone: Backbone,
    pub fpn: Fpn,
    pub rpn: RpnHead,
    pub roi_heads: RoiHeads,
}

/// Everything `dtp infer fasterrcnn` writes.
#[derive(Clone, Debug)]
pub struct FasterRcnnOutputs {
    /// The five FPN levels `[256, H, W]` (`0`..`3`, `pool`) of the padded image.
    pub features: Vec<Tensor>,
    /// Per level, the RPN head's objectness `[3, H, W]` and deltas `[12, H, W]`.
    pub rpn: Vec<(Tensor, Tensor)>,
    /// `[K, 4]` in the resized image's pixels, best first.
    pub proposals: Tensor,
    /// Final detections in the input image's pixels.
    pub detections: Detections,
}

/// An image must be `[3, H, W]` with H, W > 0, finite.
pub fn check_image(shape: &[usize], data: Option<&Tensor>) -> Result<()> {
    match shape {
        [3, h, w] if *h > 0 && *w > 0 => {}
        _ => {
            return Err(Error::Invalid(format!(
                "Faster R-CNN input must be [3, H, W] (RGB in 0..1) with H, W > 0, got {shape:?}"
            )))
        }
    }
    match data {
        Some(t) => super::check_finite("Faster R-CNN", t),
        None => Ok(()),
    }
}

/// Drop the batch dimension of `[1, C, H, W]`.
fn unbatch(t: Tensor) -> Result<Tensor> {
    let s = t.shape()[1..].to_vec();
    t.reshape(&s)
}

impl FasterRcnn {
    /// Load from safetensors with torchvision's names; a missing, misshapen
    /// or unused tensor is an error naming it.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        Weights::load(path, &PREFIXES, Self::from_weights).map(|(model, _)| model)
    }

    pub fn from_weights(w: &Weights) -> Result<Self> {
        Self::from_weights_as(w, "Faster R-CNN", roi_heads::CLASSES)
    }

    /// The detector of a torchvision state dict whose box predictor has
    /// `classes` classes (Keypoint R-CNN's: 2); `model` names it in errors.
    pub fn from_weights_as(w: &Weights, model: &str, classes: usize) -> Result<Self> {
        let root = w.root();
        if !root.contains("backbone.body.conv1.weight") {
            let some: Vec<&str> = w.keys().take(3).collect();
            return Err(Error::tensor(
                w.path(),
                "backbone.body.conv1.weight",
                format!(
                    "missing: not a torchvision {model} state dict (it holds e.g. {})",
                    some.join(", ")
                ),
            ));
        }
        Ok(FasterRcnn {
            backbone: Backbone::load(&root.pp("backbone.body"))?,
            fpn: Fpn::load(&root.pp("backbone.fpn"))?,
            rpn: RpnHead::load(&root.pp("rpn.head"))?,
            roi_heads: RoiHeads::load(&root.pp("roi_heads"), classes)?,
        })
    }

    /// CPU reference of the whole detector on `image` `[3, H, W]`.
    pub fn forward_cpu(&self, image: &Tensor, t: &Transform) -> Result<FasterRcnnOutputs> {
        let s = self.stages_cpu(image, t)?;
        finish(s.features, s.rpn, s.proposals, s.detections, &s.prepared)
    }

    /// The five FPN levels `[1, 256, H, W]` of a prepared image (CPU).
    pub fn features_cpu(&self, p: &Prepared) -> Result<Vec<Tensor>> {
        let body = self.backbone.forward_cpu(&p.tensor)?;
        self.fpn.forward_cpu(&body)
    }

    /// `forward_cpu` with its stages kept, the detections in the resized
    /// image's pixels.
    pub fn stages_cpu(&self, image: &Tensor, t: &Transform) -> Result<Stages<Tensor>> {
        check_image(image.shape(), Some(image))?;
        let p = t.prepare(image)?;
        let features = self.features_cpu(&p)?;
        let head = self.rpn.forward_cpu(&features)?;
        let proposals = rpn::proposals(Backend::Cpu, &head, padded(&p), p.resized)?;
        let detections = if proposals.shape()[0] == 0 {
            empty_detections()?
        } else {
            let (logits, deltas) = self
                .roi_heads
                .forward_cpu(&features, &proposals, p.resized)?;
            roi_heads::postprocess(Backend::Cpu, &logits, &deltas, &proposals, p.resized)?
        };
        Ok(Stages {
            features,
            rpn: head,
            proposals,
            detections,
            prepared: p,
        })
    }

    /// Multiply-adds of the convolutions and linear layers for an `h x w`
    /// image under `t`, with `proposals` RoIs.
    pub fn macs(&self, h: usize, w: usize, t: &Transform, proposals: usize) -> u64 {
        let [rh, rw] = t.resized_size(h, w);
        let d = transform::DIVISIBLE;
        let (ph, pw) = (rh.div_ceil(d) * d, rw.div_ceil(d) * d);
        let body: Vec<[usize; 4]> = (0..4)
            .map(|i| {
                let s = 4 << i;
                let c = backbone::CHANNELS[i];
                [1, c, ph.div_ceil(s), pw.div_ceil(s)]
            })
            .collect();
        let mut levels: Vec<[usize; 4]> = body.iter().map(|s| [1, 256, s[2], s[3]]).collect();
        let last = levels[3];
        levels.push([1, 256, last[2].div_ceil(2), last[3].div_ceil(2)]);
        self.backbone.macs(ph, pw)
            + self.fpn.macs(&body)
            + self.rpn.macs(&levels)
            + self.roi_heads.macs(proposals)
    }
}

/// One image through the detector, each stage's result kept.
pub struct Stages<F> {
    /// The five FPN levels (`0`..`3`, `pool`), `[1, 256, H, W]`.
    pub features: Vec<F>,
    /// Per level, the RPN head's objectness and deltas, `[1, A, H, W]`.
    pub rpn: Vec<(Tensor, Tensor)>,
    /// `[K, 4]` in the resized image's pixels.
    pub proposals: Tensor,
    /// The final detections, still in the resized image's pixels.
    pub detections: Detections,
    pub prepared: Prepared,
}

fn padded(p: &Prepared) -> [usize; 2] {
    [p.tensor.shape()[2], p.tensor.shape()[3]]
}

fn empty_detections() -> Result<Detections> {
    Ok(Detections {
        boxes: Tensor::new(vec![0, 4], vec![])?,
        scores: vec![],
        labels: vec![],
    })
}

/// Batch dims dropped, the boxes mapped back to the input image.
fn finish(
    features: Vec<Tensor>,
    head: Vec<(Tensor, Tensor)>,
    proposals: Tensor,
    mut detections: Detections,
    p: &Prepared,
) -> Result<FasterRcnnOutputs> {
    transform::boxes_to_original(&mut detections.boxes, p);
    Ok(FasterRcnnOutputs {
        features: features.into_iter().map(unbatch).collect::<Result<_>>()?,
        rpn: head
            .into_iter()
            .map(|(o, d)| Ok((unbatch(o)?, unbatch(d)?)))
            .collect::<Result<_>>()?,
        proposals,
        detections,
    })
}

/// Seconds of the last device run, by stage (wall clock on the host).
#[derive(Clone, Copy, Debug, Default)]
pub struct StageTimes {
    /// Normalise, resize and pad (CPU).
    pub transform: f64,
    /// Backbone, FPN and RPN head in one submission, with the read-back.
    pub features: f64,
    /// Anchors, decoding, top-n, clipping and NMS (host and device).
    pub proposals: f64,
    /// MultiScaleRoIAlign and the box head (device).
    pub box_head: f64,
    /// Box decoding, thresholds and per-class NMS.
    pub detections: f64,
}

/// The detector on the device.
pub struct GpuFasterRcnn {
    backbone: GpuBackbone,
    fpn: GpuFpn,
    rpn: GpuRpnHead,
    roi_heads: GpuRoiHeads,
    last_times: std::cell::Cell<StageTimes>,
}

impl GpuFasterRcnn {
    pub fn new(gpu: &Gpu, m: &FasterRcnn) -> Result<Self> {
        Ok(GpuFasterRcnn {
            backbone: GpuBackbone::new(gpu, &m.backbone)?,
            fpn: GpuFpn::new(gpu, &m.fpn)?,
            rpn: GpuRpnHead::new(gpu, &m.rpn)?,
            roi_heads: GpuRoiHeads::new(gpu, &m.roi_heads)?,
            last_times: Default::default(),
        })
    }

    /// The stages of the last `forward` or `detect`.
    pub fn last_times(&self) -> StageTimes {
        self.last_times.get()
    }

    /// Two submissions: backbone, FPN and RPN head (the features stay on the
    /// device), then, after the proposals on the host, RoIAlign and the box head.
    pub fn forward(&self, gpu: &Gpu, image: &Tensor, t: &Transform) -> Result<FasterRcnnOutputs> {
        let (s, host_features) = self.stages(gpu, image, t, true)?;
        finish(host_features, s.rpn, s.proposals, s.detections, &s.prepared)
    }

    /// `forward` without reading the features back: the final detections.
    pub fn detect(&self, gpu: &Gpu, image: &Tensor, t: &Transform) -> Result<Detections> {
        let (s, _) = self.stages(gpu, image, t, false)?;
        let mut detections = s.detections;
        transform::boxes_to_original(&mut detections.boxes, &s.prepared);
        Ok(detections)
    }

    /// Record the backbone and the FPN on the prepared image `x`: the five
    /// levels (`0`..`3`, `pool`).
    pub fn record_features(&self, pass: &mut Pass, x: &GpuTensor) -> Result<Vec<GpuTensor>> {
        let body = self.backbone.record(pass, x)?;
        self.fpn.record(pass, &body)
    }

    /// The whole detector with the FPN levels left on the device, and, with
    /// `features_out`, read back too (else that list is empty).
    pub fn stages(
        &self,
        gpu: &Gpu,
        image: &Tensor,
        t: &Transform,
        features_out: bool,
    ) -> Result<(Stages<GpuTensor>, Vec<Tensor>)> {
        check_image(image.shape(), Some(image))?;
        let mut times = StageTimes::default();
        let mut clock = std::time::Instant::now();
        let mut lap = || {
            let s = clock.elapsed().as_secs_f64();
            clock = std::time::Instant::now();
            s
        };
        let p = t.prepare(image)?;
        times.transform = lap();
        let x = gpu.upload(&p.tensor)?;
        let mut pass = gpu.pass();
        let features = self.record_features(&mut pass, &x)?;
        let head = self.rpn.record(&mut pass, &features)?;
        let mut wanted: Vec<&GpuTensor> = Vec::new();
        if features_out {
            wanted.extend(features.iter());
        }
        for (o, d) in &head {
            wanted.push(o);
            wanted.push(d);
        }
        let mut read = pass.finish(&wanted)?.into_iter();
        let n = if features_out { features.len() } else { 0 };
        let host_features: Vec<Tensor> = read.by_ref().take(n).collect();
        let mut host_head = Vec::new();
        while let (Some(o), Some(d)) = (read.next(), read.next()) {
            host_head.push((o, d));
        }
        times.features = lap();
        let backend = Backend::Gpu(gpu);
        let proposals = rpn::proposals(backend, &host_head, padded(&p), p.resized)?;
        times.proposals = lap();
        let detections = if proposals.shape()[0] == 0 {
            empty_detections()?
        } else {
            let mut pass = gpu.pass();
            let (logits, deltas) = self
                .roi_heads
                .record(&mut pass, &features, &proposals, p.resized)?;
            let mut out = pass.finish(&[&logits, &deltas])?.into_iter();
            let logits = roi_heads::boxes_last(out.next().expect("two outputs"))?;
            let deltas = roi_heads::boxes_last(out.next().expect("two outputs"))?;
            times.box_head = lap();
            roi_heads::postprocess(backend, &logits, &deltas, &proposals, p.resized)?
        };
        times.detections = lap();
        self.last_times.set(times);
        let stages = Stages {
            features,
            rpn: host_head,
            proposals,
            detections,
            prepared: p,
        };
        Ok((stages, host_features))
    }
}

/// Write `out` as safetensors with the names of `dtp infer fasterrcnn`:
/// `features.0..3`, `features.pool`, `rpn.objectness.L`, `rpn.deltas.L`,
/// `proposals`, `boxes`, `scores` (f32) and `labels` (int64).
pub fn save_outputs(path: &Path, out: &FasterRcnnOutputs) -> Result<()> {
    use safetensors::tensor::Dtype;
    let f32_bytes = |t: &Tensor| f32_bytes(t.data());
    let mut named: Vec<Named> = Vec::new();
    for (i, f) in out.features.iter().enumerate() {
        let name = if i == 4 {
            "features.pool".to_string()
        } else {
            format!("features.{i}")
        };
        named.push((name, Dtype::F32, f.shape().to_vec(), f32_bytes(f)));
    }
    for (l, (o, d)) in out.rpn.iter().enumerate() {
        named.push((
            format!("rpn.objectness.{l}"),
            Dtype::F32,
            o.shape().to_vec(),
            f32_bytes(o),
        ));
        named.push((
            format!("rpn.deltas.{l}"),
            Dtype::F32,
            d.shape().to_vec(),
            f32_bytes(d),
        ));
    }
    let det = &out.detections;
    named.push((
        "proposals".into(),
        Dtype::F32,
        out.proposals.shape().to_vec(),
        f32_bytes(&out.proposals),
    ));
    named.push((
        "boxes".into(),
        Dtype::F32,
        det.boxes.shape().to_vec(),
        f32_bytes(&det.boxes),
    ));
    let scores = self::f32_bytes(&det.scores);
    named.push(("scores".into(), Dtype::F32, vec![det.scores.len()], scores));
    let labels: Vec<u8> = det
        .labels
        .iter()
        .flat_map(|&v| (v as i64).to_le_bytes())
        .collect();
    named.push(("labels".into(), Dtype::I64, vec![det.labels.len()], labels));
    write_named(path, &named)
}

/// A tensor to write: name, dtype, shape and little-endian bytes.
pub(crate) type Named = (String, safetensors::tensor::Dtype, Vec<usize>, Vec<u8>);

/// The little-endian bytes of f32 values.
pub(crate) fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Write `named` as one safetensors file, atomically.
pub(crate) fn write_named(path: &Path, named: &[Named]) -> Result<()> {
    use safetensors::tensor::TensorView;
    let views = named
        .iter()
        .map(|(n, dt, s, b)| {
            TensorView::new(*dt, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| Error::tensor(path, n, format!("{e:?}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let bytes =
        safetensors::serialize(views, &None).map_err(|e| Error::file(path, format!("{e:?}")))?;
    crate::data::atomic::write_atomic(path, &bytes)
}
