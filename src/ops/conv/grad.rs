//! Convolution gradients for training: the CPU references of the input,
//! weight and bias gradients, and `TrainConv2d`, a convolution whose master
//! weight lives on the device and is packed each step for the forward
//! kernels (shaders/conv2d.wgsl) and for the transposed convolution that is
//! its input gradient (shaders/deconv2d.wgsl), and on 3x3 stride-1 layers
//! also transformed for Winograd, forward and input gradient
//! (shaders/winograd.wgsl). The packing kernel and the weight-gradient paths
//! are in weight_grad.rs (shaders/conv2d_grad.wgsl).
//!
//! `TrainDeconv2d` is a trainable transposed convolution built on the same
//! pieces: a transposed convolution is the input gradient of the
//! convolution whose weight is its own (`[cin, cout, kh, kw]` read as a
//! conv weight of `cin` outputs), so its forward is that convolution's
//! input-gradient kernels, its input gradient that convolution's forward,
//! and its weight gradient that convolution's weight gradient with the
//! roles of input and output gradient swapped.

use super::conv2d::{packed_channels, GpuConv2d};
use super::deconv2d::GpuDeconv2d;
use super::policy::ConvAlgo;
use super::policy::{ConvShape, DeconvAlgo, KernelPolicy, WeightGradAlgo};
use super::weight_grad::{self, ConvGradParams, WeightGradScratch, TRANSPOSE_PAD};
use super::winograd::{self, Filters, WinogradWeights};
use crate::engine::{Gpu, GpuTensor, Pass};
use crate::error::{Error, Result};
use crate::ops::channels::{channel_layout, for_each_plane, Channels};
use crate::ops::shape::{dims4, ConvGeom};
use crate::ops::{dispatch_linear, Activation};
use crate::tensor::Tensor;

/// CPU reference of the input gradient: dx `[n, cin, h, w]` of a convolution
/// whose input was `input_hw`, written as a scatter of each output
/// gradient through the taps that produced it (f64 accumulation).
pub fn conv2d_backward_input_ref(
    dy: &Tensor,
    weight: &Tensor,
    input_hw: (usize, usize),
    stride: (usize, usize),
    pad: (usize, usize),
) -> Result<Tensor> {
    const OP: &str = "conv2d_backward_input";
    let [n, _, _, _] = dims4(OP, dy.shape())?;
    let ws = dims4(OP, weight.shape())?;
    let g = ConvGeom::new([n, ws[1], input_hw.0, input_hw.1], ws, stride, pad)?;
    g.expect_output(OP, dy.shape())?;
    let mut dx = Tensor::zeros(&[g.n, g.cin, g.h, g.w]);
    let (dyd, wd) = (dy.data(), weight.data());
    let out_plane = g.ho * g.wo;
    // One input-gradient plane (image, input channel) at a time.
    for_each_plane(dx.data_mut(), g.h * g.w, |idx, dst| {
        let (img, ci) = (idx / g.cin, idx % g.cin);
        let mut acc = vec![0f64; g.h * g.w];
        for co in 0..g.cout {
            let src = &dyd[(img * g.cout + co) * out_plane..][..out_plane];
            for ky in 0..g.kh {
                for kx in 0..g.kw {
                    let wv = wd[((co * g.cin + ci) * g.kh + ky) * g.kw + kx] as f64;
                    for oy in 0..g.ho {
                        let iy = (oy * g.stride.0 + ky) as isize - g.pad.0 as isize;
                        if iy < 0 || iy >= g.h as isize {
                            continue;
                        }
                        for ox in 0..g.wo {
                            let ix = (ox * g.stride.1 + kx) as isize - g.pad.1 as isize;
                            if ix >= 0 && (ix as usize) < g.w {
                                acc[iy as usize * g.w + ix as usize] +=
                                    wv * src[oy * g.wo + ox] as f64;
                            }
                        }
                    }
                }
            }
        }
        for (d, a) in dst.iter_mut().zip(&acc) {
            *d = *a as f32;
        }
    });
    Ok(dx)
}

