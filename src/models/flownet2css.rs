//! FlowNet2-CSS (FlowNetC -> FlowNetS -> FlowNetS with warping), as
//! SPEC.md defines it, with the tensor names of the public PyTorch port's
//! `FlowNet2CSS` state dict (`flownetc.conv1.0.weight`,
//! `flownets_1.deconv5.0.bias`, `flownets_2.predict_flow2.weight`, ...).
//!
//! The architecture is written once, as structs generic over the layer
//! type whose fields follow the module paths: `FlowNet2Css<LayerSpec>` is
//! the bare architecture (FLOP counts), `FlowNet2Css<Layer>` the host model
//! with its CPU reference forward pass, and `GpuFlowNet2Css` the device
//! model, which records the whole forward pass into one `Pass`.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Mutex;

use super::weights::{save, SaveDtype, Weights};
use crate::engine::{Gpu, GpuTensor, MemoryStats, Pass, StepTime};
use crate::error::{Error, Result};
use crate::ops::activation::activation_ref;
use crate::ops::concat::{concat_channels_ref, slice_channels_ref};
use crate::ops::conv2d::conv2d_ref;
use crate::ops::correlation::{correlation_into, correlation_ref};
use crate::ops::deconv2d::deconv2d_ref;
use crate::ops::normalize::{channel_means_into, frame_pair_dims, normalize_into, normalize_ref};
use crate::ops::resample::{resize_into, resize_ref, Filter, FlowScale};
use crate::ops::shape::{nearest_multiple_of_64, Conv2dGeom, CorrelationGeom, Deconv2dGeom};
use crate::ops::warp::{stage_input_into, stage_input_ref};
use crate::ops::{Activation, Channels, ConvAlgo, DeconvAlgo, GpuConv2d, GpuDeconv2d};
use crate::tensor::Tensor;

/// Each stage predicts flow / 20.
pub const DIV_FLOW: f32 = 20.0;
/// Input frames are 0..255.
pub const RGB_MAX: f32 = 255.0;
/// After every conv and deconv of the encoders and decoders, and the correlation.
pub const LEAKY: Activation = Activation::LeakyRelu(0.1);
/// Correlation: max displacement 20, stride 2 on the second map: 21 x 21 = 441 channels.
pub const MAX_DISPLACEMENT: usize = 20;
pub const CORR_STRIDE: usize = 2;
pub const CORR_CHANNELS: usize = 441;
/// Smallest frame side accepted.
pub const MIN_SIDE: usize = 64;
/// Checkpoints saved from `nn.DataParallel` prefix every key with this.
pub const PREFIXES: [&str; 1] = ["module."];

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LayerKind {
    /// Conv2d with padding (k - 1) / 2.
    Conv { stride: usize },
    /// ConvTranspose2d(k, stride 2, padding 1).
    Deconv,
}

/// One convolution of the network: what its weights look like and what
/// follows it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LayerSpec {
    pub kind: LayerKind,
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
    pub bias: bool,
    pub act: Activation,
}

impl LayerSpec {
    /// `conv(batchNorm=False, ...)`: Conv2d with bias, then LeakyReLU(0.1).
    fn block(cin: usize, cout: usize, k: usize, stride: usize) -> Self {
        LayerSpec {
            kind: LayerKind::Conv { stride },
            cin,
            cout,
            k,
            bias: true,
            act: LEAKY,
        }
    }

    /// `predict_flow`: Conv2d(cin, 2, 3, padding 1) with bias, no activation.
    fn predict(cin: usize) -> Self {
        LayerSpec {
            kind: LayerKind::Conv { stride: 1 },
            cin,
            cout: 2,
            k: 3,
            bias: true,
            act: Activation::None,
        }
    }

    /// `deconv`: ConvTranspose2d(cin, cout, 4, 2, 1) with bias, then LeakyReLU(0.1).
    fn deconv(cin: usize, cout: usize) -> Self {
        LayerSpec {
            kind: LayerKind::Deconv,
            cin,
            cout,
            k: 4,
            bias: true,
            act: LEAKY,
        }
    }

    /// `upsampled_flow*`: ConvTranspose2d(2, 2, 4, 2, 1), no activation.
    fn upsample_flow(bias: bool) -> Self {
        LayerSpec {
            kind: LayerKind::Deconv,
            cin: 2,
            cout: 2,
            k: 4,
            bias,
            act: Activation::None,
        }
    }

    /// PyTorch's layout: `[cout, cin, k, k]` for Conv2d, `[cin, cout, k, k]`
    /// for ConvTranspose2d.
    pub fn weight_shape(&self) -> [usize; 4] {
        match self.kind {
            LayerKind::Conv { .. } => [self.cout, self.cin, self.k, self.k],
            LayerKind::Deconv => [self.cin, self.cout, self.k, self.k],
        }
    }

    pub fn stride(&self) -> usize {
        match self.kind {
            LayerKind::Conv { stride } => stride,
            LayerKind::Deconv => 2,
        }
    }

    pub fn pad(&self) -> usize {
        match self.kind {
            LayerKind::Conv { .. } => (self.k - 1) / 2,
            LayerKind::Deconv => 1,
        }
    }

    pub fn parameters(&self) -> usize {
        self.cin * self.cout * self.k * self.k + if self.bias { self.cout } else { 0 }
    }

