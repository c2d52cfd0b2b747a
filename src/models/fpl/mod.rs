//! FPL, the future-person-localisation network of Yagi et al. (CVPR 2018)
//! as DTP's paper compares against it: 1-D convolutions over the last
//! `FPL_OBS` steps of up to three feature streams (location-scale, ego
//! motion, pose), fused, and deconvolved into `FPL_PRED` future steps
//! (docs/fpl.md has the layer table and why each choice was made).
//!
//! The network is described once, here: `FplNet` is its structure, generic
//! over what a convolution, a norm and a transposed convolution hold, and
//! `FplNet::forward` its forward pass, generic over the ops that run it
//! (`FplForward`). The CPU reference (`cpu.rs`), the device inference with
//! batch norms folded (`gpu.rs`) and training (`train::fpl`, which keeps
//! what backward needs) are implementations of `FplForward`.
//!
//! A 1-D layer is its 2-D twin at height 1: a sequence `[N, D, T]` is held
//! as `[N, D, 1, T]`, a Conv1d weight `[Cout, Cin, k]` as `[Cout, Cin, 1, k]`
//! and a ConvTranspose1d weight `[Cin, Cout, k]` as `[Cin, Cout, 1, k]`.

mod cpu;
mod gpu;
mod streams;

pub use cpu::{input_4d, prepare_inputs, Conv1d, ConvT1d, Fpl, FplNorm, Stats};
pub use gpu::GpuFpl;
pub use streams::{
    ego_stream, forecast, loc_stream, normalise_pose, pose_stream, EGO_DIM, LOC_DIM, L_HIP, NECK,
    POSE_DIM, R_HIP, TARGET_LEN,
};

use std::fmt;
use std::str::FromStr;

use crate::error::{Error, Result};

/// Observed steps per input sequence.
pub const FPL_OBS: usize = 10;
/// Predicted steps: the DTP paper's 15 (1 s at 15 fps).
pub const FPL_PRED: usize = 15;
/// Output channels: x, y and scale of each future step.
pub const FPL_OUT: usize = 2;
/// Each encoder's widths (4 layers of Conv1d k3 s1 p0: length 10 -> 2).
pub const ENCODER_WIDTHS: [usize; 4] = [32, 64, 128, 128];
pub const ENCODER_KERNEL: usize = 3;
/// The fusion's widths (1x1 convolutions over the concatenated streams).
pub const FUSION_WIDTHS: [usize; 2] = [256, 256];
/// The decoder's widths and kernels (ConvTranspose1d s1 p0: length
/// 2 -> 5 -> 8 -> 11 -> 15).
pub const DECODER_WIDTHS: [usize; 4] = [128, 64, 32, 32];
pub const DECODER_KERNELS: [usize; 4] = [4, 4, 4, 5];
/// Chainer's `BatchNormalization` default eps (PyTorch's is 1e-5).
pub const FPL_BN_EPS: f32 = 2e-5;
/// Running-statistics momentum: Chainer's default decay 0.9, i.e. PyTorch's
/// momentum 0.1.
pub const FPL_BN_MOMENTUM: f64 = 0.1;

/// One input stream of FPL.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum FplStream {
    /// Location and scale of the person: (x, y, s).
    Loc,
    /// The camera's ego motion: 24 features per step.
    Ego,
    /// The person's pose: 18 keypoints x (x, y).
    Pose,
}

impl FplStream {
    /// Every stream, in the network's fixed order.
    pub const ALL: [FplStream; 3] = [FplStream::Loc, FplStream::Ego, FplStream::Pose];

    /// Features per step.
    pub const fn dim(self) -> usize {
        match self {
            FplStream::Loc => 3,
            FplStream::Ego => 24,
            FplStream::Pose => 36,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            FplStream::Loc => "loc",
            FplStream::Ego => "ego",
            FplStream::Pose => "pose",
        }
    }
}

impl fmt::Display for FplStream {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for FplStream {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        FplStream::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| format!("unknown FPL stream `{s}`: expected loc, ego or pose"))
    }
}

/// A non-empty set of streams, always in the order loc, ego, pose.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct FplStreams(Vec<FplStream>);

impl FplStreams {
    /// All three streams.
    pub fn all() -> Self {
        FplStreams(FplStream::ALL.to_vec())
    }

    /// The set of `streams`: an error if empty or if one comes twice.
    pub fn new(streams: &[FplStream]) -> std::result::Result<Self, String> {
        if streams.is_empty() {
            return Err("no FPL stream given: expected a subset of loc,ego,pose".into());
        }
        let mut v = streams.to_vec();
        v.sort();
        if let Some(w) = v.windows(2).find(|w| w[0] == w[1]) {
            return Err(format!("FPL stream `{}` given twice", w[0]));
        }
        Ok(FplStreams(v))
    }

