//! The network with its weights on the host: loading and saving under
//! torchvision's names, random weights for tests, and the CPU reference
//! forward pass (batch norms kept apart, not folded).

use std::path::Path;

use super::{
    dtp_input_channels, BasicBlock, Forward, LayerId, Net, BLOCKS, MAX_FLOWS, OUTPUTS, PREFIXES,
    WIDTHS,
};
use crate::error::{Error, Result};
use crate::models::weights::{save_prefixed, SaveDtype, Scope, Weights};
use crate::ops::conv::conv2d::conv2d_ref;
use crate::ops::nn::activation::activation_ref;
use crate::ops::nn::add::add_ref;
use crate::ops::nn::batch_norm::{batch_norm_ref, BatchNorm};
use crate::ops::nn::linear::linear_ref;
use crate::ops::nn::pool::{global_avg_pool_ref, max_pool2d_ref, max_pool2d_shape};
use crate::ops::shape::ConvGeom;
use crate::ops::Activation;
use crate::tensor::Tensor;

const BN_EPS: f32 = 1e-5;

#[derive(Clone, Debug)]
pub struct Conv {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub stride: usize,
    pub pad: usize,
}

/// The fully connected head: `[OUTPUTS, 512]` weight, `[OUTPUTS]` bias.
#[derive(Clone, Debug)]
pub struct Fc {
    pub weight: Tensor,
    pub bias: Tensor,
}

/// The network with its weights.
pub type ResNet18 = Net<Conv, BatchNorm, Fc>;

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
        crate::models::load_batch_norm(&self.0.pp(path), c, BN_EPS)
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
        let (model, w) = Weights::load(path, &PREFIXES, Self::from_weights)?;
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
        // Each convolution's tensors, then its norm's: the order in which a
        // checkpoint's errors are found.
        let pair = |init: &mut dyn Init,
                    layer: LayerId,
                    shape: [usize; 4],
                    stride,
                    pad,
                    bias|
         -> Result<(Conv, BatchNorm)> {
            let (weight, bias) = init.conv(&layer.conv_path(), shape, bias)?;
            let conv = Conv {
                weight,
                bias,
                stride,
                pad,
            };
            Ok((conv, init.bn(&layer.norm_path(), shape[0])?))
        };
        let (conv1, bn1) = pair(init, LayerId::Stem, [64, in_channels, 7, 7], 2, 3, true)?;
        let mut blocks = Vec::new();
        let mut cin = 64;
        for (stage, &c) in WIDTHS.iter().enumerate() {
            for i in 0..BLOCKS {
                let block = stage * BLOCKS + i;
                let stride = if i == 0 && stage > 0 { 2 } else { 1 };
                // Made before the block's own convolutions: random seeds follow this order.
                let downsample = if stride != 1 || cin != c {
                    let layer = LayerId::Downsample { block };
                    Some(pair(init, layer, [c, cin, 1, 1], stride, 0, false)?)
                } else {
                    None
                };
                let conv = |which| LayerId::Conv { block, which };
                let (conv1, bn1) = pair(init, conv(1), [c, cin, 3, 3], stride, 1, false)?;
                let (conv2, bn2) = pair(init, conv(2), [c, c, 3, 3], 1, 1, false)?;
                blocks.push(BasicBlock {
                    conv1,
                    bn1,
                    conv2,
                    bn2,
                    downsample,
                });
                cin = c;
            }
        }
        let (weight, bias) = init.fc()?;
        Ok(Net {
            in_channels,
            conv1,
            bn1,
            blocks,
            fc: Fc { weight, bias },
        })
    }

    /// Every tensor's torchvision name, in state-dict order.
    fn tensor_names(&self) -> Vec<String> {
        let mut out = Vec::new();
        for (layer, c, _) in self.layers() {
            let (conv, norm) = (layer.conv_path(), layer.norm_path());
            out.push(format!("{conv}.weight"));
            if c.bias.is_some() {
                out.push(format!("{conv}.bias"));
            }
            for t in ["weight", "bias", "running_mean", "running_var"] {
                out.push(format!("{norm}.{t}"));
            }
        }
        out.extend(["fc.weight".to_string(), "fc.bias".to_string()]);
        out
    }

    /// Every tensor under its torchvision name, in state-dict order.
    pub fn named_tensors(&self) -> Vec<(String, &Tensor)> {
        let mut tensors = Vec::new();
        for (_, c, n) in self.layers() {
            tensors.extend(std::iter::once(&c.weight).chain(&c.bias));
            tensors.extend([&n.gamma, &n.beta, &n.mean, &n.var]);
        }
        tensors.extend([&self.fc.weight, &self.fc.bias]);
        self.tensor_names().into_iter().zip(tensors).collect()
    }

    /// Visit every tensor under its torchvision name, mutably, in the order
    /// of `named_tensors` (training init and gradient checks).
    pub fn for_each_tensor_mut(&mut self, mut f: impl FnMut(&str, &mut Tensor)) {
        let names = self.tensor_names();
        let (layers, fc) = self.parts_mut();
        let mut tensors = Vec::new();
        for (_, c, n) in layers {
            tensors.extend(std::iter::once(&mut c.weight).chain(&mut c.bias));
            tensors.extend([&mut n.gamma, &mut n.beta, &mut n.mean, &mut n.var]);
        }
        tensors.extend([&mut fc.weight, &mut fc.bias]);
        for (name, t) in names.iter().zip(tensors) {
            f(name, t);
        }
    }

    /// Save as safetensors, each name prefixed with `prefix` (e.g. "module.resnet18.").
    pub fn save(&self, path: impl AsRef<Path>, prefix: &str, dtype: SaveDtype) -> Result<()> {
        save_prefixed(path, prefix, self.named_tensors(), dtype)
    }

    /// The input must be `[N, 2m, H, W]` and finite.
    pub fn check_input(&self, shape: &[usize], data: Option<&Tensor>) -> Result<()> {
        self.check_input_shape(shape)?;
        match data {
            Some(t) => crate::models::check_finite("ResNet-18", t),
            None => Ok(()),
        }
    }

    /// CPU reference forward pass: batch norm kept separate (not folded).
    pub fn forward_cpu(&self, x: &Tensor) -> Result<Tensor> {
        self.check_input(x.shape(), Some(x))?;
        self.forward(&mut Reference, x)
    }

    /// Multiply-adds of one forward pass at `h x w` per stack.
    pub fn macs(&self, h: usize, w: usize) -> u64 {
        let mut count = Macs(0);
        self.forward(&mut count, &[1, self.in_channels, h, w])
            .expect("the network's own shapes are valid");
        count.0
    }
}