    /// Multiply-adds on an `[n, cin, h, w]` input, and the output's size.
    pub fn macs(&self, n: usize, h: usize, w: usize) -> Result<(u64, usize, usize)> {
        let (s, p) = (self.stride(), self.pad());
        match self.kind {
            LayerKind::Conv { .. } => {
                let g = Conv2dGeom::new([n, self.cin, h, w], self.weight_shape(), (s, s), (p, p))?;
                Ok((g.macs(), g.ho, g.wo))
            }
            LayerKind::Deconv => {
                let g =
                    Deconv2dGeom::new([n, self.cin, h, w], self.weight_shape(), (s, s), (p, p))?;
                Ok((g.macs(), g.ho, g.wo))
            }
        }
    }
}

/// Anything that knows its layer's spec.
pub trait AsSpec {
    fn spec(&self) -> &LayerSpec;
}

impl AsSpec for LayerSpec {
    fn spec(&self) -> &LayerSpec {
        self
    }
}

/// Builds one layer from its full module path (e.g. `flownetc.conv1.0`)
/// and spec.
pub type Build<'a, L> = dyn FnMut(&str, LayerSpec) -> Result<L> + 'a;

/// The decoder both FlowNetC and FlowNetS share: at each level a flow
/// prediction, its upsampling, and a deconvolution of the features.
#[derive(Clone, Debug)]
pub struct Decoder<L> {
    pub deconv5: L,
    pub deconv4: L,
    pub deconv3: L,
    pub deconv2: L,
    pub predict_flow6: L,
    pub predict_flow5: L,
    pub predict_flow4: L,
    pub predict_flow3: L,
    pub predict_flow2: L,
    pub upsampled_flow6_to_5: L,
    pub upsampled_flow5_to_4: L,
    pub upsampled_flow4_to_3: L,
    pub upsampled_flow3_to_2: L,
}

impl<L> Decoder<L> {
    /// `flow_bias`: the `upsampled_flow*` deconvolutions have a bias
    /// (FlowNetC) or not (FlowNetS).
    fn build(prefix: &str, flow_bias: bool, f: &mut Build<L>) -> Result<Self> {
        let mut l = |name: &str, spec| f(&format!("{prefix}.{name}"), spec);
        Ok(Decoder {
            deconv5: l("deconv5.0", LayerSpec::deconv(1024, 512))?,
            deconv4: l("deconv4.0", LayerSpec::deconv(1026, 256))?,
            deconv3: l("deconv3.0", LayerSpec::deconv(770, 128))?,
            deconv2: l("deconv2.0", LayerSpec::deconv(386, 64))?,
            predict_flow6: l("predict_flow6", LayerSpec::predict(1024))?,
            predict_flow5: l("predict_flow5", LayerSpec::predict(1026))?,
            predict_flow4: l("predict_flow4", LayerSpec::predict(770))?,
            predict_flow3: l("predict_flow3", LayerSpec::predict(386))?,
            predict_flow2: l("predict_flow2", LayerSpec::predict(194))?,
            upsampled_flow6_to_5: l("upsampled_flow6_to_5", LayerSpec::upsample_flow(flow_bias))?,
            upsampled_flow5_to_4: l("upsampled_flow5_to_4", LayerSpec::upsample_flow(flow_bias))?,
            upsampled_flow4_to_3: l("upsampled_flow4_to_3", LayerSpec::upsample_flow(flow_bias))?,
            upsampled_flow3_to_2: l("upsampled_flow3_to_2", LayerSpec::upsample_flow(flow_bias))?,
        })
    }

    fn layers(&self) -> Vec<(&'static str, &L)> {
        vec![
            ("deconv5.0", &self.deconv5),
            ("deconv4.0", &self.deconv4),
            ("deconv3.0", &self.deconv3),
            ("deconv2.0", &self.deconv2),
            ("predict_flow6", &self.predict_flow6),
            ("predict_flow5", &self.predict_flow5),
            ("predict_flow4", &self.predict_flow4),
            ("predict_flow3", &self.predict_flow3),
            ("predict_flow2", &self.predict_flow2),
            ("upsampled_flow6_to_5", &self.upsampled_flow6_to_5),
            ("upsampled_flow5_to_4", &self.upsampled_flow5_to_4),
            ("upsampled_flow4_to_3", &self.upsampled_flow4_to_3),
            ("upsampled_flow3_to_2", &self.upsampled_flow3_to_2),
        ]
    }
}

impl<L: AsSpec> Decoder<L> {
    /// Multiply-adds with the level-6 features at `h6 x w6`.
    fn macs(&self, n: usize, h6: usize, w6: usize) -> Result<u64> {
        let m = |l: &L, s: usize| l.spec().macs(n, h6 << s, w6 << s).map(|r| r.0);
        let mut t = m(&self.predict_flow6, 0)? + m(&self.upsampled_flow6_to_5, 0)?;
        t += m(&self.deconv5, 0)? + m(&self.predict_flow5, 1)? + m(&self.upsampled_flow5_to_4, 1)?;
        t += m(&self.deconv4, 1)? + m(&self.predict_flow4, 2)? + m(&self.upsampled_flow4_to_3, 2)?;
        t += m(&self.deconv3, 2)? + m(&self.predict_flow3, 3)? + m(&self.upsampled_flow3_to_2, 3)?;
        t += m(&self.deconv2, 3)? + m(&self.predict_flow2, 4)?;
        Ok(t)
    }
}