    pub fn iter(&self) -> impl Iterator<Item = FplStream> + '_ {
        self.0.iter().copied()
    }

    pub fn as_slice(&self) -> &[FplStream] {
        &self.0
    }

    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Never true (the set is non-empty by construction); for clippy.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    pub fn contains(&self, s: FplStream) -> bool {
        self.0.contains(&s)
    }
}

impl fmt::Display for FplStreams {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        let names: Vec<&str> = self.0.iter().map(|s| s.name()).collect();
        f.write_str(&names.join(","))
    }
}

impl FromStr for FplStreams {
    type Err = String;
    /// `loc,ego,pose` or any non-empty subset, in any order.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        if s.trim().is_empty() {
            return FplStreams::new(&[]);
        }
        let parts = s
            .split(',')
            .map(|p| match p.trim() {
                "" => Err(format!(
                    "`{s}`: an empty FPL stream name; expected a subset of loc,ego,pose"
                )),
                p => p.parse(),
            })
            .collect::<std::result::Result<Vec<FplStream>, String>>()?;
        FplStreams::new(&parts)
    }
}

/// What the 2 x 15 outputs mean. The data side gives them their meaning;
/// the network only carries the name in its weights file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FplTarget {
    Displacement,
    Correction,
}

impl FplTarget {
    pub fn name(self) -> &'static str {
        match self {
            FplTarget::Displacement => "displacement",
            FplTarget::Correction => "correction",
        }
    }
}

impl fmt::Display for FplTarget {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for FplTarget {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "displacement" => Ok(FplTarget::Displacement),
            "correction" => Ok(FplTarget::Correction),
            _ => Err(format!(
                "unknown FPL target `{s}`: expected displacement or correction"
            )),
        }
    }
}

/// A layer with its batch norm.
#[derive(Clone, Debug)]
pub struct Stage<L, N> {
    pub layer: L,
    pub bn: N,
}

/// FPL's structure over what each convolution (`C`), norm (`N`) and
/// transposed convolution (`D`) holds. Module paths (PyTorch's, the
/// weights file's names): `encoders.<stream>.<i>.{conv,bn}`,
/// `fusion.<i>.{conv,bn}`, `decoder.<i>.{deconv,bn}`, `head`.
#[derive(Clone, Debug)]
pub struct FplNet<C, N, D> {
    pub streams: FplStreams,
    /// One encoder per stream, in `streams`' order, 4 stages each.
    pub encoders: Vec<Vec<Stage<C, N>>>,
    pub fusion: Vec<Stage<C, N>>,
    pub decoder: Vec<Stage<D, N>>,
    /// The 1x1 convolution 32 -> 3 with bias, no norm.
    pub head: C,
}

/// Where a layer sits, for names and profiles.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FplLayer {
    Encoder(FplStream, usize),
    Fusion(usize),
    Decoder(usize),
    Head,
}

impl FplLayer {
    /// The layer's module path: `encoders.loc.0.conv`, `decoder.3.deconv`, `head`.
    pub fn layer_path(self) -> String {
        match self {
            FplLayer::Encoder(s, i) => format!("encoders.{s}.{i}.conv"),
            FplLayer::Fusion(i) => format!("fusion.{i}.conv"),
            FplLayer::Decoder(i) => format!("decoder.{i}.deconv"),
            FplLayer::Head => "head".into(),
        }
    }

    /// Its norm's module path (`encoders.loc.0.bn`); the head has none.
    pub fn norm_path(self) -> String {
        match self {
            FplLayer::Encoder(s, i) => format!("encoders.{s}.{i}.bn"),
            FplLayer::Fusion(i) => format!("fusion.{i}.bn"),
            FplLayer::Decoder(i) => format!("decoder.{i}.bn"),
            FplLayer::Head => "head.bn".into(),
        }
    }
}

