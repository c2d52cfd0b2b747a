//! The DTP ResNet-18: torchvision's ResNet-18 with `conv1` taking the 2m
//! channels of a flow stack (with bias) and `fc` giving the 30 corrections.

use std::path::Path;

use super::weights::{save, SaveDtype, Scope, Weights};
use crate::engine::{Gpu, GpuTensor, Pass, StepTime};
use crate::error::{Error, Result};
use crate::ops::conv::conv2d::conv2d_ref;
use crate::ops::nn::activation::activation_ref;
use crate::ops::nn::batch_norm::{batch_norm_ref, BatchNorm};
use crate::ops::nn::linear::{linear_ref, GpuLinear};
use crate::ops::nn::pool::{global_avg_pool, global_avg_pool_ref, max_pool2d, max_pool2d_ref};
use crate::ops::KernelPolicy;
use crate::ops::{Activation, ConvAlgo, GpuConv2d};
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

/// Most flows per stack: samples hold 10 past boxes, and the oldest flow
/// needs the frame before its box.
pub const MAX_FLOWS: usize = 9;

/// conv1 input channels of a DTP model: 3 (an RGB crop) or 2m (m flows).
pub fn dtp_input_channels(c: usize) -> bool {
    c == 3 || (c.is_multiple_of(2) && (1..=MAX_FLOWS).contains(&(c / 2)))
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

/// Where `ResNet18::build` takes each module's tensors from, by module path.
trait Init {
    /// `[cout, cin, k, k]` weights and, with `bias`, `[cout]` biases.
    fn conv(
        &mut self,
        path: &str,
        shape: [usize; 4],
        bias: bool,
    ) -> Result<(Tensor, Option<Tensor>)>;
    fn bn(&mut self, path: &str, c: usize) -> Result<BatchNorm>;
    /// `fc`'s `[OUTPUTS, 512]` weight and `[OUTPUTS]` bias.
    fn fc(&mut self) -> Result<(Tensor, Tensor)>;
}

/// A checkpoint with torchvision names.
struct Checkpoint<'a>(Scope<'a>);

impl Init for Checkpoint<'_> {
    fn conv(
        &mut self,
        path: &str,
        shape: [usize; 4],
        bias: bool,
    ) -> Result<(Tensor, Option<Tensor>)> {
        // The weight first, so its errors (e.g. a dtype) are the ones reported.
        let s = self.0.pp(path);
        let weight = s.tensor("weight", &shape)?;
        let bias = if bias {
            Some(s.tensor("bias", &[shape[0]])?)
        } else {
            None
        };
        Ok((weight, bias))
    }

    fn bn(&mut self, path: &str, c: usize) -> Result<BatchNorm> {
        super::load_batch_norm(&self.0.pp(path), c, BN_EPS)
    }

    fn fc(&mut self) -> Result<(Tensor, Tensor)> {
        let s = self.0.pp("fc");
        Ok((
            s.tensor("weight", &[OUTPUTS, 512])?,
            s.tensor("bias", &[OUTPUTS])?,
        ))
    }
}

/// Variance-preserving uniform weights and random batch-norm statistics,
/// each tensor with its own seed in build order.
struct Random {
    seed: u64,
    conv_seed: u64,
    bn_seed: u64,
}

impl Init for Random {
    fn conv(&mut self, _: &str, shape: [usize; 4], bias: bool) -> Result<(Tensor, Option<Tensor>)> {
        let mut next = || {
            self.conv_seed = self.conv_seed.wrapping_add(1);
            self.conv_seed
        };
        let b = (3.0 / (shape[1] * shape[2] * shape[3]) as f32).sqrt();
        let weight = Tensor::random(&shape, next(), -b, b);
        Ok((
            weight,
            bias.then(|| Tensor::random(&[shape[0]], next(), -0.1, 0.1)),
        ))
    }

