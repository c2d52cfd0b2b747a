//! FlowNet2-CSS (FlowNetC -> FlowNetS -> FlowNetS with warping), as
//! SPEC.md defines it, with the tensor names of the public PyTorch port's
//! `FlowNet2CSS` state dict (`flownetc.conv1.0.weight`,
//! `flownets_1.deconv5.0.bias`, `flownets_2.predict_flow2.weight`, ...).
//!
//! The architecture is written once (arch.rs), as structs generic over the
//! layer type whose fields follow the module paths: `FlowNet2Css<LayerSpec>`
//! is the bare architecture (FLOP counts), `FlowNet2Css<Layer>` the host
//! model with its CPU reference forward pass (cpu.rs), and `GpuFlowNet2Css`
//! the device model, which records the whole forward pass into one `Pass`
//! (gpu.rs).

mod arch;
mod cpu;
mod gpu;

pub use arch::{
    architecture, macs, AsSpec, Build, Decoder, FlowNet2Css, FlowNetC, FlowNetS, Layer, LayerKind,
    LayerSpec, STAGE_CHANNELS,
};
pub use gpu::{FlowMemory, GpuFlowNet2Css, GpuLayer};

use crate::error::{Error, Result};
use crate::ops::image::normalize::frame_pair_dims;
use crate::ops::shape::nearest_multiple_of_64;
use crate::ops::Activation;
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
        super::check_finite("FlowNet2-CSS", t)?;
    }
    Ok([n, h, w])
}