/// CPU reference of the weight gradient: dw `[cout, cin, kh, kw]`, the sum
/// over images and output pixels of the output gradient times the input
/// value under the tap (f64 accumulation).
pub fn conv2d_backward_weight_ref(
    x: &Tensor,
    dy: &Tensor,
    kernel: (usize, usize),
    stride: (usize, usize),
    pad: (usize, usize),
) -> Result<Tensor> {
    const OP: &str = "conv2d_backward_weight";
    let xs = dims4(OP, x.shape())?;
    let [_, cout, _, _] = dims4(OP, dy.shape())?;
    let g = ConvGeom::new(xs, [cout, xs[1], kernel.0, kernel.1], stride, pad)?;
    g.expect_output(OP, dy.shape())?;
    let mut dw = Tensor::zeros(&[g.cout, g.cin, g.kh, g.kw]);
    let (xd, dyd) = (x.data(), dy.data());
    let (in_plane, out_plane) = (g.h * g.w, g.ho * g.wo);
    // One (output channel, input channel) block of kh x kw taps at a time.
    for_each_plane(dw.data_mut(), g.kh * g.kw, |idx, dst| {
        let (co, ci) = (idx / g.cin, idx % g.cin);
        let mut acc = vec![0f64; g.kh * g.kw];
        for img in 0..g.n {
            let src = &xd[(img * g.cin + ci) * in_plane..][..in_plane];
            let grad = &dyd[(img * g.cout + co) * out_plane..][..out_plane];
            for ky in 0..g.kh {
                for kx in 0..g.kw {
                    let a = &mut acc[ky * g.kw + kx];
                    for oy in 0..g.ho {
                        let iy = (oy * g.stride.0 + ky) as isize - g.pad.0 as isize;
                        if iy < 0 || iy >= g.h as isize {
                            continue;
                        }
                        for ox in 0..g.wo {
                            let ix = (ox * g.stride.1 + kx) as isize - g.pad.1 as isize;
                            if ix >= 0 && (ix as usize) < g.w {
                                *a += grad[oy * g.wo + ox] as f64
                                    * src[iy as usize * g.w + ix as usize] as f64;
                            }
                        }
                    }
                }
            }
        }
        for (d, a) in dst.iter_mut().zip(&acc) {
            *d = *a as f32;
        }
    });
    Ok(dw)
}

/// CPU reference of a transposed convolution's input and weight gradients
/// (`deconv2d_ref`'s weight `[cin, cout, kh, kw]`, no output padding): dx
/// is the convolution of dy with that weight, dw the weight gradient of
/// that convolution with dy as its input and `x` as its output gradient.
/// The bias gradient is `channel_sum_ref(dy)`.
pub fn deconv2d_backward_ref(
    x: &Tensor,
    dy: &Tensor,
    weight: &Tensor,
    stride: (usize, usize),
    pad: (usize, usize),
) -> Result<(Tensor, Tensor)> {
    let [_, _, kh, kw] = dims4("deconv2d_backward", weight.shape())?;
    let dx = super::conv2d::conv2d_ref(dy, weight, None, stride, pad)?;
    if dx.shape() != x.shape() {
        return Err(Error::op(
            "deconv2d_backward",
            format!(
                "dy {:?} does not come from an input of shape {:?}",
                dy.shape(),
                x.shape()
            ),
        ));
    }
    let dw = conv2d_backward_weight_ref(dy, x, (kh, kw), stride, pad)?;
    Ok((dx, dw))
}

/// CPU reference: the sum over every axis but 1 of an `[N, C, H, W]` or
/// `[N, C]` tensor, giving `[C]` (a bias gradient).
pub fn channel_sum_ref(t: &Tensor) -> Result<Tensor> {
    let (n, c, hw) = channel_layout("channel_sum", t.shape())?;
    let mut out = Tensor::zeros(&[c]);
    for (ch, o) in out.data_mut().iter_mut().enumerate() {
        let mut acc = 0f64;
        for img in 0..n {
            acc += t.data()[(img * c + ch) * hw..][..hw]
                .iter()
                .map(|&v| v as f64)
                .sum::<f64>();
        }
        *o = acc as f32;
    }
    Ok(out)
}

