//! YOLOv3 (Darknet-53 backbone, three heads) built from a Darknet cfg and
//! weights in safetensors under the names of `models::darknet`. The forward
//! pass returns the raw heads (the inputs of the `[yolo]` layers): for
//! yolov3.cfg `head0` at stride 32, `head1` at 16, `head2` at 8, each
//! `[N, 255, H/s, W/s]`.
//!
//! On the device every convolution has its batch norm folded in and its
//! activation fused; a `[shortcut]` is the residual epilogue of the
//! convolution before it (added after the activation), and a `[route]` of
//! several layers is one tensor the layers write their channel ranges of, so
//! the network runs without a copy or an elementwise kernel.

use std::path::Path;

use super::darknet::{bn_name, conv_name, Cfg, ConvWeights, LayerKind, BN_EPS};
use super::weights::{save, SaveDtype, Weights};
use crate::engine::{Gpu, GpuTensor, Pass};
use crate::error::{Error, Result};
use crate::ops::concat::concat_channels_ref;
use crate::ops::conv::conv2d::conv2d_ref;
use crate::ops::image::resample::{resize_into, resize_ref, Filter, FlowScale};
use crate::ops::nn::activation::activation_ref;
use crate::ops::nn::add::add_ref;
use crate::ops::nn::batch_norm::{batch_norm_ref, BatchNorm};
use crate::ops::KernelPolicy;
use crate::ops::{Activation, Channels, GpuConv2d, Residual};
use crate::tensor::Tensor;

/// Input sides must be multiples of this (the coarsest stride).
pub const STRIDE: usize = 32;

/// Host weights of every convolution of a cfg.
#[derive(Clone, Debug)]
pub struct YoloV3 {
    pub cfg: Cfg,
    /// Per layer, the convolution's parameters (None for other layers).
    pub convs: Vec<Option<ConvWeights>>,
}

fn conv_spec(kind: &LayerKind) -> (usize, usize, Activation) {
    match *kind {
        LayerKind::Conv {
            stride,
            pad,
            activation,
            ..
        } => (stride, pad, activation),
        _ => unreachable!("only called on convolutions"),
    }
}

impl YoloV3 {
    /// Load safetensors weights for `cfg`; missing, misshapen and unused
    /// tensors are errors naming the tensor.
    pub fn load(cfg: Cfg, path: impl AsRef<Path>) -> Result<Self> {
        let w = Weights::open(path)?;
        let model = Self::from_weights(cfg, &w)?;
        w.finish()?;
        Ok(model)
    }

    pub fn from_weights(cfg: Cfg, w: &Weights) -> Result<Self> {
        let root = w.root();
        let mut convs = vec![None; cfg.layers.len()];
        for (i, shape, has_bn) in cfg.convs() {
            let c = root.pp(conv_name(i));
            let f = shape[0];
            let (bias, bn) = if has_bn {
                let b = root.pp(bn_name(i));
                (None, Some(super::load_batch_norm(&b, f, BN_EPS)?))
            } else {
                (Some(c.tensor("bias", &[f])?), None)
            };
            convs[i] = Some(ConvWeights {
                weight: c.tensor("weight", &shape)?,
                bias,
                bn,
            });
        }
        Ok(YoloV3 { cfg, convs })
    }

    /// From the convolutions of a Darknet `.weights` file.
    pub fn from_darknet(cfg: Cfg, weights: Vec<(usize, ConvWeights)>) -> Self {
        let mut convs = vec![None; cfg.layers.len()];
        for (i, c) in weights {
            convs[i] = Some(c);
        }
        YoloV3 { cfg, convs }
    }

    /// Random weights (variance-preserving uniform) and batch-norm
    /// statistics, for tests and benchmarks.
    pub fn random(cfg: Cfg, seed: u64) -> Self {
        let mut convs = vec![None; cfg.layers.len()];
        let mut s = seed;
        let mut next = || {
            s = s.wrapping_add(1);
            s
        };
        for (i, shape, has_bn) in cfg.convs() {
            let f = shape[0];
            let fan_in = (shape[1] * shape[2] * shape[3]) as f32;
            let b = (3.0 / fan_in).sqrt();
            let weight = Tensor::random(&shape, next(), -b, b);
            convs[i] = Some(if has_bn {
                ConvWeights {
                    weight,
                    bias: None,
                    bn: Some(BatchNorm {
                        mean: Tensor::random(&[f], next(), -0.1, 0.1),
                        var: Tensor::random(&[f], next(), 0.5, 1.5),
                        gamma: Tensor::random(&[f], next(), 0.5, 1.0),
                        beta: Tensor::random(&[f], next(), -0.1, 0.1),
                        eps: BN_EPS,
                    }),
                }
            } else {
                ConvWeights {
                    weight,
                    bias: Some(Tensor::random(&[f], next(), -0.1, 0.1)),
                    bn: None,
                }
            });
        }
        YoloV3 { cfg, convs }
    }