/// A convolution's geometry: `[Cout, Cin, 1, k]`.
pub fn conv_shape(layer: FplLayer, streams: &FplStreams) -> [usize; 4] {
    match layer {
        FplLayer::Encoder(s, i) => {
            let cin = if i == 0 {
                s.dim()
            } else {
                ENCODER_WIDTHS[i - 1]
            };
            [ENCODER_WIDTHS[i], cin, 1, ENCODER_KERNEL]
        }
        FplLayer::Fusion(i) => {
            let cin = if i == 0 {
                ENCODER_WIDTHS[3] * streams.len()
            } else {
                FUSION_WIDTHS[i - 1]
            };
            [FUSION_WIDTHS[i], cin, 1, 1]
        }
        // A ConvTranspose weight is [Cin, Cout, 1, k].
        FplLayer::Decoder(i) => {
            let cin = if i == 0 {
                FUSION_WIDTHS[1]
            } else {
                DECODER_WIDTHS[i - 1]
            };
            [cin, DECODER_WIDTHS[i], 1, DECODER_KERNELS[i]]
        }
        FplLayer::Head => [FPL_OUT, DECODER_WIDTHS[3], 1, 1],
    }
}

/// Channels of a layer's output (its norm's width).
pub fn out_channels(layer: FplLayer, streams: &FplStreams) -> usize {
    let s = conv_shape(layer, streams);
    match layer {
        FplLayer::Decoder(_) => s[1],
        _ => s[0],
    }
}

impl<C, N, D> FplNet<C, N, D> {
    /// Every layer, in the order of the weights file and of training slots:
    /// each encoder (streams in order), the fusion, the decoder, the head.
    pub fn layers(streams: &FplStreams) -> Vec<FplLayer> {
        let mut out = Vec::new();
        for s in streams.iter() {
            out.extend((0..ENCODER_WIDTHS.len()).map(|i| FplLayer::Encoder(s, i)));
        }
        out.extend((0..FUSION_WIDTHS.len()).map(FplLayer::Fusion));
        out.extend((0..DECODER_WIDTHS.len()).map(FplLayer::Decoder));
        out.push(FplLayer::Head);
        out
    }

    /// The network built layer by layer in `layers` order: `conv` makes a
    /// convolution (`Encoder`, `Fusion`, `Head`), `deconv` a transposed
    /// one, `norm` the norm after each but the head.
    pub fn build<S>(
        streams: &FplStreams,
        state: &mut S,
        mut conv: impl FnMut(&mut S, FplLayer) -> Result<C>,
        mut deconv: impl FnMut(&mut S, FplLayer) -> Result<D>,
        mut norm: impl FnMut(&mut S, FplLayer) -> Result<N>,
    ) -> Result<Self> {
        // The closure borrows `conv` and `norm` until the block ends.
        let (encoders, fusion) = {
            let mut stage = |state: &mut S, l: FplLayer| -> Result<Stage<C, N>> {
                let layer = conv(state, l)?;
                Ok(Stage {
                    layer,
                    bn: norm(state, l)?,
                })
            };
            let mut encoders = Vec::new();
            for s in streams.iter() {
                encoders.push(
                    (0..ENCODER_WIDTHS.len())
                        .map(|i| stage(state, FplLayer::Encoder(s, i)))
                        .collect::<Result<Vec<_>>>()?,
                );
            }
            let fusion = (0..FUSION_WIDTHS.len())
                .map(|i| stage(state, FplLayer::Fusion(i)))
                .collect::<Result<Vec<_>>>()?;
            (encoders, fusion)
        };
        let mut decoder = Vec::new();
        for i in 0..DECODER_WIDTHS.len() {
            let l = FplLayer::Decoder(i);
            let layer = deconv(state, l)?;
            decoder.push(Stage {
                layer,
                bn: norm(state, l)?,
            });
        }
        let head = conv(state, FplLayer::Head)?;
        Ok(FplNet {
            streams: streams.clone(),
            encoders,
            fusion,
            decoder,
            head,
        })
    }