/// The sum over every axis but 1 of an `[N, C, H, W]` or `[N, C]` device
/// tensor (a bias gradient), in a fixed order.
pub fn channel_sum(pass: &mut Pass, t: &GpuTensor) -> Result<GpuTensor> {
    crate::ops::train::batch_norm::record_channel_sum(pass, t)
}

/// A trainable convolution on the device: the master weight in PyTorch
/// layout `[cout, cin, kh, kw]` (what Adam updates in place every step) and
/// optional bias `[cout]`, plus the packed copies the forward conv kernels
/// and the input-gradient deconv kernels read, refreshed by `record_pack`.
pub struct TrainConv2d {
    weight: GpuTensor,
    bias: Option<GpuTensor>,
    /// The forward convolution over `conv_packed` (`[K, packed_channels(cout)]`).
    conv: GpuConv2d,
    conv_packed: GpuTensor,
    /// The input gradient: the weight read as a ConvTranspose2d weight
    /// `[in = cout, out = cin, kh, kw]` (same memory, no flip) over
    /// `deconv_packed` (`[cout * kh * kw, packed_channels(cin)]`).
    deconv: GpuDeconv2d,
    deconv_packed: GpuTensor,
    /// On 3x3 stride-1 layers with padding up to 2: the input gradient as
    /// Winograd, the 3x3 stride-1 convolution of dy with the flipped,
    /// transposed weight and padding 2 - pad, whose output is exactly the
    /// input's size. Its transformed weights are remade with each pack, as
    /// are the forward's (`conv`'s).
    input_grad_winograd: Option<WinogradWeights>,
}

impl TrainConv2d {
    /// A trainable convolution whose kernels `KernelPolicy::for_gpu` picks.
    pub fn new(
        gpu: &Gpu,
        weight: &Tensor,
        bias: Option<&Tensor>,
        stride: (usize, usize),
        pad: (usize, usize),
    ) -> Result<Self> {
        Self::with_policy(gpu, weight, bias, stride, pad, &KernelPolicy::for_gpu(gpu)?)
    }

    /// As `new`, keeping Winograd weights where `policy` can choose
    /// Winograd (a policy forcing it keeps them on every 3x3 stride-1 layer).
    pub fn with_policy(
        gpu: &Gpu,
        weight: &Tensor,
        bias: Option<&Tensor>,
        stride: (usize, usize),
        pad: (usize, usize),
        policy: &KernelPolicy,
    ) -> Result<Self> {
        let shape = dims4("conv2d", weight.shape())?;
        let [cout, cin, kh, kw] = shape;
        let weight = gpu.upload(weight)?;
        let bias = bias.map(|b| gpu.upload(b)).transpose()?;
        let conv_packed = gpu.alloc(&[cin * kh * kw, packed_channels(cout)])?;
        let deconv_packed = gpu.alloc(&[cout * kh * kw, packed_channels(cin)])?;
        let mut conv =
            GpuConv2d::from_device(gpu, conv_packed.clone(), bias.clone(), shape, stride, pad)?;
        // Winograd weights only where the policy can choose Winograd (its
        // choice depends on the channels, not the map): remade every step,
        // they would cost time and memory for nothing elsewhere.
        let picks_winograd = |cin, cout, pad| {
            policy.conv(&ConvShape {
                n: 1,
                cin,
                cout,
                ho: 56,
                wo: 56,
                kh,
                kw,
                stride,
                pad,
                im2col_fits: false,
                winograd_weights: true,
            }) == ConvAlgo::Winograd
        };
        let mut input_grad_winograd = None;
        if winograd::applies(kh, kw, stride) {
            if picks_winograd(cin, cout, pad) {
                conv = conv.with_device_winograd(gpu)?;
            }
            if pad.0 <= 2 && pad.1 <= 2 && picks_winograd(cout, cin, (2 - pad.0, 2 - pad.1)) {
                input_grad_winograd = Some(WinogradWeights::on_device(gpu, cout, cin)?);
            }
        }
        let deconv = GpuDeconv2d::from_device(
            gpu,
            deconv_packed.clone(),
            None,
            [cout, cin, kh, kw],
            stride,
            pad,
        )?;
        Ok(TrainConv2d {
            weight,
            bias,
            conv,
            conv_packed,
            deconv,
            deconv_packed,
            input_grad_winograd,
        })
    }