    fn bn(&mut self, _: &str, c: usize) -> Result<BatchNorm> {
        self.bn_seed += 4;
        let s = self.bn_seed;
        Ok(BatchNorm {
            mean: Tensor::random(&[c], s, -0.1, 0.1),
            var: Tensor::random(&[c], s + 1, 0.5, 1.5),
            gamma: Tensor::random(&[c], s + 2, 0.5, 1.5),
            beta: Tensor::random(&[c], s + 3, -0.1, 0.1),
            eps: BN_EPS,
        })
    }

    fn fc(&mut self) -> Result<(Tensor, Tensor)> {
        let b = (1.0f32 / 512.0).sqrt();
        Ok((
            Tensor::random(&[OUTPUTS, 512], self.seed ^ 0xFC, -b, b),
            Tensor::random(&[OUTPUTS], self.seed ^ 0xFCB, -0.1, 0.1),
        ))
    }
}

/// Every tensor of a `&ResNet18` (or, with `mut`, a `&mut ResNet18`) under
/// its torchvision name, in state-dict order: the one walk of the module
/// tree behind `named_tensors` and `for_each_tensor_mut`.
macro_rules! state_dict {
    ($model:expr $(, $m:tt)?) => {{
        let model = $model;
        let mut modules = vec![
            ("conv1".to_string(), Module::Conv(& $($m)? model.conv1)),
            ("bn1".to_string(), Module::Bn(& $($m)? model.bn1)),
        ];
        for (li, layer) in (1..).zip(& $($m)? model.layers) {
            for (bi, b) in (0..).zip(layer) {
                let p = format!("layer{li}.{bi}");
                modules.push((format!("{p}.conv1"), Module::Conv(& $($m)? b.conv1)));
                modules.push((format!("{p}.bn1"), Module::Bn(& $($m)? b.bn1)));
                modules.push((format!("{p}.conv2"), Module::Conv(& $($m)? b.conv2)));
                modules.push((format!("{p}.bn2"), Module::Bn(& $($m)? b.bn2)));
                if let Some((c, n)) = & $($m)? b.downsample {
                    modules.push((format!("{p}.downsample.0"), Module::Conv(c)));
                    modules.push((format!("{p}.downsample.1"), Module::Bn(n)));
                }
            }
        }
        let mut out = Vec::new();
        for (p, module) in modules {
            match module {
                Module::Conv(c) => {
                    out.push((format!("{p}.weight"), & $($m)? c.weight));
                    if let Some(b) = & $($m)? c.bias {
                        out.push((format!("{p}.bias"), b));
                    }
                }
                Module::Bn(n) => {
                    out.push((format!("{p}.weight"), & $($m)? n.gamma));
                    out.push((format!("{p}.bias"), & $($m)? n.beta));
                    out.push((format!("{p}.running_mean"), & $($m)? n.mean));
                    out.push((format!("{p}.running_var"), & $($m)? n.var));
                }
            }
        }
        out.push(("fc.weight".to_string(), & $($m)? model.fc_weight));
        out.push(("fc.bias".to_string(), & $($m)? model.fc_bias));
        out
    }};
}

/// A module of `state_dict!`, borrowed shared or mutably.
enum Module<C, B> {
    Conv(C),
    Bn(B),
}

/// Bytes of one sample's largest activation in a ResNet-18 batch of
/// `channels` x `h` x `w` inputs: the input itself or conv1's output (64
/// channels at half the side); every later one is smaller. Batches are cut
/// into slices of as many samples as fit one storage binding.
pub fn largest_activation_bytes(channels: usize, h: usize, w: usize) -> u64 {
    let (h1, w1) = (h.div_ceil(2), w.div_ceil(2));
    4 * (channels * h * w).max(64 * h1 * w1) as u64
}

