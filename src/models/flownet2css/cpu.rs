//! The host model: layers with their weights (loaded, random or saved) and
//! the CPU reference forward pass.

use std::path::Path;

use super::arch::{Decoder, FlowNet2Css, FlowNetC, FlowNetS, Layer, LayerKind, LayerSpec};
use super::{
    check_input, run_size, CORR_STRIDE, DIV_FLOW, LEAKY, MAX_DISPLACEMENT, PREFIXES, RGB_MAX,
};
use crate::error::Result;
use crate::models::weights::{save_prefixed, SaveDtype, Weights};
use crate::ops::concat::{concat_channels_ref, slice_channels_ref};
use crate::ops::conv::conv2d::conv2d_ref;
use crate::ops::conv::deconv2d::deconv2d_ref;
use crate::ops::image::correlation::correlation_ref;
use crate::ops::image::normalize::normalize_ref;
use crate::ops::image::resample::{resize_ref, Filter, FlowScale};
use crate::ops::image::warp::stage_input_ref;
use crate::ops::nn::activation::activation_ref;
use crate::tensor::Tensor;

impl Layer {
    /// `name.weight` (and `name.bias`) from a checkpoint, shapes checked.
    pub fn load(w: &Weights, name: &str, spec: LayerSpec) -> Result<Self> {
        Ok(Layer {
            spec,
            weight: w.tensor(&format!("{name}.weight"), &spec.weight_shape())?,
            bias: if spec.bias {
                Some(w.tensor(&format!("{name}.bias"), &[spec.cout])?)
            } else {
                None
            },
        })
    }

    /// The public port's initialisation: Xavier-uniform weights (PyTorch's
    /// fans, which for ConvTranspose2d swap in and out but have the same
    /// sum) and biases uniform in [0, 1).
    pub fn random(spec: LayerSpec, seed: u64) -> Self {
        let ks = spec.k * spec.k;
        let bound = (6.0 / ((spec.cin + spec.cout) * ks) as f32).sqrt();
        Layer {
            spec,
            weight: Tensor::random(&spec.weight_shape(), seed, -bound, bound),
            bias: spec
                .bias
                .then(|| Tensor::random(&[spec.cout], seed ^ 0xB1A5, 0.0, 1.0)),
        }
    }

    /// The seed of the `i`-th layer (from 1, in state-dict order) of a
    /// random model, so host and device random models agree.
    pub(super) fn random_seed(seed: u64, i: u64) -> u64 {
        seed.wrapping_mul(1000).wrapping_add(i)
    }

    /// CPU reference: the convolution, then the activation.
    pub fn forward_cpu(&self, x: &Tensor) -> Result<Tensor> {
        let (s, p) = (self.spec.stride(), self.spec.pad());
        let y = match self.spec.kind {
            LayerKind::Conv { .. } => {
                conv2d_ref(x, &self.weight, self.bias.as_ref(), (s, s), (p, p))?
            }
            LayerKind::Deconv => deconv2d_ref(x, &self.weight, self.bias.as_ref(), (s, s), (p, p))?,
        };
        Ok(activation_ref(&y, self.spec.act))
    }
}

impl Decoder<Layer> {
    /// From the encoder outputs at levels 2..6 to flow2 (flow / 20 at 1/4 size).
    fn forward_cpu(
        &self,
        c2: &Tensor,
        c3: &Tensor,
        c4: &Tensor,
        c5: &Tensor,
        c6: &Tensor,
    ) -> Result<Tensor> {
        let flow6 = self.predict_flow6.forward_cpu(c6)?;
        let up6 = self.upsampled_flow6_to_5.forward_cpu(&flow6)?;
        let d5 = self.deconv5.forward_cpu(c6)?;
        let cat5 = concat_channels_ref(&[c5, &d5, &up6])?;
        let flow5 = self.predict_flow5.forward_cpu(&cat5)?;
        let up5 = self.upsampled_flow5_to_4.forward_cpu(&flow5)?;
        let d4 = self.deconv4.forward_cpu(&cat5)?;
        let cat4 = concat_channels_ref(&[c4, &d4, &up5])?;
        let flow4 = self.predict_flow4.forward_cpu(&cat4)?;
        let up4 = self.upsampled_flow4_to_3.forward_cpu(&flow4)?;
        let d3 = self.deconv3.forward_cpu(&cat4)?;
        let cat3 = concat_channels_ref(&[c3, &d3, &up4])?;
        let flow3 = self.predict_flow3.forward_cpu(&cat3)?;
        let up3 = self.upsampled_flow3_to_2.forward_cpu(&flow3)?;
        let d2 = self.deconv2.forward_cpu(&cat3)?;
        let cat2 = concat_channels_ref(&[c2, &d2, &up3])?;
        self.predict_flow2.forward_cpu(&cat2)
    }
}