/// FlowNetC: a shared three-layer encoder on each frame, correlation of
/// the two conv3 maps, then one encoder-decoder.
#[derive(Clone, Debug)]
pub struct FlowNetC<L> {
    pub conv1: L,
    pub conv2: L,
    pub conv3: L,
    pub conv_redir: L,
    pub conv3_1: L,
    pub conv4: L,
    pub conv4_1: L,
    pub conv5: L,
    pub conv5_1: L,
    pub conv6: L,
    pub conv6_1: L,
    pub decoder: Decoder<L>,
}

impl<L> FlowNetC<L> {
    pub fn build(prefix: &str, f: &mut Build<L>) -> Result<Self> {
        let mut l = |name: &str, spec| f(&format!("{prefix}.{name}.0"), spec);
        Ok(FlowNetC {
            conv1: l("conv1", LayerSpec::block(3, 64, 7, 2))?,
            conv2: l("conv2", LayerSpec::block(64, 128, 5, 2))?,
            conv3: l("conv3", LayerSpec::block(128, 256, 5, 2))?,
            conv_redir: l("conv_redir", LayerSpec::block(256, 32, 1, 1))?,
            conv3_1: l("conv3_1", LayerSpec::block(32 + CORR_CHANNELS, 256, 3, 1))?,
            conv4: l("conv4", LayerSpec::block(256, 512, 3, 2))?,
            conv4_1: l("conv4_1", LayerSpec::block(512, 512, 3, 1))?,
            conv5: l("conv5", LayerSpec::block(512, 512, 3, 2))?,
            conv5_1: l("conv5_1", LayerSpec::block(512, 512, 3, 1))?,
            conv6: l("conv6", LayerSpec::block(512, 1024, 3, 2))?,
            conv6_1: l("conv6_1", LayerSpec::block(1024, 1024, 3, 1))?,
            decoder: Decoder::build(prefix, true, f)?,
        })
    }

    /// Every layer under its module path relative to this network.
    pub fn layers(&self) -> Vec<(String, &L)> {
        let mut v: Vec<(String, &L)> = [
            ("conv1.0", &self.conv1),
            ("conv2.0", &self.conv2),
            ("conv3.0", &self.conv3),
            ("conv_redir.0", &self.conv_redir),
            ("conv3_1.0", &self.conv3_1),
            ("conv4.0", &self.conv4),
            ("conv4_1.0", &self.conv4_1),
            ("conv5.0", &self.conv5),
            ("conv5_1.0", &self.conv5_1),
            ("conv6.0", &self.conv6),
            ("conv6_1.0", &self.conv6_1),
        ]
        .into_iter()
        .map(|(n, l)| (n.to_string(), l))
        .collect();
        v.extend(
            self.decoder
                .layers()
                .into_iter()
                .map(|(n, l)| (n.to_string(), l)),
        );
        v
    }
}

impl<L: AsSpec> FlowNetC<L> {
    /// Multiply-adds at input size `h x w` (multiples of 64), correlation included.
    pub fn macs(&self, n: usize, h: usize, w: usize) -> Result<u64> {
        let m = |l: &L, d: usize| l.spec().macs(n, h >> d, w >> d).map(|r| r.0);
        let mut t = 2 * (m(&self.conv1, 0)? + m(&self.conv2, 1)? + m(&self.conv3, 2)?);
        let feat = [n, 256, h >> 3, w >> 3];
        t += CorrelationGeom::new(&feat, &feat, MAX_DISPLACEMENT, CORR_STRIDE)?.macs();
        t += m(&self.conv_redir, 3)? + m(&self.conv3_1, 3)? + m(&self.conv4, 3)?;
        t += m(&self.conv4_1, 4)? + m(&self.conv5, 4)? + m(&self.conv5_1, 5)?;
        t += m(&self.conv6, 5)? + m(&self.conv6_1, 6)?;
        Ok(t + self.decoder.macs(n, h >> 6, w >> 6)?)
    }
}

/// FlowNetS on the 12-channel stage input.
#[derive(Clone, Debug)]
pub struct FlowNetS<L> {
    pub conv1: L,
    pub conv2: L,
    pub conv3: L,
    pub conv3_1: L,
    pub conv4: L,
    pub conv4_1: L,
    pub conv5: L,
    pub conv5_1: L,
    pub conv6: L,
    pub conv6_1: L,
    pub decoder: Decoder<L>,
}

/// Channels of the FlowNetS input: x0, x1, warped x1, flow / 20, norm.
pub const STAGE_CHANNELS: usize = 12;

impl<L> FlowNetS<L> {
    pub fn build(prefix: &str, f: &mut Build<L>) -> Result<Self> {
        let mut l = |name: &str, spec| f(&format!("{prefix}.{name}.0"), spec);
        Ok(FlowNetS {
            conv1: l("conv1", LayerSpec::block(STAGE_CHANNELS, 64, 7, 2))?,
            conv2: l("conv2", LayerSpec::block(64, 128, 5, 2))?,
            conv3: l("conv3", LayerSpec::block(128, 256, 5, 2))?,
            conv3_1: l("conv3_1", LayerSpec::block(256, 256, 3, 1))?,
            conv4: l("conv4", LayerSpec::block(256, 512, 3, 2))?,
            conv4_1: l("conv4_1", LayerSpec::block(512, 512, 3, 1))?,
            conv5: l("conv5", LayerSpec::block(512, 512, 3, 2))?,
            conv5_1: l("conv5_1", LayerSpec::block(512, 512, 3, 1))?,
            conv6: l("conv6", LayerSpec::block(512, 1024, 3, 2))?,
            conv6_1: l("conv6_1", LayerSpec::block(1024, 1024, 3, 1))?,
            decoder: Decoder::build(prefix, false, f)?,
        })
    }