    /// The master weight `[cout, cin, kh, kw]`.
    pub fn weight(&self) -> &GpuTensor {
        &self.weight
    }

    /// The bias `[cout]`, if any.
    pub fn bias(&self) -> Option<&GpuTensor> {
        self.bias.as_ref()
    }

    /// Re-pack the master weight into the forward and input-gradient
    /// layouts, Winograd's included (after every update, before the next
    /// forward).
    pub fn record_pack(&self, pass: &mut Pass) -> Result<()> {
        let c = &self.conv;
        let taps = c.kh * c.kw;
        // Conv: [cout, K] -> [K, cout_pad]. Deconv: per output channel,
        // [cin, taps] -> [taps, cin_pad].
        for (packed, batches, rows, cols) in [
            (&self.conv_packed, 1, c.cout, c.cin * taps),
            (&self.deconv_packed, c.cout, c.cin, taps),
        ] {
            let params = ConvGradParams {
                batches: batches as u32,
                rows: rows as u32,
                cols: cols as u32,
                rows_pad: packed_channels(rows) as u32,
                ..Default::default()
            };
            dispatch_linear(
                pass,
                TRANSPOSE_PAD,
                &params,
                &[packed, &self.weight],
                packed.len(),
            )?;
        }
        if let Some(u) = self.conv.winograd_weights() {
            u.record_transform(pass, &self.weight, Filters::Forward)?;
        }
        if let Some(u) = &self.input_grad_winograd {
            u.record_transform(pass, &self.weight, Filters::FlippedTransposed)?;
        }
        Ok(())
    }

    /// The forward kernel `policy` chooses on an input of shape `input`
    /// (Winograd possibly, on 3x3 stride-1 layers).
    pub fn choose(&self, policy: &KernelPolicy, input: &[usize]) -> Result<ConvAlgo> {
        self.conv.choose(policy, input)
    }

    /// Convolution plus bias, no activation, with the forward's kernels
    /// (`algo` as `KernelPolicy::conv` picks it).
    pub fn record_forward(
        &self,
        pass: &mut Pass,
        x: &GpuTensor,
        algo: ConvAlgo,
    ) -> Result<GpuTensor> {
        self.conv.record(pass, x, None, Activation::None, algo)
    }

    /// dx for an input of `input_shape`: through Winograd where
    /// `KernelPolicy::conv` chooses it for the convolution that is the
    /// input gradient, else through the deconv kernels `KernelPolicy::deconv`
    /// picks.
    pub fn record_backward_input(
        &self,
        pass: &mut Pass,
        dy: &GpuTensor,
        input_shape: &[usize],
    ) -> Result<GpuTensor> {
        let policy = KernelPolicy::for_gpu(pass.gpu())?;
        if let Some((g, u)) = self.input_grad_geom(dy, input_shape)? {
            let shape = ConvShape {
                n: g.n,
                cin: g.cin,
                cout: g.cout,
                ho: g.ho,
                wo: g.wo,
                kh: 3,
                kw: 3,
                stride: (1, 1),
                pad: g.pad,
                // Only whether the choice is Winograd matters here.
                im2col_fits: false,
                winograd_weights: u.fits(&g),
            };
            if policy.conv(&shape) == ConvAlgo::Winograd {
                return self.record_backward_input_winograd(pass, dy, input_shape);
            }
        }
        self.record_backward_input_with(pass, dy, input_shape, policy.deconv())
    }