impl ResNet18 {
    /// Load from safetensors with torchvision names (prefixes in `PREFIXES` accepted).
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        Self::load_with_metadata(path).map(|(model, _)| model)
    }

    /// `load`, and the file's safetensors metadata from the same read
    /// (empty for a PyTorch checkpoint).
    pub fn load_with_metadata(
        path: impl AsRef<Path>,
    ) -> Result<(Self, std::collections::HashMap<String, String>)> {
        let mut w = Weights::open(path)?;
        w.strip_common_prefix(&PREFIXES);
        let model = Self::from_weights(&w)?;
        w.finish()?;
        Ok((model, w.metadata().clone()))
    }

    pub fn from_weights(w: &Weights) -> Result<Self> {
        let root = w.root();
        let c1 = root.shape("conv1.weight")?;
        let in_channels = match c1.as_slice() {
            [64, c, 7, 7] if dtp_input_channels(*c) => *c,
            _ => {
                return Err(Error::tensor(
                    w.path(),
                    "conv1.weight",
                    format!(
                        "expected shape [64, C, 7, 7] with C = 3 (RGB) or 2m flow channels, \
                         m in 1..={MAX_FLOWS}; found {c1:?}"
                    ),
                ))
            }
        };
        Self::build(in_channels, &mut Checkpoint(root))
    }

    /// Random weights and batch-norm statistics (variance-preserving
    /// uniform init), for tests and benchmarks.
    pub fn random(in_channels: usize, seed: u64) -> Self {
        let mut init = Random {
            seed,
            conv_seed: seed,
            bn_seed: seed ^ 0xB0B,
        };
        Self::build(in_channels, &mut init).expect("random weights cannot fail")
    }

    /// The architecture, written once: torchvision's ResNet-18 (a
    /// downsample where a block changes stride or width), with
    /// `in_channels` into a conv1 with bias and `OUTPUTS` out of fc.
    fn build(in_channels: usize, init: &mut dyn Init) -> Result<Self> {
        let conv = |init: &mut dyn Init, path: &str, shape, stride, pad, bias| -> Result<Conv> {
            let (weight, bias) = init.conv(path, shape, bias)?;
            Ok(Conv {
                weight,
                bias,
                stride,
                pad,
            })
        };
        let conv1 = conv(init, "conv1", [64, in_channels, 7, 7], 2, 3, true)?;
        let bn1 = init.bn("bn1", 64)?;
        let mut layers = Vec::new();
        let mut cin = 64;
        for (li, &c) in WIDTHS.iter().enumerate() {
            let mut blocks = Vec::new();
            for bi in 0..2 {
                let p = format!("layer{}.{bi}", li + 1);
                let stride = if bi == 0 && li > 0 { 2 } else { 1 };
                let bcin = if bi == 0 { cin } else { c };
                // Made before the block's own convolutions: random seeds follow this order.
                let downsample = if stride != 1 || bcin != c {
                    let d = format!("{p}.downsample");
                    Some((
                        conv(init, &format!("{d}.0"), [c, bcin, 1, 1], stride, 0, false)?,
                        init.bn(&format!("{d}.1"), c)?,
                    ))
                } else {
                    None
                };
                blocks.push(BasicBlock {
                    conv1: conv(
                        init,
                        &format!("{p}.conv1"),
                        [c, bcin, 3, 3],
                        stride,
                        1,
                        false,
                    )?,
                    bn1: init.bn(&format!("{p}.bn1"), c)?,
                    conv2: conv(init, &format!("{p}.conv2"), [c, c, 3, 3], 1, 1, false)?,
                    bn2: init.bn(&format!("{p}.bn2"), c)?,
                    downsample,
                });
            }
            layers.push(blocks);
            cin = c;
        }
        let (fc_weight, fc_bias) = init.fc()?;
        Ok(ResNet18 {
            in_channels,
            conv1,
            bn1,
            layers,
            fc_weight,
            fc_bias,
        })
    }

    /// Every tensor under its torchvision name.
    pub fn named_tensors(&self) -> Vec<(String, &Tensor)> {
        state_dict!(self)
    }

    /// Visit every tensor under its torchvision name, mutably, in the order
    /// of `named_tensors` (training init and gradient checks).
    pub fn for_each_tensor_mut(&mut self, mut f: impl FnMut(&str, &mut Tensor)) {
        for (name, t) in state_dict!(self, mut) {
            f(&name, t);
        }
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
        match data {
            Some(t) => super::check_finite("ResNet-18", t),
            None => Ok(()),
        }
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
                h = relu(crate::ops::nn::add::add_ref(&y, &identity)?);
            }
        }
        let pooled = global_avg_pool_ref(&h)?;
        linear_ref(&pooled, &self.fc_weight, Some(&self.fc_bias))
    }

    /// Multiply-adds of one forward pass at `h x w` per stack.
    pub fn macs(&self, h: usize, w: usize) -> u64 {
        use crate::ops::shape::ConvGeom;
        let mut total = 0u64;
        let mut shape = [1, self.in_channels, h, w];
        let mut add = |shape: [usize; 4], c: &Conv| -> [usize; 4] {
            let ws = c.weight.shape();
            let g = ConvGeom::new(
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
        shape = crate::ops::nn::pool::max_pool2d_shape(&shape, 3, 2, 1).expect("valid pool");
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
    kernels: KernelPolicy,
}

impl GpuResNet18 {
    pub fn new(gpu: &Gpu, model: &ResNet18) -> Result<Self> {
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
            kernels: KernelPolicy::for_gpu(gpu)?,
        })
    }

    /// Choose the kernels by `kernels` instead of `KernelPolicy::for_gpu`'s.
    pub fn set_kernels(&mut self, kernels: KernelPolicy) {
        self.kernels = kernels;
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
        let a = |c: &GpuConv2d, x: &GpuTensor| -> Result<ConvAlgo> {
            c.choose(&self.kernels, &x.shape)
        };
        pass.set_label("conv1");
        let mut h = self
            .conv1
            .record(pass, x, None, Activation::Relu, a(&self.conv1, x)?)?;
        pass.set_label("maxpool");
        h = max_pool2d(pass, &h, 3, 2, 1)?;
        for (i, b) in self.blocks.iter().enumerate() {
            // Two blocks per stage: `layer1.0` .. `layer4.1`, as PyTorch names them.
            let name = format!("layer{}.{}", i / 2 + 1, i % 2);
            pass.set_label(&format!("{name}.downsample"));
            let identity = match &b.downsample {
                Some(d) => d.record(pass, &h, None, Activation::None, a(d, &h)?)?,
                None => h.clone(),
            };
            pass.set_label(&format!("{name}.conv1"));
            let y = b
                .conv1
                .record(pass, &h, None, Activation::Relu, a(&b.conv1, &h)?)?;
            pass.set_label(&format!("{name}.conv2"));
            h = b.conv2.record(
                pass,
                &y,
                Some(&identity),
                Activation::Relu,
                a(&b.conv2, &y)?,
            )?;
        }
        pass.set_label("avgpool + fc");
        let pooled = global_avg_pool(pass, &h)?;
        self.fc.record(pass, &pooled)
    }

    /// Run with every dispatch submitted and timed on its own, labelled by
    /// layer (for profiles; slower than `forward`).
    pub fn forward_profiled(&self, gpu: &Gpu, x: &Tensor) -> Result<(Tensor, Vec<StepTime>)> {
        super::check_finite("ResNet-18", x)?;
        let gx = gpu.upload(x)?;
        let mut pass = gpu.pass();
        let y = self.record(&mut pass, &gx)?;
        let (mut out, times) = pass.finish_profiled(&[&y])?;
        Ok((out.remove(0), times))
    }

    /// Upload, run in one submission, read back.
    pub fn forward(&self, gpu: &Gpu, x: &Tensor) -> Result<Tensor> {
        super::check_finite("ResNet-18", x)?;
        let gx = gpu.upload(x)?;
        let mut pass = gpu.pass();
        let y = self.record(&mut pass, &gx)?;
        Ok(pass.finish(&[&y])?.remove(0))
    }
}