    pub fn layers(&self) -> Vec<(String, &L)> {
        let mut v: Vec<(String, &L)> = [
            ("conv1.0", &self.conv1),
            ("conv2.0", &self.conv2),
            ("conv3.0", &self.conv3),
            ("conv3_1.0", &self.conv3_1),
            ("conv4.0", &self.conv4),
            ("conv4_1.0", &self.conv4_1),
            ("conv5.0", &self.conv5),
            ("conv5_1.0", &self.conv5_1),
            ("conv6.0", &self.conv6),
            ("conv6_1.0", &self.conv6_1),
        ]
        .into_iter()
        .map(|(n, l)| (n.to_string(), l))
        .collect();
        v.extend(
            self.decoder
                .layers()
                .into_iter()
                .map(|(n, l)| (n.to_string(), l)),
        );
        v
    }
}

impl<L: AsSpec> FlowNetS<L> {
    pub fn macs(&self, n: usize, h: usize, w: usize) -> Result<u64> {
        let m = |l: &L, d: usize| l.spec().macs(n, h >> d, w >> d).map(|r| r.0);
        let mut t = m(&self.conv1, 0)? + m(&self.conv2, 1)? + m(&self.conv3, 2)?;
        t += m(&self.conv3_1, 3)? + m(&self.conv4, 3)? + m(&self.conv4_1, 4)?;
        t += m(&self.conv5, 4)? + m(&self.conv5_1, 5)? + m(&self.conv6, 5)?;
        t += m(&self.conv6_1, 6)?;
        Ok(t + self.decoder.macs(n, h >> 6, w >> 6)?)
    }
}

/// The whole network, fields named as in the public `FlowNet2CSS`.
#[derive(Clone, Debug)]
pub struct FlowNet2Css<L = Layer> {
    pub flownetc: FlowNetC<L>,
    pub flownets_1: FlowNetS<L>,
    pub flownets_2: FlowNetS<L>,
}

impl<L> FlowNet2Css<L> {
    /// Build every layer, in state-dict order, through `f`.
    pub fn build(f: &mut Build<L>) -> Result<Self> {
        Ok(FlowNet2Css {
            flownetc: FlowNetC::build("flownetc", f)?,
            flownets_1: FlowNetS::build("flownets_1", f)?,
            flownets_2: FlowNetS::build("flownets_2", f)?,
        })
    }

    /// Every layer under its full module path (`flownets_1.conv3_1.0`).
    pub fn layers(&self) -> Vec<(String, &L)> {
        let mut v = Vec::new();
        for (prefix, layers) in [
            ("flownetc", self.flownetc.layers()),
            ("flownets_1", self.flownets_1.layers()),
            ("flownets_2", self.flownets_2.layers()),
        ] {
            v.extend(
                layers
                    .into_iter()
                    .map(|(n, l)| (format!("{prefix}.{n}"), l)),
            );
        }
        v
    }
}

impl<L: AsSpec> FlowNet2Css<L> {
    /// Multiply-adds of convolutions, deconvolutions and the correlation
    /// for `n` pairs run at `h x w` (multiples of 64); the pointwise ops
    /// (normalisation, warps, norms, resizes) are left out.
    pub fn macs(&self, n: usize, h: usize, w: usize) -> Result<u64> {
        Ok(self.flownetc.macs(n, h, w)?
            + self.flownets_1.macs(n, h, w)?
            + self.flownets_2.macs(n, h, w)?)
    }

    pub fn parameters(&self) -> usize {
        self.layers()
            .iter()
            .map(|(_, l)| l.spec().parameters())
            .sum()
    }
}

/// The bare architecture.
pub fn architecture() -> FlowNet2Css<LayerSpec> {
    FlowNet2Css::build(&mut |_, spec| Ok(spec)).expect("building specs cannot fail")
}

/// Multiply-adds of one forward pass at `h x w` (the size it runs at, a
/// multiple of 64), for FLOP rates.
pub fn macs(n: usize, h: usize, w: usize) -> Result<u64> {
    architecture().macs(n, h, w)
}