    /// The input gradient as a convolution of dy (its geometry), with its
    /// Winograd weights, on layers that have them; after checking dy against
    /// an input of `input_shape`.
    fn input_grad_geom(
        &self,
        dy: &GpuTensor,
        input_shape: &[usize],
    ) -> Result<Option<(ConvGeom, &WinogradWeights)>> {
        const OP: &str = "conv2d_backward_input";
        let c = &self.conv;
        ConvGeom::new(
            dims4(OP, input_shape)?,
            [c.cout, c.cin, c.kh, c.kw],
            c.stride,
            c.pad,
        )?
        .expect_output(OP, &dy.shape)?;
        let Some(u) = &self.input_grad_winograd else {
            return Ok(None);
        };
        let g = ConvGeom::new(
            dims4(OP, &dy.shape)?,
            [c.cin, c.cout, 3, 3],
            (1, 1),
            (2 - c.pad.0, 2 - c.pad.1),
        )?;
        Ok(Some((g, u)))
    }

    /// dx for an input of `input_shape` through Winograd F(4x4, 3x3), on
    /// 3x3 stride-1 layers with padding up to 2 (an error elsewhere).
    pub fn record_backward_input_winograd(
        &self,
        pass: &mut Pass,
        dy: &GpuTensor,
        input_shape: &[usize],
    ) -> Result<GpuTensor> {
        let Some((g, u)) = self.input_grad_geom(dy, input_shape)? else {
            let c = &self.conv;
            return Err(Error::op(
                "conv2d_backward_input",
                format!(
                    "Winograd needs a 3x3 stride-1 layer with padding up to 2, not {}x{} \
                     stride {:?} pad {:?}",
                    c.kh, c.kw, c.stride, c.pad
                ),
            ));
        };
        let dx = pass.gpu().alloc(&g.output_shape())?;
        // Counted as the deconvolution counts it (no padding taps), so the
        // two kernels' profiles compare.
        pass.add_flop(2.0 * self.deconv.geom(&dy.shape)?.macs() as f64);
        winograd::record(
            pass,
            &g,
            u,
            None,
            &self.conv.placeholder,
            Channels::all(dy),
            Channels::all(&dx),
            None,
            Activation::None,
        )?;
        Ok(dx)
    }

    /// dx for an input of `input_shape` with a given deconv kernel: the
    /// transposed convolution of dy, output-padded back to the input size
    /// (a strided conv maps up to `stride` input sizes to one output size).
    pub fn record_backward_input_with(
        &self,
        pass: &mut Pass,
        dy: &GpuTensor,
        input_shape: &[usize],
        algo: DeconvAlgo,
    ) -> Result<GpuTensor> {
        const OP: &str = "conv2d_backward_input";
        let c = &self.conv;
        let [n, _, h, w] = dims4(OP, input_shape)?;
        let g = ConvGeom::new(
            [n, input_shape[1], h, w],
            [c.cout, c.cin, c.kh, c.kw],
            c.stride,
            c.pad,
        )?;
        g.expect_output(OP, &dy.shape)?;
        // What the deconvolution without output padding leaves short.
        let short = |inp: usize, out: usize, k: usize, s: usize, p: usize| {
            inp + 2 * p - ((out - 1) * s + k)
        };
        let output_padding = (
            short(g.h, g.ho, g.kh, g.stride.0, g.pad.0),
            short(g.w, g.wo, g.kw, g.stride.1, g.pad.1),
        );
        let deconv = self.deconv.clone().with_output_padding(output_padding)?;
        deconv.record(pass, dy, Activation::None, algo)
    }

    /// dw `[cout, cin, kh, kw]` with the kernel `KernelPolicy::weight_grad`
    /// picks for this layer; the GEMM path's rows go through `scratch`.
    pub fn record_backward_weight(
        &self,
        pass: &mut Pass,
        x: &GpuTensor,
        dy: &GpuTensor,
        scratch: &mut WeightGradScratch,
    ) -> Result<GpuTensor> {
        let policy = KernelPolicy::for_gpu(pass.gpu())?;
        let (g, s) = (self.conv.geom(&x.shape)?, self.conv.shape(&x.shape)?);
        let algo = weight_grad::choose(pass.gpu(), &policy, &g, &s, scratch);
        self.record_backward_weight_with(pass, x, dy, algo, scratch)
    }

