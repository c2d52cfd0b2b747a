//! FPL on the device for inference: each batch norm folded into the
//! convolution or transposed convolution before it, ReLU fused into its
//! epilogue, the streams' codes concatenated by channel copies, every
//! dispatch recorded into one `Pass`.

use super::{
    input_4d, prepare_inputs, Fpl, FplForward, FplLayer, FplNet, FplStreams, FPL_OUT, FPL_PRED,
};
use crate::engine::{Gpu, GpuTensor, Pass};
use crate::error::{Error, Result};
use crate::ops::concat::concat_channels;
use crate::ops::nn::batch_norm::BatchNorm;
use crate::ops::{Activation, GpuConv2d, GpuDeconv2d, KernelPolicy};
use crate::tensor::Tensor;

/// FPL on the device, batch norms folded.
pub struct GpuFpl {
    net: FplNet<GpuConv2d, (), GpuDeconv2d>,
    kernels: KernelPolicy,
}

/// A transposed convolution's weight `[Cin, Cout, 1, k]` and bias `[Cout]`
/// with `bn` (over its Cout outputs) folded in: the output channel is axis 1.
pub fn fold_into_transposed(
    bn: &BatchNorm,
    weight: &Tensor,
    bias: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let s = weight.shape();
    let (cin, cout) = (s[0], s[1]);
    if cout != bn.channels() || bias.len() != cout {
        return Err(Error::op(
            "batch_norm",
            format!(
                "{} channels cannot fold into a transposed convolution with {cout} outputs",
                bn.channels()
            ),
        ));
    }
    let taps = weight.len() / (cin * cout);
    let scale: Vec<f64> = (0..cout)
        .map(|c| bn.gamma.data()[c] as f64 / (bn.var.data()[c] as f64 + bn.eps as f64).sqrt())
        .collect();
    let mut w = weight.clone();
    for (i, v) in w.data_mut().iter_mut().enumerate() {
        *v = (*v as f64 * scale[(i / taps) % cout]) as f32;
    }
    let b = Tensor::from_fn(&[cout], |c| {
        ((bias.data()[c] as f64 - bn.mean.data()[c] as f64) * scale[c] + bn.beta.data()[c] as f64)
            as f32
    });
    Ok((w, b))
}

impl GpuFpl {
    pub fn new(gpu: &Gpu, model: &Fpl) -> Result<Self> {
        // The norm of each layer is folded while visiting the layer; `map`
        // visits a layer and then its norm, so the norm is looked up here.
        let norms: Vec<(FplLayer, BatchNorm)> = {
            let mut v = Vec::new();
            model.net.map(
                &mut v,
                |_, _, _| Ok(()),
                |_, _, _| Ok(()),
                |v, l, n| {
                    v.push((l, n.clone()));
                    Ok(())
                },
            )?;
            v
        };
        let norm = |l: FplLayer| norms.iter().find(|(k, _)| *k == l).map(|(_, n)| n);
        let net = model.net.map(
            &mut (),
            |_, l, c| match norm(l) {
                Some(bn) => {
                    let (w, b) = bn.fold_into(&c.weight, Some(&c.bias))?;
                    GpuConv2d::new(gpu, &w, Some(&b), (1, 1), (0, 0))
                }
                None => GpuConv2d::new(gpu, &c.weight, Some(&c.bias), (1, 1), (0, 0)),
            },
            |_, l, d| {
                let bn = norm(l).expect("every transposed convolution has a norm");
                let (w, b) = fold_into_transposed(bn, &d.weight, &d.bias)?;
                GpuDeconv2d::new(gpu, &w, Some(&b), (1, 1), (0, 0))
            },
            |_, _, _| Ok(()),
        )?;
        Ok(GpuFpl {
            net,
            kernels: KernelPolicy::for_gpu(gpu)?,
        })
    }

    pub fn streams(&self) -> &FplStreams {
        &self.net.streams
    }

    /// Record the forward of `inputs` (`[N, D, 1, FPL_OBS]` each) into
    /// `pass`; the result `[N, FPL_OUT, 1, FPL_PRED]` stays on the device.
    pub fn record(&self, pass: &mut Pass, inputs: &[GpuTensor]) -> Result<GpuTensor> {
        let mut ops = Recorder {
            pass,
            kernels: &self.kernels,
        };
        self.net.forward(&mut ops, inputs)
    }

    /// Upload, run in one submission, read back: one `[N, D, FPL_OBS]`
    /// tensor per stream to `[N, FPL_OUT, FPL_PRED]`.
    pub fn forward(&self, gpu: &Gpu, inputs: &[Tensor]) -> Result<Tensor> {
        let n = prepare_inputs(self.streams(), inputs)?;
        let xs = inputs
            .iter()
            .map(|t| gpu.upload(&input_4d(t)?))
            .collect::<Result<Vec<_>>>()?;
        let mut pass = gpu.pass();
        let y = self.record(&mut pass, &xs)?;
        pass.finish(&[&y])?
            .remove(0)
            .reshape(&[n, FPL_OUT, FPL_PRED])
    }
}

/// Records the forward into a `Pass`, each dispatch labelled by its module path.
struct Recorder<'p, 'g> {
    pass: &'p mut Pass<'g>,
    kernels: &'p KernelPolicy,
}

impl FplForward for Recorder<'_, '_> {
    type T = GpuTensor;
    type Conv = GpuConv2d;
    type Norm = ();
    type Deconv = GpuDeconv2d;

    fn conv_norm_relu(
        &mut self,
        layer: FplLayer,
        conv: &GpuConv2d,
        _: &(),
        x: &GpuTensor,
    ) -> Result<GpuTensor> {
        self.pass.set_label(&layer.layer_path());
        let algo = conv.choose(self.kernels, &x.shape)?;
        conv.record(self.pass, x, None, Activation::Relu, algo)
    }

    fn deconv_norm_relu(
        &mut self,
        layer: FplLayer,
        deconv: &GpuDeconv2d,
        _: &(),
        x: &GpuTensor,
    ) -> Result<GpuTensor> {
        self.pass.set_label(&layer.layer_path());
        deconv.record(self.pass, x, Activation::Relu, self.kernels.deconv())
    }

    fn concat(&mut self, parts: &[GpuTensor]) -> Result<GpuTensor> {
        self.pass.set_label("concat");
        concat_channels(self.pass, &parts.iter().collect::<Vec<_>>())
    }

    fn head(&mut self, conv: &GpuConv2d, x: &GpuTensor) -> Result<GpuTensor> {
        self.pass.set_label("head");
        let algo = conv.choose(self.kernels, &x.shape)?;
        conv.record(self.pass, x, None, Activation::None, algo)
    }
}
