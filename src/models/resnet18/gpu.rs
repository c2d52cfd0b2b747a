//! The network on the device for inference: each batch norm folded into its
//! convolution, the residual sum and ReLU fused into the second convolution
//! of a block, every dispatch recorded into one `Pass`.

use super::{Forward, LayerId, Net, ResNet18};
use crate::engine::{Gpu, GpuTensor, Pass, StepTime};
use crate::error::Result;
use crate::ops::nn::linear::GpuLinear;
use crate::ops::nn::pool::{global_avg_pool, max_pool2d};
use crate::ops::{Activation, GpuConv2d, KernelPolicy};
use crate::tensor::Tensor;

/// The ResNet-18 on the device, batch norms folded into the convolutions.
pub struct GpuResNet18 {
    net: Net<GpuConv2d, (), GpuLinear>,
    kernels: KernelPolicy,
}

impl GpuResNet18 {
    pub fn new(gpu: &Gpu, model: &ResNet18) -> Result<Self> {
        let net = model.map(
            &mut (),
            |_, _, c, bn| {
                let (w, b) = bn.fold_into(&c.weight, c.bias.as_ref())?;
                let conv = GpuConv2d::new(gpu, &w, Some(&b), (c.stride, c.stride), (c.pad, c.pad))?;
                Ok((conv, ()))
            },
            |_, fc| GpuLinear::new(gpu, &fc.weight, Some(&fc.bias)),
        )?;
        Ok(GpuResNet18 {
            net,
            kernels: KernelPolicy::for_gpu(gpu)?,
        })
    }

    /// Compile every kernel a forward of a `shape` input dispatches, now
    /// rather than inside the first forward (which on lavapipe would spend
    /// most of its time in the compiler); returns the wall time. The
    /// forward is recorded on an unfilled input and never submitted.
    pub fn prepare(&self, gpu: &Gpu, shape: &[usize]) -> Result<std::time::Duration> {
        let x = gpu.alloc(shape)?;
        let mut pass = gpu.pass();
        self.record(&mut pass, &x)?;
        pass.compile()
    }

    /// Choose the kernels by `kernels` instead of `KernelPolicy::for_gpu`'s.
    pub fn set_kernels(&mut self, kernels: KernelPolicy) {
        self.kernels = kernels;
    }

    /// Record the forward pass of `x` (`[N, 2m, H, W]`) into `pass`; the
    /// result `[N, 30]` stays on the device.
    pub fn record(&self, pass: &mut Pass, x: &GpuTensor) -> Result<GpuTensor> {
        self.net.check_input_shape(&x.shape)?;
        let mut ops = Recorder {
            pass,
            kernels: &self.kernels,
        };
        self.net.forward(&mut ops, x)
    }

    /// Run with every dispatch submitted and timed on its own, labelled by
    /// layer (for profiles; slower than `forward`).
    pub fn forward_profiled(&self, gpu: &Gpu, x: &Tensor) -> Result<(Tensor, Vec<StepTime>)> {
        crate::models::check_finite("ResNet-18", x)?;
        let gx = gpu.upload(x)?;
        let mut pass = gpu.pass();
        let y = self.record(&mut pass, &gx)?;
        let (mut out, times) = pass.finish_profiled(&[&y])?;
        Ok((out.remove(0), times))
    }

    /// Upload, run in one submission, read back.
    pub fn forward(&self, gpu: &Gpu, x: &Tensor) -> Result<Tensor> {
        crate::models::check_finite("ResNet-18", x)?;
        let gx = gpu.upload(x)?;
        let mut pass = gpu.pass();
        let y = self.record(&mut pass, &gx)?;
        Ok(pass.finish(&[&y])?.remove(0))
    }
}

/// Records the forward pass into a `Pass`, each dispatch labelled by its
/// module path for profiles.
struct Recorder<'p, 'g> {
    pass: &'p mut Pass<'g>,
    kernels: &'p KernelPolicy,
}

impl Forward for Recorder<'_, '_> {
    type T = GpuTensor;
    type Conv = GpuConv2d;
    type Norm = ();
    type Fc = GpuLinear;

    fn conv_norm(
        &mut self,
        layer: LayerId,
        conv: &GpuConv2d,
        _: &(),
        x: &GpuTensor,
        residual: Option<&GpuTensor>,
        relu: bool,
    ) -> Result<GpuTensor> {
        self.pass.set_label(&layer.conv_path());
        let act = if relu {
            Activation::Relu
        } else {
            Activation::None
        };
        let algo = conv.choose(self.kernels, &x.shape)?;
        conv.record(self.pass, x, residual, act, algo)
    }

    fn max_pool(&mut self, x: &GpuTensor) -> Result<GpuTensor> {
        self.pass.set_label("maxpool");
        max_pool2d(self.pass, x, 3, 2, 1)
    }

    fn head(&mut self, fc: &GpuLinear, x: &GpuTensor) -> Result<GpuTensor> {
        self.pass.set_label("avgpool + fc");
        let pooled = global_avg_pool(self.pass, x)?;
        fc.record(self.pass, &pooled)
    }
}
