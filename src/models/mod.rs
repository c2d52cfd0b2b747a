//! Networks as typed structs whose fields follow the PyTorch module paths,
//! so safetensors keys map 1:1.

pub mod darknet;
pub mod dtp;
pub mod fasterrcnn;
pub mod flownet2css;
pub mod fpl;
pub mod keypointrcnn;
pub mod pickle;
pub mod pth;
pub mod resnet18;
pub mod stored_tensor;
pub mod weights;
pub mod yolov3;

pub use dtp::{DtpInput, DtpModel, DtpTarget};
pub use flownet2css::{FlowNet2Css, GpuFlowNet2Css};
pub use fpl::{Fpl, FplStream, FplStreams, FplTarget, GpuFpl, FPL_OBS, FPL_PRED};
pub use resnet18::{GpuResNet18, ResNet18};
pub use weights::{Scope, Weights};
pub use yolov3::{GpuYoloV3, YoloV3};

use crate::error::{Error, Result};
use crate::ops::nn::batch_norm::BatchNorm;
use crate::tensor::Tensor;

/// A batch norm's four tensors of `c` channels under torchvision's names
/// (`weight`, `bias`, `running_mean`, `running_var`) in scope `s`.
pub fn load_batch_norm(s: &Scope, c: usize, eps: f32) -> Result<BatchNorm> {
    Ok(BatchNorm {
        gamma: s.tensor("weight", &[c])?,
        beta: s.tensor("bias", &[c])?,
        mean: s.tensor("running_mean", &[c])?,
        var: s.tensor("running_var", &[c])?,
        eps,
    })
}

/// A model's input must be finite: the first NaN or infinity is an error
/// naming `model` and the element.
pub fn check_finite(model: &str, t: &Tensor) -> Result<()> {
    match t.first_non_finite() {
        None => Ok(()),
        Some(i) => Err(Error::Invalid(format!(
            "{model} input has a non-finite value {} at index {:?}",
            t.data()[i],
            t.unravel(i)
        ))),
    }
}
