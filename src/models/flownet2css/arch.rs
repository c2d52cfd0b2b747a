//! The bare architecture: each layer's spec, and the networks as structs
//! generic over the layer type, every field (with its module path and
//! spec) written once, in `layers!`.

use super::{CORR_CHANNELS, CORR_STRIDE, LEAKY, MAX_DISPLACEMENT};
use crate::error::Result;
use crate::ops::shape::{ConvGeom, CorrelationGeom};
use crate::ops::Activation;
use crate::tensor::Tensor;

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
        let x = [n, self.cin, h, w];
        let g = match self.kind {
            LayerKind::Conv { .. } => ConvGeom::new(x, self.weight_shape(), (s, s), (p, p))?,
            LayerKind::Deconv => {
                ConvGeom::transposed(x, self.weight_shape(), (s, s), (p, p), (0, 0))?
            }
        };
        Ok((g.macs(), g.ho, g.wo))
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

/// A struct of layers, each field written once with its module path
/// (`conv1.0` is `nn.Sequential`'s first module, `predict_flow6` a bare
/// one) and its spec, plus optionally one nested struct whose layers sit
/// directly under the same prefix. Generates the struct, `build` (every
/// layer in state-dict order) and `layers` (each under its path).
macro_rules! layers {
    (
        $(#[$doc:meta])*
        $name:ident($($arg:ident: $ty:ty),*) {
            $($field:ident $(. $seq:tt)?: $spec:expr,)*
        }
        $(flat $sub:ident: $sub_ty:ident($($sub_arg:expr),*))?
    ) => {
        $(#[$doc])*
        #[derive(Clone, Debug)]
        pub struct $name<L> {
            $(pub $field: L,)*
            $(pub $sub: $sub_ty<L>,)?
        }

        impl<L> $name<L> {
            pub fn build(prefix: &str, $($arg: $ty,)* f: &mut Build<L>) -> Result<Self> {
                Ok($name {
                    $($field: f(
                        &format!("{prefix}.{}", concat!(stringify!($field) $(, ".", stringify!($seq))?)),
                        $spec,
                    )?,)*
                    $($sub: $sub_ty::build(prefix, $($sub_arg,)* f)?,)?
                })
            }

            /// Every layer under its module path relative to this network.
            pub fn layers(&self) -> Vec<(String, &L)> {
                #[allow(unused_mut)]
                let mut v = vec![$((
                    concat!(stringify!($field) $(, ".", stringify!($seq))?).to_string(),
                    &self.$field,
                ),)*];
                $(v.extend(self.$sub.layers());)?
                v
            }
        }
    };
}

layers! {
    /// The decoder both FlowNetC and FlowNetS share: at each level a flow
    /// prediction, its upsampling, and a deconvolution of the features.
    /// `flow_bias`: the `upsampled_flow*` deconvolutions have a bias
    /// (FlowNetC) or not (FlowNetS).
    Decoder(flow_bias: bool) {
        deconv5.0: LayerSpec::deconv(1024, 512),
        deconv4.0: LayerSpec::deconv(1026, 256),
        deconv3.0: LayerSpec::deconv(770, 128),
        deconv2.0: LayerSpec::deconv(386, 64),
        predict_flow6: LayerSpec::predict(1024),
        predict_flow5: LayerSpec::predict(1026),
        predict_flow4: LayerSpec::predict(770),
        predict_flow3: LayerSpec::predict(386),
        predict_flow2: LayerSpec::predict(194),
        upsampled_flow6_to_5: LayerSpec::upsample_flow(flow_bias),
        upsampled_flow5_to_4: LayerSpec::upsample_flow(flow_bias),
        upsampled_flow4_to_3: LayerSpec::upsample_flow(flow_bias),
        upsampled_flow3_to_2: LayerSpec::upsample_flow(flow_bias),
    }
}

layers! {
    /// FlowNetC: a shared three-layer encoder on each frame, correlation of
    /// the two conv3 maps, then one encoder-decoder.
    FlowNetC() {
        conv1.0: LayerSpec::block(3, 64, 7, 2),
        conv2.0: LayerSpec::block(64, 128, 5, 2),
        conv3.0: LayerSpec::block(128, 256, 5, 2),
        conv_redir.0: LayerSpec::block(256, 32, 1, 1),
        conv3_1.0: LayerSpec::block(32 + CORR_CHANNELS, 256, 3, 1),
        conv4.0: LayerSpec::block(256, 512, 3, 2),
        conv4_1.0: LayerSpec::block(512, 512, 3, 1),
        conv5.0: LayerSpec::block(512, 512, 3, 2),
        conv5_1.0: LayerSpec::block(512, 512, 3, 1),
        conv6.0: LayerSpec::block(512, 1024, 3, 2),
        conv6_1.0: LayerSpec::block(1024, 1024, 3, 1),
    }
    flat decoder: Decoder(true)
}

/// Channels of the FlowNetS input: x0, x1, warped x1, flow / 20, norm.
pub const STAGE_CHANNELS: usize = 12;

layers! {
    /// FlowNetS on the 12-channel stage input.
    FlowNetS() {
        conv1.0: LayerSpec::block(STAGE_CHANNELS, 64, 7, 2),
        conv2.0: LayerSpec::block(64, 128, 5, 2),
        conv3.0: LayerSpec::block(128, 256, 5, 2),
        conv3_1.0: LayerSpec::block(256, 256, 3, 1),
        conv4.0: LayerSpec::block(256, 512, 3, 2),
        conv4_1.0: LayerSpec::block(512, 512, 3, 1),
        conv5.0: LayerSpec::block(512, 512, 3, 2),
        conv5_1.0: LayerSpec::block(512, 512, 3, 1),
        conv6.0: LayerSpec::block(512, 1024, 3, 2),
        conv6_1.0: LayerSpec::block(1024, 1024, 3, 1),
    }
    flat decoder: Decoder(false)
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

    /// The channel widths of the concatenation `[encoder skip, deconv,
    /// upsampled flow]` that `predict` reads, from the layers around it.
    pub fn concat(&self, predict: &L, deconv: &L, up: &L) -> [usize; 3] {
        let (d, u) = (deconv.spec().cout, up.spec().cout);
        [predict.spec().cin - d - u, d, u]
    }
}

impl<L: AsSpec> FlowNetC<L> {
    /// Multiply-adds at input size `h x w` (multiples of 64), correlation included.
    pub fn macs(&self, n: usize, h: usize, w: usize) -> Result<u64> {
        let m = |l: &L, d: usize| l.spec().macs(n, h >> d, w >> d).map(|r| r.0);
        let mut t = 2 * (m(&self.conv1, 0)? + m(&self.conv2, 1)? + m(&self.conv3, 2)?);
        let feat = [n, self.conv3.spec().cout, h >> 3, w >> 3];
        t += CorrelationGeom::new(&feat, &feat, MAX_DISPLACEMENT, CORR_STRIDE)?.macs();
        t += m(&self.conv_redir, 3)? + m(&self.conv3_1, 3)? + m(&self.conv4, 3)?;
        t += m(&self.conv4_1, 4)? + m(&self.conv5, 4)? + m(&self.conv5_1, 5)?;
        t += m(&self.conv6, 5)? + m(&self.conv6_1, 6)?;
        Ok(t + self.decoder.macs(n, h >> 6, w >> 6)?)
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

/// A layer with its weights on the host (loading and the CPU forward pass
/// are in cpu.rs).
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
