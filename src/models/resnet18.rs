//! The DTP ResNet-18: torchvision's ResNet-18 with `conv1` taking the 2m
//! channels of a flow stack (with bias) and `fc` giving the 30 corrections.

use std::path::Path;

use super::weights::{save, SaveDtype, Scope, Weights};
use crate::engine::{Gpu, GpuTensor, Pass};
use crate::error::{Error, Result};
use crate::ops::batch_norm::{batch_norm_ref, BatchNorm};
use crate::ops::conv2d::conv2d_ref;
use crate::ops::linear::{linear_ref, GpuLinear};
use crate::ops::pool::{global_avg_pool, global_avg_pool_ref, max_pool2d, max_pool2d_ref};
use crate::ops::{activation::activation_ref, Activation, ConvAlgo, GpuConv2d};
use crate::tensor::Tensor;

/// Outputs of the head: 15 x offsets then 15 y offsets.
pub const OUTPUTS: usize = 30;
const BN_EPS: f32 = 1e-5;
/// Prefixes of checkpoints from the public reference code, stripped on load.
pub const PREFIXES: [&str; 3] = ["module.resnet18.", "resnet18.", "module."];

#[derive(Clone, Debug)]
pub struct Conv {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub stride: usize,
    pub pad: usize,
}

#[derive(Clone, Debug)]
pub struct BasicBlock {
    pub conv1: Conv,
    pub bn1: BatchNorm,
    pub conv2: Conv,
    pub bn2: BatchNorm,
    pub downsample: Option<(Conv, BatchNorm)>,
}

#[derive(Clone, Debug)]
pub struct ResNet18 {
    /// Input channels: 2m for a stack of m flows, 3 for an RGB crop.
    pub in_channels: usize,
    pub conv1: Conv,
    pub bn1: BatchNorm,
    /// layer1..layer4, two blocks each.
    pub layers: Vec<Vec<BasicBlock>>,
    pub fc_weight: Tensor,
    pub fc_bias: Tensor,
}

const WIDTHS: [usize; 4] = [64, 128, 256, 512];

fn load_bn(s: &Scope, c: usize) -> Result<BatchNorm> {
    Ok(BatchNorm {
        gamma: s.tensor("weight", &[c])?,
        beta: s.tensor("bias", &[c])?,
        mean: s.tensor("running_mean", &[c])?,
        var: s.tensor("running_var", &[c])?,
        eps: BN_EPS,
    })
}

fn load_conv(s: &Scope, shape: [usize; 4], stride: usize, pad: usize, bias: bool) -> Result<Conv> {
    Ok(Conv {
        weight: s.tensor("weight", &shape)?,
        bias: if bias {
            Some(s.tensor("bias", &[shape[0]])?)
        } else {
            None
        },
        stride,
        pad,
    })
}