    /// Every tensor under its safetensors name.
    pub fn named_tensors(&self) -> Vec<(String, &Tensor)> {
        let mut out = Vec::new();
        for (i, c) in self.convs.iter().enumerate() {
            let Some(c) = c else { continue };
            out.push((format!("{}.weight", conv_name(i)), &c.weight));
            if let Some(b) = &c.bias {
                out.push((format!("{}.bias", conv_name(i)), b));
            }
            if let Some(bn) = &c.bn {
                let p = bn_name(i);
                out.push((format!("{p}.weight"), &bn.gamma));
                out.push((format!("{p}.bias"), &bn.beta));
                out.push((format!("{p}.running_mean"), &bn.mean));
                out.push((format!("{p}.running_var"), &bn.var));
            }
        }
        out
    }

    pub fn parameters(&self) -> usize {
        self.named_tensors().iter().map(|(_, t)| t.len()).sum()
    }

    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        save(path, &self.named_tensors(), SaveDtype::F32)
    }

    /// CPU reference forward pass (batch norm separate, not folded): the raw
    /// heads, in `[yolo]` order.
    pub fn forward_cpu(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        check_input(&self.cfg, x.shape(), Some(x))?;
        let mut outs: Vec<Tensor> = Vec::with_capacity(self.cfg.layers.len());
        let mut heads = Vec::new();
        for (i, l) in self.cfg.layers.iter().enumerate() {
            let prev = if i == 0 { x } else { &outs[i - 1] };
            let y = match &l.kind {
                LayerKind::Conv { .. } => {
                    let c = self.convs[i].as_ref().expect("every conv has weights");
                    let (stride, pad, act) = conv_spec(&l.kind);
                    let mut y = conv2d_ref(
                        prev,
                        &c.weight,
                        c.bias.as_ref(),
                        (stride, stride),
                        (pad, pad),
                    )?;
                    if let Some(bn) = &c.bn {
                        y = batch_norm_ref(&y, bn)?;
                    }
                    activation_ref(&y, act)
                }
                LayerKind::Shortcut { from } => add_ref(prev, &outs[*from])?,
                LayerKind::Route { layers } => {
                    let parts: Vec<&Tensor> = layers.iter().map(|&r| &outs[r]).collect();
                    concat_channels_ref(&parts)?
                }
                LayerKind::Upsample { stride } => {
                    let [_, _, h, w] = <[usize; 4]>::try_from(prev.shape()).expect("4-D");
                    resize_ref(
                        prev,
                        h * stride,
                        w * stride,
                        Filter::Nearest,
                        FlowScale::NONE,
                    )?
                }
                LayerKind::Yolo(_) => {
                    heads.push(prev.clone());
                    prev.clone()
                }
            };
            outs.push(y);
        }
        Ok(heads)
    }
}

/// The input must be `[N, channels, H, W]` with H and W positive multiples
/// of 32, and finite.
pub fn check_input(cfg: &Cfg, shape: &[usize], data: Option<&Tensor>) -> Result<()> {
    match shape {
        [n, c, h, w]
            if *n > 0
                && *c == cfg.channels
                && *h > 0
                && *w > 0
                && h.is_multiple_of(STRIDE)
                && w.is_multiple_of(STRIDE) => {}
        _ => {
            return Err(Error::Invalid(format!(
            "YOLOv3 input must be [N, {}, H, W] with H and W multiples of {STRIDE}, got {shape:?}",
            cfg.channels
        )))
        }
    }
    match data {
        Some(t) => super::check_finite("YOLOv3", t),
        None => Ok(()),
    }
}

/// Where a layer's output lives on the device: a channel range of a tensor.
#[derive(Clone)]
struct Slot {
    tensor: usize,
    offset: usize,
    count: usize,
}

/// YOLOv3 on the device.
pub struct GpuYoloV3 {
    pub cfg: Cfg,
    convs: Vec<Option<GpuConv2d>>,
    /// Convolutions whose output is only the next layer's `[shortcut]`: they
    /// compute the shortcut's output directly.
    fused: Vec<bool>,
    weight_bytes: u64,
    kernels: KernelPolicy,
}

impl GpuYoloV3 {
    /// Load a cfg and safetensors weights straight to the device.
    pub fn load(gpu: &Gpu, cfg: Cfg, path: impl AsRef<Path>) -> Result<Self> {
        Self::new(gpu, &YoloV3::load(cfg, path)?)
    }