/// A layer with its weights on the host.
#[derive(Clone, Debug)]
pub struct Layer {
    pub spec: LayerSpec,
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl AsSpec for Layer {
    fn spec(&self) -> &LayerSpec {
        &self.spec
    }
}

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
        let (c2a, c3a) = encode(&slice_channels_ref(x, 0, 3)?)?;
        let (_, c3b) = encode(&slice_channels_ref(x, 3, 3)?)?;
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

/// The size a `h x w` pair runs at: each side the nearest multiple of 64.
pub fn run_size(h: usize, w: usize) -> (usize, usize) {
    (nearest_multiple_of_64(h), nearest_multiple_of_64(w))
}

/// The input must be `[N, 3, 2, H, W]`, both sides at least 64, and finite.
pub fn check_input(shape: &[usize], data: Option<&Tensor>) -> Result<[usize; 3]> {
    let [n, h, w] = frame_pair_dims(shape).map_err(|_| {
        Error::Invalid(format!(
            "FlowNet2-CSS input must be frame pairs [N, 3, 2, H, W] (RGB 0..255, frame index on axis 2), got {shape:?}"
        ))
    })?;
    if h < MIN_SIDE || w < MIN_SIDE {
        return Err(Error::Invalid(format!(
            "FlowNet2-CSS needs frames of at least {MIN_SIDE}x{MIN_SIDE} pixels, got {w}x{h} (width x height)"
        )));
    }
    if let Some(t) = data {
        if let Some(i) = t.first_non_finite() {
            return Err(Error::Invalid(format!(
                "FlowNet2-CSS input has a non-finite value {} at index {:?}",
                t.data()[i],
                t.unravel(i)
            )));
        }
    }
    Ok([n, h, w])
}

impl FlowNet2Css<Layer> {
    /// Load from safetensors with the public port's names (a leading
    /// `module.` accepted); every shape checked, unused tensors an error.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let mut w = Weights::open(path)?;
        w.strip_common_prefix(&PREFIXES);
        let model = Self::from_weights(&w)?;
        w.finish()?;
        Ok(model)
    }

    pub fn from_weights(w: &Weights) -> Result<Self> {
        FlowNet2Css::build(&mut |name, spec| Layer::load(w, name, spec))
    }