impl ResNet18 {
    /// Load from safetensors with torchvision names (prefixes in `PREFIXES` accepted).
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let mut w = Weights::open(path)?;
        w.strip_common_prefix(&PREFIXES);
        let model = Self::from_weights(&w)?;
        w.finish()?;
        Ok(model)
    }

    pub fn from_weights(w: &Weights) -> Result<Self> {
        let root = w.root();
        let c1 = root.shape("conv1.weight")?;
        let in_channels = match c1.as_slice() {
            [64, c, 7, 7] if *c > 0 => *c,
            _ => {
                return Err(Error::tensor(
                    w.path(),
                    "conv1.weight",
                    format!(
                    "expected shape [64, C, 7, 7] (C = 2m flow channels, or 3 for RGB), found {c1:?}"
                ),
                ))
            }
        };
        let conv1 = load_conv(&root.pp("conv1"), [64, in_channels, 7, 7], 2, 3, true)?;
        let bn1 = load_bn(&root.pp("bn1"), 64)?;
        let mut layers = Vec::new();
        let mut cin = 64;
        for (li, &c) in WIDTHS.iter().enumerate() {
            let layer = root.pp(format!("layer{}", li + 1));
            let mut blocks = Vec::new();
            for bi in 0..2 {
                let b = layer.pp(bi);
                let stride = if bi == 0 && li > 0 { 2 } else { 1 };
                let bcin = if bi == 0 { cin } else { c };
                let downsample = if bi == 0 && (stride != 1 || cin != c) {
                    let d = b.pp("downsample");
                    Some((
                        load_conv(&d.pp(0), [c, bcin, 1, 1], stride, 0, false)?,
                        load_bn(&d.pp(1), c)?,
                    ))
                } else {
                    None
                };
                blocks.push(BasicBlock {
                    conv1: load_conv(&b.pp("conv1"), [c, bcin, 3, 3], stride, 1, false)?,
                    bn1: load_bn(&b.pp("bn1"), c)?,
                    conv2: load_conv(&b.pp("conv2"), [c, c, 3, 3], 1, 1, false)?,
                    bn2: load_bn(&b.pp("bn2"), c)?,
                    downsample,
                });
            }
            layers.push(blocks);
            cin = c;
        }
        Ok(ResNet18 {
            in_channels,
            conv1,
            bn1,
            layers,
            fc_weight: root.tensor("fc.weight", &[OUTPUTS, 512])?,
            fc_bias: root.tensor("fc.bias", &[OUTPUTS])?,
        })
    }

    /// Random weights and batch-norm statistics (variance-preserving
    /// uniform init), for tests and benchmarks.
    pub fn random(in_channels: usize, seed: u64) -> Self {
        let mut s = seed;
        let mut next = || {
            s = s.wrapping_add(1);
            s
        };
        let mut conv = |shape: [usize; 4], stride, pad, bias: bool| {
            let fan_in = (shape[1] * shape[2] * shape[3]) as f32;
            let b = (3.0 / fan_in).sqrt();
            Conv {
                weight: Tensor::random(&shape, next(), -b, b),
                bias: bias.then(|| Tensor::random(&[shape[0]], next(), -0.1, 0.1)),
                stride,
                pad,
            }
        };
        let mut s2 = seed ^ 0xB0B;
        let mut bn = |c: usize| {
            s2 += 4;
            BatchNorm {
                mean: Tensor::random(&[c], s2, -0.1, 0.1),
                var: Tensor::random(&[c], s2 + 1, 0.5, 1.5),
                gamma: Tensor::random(&[c], s2 + 2, 0.5, 1.5),
                beta: Tensor::random(&[c], s2 + 3, -0.1, 0.1),
                eps: BN_EPS,
            }
        };
        let conv1 = conv([64, in_channels, 7, 7], 2, 3, true);
        let bn1 = bn(64);
        let mut layers = Vec::new();
        let mut cin = 64;
        for (li, &c) in WIDTHS.iter().enumerate() {
            let mut blocks = Vec::new();
            for bi in 0..2 {
                let stride = if bi == 0 && li > 0 { 2 } else { 1 };
                let bcin = if bi == 0 { cin } else { c };
                let downsample =
                    (bi == 0 && li > 0).then(|| (conv([c, bcin, 1, 1], stride, 0, false), bn(c)));
                blocks.push(BasicBlock {
                    conv1: conv([c, bcin, 3, 3], stride, 1, false),
                    bn1: bn(c),
                    conv2: conv([c, c, 3, 3], 1, 1, false),
                    bn2: bn(c),
                    downsample,
                });
            }
            layers.push(blocks);
            cin = c;
        }
        let b = (1.0f32 / 512.0).sqrt();
        ResNet18 {
            in_channels,
            conv1,
            bn1,
            layers,
            fc_weight: Tensor::random(&[OUTPUTS, 512], seed ^ 0xFC, -b, b),
            fc_bias: Tensor::random(&[OUTPUTS], seed ^ 0xFCB, -0.1, 0.1),
        }
    }

    /// Every tensor under its torchvision name.
    pub fn named_tensors(&self) -> Vec<(String, &Tensor)> {
        let mut out: Vec<(String, &Tensor)> = Vec::new();
        fn conv<'a>(out: &mut Vec<(String, &'a Tensor)>, p: &str, c: &'a Conv) {
            out.push((format!("{p}.weight"), &c.weight));
            if let Some(b) = &c.bias {
                out.push((format!("{p}.bias"), b));
            }
        }
        fn bn<'a>(out: &mut Vec<(String, &'a Tensor)>, p: &str, b: &'a BatchNorm) {
            out.push((format!("{p}.weight"), &b.gamma));
            out.push((format!("{p}.bias"), &b.beta));
            out.push((format!("{p}.running_mean"), &b.mean));
            out.push((format!("{p}.running_var"), &b.var));
        }
        conv(&mut out, "conv1", &self.conv1);
        bn(&mut out, "bn1", &self.bn1);
        for (li, layer) in self.layers.iter().enumerate() {
            for (bi, b) in layer.iter().enumerate() {
                let p = format!("layer{}.{bi}", li + 1);
                conv(&mut out, &format!("{p}.conv1"), &b.conv1);
                bn(&mut out, &format!("{p}.bn1"), &b.bn1);
                conv(&mut out, &format!("{p}.conv2"), &b.conv2);
                bn(&mut out, &format!("{p}.bn2"), &b.bn2);
                if let Some((c, n)) = &b.downsample {
                    conv(&mut out, &format!("{p}.downsample.0"), c);
                    bn(&mut out, &format!("{p}.downsample.1"), n);
                }
            }
        }
        out.push(("fc.weight".into(), &self.fc_weight));
        out.push(("fc.bias".into(), &self.fc_bias));
        out
    }

    /// Visit every tensor under its torchvision name, mutably, in the order
    /// of `named_tensors` (training init and gradient checks).
    pub fn for_each_tensor_mut(&mut self, mut f: impl FnMut(&str, &mut Tensor)) {
        fn conv(f: &mut dyn FnMut(&str, &mut Tensor), p: &str, c: &mut Conv) {
            f(&format!("{p}.weight"), &mut c.weight);
            if let Some(b) = &mut c.bias {
                f(&format!("{p}.bias"), b);
            }
        }
        fn bn(f: &mut dyn FnMut(&str, &mut Tensor), p: &str, b: &mut BatchNorm) {
            f(&format!("{p}.weight"), &mut b.gamma);
            f(&format!("{p}.bias"), &mut b.beta);
            f(&format!("{p}.running_mean"), &mut b.mean);
            f(&format!("{p}.running_var"), &mut b.var);
        }
        conv(&mut f, "conv1", &mut self.conv1);
        bn(&mut f, "bn1", &mut self.bn1);
        for (li, layer) in self.layers.iter_mut().enumerate() {
            for (bi, b) in layer.iter_mut().enumerate() {
                let p = format!("layer{}.{bi}", li + 1);
                conv(&mut f, &format!("{p}.conv1"), &mut b.conv1);
                bn(&mut f, &format!("{p}.bn1"), &mut b.bn1);
                conv(&mut f, &format!("{p}.conv2"), &mut b.conv2);
                bn(&mut f, &format!("{p}.bn2"), &mut b.bn2);
                if let Some((c, n)) = &mut b.downsample {
                    conv(&mut f, &format!("{p}.downsample.0"), c);
                    bn(&mut f, &format!("{p}.downsample.1"), n);
                }
            }
        }
        f("fc.weight", &mut self.fc_weight);
        f("fc.bias", &mut self.fc_bias);
    }

    /// Save as safetensors, each name prefixed with `prefix` (e.g. "module.resnet18.").
    pub fn save(&self, path: impl AsRef<Path>, prefix: &str, dtype: SaveDtype) -> Result<()> {
        let named: Vec<(String, &Tensor)> = self
            .named_tensors()
            .into_iter()
            .map(|(n, t)| (format!("{prefix}{n}"), t))
            .collect();
        save(path, &named, dtype)
    }

    /// The input must be `[N, 2m, H, W]` and finite.
    pub fn check_input(&self, shape: &[usize], data: Option<&Tensor>) -> Result<()> {
        match shape {
            [n, c, h, w] if *n > 0 && *c == self.in_channels && *h > 0 && *w > 0 => {}
            _ => {
                return Err(Error::Invalid(format!(
                    "ResNet-18 input must be [N, {}, H, W] (the model's input channels), got {shape:?}",
                    self.in_channels
                )))
            }
        }
        if let Some(i) = data.and_then(|t| t.first_non_finite()) {
            let t = data.unwrap();
            return Err(Error::Invalid(format!(
                "ResNet-18 input has a non-finite value {} at index {:?}",
                t.data()[i],
                t.unravel(i)
            )));
        }
        Ok(())
    }

    /// CPU reference forward pass: batch norm kept separate (not folded).
    pub fn forward_cpu(&self, x: &Tensor) -> Result<Tensor> {
        self.check_input(x.shape(), Some(x))?;
        let conv = |x: &Tensor, c: &Conv| {
            conv2d_ref(
                x,
                &c.weight,
                c.bias.as_ref(),
                (c.stride, c.stride),
                (c.pad, c.pad),
            )
        };
        let relu = |x: Tensor| activation_ref(&x, Activation::Relu);
        let mut h = relu(batch_norm_ref(&conv(x, &self.conv1)?, &self.bn1)?);
        h = max_pool2d_ref(&h, 3, 2, 1)?;
        for layer in &self.layers {
            for b in layer {
                let identity = match &b.downsample {
                    Some((c, n)) => batch_norm_ref(&conv(&h, c)?, n)?,
                    None => h.clone(),
                };
                let y = relu(batch_norm_ref(&conv(&h, &b.conv1)?, &b.bn1)?);
                let y = batch_norm_ref(&conv(&y, &b.conv2)?, &b.bn2)?;
                h = relu(crate::ops::add::add_ref(&y, &identity)?);
            }
        }
        let pooled = global_avg_pool_ref(&h)?;
        linear_ref(&pooled, &self.fc_weight, Some(&self.fc_bias))
    }

    /// Multiply-adds of one forward pass at `h x w` per stack.
    pub fn macs(&self, h: usize, w: usize) -> u64 {
        use crate::ops::shape::Conv2dGeom;
        let mut total = 0u64;
        let mut shape = [1, self.in_channels, h, w];
        let mut add = |shape: [usize; 4], c: &Conv| -> [usize; 4] {
            let ws = c.weight.shape();
            let g = Conv2dGeom::new(
                shape,
                [ws[0], ws[1], ws[2], ws[3]],
                (c.stride, c.stride),
                (c.pad, c.pad),
            )
            .expect("valid geometry");
            total += g.macs();
            g.output_shape()
        };
        shape = add(shape, &self.conv1);
        shape = crate::ops::pool::max_pool2d_shape(&shape, 3, 2, 1).expect("valid pool");
        for layer in &self.layers {
            for b in layer {
                if let Some((c, _)) = &b.downsample {
                    add(shape, c);
                }
                let s = add(shape, &b.conv1);
                shape = add(s, &b.conv2);
            }
        }
        total + (512 * OUTPUTS) as u64
    }
}