    pub fn new(gpu: &Gpu, model: &YoloV3) -> Result<Self> {
        let cfg = model.cfg.clone();
        let n = cfg.layers.len();
        // Consumers of every layer's output.
        let mut users: Vec<Vec<usize>> = vec![Vec::new(); n];
        for (i, l) in cfg.layers.iter().enumerate() {
            for src in l.inputs(i).into_iter().flatten() {
                users[src].push(i);
            }
        }
        let mut fused = vec![false; n];
        let mut convs = Vec::with_capacity(n);
        let mut weight_bytes = 0;
        for (i, l) in cfg.layers.iter().enumerate() {
            let conv = match &l.kind {
                LayerKind::Conv { .. } => {
                    let c = model.convs[i].as_ref().ok_or_else(|| {
                        Error::Invalid(format!("layer {i} (a convolution) has no weights"))
                    })?;
                    let (w, b) = match &c.bn {
                        Some(bn) => {
                            let (w, b) = bn.fold_into(&c.weight, c.bias.as_ref())?;
                            (w, Some(b))
                        }
                        None => (c.weight.clone(), c.bias.clone()),
                    };
                    let (stride, pad, _) = conv_spec(&l.kind);
                    weight_bytes += 4 * (w.len() + w.shape()[0]) as u64;
                    fused[i] = users[i] == [i + 1]
                        && matches!(cfg.layers[i + 1].kind, LayerKind::Shortcut { .. });
                    Some(GpuConv2d::new(
                        gpu,
                        &w,
                        b.as_ref(),
                        (stride, stride),
                        (pad, pad),
                    )?)
                }
                LayerKind::Shortcut { .. } if i == 0 || !fused[i - 1] => {
                    return Err(Error::Invalid(format!(
                        "{}:{}: a [shortcut] is only supported right after a convolution \
                         whose output nothing else reads",
                        cfg.path.display(),
                        l.line
                    )));
                }
                _ => None,
            };
            convs.push(conv);
        }
        Ok(GpuYoloV3 {
            cfg,
            convs,
            fused,
            weight_bytes,
            kernels: KernelPolicy::for_gpu(gpu)?,
        })
    }

    /// Choose the kernels by `kernels` instead of `KernelPolicy::for_gpu`'s.
    pub fn set_kernels(&mut self, kernels: KernelPolicy) {
        self.kernels = kernels;
    }

    /// Bytes of weights and biases on the device (before channel padding).
    pub fn weight_bytes(&self) -> u64 {
        self.weight_bytes
    }

