//! Networks as typed structs whose fields follow the PyTorch module paths,
//! so safetensors keys map 1:1.

pub mod darknet;
pub mod dtp;
pub mod flownet2css;
pub mod resnet18;
pub mod weights;
pub mod yolov3;

pub use dtp::{DtpInput, DtpModel, DtpTarget};
pub use flownet2css::{FlowNet2Css, GpuFlowNet2Css};
pub use resnet18::{GpuResNet18, ResNet18};
pub use weights::{Scope, Weights};
pub use yolov3::{GpuYoloV3, YoloV3};
