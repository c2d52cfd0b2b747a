//! The ResNet-50 body of `backbone.body`: torchvision's bottlenecks (the
//! stride on the 3x3), FrozenBatchNorm folded into each convolution at load.
//! It returns the outputs of layer1..layer4 (strides 4, 8, 16, 32).

use super::Conv;
use crate::engine::{GpuTensor, Pass};
use crate::error::Result;
use crate::models::Scope;
use crate::ops::nn::pool::{max_pool2d, max_pool2d_ref};
use crate::ops::{Activation, GpuConv2d};
use crate::tensor::Tensor;

/// Blocks per layer and the layers' bottleneck widths (outputs are 4x).
const BLOCKS: [usize; 4] = [3, 4, 6, 3];
const WIDTHS: [usize; 4] = [64, 128, 256, 512];
const EXPANSION: usize = 4;
/// Output channels of layer1..layer4, the FPN's inputs.
pub const CHANNELS: [usize; 4] = [256, 512, 1024, 2048];

#[derive(Clone, Debug)]
pub struct Bottleneck {
    pub conv1: Conv,
    pub conv2: Conv,
    pub conv3: Conv,
    pub downsample: Option<Conv>,
}

#[derive(Clone, Debug)]
pub struct Backbone {
    pub stem: Conv,
    pub layers: Vec<Vec<Bottleneck>>,
}

impl Backbone {
    /// From the scope `backbone.body`.
    pub fn load(s: &Scope) -> Result<Self> {
        let stem = Conv::load_bn(s, "conv1", "bn1", [64, 3, 7, 7], 2, 3)?;
        let mut layers = Vec::new();
        let mut cin = 64;
        for (li, (&blocks, &width)) in BLOCKS.iter().zip(&WIDTHS).enumerate() {
            let out = width * EXPANSION;
            let mut layer = Vec::new();
            for bi in 0..blocks {
                let b = s.pp(format!("layer{}", li + 1)).pp(bi);
                let stride = if bi == 0 && li > 0 { 2 } else { 1 };
                let bcin = if bi == 0 { cin } else { out };
                let downsample = if bi == 0 {
                    Some(Conv::load_bn(
                        &b,
                        "downsample.0",
                        "downsample.1",
                        [out, bcin, 1, 1],
                        stride,
                        0,
                    )?)
                } else {
                    None
                };
                layer.push(Bottleneck {
                    conv1: Conv::load_bn(&b, "conv1", "bn1", [width, bcin, 1, 1], 1, 0)?,
                    conv2: Conv::load_bn(&b, "conv2", "bn2", [width, width, 3, 3], stride, 1)?,
                    conv3: Conv::load_bn(&b, "conv3", "bn3", [out, width, 1, 1], 1, 0)?,
                    downsample,
                });
            }
            layers.push(layer);
            cin = out;
        }
        Ok(Backbone { stem, layers })
    }

    /// CPU reference: `[1, 3, H, W]` -> the four layer outputs.
    pub fn forward_cpu(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let mut h = self.stem.cpu(x, Activation::Relu, None)?;
        h = max_pool2d_ref(&h, 3, 2, 1)?;
        let mut outs = Vec::new();
        for layer in &self.layers {
            for b in layer {
                let identity = match &b.downsample {
                    Some(d) => d.cpu(&h, Activation::None, None)?,
                    None => h.clone(),
                };
                let y = b.conv1.cpu(&h, Activation::Relu, None)?;
                let y = b.conv2.cpu(&y, Activation::Relu, None)?;
                h = b.conv3.cpu(&y, Activation::Relu, Some(&identity))?;
            }
            outs.push(h.clone());
        }
        Ok(outs)
    }

    /// Multiply-adds at an `h x w` input.
    pub fn macs(&self, h: usize, w: usize) -> u64 {
        let mut total = 0;
        let mut shape = self.stem.count(&mut total, [1, 3, h, w]);
        shape = crate::ops::nn::pool::max_pool2d_shape(&shape, 3, 2, 1).expect("valid pool");
        for b in self.layers.iter().flatten() {
            if let Some(d) = &b.downsample {
                d.count(&mut total, shape);
            }
            let s = b.conv1.count(&mut total, shape);
            let s = b.conv2.count(&mut total, s);
            shape = b.conv3.count(&mut total, s);
        }
        total
    }
}

struct GpuBottleneck {
    conv1: GpuConv2d,
    conv2: GpuConv2d,
    conv3: GpuConv2d,
    downsample: Option<GpuConv2d>,
}

pub struct GpuBackbone {
    stem: GpuConv2d,
    layers: Vec<Vec<GpuBottleneck>>,
}

impl GpuBackbone {
    pub fn new(gpu: &crate::engine::Gpu, b: &Backbone) -> Result<Self> {
        let layers = b
            .layers
            .iter()
            .map(|layer| {
                layer
                    .iter()
                    .map(|b| {
                        Ok(GpuBottleneck {
                            conv1: b.conv1.gpu(gpu)?,
                            conv2: b.conv2.gpu(gpu)?,
                            conv3: b.conv3.gpu(gpu)?,
                            downsample: b.downsample.as_ref().map(|d| d.gpu(gpu)).transpose()?,
                        })
                    })
                    .collect::<Result<Vec<_>>>()
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(GpuBackbone {
            stem: b.stem.gpu(gpu)?,
            layers,
        })
    }

    /// Record `[1, 3, H, W]` -> the four layer outputs; the residual add
    /// and the ReLU are conv3's epilogue.
    pub fn record(&self, pass: &mut Pass, x: &GpuTensor) -> Result<Vec<GpuTensor>> {
        let mut h = super::record_conv(pass, &self.stem, x, Activation::Relu, None)?;
        h = max_pool2d(pass, &h, 3, 2, 1)?;
        let mut outs = Vec::new();
        for layer in &self.layers {
            for b in layer {
                let identity = match &b.downsample {
                    Some(d) => super::record_conv(pass, d, &h, Activation::None, None)?,
                    None => h.clone(),
                };
                let y = super::record_conv(pass, &b.conv1, &h, Activation::Relu, None)?;
                let y = super::record_conv(pass, &b.conv2, &y, Activation::Relu, None)?;
                h = super::record_conv(pass, &b.conv3, &y, Activation::Relu, Some(&identity))?;
            }
            outs.push(h.clone());
        }
        Ok(outs)
    }
}