    /// Random weights initialised as the public code does.
    pub fn random(seed: u64) -> Self {
        let mut i = 0u64;
        FlowNet2Css::build(&mut |_, spec| {
            i += 1;
            Ok(Layer::random(spec, seed.wrapping_mul(1000).wrapping_add(i)))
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
        let named: Vec<(String, &Tensor)> = self
            .named_tensors()
            .into_iter()
            .map(|(n, t)| (format!("{prefix}{n}"), t))
            .collect();
        save(path, &named, dtype)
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

/// The layer on the device (with the deconvolution kernel chosen for it;
/// a convolution's depends on its output width, so it is chosen per run).
enum GpuOp {
    Conv(GpuConv2d),
    Deconv(GpuDeconv2d, DeconvAlgo),
}

/// A layer on the device.
pub struct GpuLayer {
    /// The module path, which also labels its dispatches in profiles.
    pub name: String,
    pub spec: LayerSpec,
    op: GpuOp,
}

impl AsSpec for GpuLayer {
    fn spec(&self) -> &LayerSpec {
        &self.spec
    }
}

impl GpuLayer {
    pub fn new(
        gpu: &Gpu,
        name: &str,
        spec: LayerSpec,
        weight: &Tensor,
        bias: Option<&Tensor>,
    ) -> Result<Self> {
        let (s, p) = (spec.stride(), spec.pad());
        let op = match spec.kind {
            LayerKind::Conv { .. } => {
                GpuOp::Conv(GpuConv2d::new(gpu, weight, bias, (s, s), (p, p))?)
            }
            LayerKind::Deconv => GpuOp::Deconv(
                GpuDeconv2d::new(gpu, weight, bias, (s, s), (p, p))?,
                DeconvAlgo::for_adapter(gpu),
            ),
        };
        Ok(GpuLayer {
            name: name.to_string(),
            spec,
            op,
        })
    }

    fn record(&self, pass: &mut Pass, x: Channels, out: Channels, algos: Algos) -> Result<()> {
        pass.set_label(&self.name);
        match &self.op {
            GpuOp::Conv(c) => {
                let wo = c.geom(&x.tensor.shape)?.wo;
                let algo = algos
                    .conv
                    .unwrap_or_else(|| ConvAlgo::for_layer(pass.gpu(), self.spec.cout, wo));
                c.record_into(pass, x, out, None, self.spec.act, algo)
            }
            GpuOp::Deconv(d, own) => {
                let algo = algos.deconv.unwrap_or(*own);
                d.record_into(pass, x, out, self.spec.act, algo)
            }
        }
    }
}

/// Kernels forced on every layer (`None`: each layer's own choice).
#[derive(Clone, Copy, Debug, Default)]
struct Algos {
    conv: Option<ConvAlgo>,
    deconv: Option<DeconvAlgo>,
}

/// Every activation buffer of one forward pass at one run size, allocated
/// once and shared by the three networks (FlowNetS 1 and 2 have the same
/// shapes as FlowNetC from conv3_1 on; the pass orders the reuse).
struct Workspace {
    key: (usize, usize, usize),
    /// The frames resized to the run size, when it differs from the input's.
    resized: GpuTensor,
    means: GpuTensor,
    /// Normalised x0 then x1 `[N, 6, H, W]`.
    x: GpuTensor,
    /// The 12-channel FlowNetS input.
    stage: GpuTensor,
    /// The upsampled flow in pixels `[N, 2, H, W]`.
    flow: GpuTensor,
    c1: GpuTensor,
    c1b: GpuTensor,
    c2b: GpuTensor,
    c3: GpuTensor,
    c3b: GpuTensor,
    /// `[conv_redir (32), correlation (441)]`.
    in3_1: GpuTensor,
    c4: GpuTensor,
    c5: GpuTensor,
    c6: GpuTensor,
    c6_1: GpuTensor,
    /// Concatenations `[encoder, deconv, upsampled flow]` at levels 2..5.
    cat2: GpuTensor,
    cat3: GpuTensor,
    cat4: GpuTensor,
    cat5: GpuTensor,
    flow6: GpuTensor,
    flow5: GpuTensor,
    flow4: GpuTensor,
    flow3: GpuTensor,
    flow2: GpuTensor,
}

impl Workspace {
    fn new(gpu: &Gpu, n: usize, h: usize, w: usize, resize: bool) -> Result<Self> {
        let a = |c: usize, d: usize| gpu.alloc(&[n, c, h >> d, w >> d]);
        Ok(Workspace {
            key: (n, h, w),
            resized: if resize { a(6, 0)? } else { gpu.alloc(&[1])? },
            means: gpu.alloc(&[n * 3])?,
            x: a(6, 0)?,
            stage: a(STAGE_CHANNELS, 0)?,
            flow: a(2, 0)?,
            c1: a(64, 1)?,
            c1b: a(64, 1)?,
            c2b: a(128, 2)?,
            c3: a(256, 3)?,
            c3b: a(256, 3)?,
            in3_1: a(32 + CORR_CHANNELS, 3)?,
            c4: a(512, 4)?,
            c5: a(512, 5)?,
            c6: a(1024, 6)?,
            c6_1: a(1024, 6)?,
            cat2: a(128 + 64 + 2, 2)?,
            cat3: a(256 + 128 + 2, 3)?,
            cat4: a(512 + 256 + 2, 4)?,
            cat5: a(512 + 512 + 2, 5)?,
            flow6: a(2, 6)?,
            flow5: a(2, 5)?,
            flow4: a(2, 4)?,
            flow3: a(2, 3)?,
            flow2: a(2, 2)?,
        })
    }
}

/// FlowNet2-CSS on the device: weights in one buffer per tensor.
pub struct GpuFlowNet2Css {
    net: FlowNet2Css<GpuLayer>,
    algos: Algos,
    workspace: Mutex<Option<Workspace>>,
    weight_bytes: u64,
}

/// Device memory of one forward pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FlowMemory {
    /// Bytes held by the weights (as uploaded, padded for the kernels).
    pub weight_bytes: u64,
    /// The engine's peak during the last `forward` (weights included).
    pub peak_bytes: u64,
}

impl GpuFlowNet2Css {
    /// Load straight from a checkpoint: each tensor is read, converted,
    /// uploaded into its own buffer and dropped, so the host never holds
    /// the whole model as f32.
    pub fn load(gpu: &Gpu, path: impl AsRef<Path>) -> Result<Self> {
        let mut w = Weights::open(path)?;
        w.strip_common_prefix(&PREFIXES);
        let before = gpu.memory().live_bytes;
        let net = FlowNet2Css::build(&mut |name, spec| {
            let l = Layer::load(&w, name, spec)?;
            GpuLayer::new(gpu, name, spec, &l.weight, l.bias.as_ref())
        })?;
        w.finish()?;
        Ok(Self::with_net(gpu, net, before))
    }

    /// Random weights (as `FlowNet2Css::random`) made layer by layer on the
    /// host and uploaded, for benchmarks.
    pub fn random(gpu: &Gpu, seed: u64) -> Result<Self> {
        let before = gpu.memory().live_bytes;
        let mut i = 0u64;
        let net = FlowNet2Css::build(&mut |name, spec| {
            i += 1;
            let l = Layer::random(spec, seed.wrapping_mul(1000).wrapping_add(i));
            GpuLayer::new(gpu, name, spec, &l.weight, l.bias.as_ref())
        })?;
        Ok(Self::with_net(gpu, net, before))
    }

    /// Upload a host model.
    pub fn new(gpu: &Gpu, model: &FlowNet2Css<Layer>) -> Result<Self> {
        let by_name: HashMap<String, &Layer> = model.layers().into_iter().collect();
        let before = gpu.memory().live_bytes;
        let net = FlowNet2Css::build(&mut |name, spec| {
            let l = by_name
                .get(name)
                .ok_or_else(|| Error::Invalid(format!("host model has no layer {name}")))?;
            GpuLayer::new(gpu, name, spec, &l.weight, l.bias.as_ref())
        })?;
        Ok(Self::with_net(gpu, net, before))
    }

    fn with_net(gpu: &Gpu, net: FlowNet2Css<GpuLayer>, before: u64) -> Self {
        GpuFlowNet2Css {
            net,
            algos: Algos::default(),
            workspace: Mutex::new(None),
            weight_bytes: gpu.memory().live_bytes.saturating_sub(before),
        }
    }

    /// Run every layer with these kernels instead of each layer's default
    /// (`ConvAlgo::for_layer`, `DeconvAlgo::for_adapter`); `None` restores it.
    pub fn set_algos(&mut self, conv: Option<ConvAlgo>, deconv: Option<DeconvAlgo>) {
        self.algos = Algos { conv, deconv };
    }

    pub fn parameters(&self) -> usize {
        self.net.parameters()
    }

    pub fn weight_bytes(&self) -> u64 {
        self.weight_bytes
    }

    /// Run on `[N, 3, 2, H, W]` RGB 0..255 and return `[N, 2, H, W]` flow in
    /// pixels, with the device's peak memory during the run.
    pub fn forward_with_memory(&self, gpu: &Gpu, input: &Tensor) -> Result<(Tensor, MemoryStats)> {
        let y = self.run(gpu, input, true, |pass, out| {
            Ok(pass.finish(&[out])?.remove(0))
        })?;
        Ok((y, gpu.memory()))
    }

    /// Run on `[N, 3, 2, H, W]` and leave the `[N, 2, H, W]` flow on the
    /// device: submitted, not waited for, nothing read back (the pipeline
    /// crops from it). Does not reset the engine's peak memory.
    pub fn forward_on_device(&self, gpu: &Gpu, input: &Tensor) -> Result<GpuTensor> {
        self.run(gpu, input, false, |pass, out| {
            pass.submit()?;
            Ok(out.clone())
        })
    }

    /// Check the input, make the workspace for its size, record the network
    /// and hand the pass and the output tensor to `finish`.
    fn run<T>(
        &self,
        gpu: &Gpu,
        input: &Tensor,
        reset_peak: bool,
        finish: impl FnOnce(Pass, &GpuTensor) -> Result<T>,
    ) -> Result<T> {
        let [n, h, w] = check_input(input.shape(), Some(input))?;
        let (h64, w64) = run_size(h, w);
        let mut guard = self.workspace.lock().unwrap_or_else(|e| e.into_inner());
        if guard.as_ref().map(|ws| ws.key) != Some((n, h64, w64)) {
            // Free the old workspace before allocating the new one.
            *guard = None;
            *guard = Some(Workspace::new(gpu, n, h64, w64, (h64, w64) != (h, w))?);
        }
        let ws = guard.as_ref().expect("just created");
        if reset_peak {
            gpu.reset_peak();
        }
        let frames = gpu.upload(input)?;
        let out = gpu.alloc(&[n, 2, h, w])?;
        let mut pass = gpu.pass();
        self.record(&mut pass, ws, &frames, &out)?;
        finish(pass, &out)
    }

    pub fn forward(&self, gpu: &Gpu, input: &Tensor) -> Result<Tensor> {
        self.forward_with_memory(gpu, input).map(|r| r.0)
    }

    /// Run with every dispatch submitted and timed on its own, for finding
    /// hot spots: the wall time of each, labelled by layer.
    pub fn forward_profiled(&self, gpu: &Gpu, input: &Tensor) -> Result<(Tensor, Vec<StepTime>)> {
        self.run(gpu, input, false, |pass, out| {
            let (mut y, times) = pass.finish_profiled(&[out])?;
            Ok((y.remove(0), times))
        })
    }

    fn record(
        &self,
        pass: &mut Pass,
        ws: &Workspace,
        frames: &GpuTensor,
        out: &GpuTensor,
    ) -> Result<()> {
        let (n, h64, w64) = ws.key;
        let (h, w) = (frames.shape[3], frames.shape[4]);
        let resized = (h64, w64) != (h, w);
        pass.set_label("resize frames");
        let src = if resized {
            // [N, 3, 2, H, W] is [N, 6, H, W] with channel c * 2 + f.
            let planes = frames.view(&[n, 6, h, w])?;
            resize_into(
                pass,
                Channels::all(&planes),
                Channels::all(&ws.resized),
                Filter::Bilinear,
                FlowScale::NONE,
            )?;
            &ws.resized
        } else {
            frames
        };
        pass.set_label("normalize");
        channel_means_into(pass, src, &ws.means)?;
        normalize_into(pass, src, &ws.means, Channels::all(&ws.x), RGB_MAX)?;
        normalize_into(
            pass,
            src,
            &ws.means,
            Channels::range(&ws.stage, 0, 6),
            RGB_MAX,
        )?;

        self.record_flownetc(pass, ws)?;
        self.record_upsample(pass, ws, Filter::Bilinear, Channels::all(&ws.flow))?;
        self.record_stage_input(pass, ws)?;
        self.record_flownets(pass, ws, &self.net.flownets_1)?;
        self.record_upsample(pass, ws, Filter::Bilinear, Channels::all(&ws.flow))?;
        self.record_stage_input(pass, ws)?;
        self.record_flownets(pass, ws, &self.net.flownets_2)?;
        if !resized {
            return self.record_upsample(pass, ws, Filter::Nearest, Channels::all(out));
        }
        self.record_upsample(pass, ws, Filter::Nearest, Channels::all(&ws.flow))?;
        pass.set_label("resize flow");
        let scale = FlowScale(w as f32 / w64 as f32, h as f32 / h64 as f32);
        resize_into(
            pass,
            Channels::all(&ws.flow),
            Channels::all(out),
            Filter::Bilinear,
            scale,
        )
    }

    fn record_upsample(
        &self,
        pass: &mut Pass,
        ws: &Workspace,
        filter: Filter,
        out: Channels,
    ) -> Result<()> {
        pass.set_label("upsample flow");
        let scale = FlowScale(DIV_FLOW, DIV_FLOW);
        resize_into(pass, Channels::all(&ws.flow2), out, filter, scale)
    }

    fn record_stage_input(&self, pass: &mut Pass, ws: &Workspace) -> Result<()> {
        pass.set_label("warp + norm");
        stage_input_into(
            pass,
            Channels::all(&ws.x),
            Channels::all(&ws.flow),
            Channels::range(&ws.stage, 6, 6),
            DIV_FLOW,
        )
    }

    fn record_flownetc(&self, pass: &mut Pass, ws: &Workspace) -> Result<()> {
        let c = &self.net.flownetc;
        let a = self.algos;
        let all = Channels::all;
        // Frame 0: conv2's output is also the decoder's level-2 skip.
        c.conv1
            .record(pass, Channels::range(&ws.x, 0, 3), all(&ws.c1), a)?;
        c.conv2
            .record(pass, all(&ws.c1), Channels::range(&ws.cat2, 0, 128), a)?;
        c.conv3
            .record(pass, Channels::range(&ws.cat2, 0, 128), all(&ws.c3), a)?;
        c.conv1
            .record(pass, Channels::range(&ws.x, 3, 3), all(&ws.c1b), a)?;
        c.conv2.record(pass, all(&ws.c1b), all(&ws.c2b), a)?;
        c.conv3.record(pass, all(&ws.c2b), all(&ws.c3b), a)?;
        pass.set_label("flownetc.corr");
        correlation_into(
            pass,
            &ws.c3,
            &ws.c3b,
            Channels::range(&ws.in3_1, 32, CORR_CHANNELS),
            MAX_DISPLACEMENT,
            CORR_STRIDE,
            LEAKY,
        )?;
        c.conv_redir
            .record(pass, all(&ws.c3), Channels::range(&ws.in3_1, 0, 32), a)?;
        c.conv3_1
            .record(pass, all(&ws.in3_1), Channels::range(&ws.cat3, 0, 256), a)?;
        self.record_tail(
            pass,
            ws,
            [
                &c.conv4, &c.conv4_1, &c.conv5, &c.conv5_1, &c.conv6, &c.conv6_1,
            ],
        )?;
        self.record_decoder(pass, ws, &c.decoder)
    }

    fn record_flownets(
        &self,
        pass: &mut Pass,
        ws: &Workspace,
        s: &FlowNetS<GpuLayer>,
    ) -> Result<()> {
        let a = self.algos;
        let all = Channels::all;
        s.conv1.record(pass, all(&ws.stage), all(&ws.c1), a)?;
        s.conv2
            .record(pass, all(&ws.c1), Channels::range(&ws.cat2, 0, 128), a)?;
        s.conv3
            .record(pass, Channels::range(&ws.cat2, 0, 128), all(&ws.c3), a)?;
        s.conv3_1
            .record(pass, all(&ws.c3), Channels::range(&ws.cat3, 0, 256), a)?;
        self.record_tail(
            pass,
            ws,
            [
                &s.conv4, &s.conv4_1, &s.conv5, &s.conv5_1, &s.conv6, &s.conv6_1,
            ],
        )?;
        self.record_decoder(pass, ws, &s.decoder)
    }

    /// conv4 .. conv6_1, from conv3_1's output in `cat3`; conv4_1 and
    /// conv5_1 write into their concatenations.
    fn record_tail(&self, pass: &mut Pass, ws: &Workspace, l: [&GpuLayer; 6]) -> Result<()> {
        let a = self.algos;
        let (all, range) = (Channels::all, Channels::range);
        l[0].record(pass, range(&ws.cat3, 0, 256), all(&ws.c4), a)?;
        l[1].record(pass, all(&ws.c4), range(&ws.cat4, 0, 512), a)?;
        l[2].record(pass, range(&ws.cat4, 0, 512), all(&ws.c5), a)?;
        l[3].record(pass, all(&ws.c5), range(&ws.cat5, 0, 512), a)?;
        l[4].record(pass, range(&ws.cat5, 0, 512), all(&ws.c6), a)?;
        l[5].record(pass, all(&ws.c6), all(&ws.c6_1), a)
    }

    fn record_decoder(&self, pass: &mut Pass, ws: &Workspace, d: &Decoder<GpuLayer>) -> Result<()> {
        let a = self.algos;
        let (all, range) = (Channels::all, Channels::range);
        d.predict_flow6
            .record(pass, all(&ws.c6_1), all(&ws.flow6), a)?;
        d.upsampled_flow6_to_5
            .record(pass, all(&ws.flow6), range(&ws.cat5, 1024, 2), a)?;
        d.deconv5
            .record(pass, all(&ws.c6_1), range(&ws.cat5, 512, 512), a)?;
        d.predict_flow5
            .record(pass, all(&ws.cat5), all(&ws.flow5), a)?;
        d.upsampled_flow5_to_4
            .record(pass, all(&ws.flow5), range(&ws.cat4, 768, 2), a)?;
        d.deconv4
            .record(pass, all(&ws.cat5), range(&ws.cat4, 512, 256), a)?;
        d.predict_flow4
            .record(pass, all(&ws.cat4), all(&ws.flow4), a)?;
        d.upsampled_flow4_to_3
            .record(pass, all(&ws.flow4), range(&ws.cat3, 384, 2), a)?;
        d.deconv3
            .record(pass, all(&ws.cat4), range(&ws.cat3, 256, 128), a)?;
        d.predict_flow3
            .record(pass, all(&ws.cat3), all(&ws.flow3), a)?;
        d.upsampled_flow3_to_2
            .record(pass, all(&ws.flow3), range(&ws.cat2, 192, 2), a)?;
        d.deconv2
            .record(pass, all(&ws.cat3), range(&ws.cat2, 128, 64), a)?;
        d.predict_flow2
            .record(pass, all(&ws.cat2), all(&ws.flow2), a)
    }
}