struct GpuBlock {
    conv1: GpuConv2d,
    conv2: GpuConv2d,
    downsample: Option<GpuConv2d>,
}

/// The ResNet-18 on the device, batch norms folded into the convolutions.
pub struct GpuResNet18 {
    pub in_channels: usize,
    conv1: GpuConv2d,
    blocks: Vec<GpuBlock>,
    fc: GpuLinear,
    /// `None`: each convolution's kernel by `ConvAlgo::for_layer`, from its
    /// output channels and row width, as FlowNet2-CSS chooses (on CPU
    /// adapters the register-blocked kernels, several times faster here
    /// than the one-pixel `RegisterTiled` of `for_adapter`).
    algo: Option<ConvAlgo>,
}

impl GpuResNet18 {
    pub fn new(gpu: &Gpu, model: &ResNet18) -> Result<Self> {
        Self::build(gpu, model, None)
    }

    /// Every convolution with the kernel `algo`.
    pub fn with_algo(gpu: &Gpu, model: &ResNet18, algo: ConvAlgo) -> Result<Self> {
        Self::build(gpu, model, Some(algo))
    }

    fn build(gpu: &Gpu, model: &ResNet18, algo: Option<ConvAlgo>) -> Result<Self> {
        let folded = |c: &Conv, bn: &BatchNorm| -> Result<GpuConv2d> {
            let (w, b) = bn.fold_into(&c.weight, c.bias.as_ref())?;
            GpuConv2d::new(gpu, &w, Some(&b), (c.stride, c.stride), (c.pad, c.pad))
        };
        let mut blocks = Vec::new();
        for layer in &model.layers {
            for b in layer {
                blocks.push(GpuBlock {
                    conv1: folded(&b.conv1, &b.bn1)?,
                    conv2: folded(&b.conv2, &b.bn2)?,
                    downsample: b
                        .downsample
                        .as_ref()
                        .map(|(c, n)| folded(c, n))
                        .transpose()?,
                });
            }
        }
        Ok(GpuResNet18 {
            in_channels: model.in_channels,
            conv1: folded(&model.conv1, &model.bn1)?,
            blocks,
            fc: GpuLinear::new(gpu, &model.fc_weight, Some(&model.fc_bias))?,
            algo,
        })
    }