    /// dw `[cout, cin, kh, kw]`, the GEMM `dw[co, k] = sum over pixels of
    /// dy[co, pixel] * im2col(x)[pixel, k]`, with a given kernel.
    pub fn record_backward_weight_with(
        &self,
        pass: &mut Pass,
        x: &GpuTensor,
        dy: &GpuTensor,
        algo: WeightGradAlgo,
        scratch: &mut WeightGradScratch,
    ) -> Result<GpuTensor> {
        const OP: &str = "conv2d_backward_weight";
        let c = &self.conv;
        let xs = dims4(OP, &x.shape)?;
        let g = ConvGeom::new(xs, [c.cout, c.cin, c.kh, c.kw], c.stride, c.pad)?;
        g.expect_output(OP, &dy.shape)?;
        let dw = pass.gpu().alloc(&[g.cout, g.cin, g.kh, g.kw])?;
        pass.add_flop(2.0 * g.macs() as f64);
        weight_grad::record(pass, &g, algo, x, dy, &dw, &c.placeholder, scratch)?;
        Ok(dw)
    }
}

/// A trainable transposed convolution on the device (PyTorch
/// `ConvTranspose2d`, no output padding): the master weight
/// `[cin, cout, kh, kw]` and bias `[cout]`, over the convolution it is the
/// input gradient of (see the file's opening).
pub struct TrainDeconv2d {
    /// The convolution with this weight, `cout` (its input) to `cin` (its
    /// output), no bias: its packed input-gradient weight is this layer's
    /// forward weight, its forward this layer's input gradient.
    adjoint: TrainConv2d,
    bias: GpuTensor,
    /// The forward: the adjoint's packed deconv weight, with the bias.
    forward: GpuDeconv2d,
}

impl TrainDeconv2d {
    pub fn new(
        gpu: &Gpu,
        weight: &Tensor,
        bias: &Tensor,
        stride: (usize, usize),
        pad: (usize, usize),
    ) -> Result<Self> {
        let shape = dims4("conv_transpose2d", weight.shape())?;
        crate::ops::shape::check_bias("conv_transpose2d", Some(bias.shape()), shape[1])?;
        let adjoint = TrainConv2d::new(gpu, weight, None, stride, pad)?;
        let bias = gpu.upload(bias)?;
        let forward = GpuDeconv2d::from_device(
            gpu,
            adjoint.deconv_packed.clone(),
            Some(bias.clone()),
            shape,
            stride,
            pad,
        )?;
        Ok(TrainDeconv2d {
            adjoint,
            bias,
            forward,
        })
    }

    /// The master weight `[cin, cout, kh, kw]` (what Adam updates in place).
    pub fn weight(&self) -> &GpuTensor {
        self.adjoint.weight()
    }

    pub fn bias(&self) -> &GpuTensor {
        &self.bias
    }

    /// Re-pack the master weight (after every update, before the next forward).
    pub fn record_pack(&self, pass: &mut Pass) -> Result<()> {
        self.adjoint.record_pack(pass)
    }

    /// The transposed convolution plus bias, no activation.
    pub fn record_forward(&self, pass: &mut Pass, x: &GpuTensor) -> Result<GpuTensor> {
        let policy = KernelPolicy::for_gpu(pass.gpu())?;
        self.forward
            .record(pass, x, Activation::None, policy.deconv())
    }

    /// dx: the adjoint convolution of dy (its shape checked against `x`'s).
    pub fn record_backward_input(
        &self,
        pass: &mut Pass,
        x: &GpuTensor,
        dy: &GpuTensor,
    ) -> Result<GpuTensor> {
        let g = self.forward.geom(&x.shape)?;
        g.expect_output("conv_transpose2d_backward", &dy.shape)?;
        let policy = KernelPolicy::for_gpu(pass.gpu())?;
        let algo = self.adjoint.choose(&policy, &dy.shape)?;
        self.adjoint.record_forward(pass, dy, algo)
    }

    /// dw `[cin, cout, kh, kw]`: the adjoint's weight gradient with dy as
    /// its input and x as its output gradient.
    pub fn record_backward_weight(
        &self,
        pass: &mut Pass,
        x: &GpuTensor,
        dy: &GpuTensor,
        scratch: &mut WeightGradScratch,
    ) -> Result<GpuTensor> {
        self.adjoint.record_backward_weight(pass, dy, x, scratch)
    }
}
