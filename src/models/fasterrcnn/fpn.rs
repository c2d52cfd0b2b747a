//! `backbone.fpn`: torchvision's FeaturePyramidNetwork over layer1..layer4
//! with the LastLevelMaxPool extra block. Each level has a 1x1 lateral
//! (`inner_blocks.i.0`) and a 3x3 output conv (`layer_blocks.i.0`); the
//! top-down path adds the coarser lateral sum, nearest-upsampled to the
//! lateral's size (`F.interpolate(mode="nearest")`). `pool` is a max pool
//! with kernel 1 and stride 2 on the last output.

use super::backbone::CHANNELS;
use super::Conv;
use crate::engine::{GpuTensor, Pass};
use crate::error::Result;
use crate::models::Scope;
use crate::ops::image::resample::{resize, resize_ref, Filter, FlowScale};
use crate::ops::nn::add::add_ref;
use crate::ops::nn::pool::{max_pool2d, max_pool2d_ref};
use crate::ops::{Activation, GpuConv2d};
use crate::tensor::Tensor;

/// Channels of every FPN output.
pub const OUT: usize = 256;

#[derive(Clone, Debug)]
pub struct Fpn {
    pub inner: Vec<Conv>,
    pub layer: Vec<Conv>,
}

impl Fpn {
    /// From the scope `backbone.fpn`.
    pub fn load(s: &Scope) -> Result<Self> {
        let mut inner = Vec::new();
        let mut layer = Vec::new();
        for (i, &c) in CHANNELS.iter().enumerate() {
            let p = format!("inner_blocks.{i}.0");
            inner.push(Conv::load(&s.pp(p), [OUT, c, 1, 1], 1, 0)?);
            let p = format!("layer_blocks.{i}.0");
            layer.push(Conv::load(&s.pp(p), [OUT, OUT, 3, 3], 1, 1)?);
        }
        Ok(Fpn { inner, layer })
    }

    /// CPU reference: the four layer outputs -> the five FPN levels
    /// (`0`..`3`, `pool`).
    pub fn forward_cpu(&self, x: &[Tensor]) -> Result<Vec<Tensor>> {
        let n = self.inner.len();
        let mut last = self.inner[n - 1].cpu(&x[n - 1], Activation::None, None)?;
        let mut outs = vec![self.layer[n - 1].cpu(&last, Activation::None, None)?];
        for i in (0..n - 1).rev() {
            let lateral = self.inner[i].cpu(&x[i], Activation::None, None)?;
            let (h, w) = (lateral.shape()[2], lateral.shape()[3]);
            let up = resize_ref(&last, h, w, Filter::Nearest, FlowScale::NONE)?;
            last = add_ref(&lateral, &up)?;
            outs.insert(0, self.layer[i].cpu(&last, Activation::None, None)?);
        }
        let pool = max_pool2d_ref(&outs[n - 1], 1, 2, 0)?;
        outs.push(pool);
        Ok(outs)
    }

    pub fn macs(&self, shapes: &[[usize; 4]]) -> u64 {
        let mut total = 0;
        for ((i, l), &s) in self.inner.iter().zip(&self.layer).zip(shapes) {
            let s = i.count(&mut total, s);
            l.count(&mut total, s);
        }
        total
    }
}

pub struct GpuFpn {
    inner: Vec<GpuConv2d>,
    layer: Vec<GpuConv2d>,
}

impl GpuFpn {
    pub fn new(gpu: &crate::engine::Gpu, f: &Fpn) -> Result<Self> {
        Ok(GpuFpn {
            inner: f.inner.iter().map(|c| c.gpu(gpu)).collect::<Result<_>>()?,
            layer: f.layer.iter().map(|c| c.gpu(gpu)).collect::<Result<_>>()?,
        })
    }

    /// The top-down sum is the lateral conv's residual epilogue.
    pub fn record(&self, pass: &mut Pass, x: &[GpuTensor]) -> Result<Vec<GpuTensor>> {
        let n = self.inner.len();
        let rec = super::record_conv;
        let mut last = rec(pass, &self.inner[n - 1], &x[n - 1], Activation::None, None)?;
        let mut outs = vec![rec(
            pass,
            &self.layer[n - 1],
            &last,
            Activation::None,
            None,
        )?];
        for i in (0..n - 1).rev() {
            let (h, w) = (x[i].shape[2], x[i].shape[3]);
            let up = resize(pass, &last, h, w, Filter::Nearest, FlowScale::NONE)?;
            last = rec(pass, &self.inner[i], &x[i], Activation::None, Some(&up))?;
            outs.insert(0, rec(pass, &self.layer[i], &last, Activation::None, None)?);
        }
        let pool = max_pool2d(pass, &outs[n - 1], 1, 2, 0)?;
        outs.push(pool);
        Ok(outs)
    }
}