    /// The same structure over other layer types, visiting layers in
    /// `layers` order.
    pub fn map<'a, S, C2, N2, D2>(
        &'a self,
        state: &mut S,
        mut conv: impl FnMut(&mut S, FplLayer, &'a C) -> Result<C2>,
        mut deconv: impl FnMut(&mut S, FplLayer, &'a D) -> Result<D2>,
        mut norm: impl FnMut(&mut S, FplLayer, &'a N) -> Result<N2>,
    ) -> Result<FplNet<C2, N2, D2>> {
        let mut encoders = Vec::new();
        for (s, enc) in self.streams.iter().zip(&self.encoders) {
            let mut stages = Vec::new();
            for (i, st) in enc.iter().enumerate() {
                let l = FplLayer::Encoder(s, i);
                let layer = conv(state, l, &st.layer)?;
                stages.push(Stage {
                    layer,
                    bn: norm(state, l, &st.bn)?,
                });
            }
            encoders.push(stages);
        }
        let mut fusion = Vec::new();
        for (i, st) in self.fusion.iter().enumerate() {
            let l = FplLayer::Fusion(i);
            let layer = conv(state, l, &st.layer)?;
            fusion.push(Stage {
                layer,
                bn: norm(state, l, &st.bn)?,
            });
        }
        let mut decoder = Vec::new();
        for (i, st) in self.decoder.iter().enumerate() {
            let l = FplLayer::Decoder(i);
            let layer = deconv(state, l, &st.layer)?;
            decoder.push(Stage {
                layer,
                bn: norm(state, l, &st.bn)?,
            });
        }
        let head = conv(state, FplLayer::Head, &self.head)?;
        Ok(FplNet {
            streams: self.streams.clone(),
            encoders,
            fusion,
            decoder,
            head,
        })
    }

    /// The forward pass, written once: `inputs` holds one `[N, D, 1, T]`
    /// sequence per stream (in `streams`' order); the result is
    /// `[N, FPL_OUT, 1, FPL_PRED]` for `T = FPL_OBS`.
    pub fn forward<F>(&self, ops: &mut F, inputs: &[F::T]) -> Result<F::T>
    where
        F: FplForward<Conv = C, Norm = N, Deconv = D>,
    {
        if inputs.len() != self.streams.len() {
            return Err(Error::Invalid(format!(
                "FPL over streams {} takes {} inputs, got {}",
                self.streams,
                self.streams.len(),
                inputs.len()
            )));
        }
        let mut encoded = Vec::new();
        for ((s, enc), x) in self.streams.iter().zip(&self.encoders).zip(inputs) {
            let mut h = x.clone();
            for (i, st) in enc.iter().enumerate() {
                h = ops.conv_norm_relu(FplLayer::Encoder(s, i), &st.layer, &st.bn, &h)?;
            }
            encoded.push(h);
        }
        let mut h = if encoded.len() == 1 {
            encoded.pop().expect("one stream")
        } else {
            ops.concat(&encoded)?
        };
        for (i, st) in self.fusion.iter().enumerate() {
            h = ops.conv_norm_relu(FplLayer::Fusion(i), &st.layer, &st.bn, &h)?;
        }
        for (i, st) in self.decoder.iter().enumerate() {
            h = ops.deconv_norm_relu(FplLayer::Decoder(i), &st.layer, &st.bn, &h)?;
        }
        ops.head(&self.head, &h)
    }
}

/// The ops `FplNet::forward` runs on.
pub trait FplForward {
    type T: Clone;
    type Conv;
    type Norm;
    type Deconv;

    /// Conv1d (with bias) -> batch norm -> ReLU.
    fn conv_norm_relu(
        &mut self,
        layer: FplLayer,
        conv: &Self::Conv,
        norm: &Self::Norm,
        x: &Self::T,
    ) -> Result<Self::T>;
    /// ConvTranspose1d (with bias) -> batch norm -> ReLU.
    fn deconv_norm_relu(
        &mut self,
        layer: FplLayer,
        deconv: &Self::Deconv,
        norm: &Self::Norm,
        x: &Self::T,
    ) -> Result<Self::T>;
    /// The streams' codes along channels (`torch.cat(dim=1)`).
    fn concat(&mut self, parts: &[Self::T]) -> Result<Self::T>;
    /// The last 1x1 convolution with bias, no norm or activation.
    fn head(&mut self, conv: &Self::Conv, x: &Self::T) -> Result<Self::T>;
}

/// That `inputs` are one `[N, D, FPL_OBS]` sequence per stream of
/// `streams` with a common N > 0: N.
pub fn check_inputs(streams: &FplStreams, shapes: &[&[usize]]) -> Result<usize> {
    if shapes.len() != streams.len() {
        return Err(Error::Invalid(format!(
            "FPL over streams {streams} takes {} input tensors (one per stream), got {}",
            streams.len(),
            shapes.len()
        )));
    }
    let mut n = None;
    for (s, shape) in streams.iter().zip(shapes) {
        let ok = match shape {
            [b, d, t] => *b > 0 && *d == s.dim() && *t == FPL_OBS && n.is_none_or(|n| n == *b),
            _ => false,
        };
        if !ok {
            let want_n = n.map_or("N".to_string(), |n: usize| n.to_string());
            return Err(Error::Invalid(format!(
                "FPL input `{s}` must be [{want_n}, {}, {FPL_OBS}] (batch, features, steps), got {shape:?}",
                s.dim()
            )));
        }
        n = Some(shape[0]);
    }
    Ok(n.expect("at least one stream"))
}