    /// Record the forward pass of `x` (`[N, 2m, H, W]`) into `pass`; the
    /// result `[N, 30]` stays on the device.
    pub fn record(&self, pass: &mut Pass, x: &GpuTensor) -> Result<GpuTensor> {
        match x.shape.as_slice() {
            [n, c, h, w] if *n > 0 && *c == self.in_channels && *h > 0 && *w > 0 => {}
            s => {
                return Err(Error::Invalid(format!(
                    "ResNet-18 input must be [N, {}, H, W], got {s:?}",
                    self.in_channels
                )))
            }
        }
        let gpu = pass.gpu();
        let a = |c: &GpuConv2d, x: &GpuTensor| -> Result<ConvAlgo> {
            Ok(match self.algo {
                Some(a) => a,
                None => ConvAlgo::for_layer(gpu, c.cout, c.geom(&x.shape)?.wo),
            })
        };
        let mut h = self
            .conv1
            .record(pass, x, None, Activation::Relu, a(&self.conv1, x)?)?;
        h = max_pool2d(pass, &h, 3, 2, 1)?;
        for b in &self.blocks {
            let identity = match &b.downsample {
                Some(d) => d.record(pass, &h, None, Activation::None, a(d, &h)?)?,
                None => h.clone(),
            };
            let y = b
                .conv1
                .record(pass, &h, None, Activation::Relu, a(&b.conv1, &h)?)?;
            h = b.conv2.record(
                pass,
                &y,
                Some(&identity),
                Activation::Relu,
                a(&b.conv2, &y)?,
            )?;
        }
        let pooled = global_avg_pool(pass, &h)?;
        self.fc.record(pass, &pooled)
    }

    /// Upload, run in one submission, read back.
    pub fn forward(&self, gpu: &Gpu, x: &Tensor) -> Result<Tensor> {
        if let Some(i) = x.first_non_finite() {
            return Err(Error::Invalid(format!(
                "ResNet-18 input has a non-finite value {} at index {:?}",
                x.data()[i],
                x.unravel(i)
            )));
        }
        let gx = gpu.upload(x)?;
        let mut pass = gpu.pass();
        let y = self.record(&mut pass, &gx)?;
        Ok(pass.finish(&[&y])?.remove(0))
    }
}