    /// Record the forward pass of `x` (`[N, C, H, W]`); returns the raw heads.
    pub fn record(&self, pass: &mut Pass, x: &GpuTensor) -> Result<Vec<GpuTensor>> {
        check_input(&self.cfg, &x.shape, None)?;
        let [n, _, h, w] = <[usize; 4]>::try_from(x.shape.as_slice()).expect("checked");
        let shapes = self.cfg.shapes(h, w)?;
        let layers = &self.cfg.layers;
        let gpu = pass.gpu();
        let unsupported = |i: usize, what: &str| {
            Error::Invalid(format!(
                "{}:{}: layer {i}: {what}",
                self.cfg.path.display(),
                layers[i].line
            ))
        };
        // The layer that writes layer i's output: a fused convolution writes
        // its shortcut's, a one-layer route is its source's.
        let producer = |mut i: usize| loop {
            match &layers[i].kind {
                LayerKind::Route { layers: r } if r.len() == 1 => i = r[0],
                _ => return i,
            }
        };
        let mut tensors: Vec<GpuTensor> = vec![x.clone()];
        let mut slots: Vec<Option<Slot>> = vec![None; layers.len()];
        // Concatenations first: their inputs write into them when they run.
        for (i, l) in layers.iter().enumerate() {
            let LayerKind::Route { layers: r } = &l.kind else {
                continue;
            };
            if r.len() == 1 {
                continue;
            }
            let [c, rh, rw] = shapes[i];
            tensors.push(gpu.alloc(&[n, c, rh, rw])?);
            let t = tensors.len() - 1;
            slots[i] = Some(Slot {
                tensor: t,
                offset: 0,
                count: c,
            });
            let mut offset = 0;
            for &src in r {
                let p = producer(src);
                let writes = match layers[p].kind {
                    LayerKind::Conv { .. } => !self.fused[p],
                    LayerKind::Upsample { .. } => true,
                    LayerKind::Shortcut { .. } => true,
                    _ => false,
                };
                if !writes || slots[p].is_some() {
                    return Err(unsupported(
                        i,
                        "a route may only join convolutions, shortcuts and upsamplings \
                         that feed no other route",
                    ));
                }
                slots[p] = Some(Slot {
                    tensor: t,
                    offset,
                    count: shapes[p][0],
                });
                offset += shapes[p][0];
            }
        }
        let mut heads = Vec::new();
        let alloc_slot = |tensors: &mut Vec<GpuTensor>, i: usize| -> Result<Slot> {
            let [c, oh, ow] = shapes[i];
            tensors.push(gpu.alloc(&[n, c, oh, ow])?);
            Ok(Slot {
                tensor: tensors.len() - 1,
                offset: 0,
                count: c,
            })
        };
        let input_slot = Slot {
            tensor: 0,
            offset: 0,
            count: x.shape[1],
        };
        for (i, l) in layers.iter().enumerate() {
            let src = |slots: &[Option<Slot>], j: Option<usize>| -> Slot {
                match j {
                    None => input_slot.clone(),
                    Some(j) => slots[j]
                        .clone()
                        .unwrap_or_else(|| panic!("layer {i} input {j}")),
                }
            };
            // Shortcuts and routes read nothing here (a fused convolution's own
            // output has no slot), so only the others look up their input.
            let prev = |slots: &[Option<Slot>]| src(slots, i.checked_sub(1));
            match &l.kind {
                LayerKind::Conv { .. } => {
                    let conv = self.convs[i].as_ref().expect("built in new");
                    let (_, _, act) = conv_spec(&l.kind);
                    // A fused convolution produces its shortcut's output.
                    let (target, residual) = if self.fused[i] {
                        let LayerKind::Shortcut { from } = layers[i + 1].kind else {
                            unreachable!("fused onto a shortcut")
                        };
                        (i + 1, Some(src(&slots, Some(from))))
                    } else {
                        (i, None)
                    };
                    if slots[target].is_none() {
                        slots[target] = Some(alloc_slot(&mut tensors, target)?);
                    }
                    let out = slots[target].clone().expect("set above");
                    let input = &tensors[prev(&slots).tensor].shape;
                    let algo = conv.choose(&self.kernels, input)?;
                    pass.set_label(&format!("conv {i} {}x{}", conv.kh, conv.kw));
                    let ch = |s: &Slot| Channels::range(&tensors[s.tensor], s.offset, s.count);
                    conv.record_into(
                        pass,
                        ch(&prev(&slots)),
                        ch(&out),
                        residual.as_ref().map(|r| Residual::AfterActivation(ch(r))),
                        act,
                        algo,
                    )?;
                }
                LayerKind::Shortcut { .. } => {} // written by the fused convolution
                LayerKind::Route { layers: r } => {
                    if r.len() == 1 {
                        slots[i] = slots[producer(r[0])].clone();
                    }
                }
                LayerKind::Upsample { .. } => {
                    if slots[i].is_none() {
                        slots[i] = Some(alloc_slot(&mut tensors, i)?);
                    }
                    let (prev, out) = (prev(&slots), slots[i].clone().expect("set above"));
                    let [_, oh, ow] = shapes[i];
                    pass.set_label(&format!("upsample {i} to {oh}x{ow}"));
                    resize_into(
                        pass,
                        Channels::range(&tensors[prev.tensor], prev.offset, prev.count),
                        Channels::range(&tensors[out.tensor], out.offset, out.count),
                        Filter::Nearest,
                        FlowScale::NONE,
                    )?;
                }
                LayerKind::Yolo(_) => {
                    let prev = prev(&slots);
                    let t = &tensors[prev.tensor];
                    if prev.offset != 0 || prev.count != t.shape[1] {
                        return Err(unsupported(i, "a head must be a whole tensor"));
                    }
                    heads.push(t.clone());
                    slots[i] = Some(prev);
                }
            }
        }
        Ok(heads)
    }

    /// Upload, run in one submission, read the heads back.
    pub fn forward(&self, gpu: &Gpu, x: &Tensor) -> Result<Vec<Tensor>> {
        check_input(&self.cfg, x.shape(), Some(x))?;
        let gx = gpu.upload(x)?;
        let mut pass = gpu.pass();
        let heads = self.record(&mut pass, &gx)?;
        let refs: Vec<&GpuTensor> = heads.iter().collect();
        pass.finish(&refs)
    }

    /// The same, each dispatch timed on its own.
    pub fn forward_profiled(
        &self,
        gpu: &Gpu,
        x: &Tensor,
    ) -> Result<(Vec<Tensor>, Vec<crate::engine::StepTime>)> {
        let gx = gpu.upload(x)?;
        let mut pass = gpu.pass();
        let heads = self.record(&mut pass, &gx)?;
        let refs: Vec<&GpuTensor> = heads.iter().collect();
        pass.finish_profiled(&refs)
    }
}
