//! The DTP ResNet-18: torchvision's ResNet-18 with `conv1` taking the 2m
//! channels of a flow stack (with bias) and `fc` giving the 30 corrections.
//!
//! The network is described once, here: `Net` is its structure, generic
//! over what a layer holds, and `Net::forward` its forward pass, generic
//! over the ops that run it (`Forward`). The CPU reference (`cpu.rs`), the
//! device inference with batch norms folded (`gpu.rs`), the MAC count and
//! training (`train::graph`, which keeps what backward needs) are each an
//! implementation of `Forward`, not another copy of the network.

mod cpu;
mod gpu;

pub use cpu::{Conv, Fc, ResNet18};
pub use gpu::GpuResNet18;

use crate::error::Result;

/// Outputs of the head: 15 x offsets then 15 y offsets.
pub const OUTPUTS: usize = 30;
/// Prefixes of checkpoints from the public reference code, stripped on load.
pub const PREFIXES: [&str; 3] = ["module.resnet18.", "resnet18.", "module."];
/// Most flows per stack: samples hold 10 past boxes, and the oldest flow
/// needs the frame before its box.
pub const MAX_FLOWS: usize = 9;
/// Output channels of each stage, `layer1` .. `layer4`.
const WIDTHS: [usize; 4] = [64, 128, 256, 512];
/// Blocks per stage.
const BLOCKS: usize = 2;

/// conv1 input channels of a DTP model: 3 (an RGB crop) or 2m (m flows).
pub fn dtp_input_channels(c: usize) -> bool {
    c == 3 || (c.is_multiple_of(2) && (1..=MAX_FLOWS).contains(&(c / 2)))
}

/// Bytes of one sample's largest activation in a ResNet-18 batch of
/// `channels` x `h` x `w` inputs: the input itself or conv1's output (64
/// channels at half the side); every later one is smaller. Batches are cut
/// into slices of as many samples as fit one storage binding.
pub fn largest_activation_bytes(channels: usize, h: usize, w: usize) -> u64 {
    let (h1, w1) = (h.div_ceil(2), w.div_ceil(2));
    4 * (channels * h * w).max(64 * h1 * w1) as u64
}

/// One basic block: two 3x3 convolutions, each with its norm, and a
/// projection of the input where the block changes stride or width.
#[derive(Clone, Debug)]
pub struct BasicBlock<C, N> {
    pub conv1: C,
    pub bn1: N,
    pub conv2: C,
    pub bn2: N,
    pub downsample: Option<(C, N)>,
}

/// ResNet-18's structure over what each convolution (`C`), its norm (`N`)
/// and the head (`F`) hold.
#[derive(Clone, Debug)]
pub struct Net<C, N, F> {
    /// Input channels: 2m for a stack of m flows, 3 for an RGB crop.
    pub in_channels: usize,
    pub conv1: C,
    pub bn1: N,
    /// `layer1.0` .. `layer4.1`, two blocks a stage.
    pub blocks: Vec<BasicBlock<C, N>>,
    pub fc: F,
}

/// Which convolution-and-norm pair of the network, for module paths.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LayerId {
    /// `conv1`, `bn1`.
    Stem,
    /// A block's first (`1`) or second (`2`) convolution.
    Conv { block: usize, which: u8 },
    /// A block's `downsample.0` and `downsample.1`.
    Downsample { block: usize },
}

impl LayerId {
    /// PyTorch's prefix of a block: `layer1.0` .. `layer4.1`.
    fn block_path(block: usize) -> String {
        format!("layer{}.{}", block / BLOCKS + 1, block % BLOCKS)
    }

    /// The convolution's module path (`layer2.0.downsample.0`).
    pub fn conv_path(self) -> String {
        match self {
            LayerId::Stem => "conv1".into(),
            LayerId::Conv { block, which } => format!("{}.conv{which}", Self::block_path(block)),
            LayerId::Downsample { block } => format!("{}.downsample.0", Self::block_path(block)),
        }
    }

    /// The norm's module path (`layer2.0.downsample.1`).
    pub fn norm_path(self) -> String {
        match self {
            LayerId::Stem => "bn1".into(),
            LayerId::Conv { block, which } => format!("{}.bn{which}", Self::block_path(block)),
            LayerId::Downsample { block } => format!("{}.downsample.1", Self::block_path(block)),
        }
    }
}

/// What `Net::forward` needs from whatever runs it.
pub trait Forward {
    type T: Clone;
    type Conv;
    type Norm;
    type Fc;