impl FlowNetC<Layer> {
    /// `x`: `[N, 6, H, W]`, the normalised x0 then x1. Returns flow / 20 at 1/4 size.
    pub fn forward_cpu(&self, x: &Tensor) -> Result<Tensor> {
        let encode = |x: &Tensor| -> Result<(Tensor, Tensor)> {
            let c1 = self.conv1.forward_cpu(x)?;
            let c2 = self.conv2.forward_cpu(&c1)?;
            let c3 = self.conv3.forward_cpu(&c2)?;
            Ok((c2, c3))
        };
        let frame = self.conv1.spec.cin;
        let (c2a, c3a) = encode(&slice_channels_ref(x, 0, frame)?)?;
        let (_, c3b) = encode(&slice_channels_ref(x, frame, frame)?)?;
        let corr = activation_ref(
            &correlation_ref(&c3a, &c3b, MAX_DISPLACEMENT, CORR_STRIDE)?,
            LEAKY,
        );
        let redir = self.conv_redir.forward_cpu(&c3a)?;
        let c3 = self
            .conv3_1
            .forward_cpu(&concat_channels_ref(&[&redir, &corr])?)?;
        let c4 = self.conv4_1.forward_cpu(&self.conv4.forward_cpu(&c3)?)?;
        let c5 = self.conv5_1.forward_cpu(&self.conv5.forward_cpu(&c4)?)?;
        let c6 = self.conv6_1.forward_cpu(&self.conv6.forward_cpu(&c5)?)?;
        self.decoder.forward_cpu(&c2a, &c3, &c4, &c5, &c6)
    }
}

impl FlowNetS<Layer> {
    /// `x`: the 12-channel stage input. Returns flow / 20 at 1/4 size.
    pub fn forward_cpu(&self, x: &Tensor) -> Result<Tensor> {
        let c2 = self.conv2.forward_cpu(&self.conv1.forward_cpu(x)?)?;
        let c3 = self.conv3_1.forward_cpu(&self.conv3.forward_cpu(&c2)?)?;
        let c4 = self.conv4_1.forward_cpu(&self.conv4.forward_cpu(&c3)?)?;
        let c5 = self.conv5_1.forward_cpu(&self.conv5.forward_cpu(&c4)?)?;
        let c6 = self.conv6_1.forward_cpu(&self.conv6.forward_cpu(&c5)?)?;
        self.decoder.forward_cpu(&c2, &c3, &c4, &c5, &c6)
    }
}

impl FlowNet2Css<Layer> {
    /// Load from safetensors with the public port's names (a leading
    /// `module.` accepted); every shape checked, unused tensors an error.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        Weights::load(path, &PREFIXES, Self::from_weights).map(|(model, _)| model)
    }

    pub fn from_weights(w: &Weights) -> Result<Self> {
        FlowNet2Css::build(&mut |name, spec| Layer::load(w, name, spec))
    }

    /// Random weights initialised as the public code does.
    pub fn random(seed: u64) -> Self {
        let mut i = 0u64;
        FlowNet2Css::build(&mut |_, spec| {
            i += 1;
            Ok(Layer::random(spec, Layer::random_seed(seed, i)))
        })
        .expect("random layers cannot fail")
    }

    /// Every tensor under its state-dict name.
    pub fn named_tensors(&self) -> Vec<(String, &Tensor)> {
        let mut out = Vec::new();
        for (name, l) in self.layers() {
            out.push((format!("{name}.weight"), &l.weight));
            if let Some(b) = &l.bias {
                out.push((format!("{name}.bias"), b));
            }
        }
        out
    }

    /// Save as safetensors, each name prefixed with `prefix` (e.g. "module.").
    pub fn save(&self, path: impl AsRef<Path>, prefix: &str, dtype: SaveDtype) -> Result<()> {
        save_prefixed(path, prefix, self.named_tensors(), dtype)
    }

    /// CPU reference forward pass: `[N, 3, 2, H, W]` RGB 0..255 -> `[N, 2, H, W]`
    /// flow in pixels (u then v).
    pub fn forward_cpu(&self, input: &Tensor) -> Result<Tensor> {
        let [n, h, w] = check_input(input.shape(), Some(input))?;
        let (h64, w64) = run_size(h, w);
        let resized = (h64, w64) != (h, w);
        let frames = if resized {
            let planes = input.clone().reshape(&[n, 6, h, w])?;
            resize_ref(&planes, h64, w64, Filter::Bilinear, FlowScale::NONE)?
                .reshape(&[n, 3, 2, h64, w64])?
        } else {
            input.clone()
        };
        let x = normalize_ref(&frames, RGB_MAX)?;
        let up =
            |f: &Tensor, filter| resize_ref(f, h64, w64, filter, FlowScale(DIV_FLOW, DIV_FLOW));
        let flow = up(&self.flownetc.forward_cpu(&x)?, Filter::Bilinear)?;
        let stage = stage_input_ref(&x, &flow, DIV_FLOW)?;
        let flow = up(&self.flownets_1.forward_cpu(&stage)?, Filter::Bilinear)?;
        let stage = stage_input_ref(&x, &flow, DIV_FLOW)?;
        let flow = up(&self.flownets_2.forward_cpu(&stage)?, Filter::Nearest)?;
        if !resized {
            return Ok(flow);
        }
        let scale = FlowScale(w as f32 / w64 as f32, h as f32 / h64 as f32);
        resize_ref(&flow, h, w, Filter::Bilinear, scale)
    }
}