/// The CPU reference ops.
struct Reference;

impl Forward for Reference {
    type T = Tensor;
    type Conv = Conv;
    type Norm = BatchNorm;
    type Fc = Fc;

    fn conv_norm(
        &mut self,
        _: LayerId,
        c: &Conv,
        n: &BatchNorm,
        x: &Tensor,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> Result<Tensor> {
        let y = conv2d_ref(
            x,
            &c.weight,
            c.bias.as_ref(),
            (c.stride, c.stride),
            (c.pad, c.pad),
        )?;
        let mut y = batch_norm_ref(&y, n)?;
        if let Some(r) = residual {
            y = add_ref(&y, r)?;
        }
        Ok(if relu {
            activation_ref(&y, Activation::Relu)
        } else {
            y
        })
    }

    fn max_pool(&mut self, x: &Tensor) -> Result<Tensor> {
        max_pool2d_ref(x, 3, 2, 1)
    }

    fn head(&mut self, fc: &Fc, x: &Tensor) -> Result<Tensor> {
        linear_ref(&global_avg_pool_ref(x)?, &fc.weight, Some(&fc.bias))
    }
}

/// Counts multiply-adds, running on shapes alone.
struct Macs(u64);

impl Forward for Macs {
    type T = [usize; 4];
    type Conv = Conv;
    type Norm = BatchNorm;
    type Fc = Fc;

    fn conv_norm(
        &mut self,
        _: LayerId,
        c: &Conv,
        _: &BatchNorm,
        x: &[usize; 4],
        _: Option<&[usize; 4]>,
        _: bool,
    ) -> Result<[usize; 4]> {
        let w = c.weight.shape();
        let g = ConvGeom::new(
            *x,
            [w[0], w[1], w[2], w[3]],
            (c.stride, c.stride),
            (c.pad, c.pad),
        )?;
        self.0 += g.macs();
        Ok(g.output_shape())
    }

    fn max_pool(&mut self, x: &[usize; 4]) -> Result<[usize; 4]> {
        max_pool2d_shape(x, 3, 2, 1)
    }

    fn head(&mut self, fc: &Fc, x: &[usize; 4]) -> Result<[usize; 4]> {
        let [rows, cols] = [fc.weight.shape()[0], fc.weight.shape()[1]];
        self.0 += (rows * cols) as u64;
        Ok([x[0], rows, 1, 1])
    }
}