    /// `relu(norm(conv(x)) + residual)`, the sum only with a residual and
    /// the ReLU only with `relu`.
    fn conv_norm(
        &mut self,
        layer: LayerId,
        conv: &Self::Conv,
        norm: &Self::Norm,
        x: &Self::T,
        residual: Option<&Self::T>,
        relu: bool,
    ) -> Result<Self::T>;
    /// Max pooling, 3x3 window, stride 2, padding 1.
    fn max_pool(&mut self, x: &Self::T) -> Result<Self::T>;
    /// Global average pooling, then the fully connected layer.
    fn head(&mut self, fc: &Self::Fc, x: &Self::T) -> Result<Self::T>;
}

impl<C, N, F> Net<C, N, F> {
    /// The forward pass: `[N, in_channels, H, W]` to `[N, 30]`.
    pub fn forward<O>(&self, ops: &mut O, x: &O::T) -> Result<O::T>
    where
        O: Forward<Conv = C, Norm = N, Fc = F>,
    {
        let mut h = ops.conv_norm(LayerId::Stem, &self.conv1, &self.bn1, x, None, true)?;
        h = ops.max_pool(&h)?;
        for (block, b) in self.blocks.iter().enumerate() {
            let identity = match &b.downsample {
                Some((c, n)) => {
                    ops.conv_norm(LayerId::Downsample { block }, c, n, &h, None, false)?
                }
                None => h.clone(),
            };
            let conv = |which| LayerId::Conv { block, which };
            let y = ops.conv_norm(conv(1), &b.conv1, &b.bn1, &h, None, true)?;
            h = ops.conv_norm(conv(2), &b.conv2, &b.bn2, &y, Some(&identity), true)?;
        }
        ops.head(&self.fc, &h)
    }

    /// The input must be `[N, in_channels, H, W]`, nothing empty.
    pub fn check_input_shape(&self, shape: &[usize]) -> Result<()> {
        match shape {
            [n, c, h, w] if *n > 0 && *c == self.in_channels && *h > 0 && *w > 0 => Ok(()),
            _ => Err(crate::error::Error::Invalid(format!(
                "ResNet-18 input must be [N, {}, H, W] (the model's input channels), got {shape:?}",
                self.in_channels
            ))),
        }
    }

    /// Every convolution with its norm, in state-dict order.
    pub fn layers(&self) -> Vec<(LayerId, &C, &N)> {
        let mut out = vec![(LayerId::Stem, &self.conv1, &self.bn1)];
        for (block, b) in self.blocks.iter().enumerate() {
            out.push((LayerId::Conv { block, which: 1 }, &b.conv1, &b.bn1));
            out.push((LayerId::Conv { block, which: 2 }, &b.conv2, &b.bn2));
            if let Some((c, n)) = &b.downsample {
                out.push((LayerId::Downsample { block }, c, n));
            }
        }
        out
    }

    /// `layers`, mutably, and the head.
    pub fn parts_mut(&mut self) -> (Vec<(LayerId, &mut C, &mut N)>, &mut F) {
        let mut out = vec![(LayerId::Stem, &mut self.conv1, &mut self.bn1)];
        for (block, b) in self.blocks.iter_mut().enumerate() {
            out.push((LayerId::Conv { block, which: 1 }, &mut b.conv1, &mut b.bn1));
            out.push((LayerId::Conv { block, which: 2 }, &mut b.conv2, &mut b.bn2));
            if let Some((c, n)) = &mut b.downsample {
                out.push((LayerId::Downsample { block }, c, n));
            }
        }
        (out, &mut self.fc)
    }

    /// The same network with each convolution-and-norm pair made by
    /// `layer` (called in state-dict order) and then the head by `fc`; both
    /// see `state`.
    pub fn map<S, C2, N2, F2>(
        &self,
        state: &mut S,
        mut layer: impl FnMut(&mut S, LayerId, &C, &N) -> Result<(C2, N2)>,
        fc: impl FnOnce(&mut S, &F) -> Result<F2>,
    ) -> Result<Net<C2, N2, F2>> {
        let mut layer = |l, c, n| layer(state, l, c, n);
        let (conv1, bn1) = layer(LayerId::Stem, &self.conv1, &self.bn1)?;
        let mut blocks = Vec::with_capacity(self.blocks.len());
        for (block, b) in self.blocks.iter().enumerate() {
            let (conv1, bn1) = layer(LayerId::Conv { block, which: 1 }, &b.conv1, &b.bn1)?;
            let (conv2, bn2) = layer(LayerId::Conv { block, which: 2 }, &b.conv2, &b.bn2)?;
            let downsample = match &b.downsample {
                Some((c, n)) => Some(layer(LayerId::Downsample { block }, c, n)?),
                None => None,
            };
            blocks.push(BasicBlock {
                conv1,
                bn1,
                conv2,
                bn2,
                downsample,
            });
        }
        Ok(Net {
            in_channels: self.in_channels,
            conv1,
            bn1,
            blocks,
            fc: fc(state, &self.fc)?,
        })
    }
}
