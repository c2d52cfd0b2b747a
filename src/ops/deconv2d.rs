//! Transposed 2-D convolution (PyTorch `ConvTranspose2d`, weight layout
//! `[cin, cout, kh, kw]`, dilation 1; the GPU kernels take an output
//! padding, which is how a convolution's input gradient gets its size).

use super::conv2d::{check_packed, for_each_plane, packed_channels, Channels};
use super::shape::{dims4, Deconv2dGeom};
use super::{placeholder, Activation};
use crate::engine::{grid_1d, AdapterChoice, Gpu, GpuTensor, Kernel, Pass, WORKGROUP};
use crate::error::{Error, Result};
use crate::tensor::Tensor;

/// CPU reference, written as a scatter (each input pixel adds its kernel
/// footprint to the output) so it shares no indexing with the GPU gather;
/// f64 accumulation.
pub fn deconv2d_ref(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: (usize, usize),
    pad: (usize, usize),
) -> Result<Tensor> {
    let g = Deconv2dGeom::new(
        dims4("deconv2d", x.shape())?,
        dims4("deconv2d", weight.shape())?,
        stride,
        pad,
    )?;
    if let Some(b) = bias {
        if b.shape() != [g.cout] {
            return Err(Error::op(
                "deconv2d",
                format!("bias shape {:?}, expected [{}]", b.shape(), g.cout),
            ));
        }
    }
    let mut out = Tensor::zeros(&g.output_shape());
    let plane = g.ho * g.wo;
    let (xd, wd) = (x.data(), weight.data());
    for_each_plane(out.data_mut(), plane, |idx, dst| {
        let (img, co) = (idx / g.cout, idx % g.cout);
        let mut acc = vec![0f64; plane];
        for ci in 0..g.cin {
            let src = &xd[(img * g.cin + ci) * g.h * g.w..][..g.h * g.w];
            let wk = &wd[(ci * g.cout + co) * g.kh * g.kw..][..g.kh * g.kw];
            for iy in 0..g.h {
                for ix in 0..g.w {
                    let v = src[iy * g.w + ix] as f64;
                    for ky in 0..g.kh {
                        let oy = (iy * g.stride.0 + ky) as isize - g.pad.0 as isize;
                        if oy < 0 || oy as usize >= g.ho {
                            continue;
                        }
                        for kx in 0..g.kw {
                            let ox = (ix * g.stride.1 + kx) as isize - g.pad.1 as isize;
                            if ox >= 0 && (ox as usize) < g.wo {
                                acc[oy as usize * g.wo + ox as usize] +=
                                    v * wk[ky * g.kw + kx] as f64;
                            }
                        }
                    }
                }
            }
        }
        let b = bias.map_or(0.0, |b| b.data()[co] as f64);
        for (d, a) in dst.iter_mut().zip(&acc) {
            *d = (a + b) as f32;
        }
    });
    Ok(out)
}

/// Which GPU deconvolution kernel to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeconvAlgo {
    /// One invocation per output element: the reference.
    Direct,
    /// One pixel per invocation, 16 channels per workgroup (uniform weights).
    RegisterTiled,
    /// 32 channels x 8 pixels per invocation: fastest on CPU adapters.
    Blocked,
}

impl DeconvAlgo {
    pub fn kernel(self) -> Kernel {
        match self {
            DeconvAlgo::Direct => Kernel::Deconv2dDirect,
            DeconvAlgo::RegisterTiled => Kernel::Deconv2dRegisterTiled,
            DeconvAlgo::Blocked => Kernel::Deconv2dBlocked,
        }
    }

    /// Blocked on CPU adapters, register-tiled on GPUs;
    /// `DTP_DECONV_KERNEL=direct|register|blocked` overrides.
    pub fn for_adapter(gpu: &Gpu) -> DeconvAlgo {
        match std::env::var("DTP_DECONV_KERNEL").as_deref() {
            Ok("direct") => return DeconvAlgo::Direct,
            Ok("register") => return DeconvAlgo::RegisterTiled,
            Ok("blocked") => return DeconvAlgo::Blocked,
            _ => {}
        }
        match gpu.kind {
            AdapterChoice::Cpu => DeconvAlgo::Blocked,
            AdapterChoice::Gpu => DeconvAlgo::RegisterTiled,
        }
    }
}

/// Mirrors `Deconv2dParams` in shaders/deconv2d.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Deconv2dParams {
    pub n: u32,
    pub cin: u32,
    pub h: u32,
    pub w: u32,
    pub cout: u32,
    pub ho: u32,
    pub wo: u32,
    pub kh: u32,
    pub kw: u32,
    pub stride_h: u32,
    pub stride_w: u32,
    pub pad_h: u32,
    pub pad_w: u32,
    pub cout_pad: u32,
    pub in_c_offset: u32,
    pub in_c_total: u32,
    pub out_c_offset: u32,
    pub out_c_total: u32,
    pub has_bias: u32,
    pub activation: u32,
    pub alpha: f32,
    /// Rows and columns of one output phase (see the shader).
    pub qh: u32,
    pub qw: u32,
    pub _pad0: u32,
}

/// A transposed convolution whose weights live on the device, transposed
/// to `[cin*kh*kw][cout_pad]` once at load time (or packed there on the
/// device by `TrainConv2d`). Clones share the device buffers.
#[derive(Clone)]
pub struct GpuDeconv2d {
    wt: GpuTensor,
    bias: Option<GpuTensor>,
    placeholder: GpuTensor,
    pub cin: usize,
    pub cout: usize,
    pub kh: usize,
    pub kw: usize,
    cout_pad: usize,
    pub stride: (usize, usize),
    pub pad: (usize, usize),
    /// Extra output rows and columns (see `with_output_padding`).
    pub output_padding: (usize, usize),
}

impl GpuDeconv2d {
    pub fn new(
        gpu: &Gpu,
        weight: &Tensor,
        bias: Option<&Tensor>,
        stride: (usize, usize),
        pad: (usize, usize),
    ) -> Result<Self> {
        let [cin, cout, kh, kw] = dims4("deconv2d", weight.shape())?;
        if let Some(b) = bias {
            if b.shape() != [cout] {
                return Err(Error::op(
                    "deconv2d",
                    format!("bias shape {:?}, expected [{cout}]", b.shape()),
                ));
            }
        }
        let cout_pad = packed_channels(cout);
        let taps = kh * kw;
        let mut wt = vec![0f32; cin * taps * cout_pad];
        let wd = weight.data();
        for ci in 0..cin {
            for co in 0..cout {
                for t in 0..taps {
                    wt[(ci * taps + t) * cout_pad + co] = wd[(ci * cout + co) * taps + t];
                }
            }
        }
        Ok(GpuDeconv2d {
            wt: gpu.upload_slice(&[cin * taps, cout_pad], &wt)?,
            bias: bias.map(|b| gpu.upload(b)).transpose()?,
            placeholder: placeholder(gpu)?,
            cin,
            cout,
            kh,
            kw,
            cout_pad,
            stride,
            pad,
            output_padding: (0, 0),
        })
    }

    /// Over a packed weight already on the device: `wt` is
    /// `[cin * kh * kw, packed_channels(cout)]`, row `(ci * kh + ky) * kw + kx`
    /// holding the `cout` weights of that input channel and tap, zero padded;
    /// `weight_shape` is the PyTorch `[cin, cout, kh, kw]` it was packed from.
    pub fn from_device(
        gpu: &Gpu,
        wt: GpuTensor,
        bias: Option<GpuTensor>,
        weight_shape: [usize; 4],
        stride: (usize, usize),
        pad: (usize, usize),
    ) -> Result<Self> {
        let [cin, cout, kh, kw] = weight_shape;
        let cout_pad = packed_channels(cout);
        check_packed(
            "deconv2d",
            &wt,
            bias.as_ref(),
            cin * kh * kw,
            cout,
            weight_shape,
        )?;
        Ok(GpuDeconv2d {
            wt,
            bias,
            placeholder: placeholder(gpu)?,
            cin,
            cout,
            kh,
            kw,
            cout_pad,
            stride,
            pad,
            output_padding: (0, 0),
        })
    }

    /// The same deconvolution with `output_padding` extra rows and columns
    /// (each below its stride, as in PyTorch): the output grows from
    /// `(h - 1) * stride + k - 2 * pad` to any of the `stride` sizes a
    /// convolution with these parameters maps back to `h`.
    pub fn with_output_padding(self, output_padding: (usize, usize)) -> Result<Self> {
        if output_padding.0 >= self.stride.0 || output_padding.1 >= self.stride.1 {
            return Err(Error::op(
                "deconv2d",
                format!(
                    "output padding {output_padding:?} must be smaller than the stride {:?}",
                    self.stride
                ),
            ));
        }
        Ok(GpuDeconv2d {
            output_padding,
            ..self
        })
    }

    pub fn geom(&self, input: &[usize]) -> Result<Deconv2dGeom> {
        let [n, _, h, w] = dims4("deconv2d", input)?;
        Deconv2dGeom::with_output_padding(
            [n, self.cin, h, w],
            [self.cin, self.cout, self.kh, self.kw],
            self.stride,
            self.pad,
            self.output_padding,
        )
    }

    /// Deconvolve all of `x` into a new tensor.
    pub fn record(
        &self,
        pass: &mut Pass,
        x: &GpuTensor,
        act: Activation,
        algo: DeconvAlgo,
    ) -> Result<GpuTensor> {
        let g = self.geom(&x.shape)?;
        let out = pass.gpu().alloc(&g.output_shape())?;
        self.record_into(pass, Channels::all(x), Channels::all(&out), act, algo)?;
        Ok(out)
    }

    /// Deconvolve a channel range of `x` into a channel range of `out`.
    pub fn record_into(
        &self,
        pass: &mut Pass,
        x: Channels,
        out: Channels,
        act: Activation,
        algo: DeconvAlgo,
    ) -> Result<()> {
        let xs = dims4("deconv2d", &x.tensor.shape)?;
        let os = dims4("deconv2d", &out.tensor.shape)?;
        if x.count != self.cin || x.offset + x.count > xs[1] {
            return Err(Error::op(
                "deconv2d",
                format!(
                    "input channels {}..{} of a {}-channel tensor, weight expects {}",
                    x.offset,
                    x.offset + x.count,
                    xs[1],
                    self.cin
                ),
            ));
        }
        let g = self.geom(&xs)?;
        if out.count != self.cout
            || out.offset + out.count > os[1]
            || os[0] != g.n
            || os[2] != g.ho
            || os[3] != g.wo
        {
            return Err(Error::op(
                "deconv2d",
                format!(
                    "output channels {}..{} of shape {:?} cannot hold a result of shape {:?}",
                    out.offset,
                    out.offset + out.count,
                    os,
                    g.output_shape()
                ),
            ));
        }
        let (activation, alpha) = act.code();
        // Rows and columns of one output phase (see first_q in the shader).
        let qh = g.ho.div_ceil(g.stride.0);
        let qw = g.wo.div_ceil(g.stride.1);
        let params = Deconv2dParams {
            n: g.n as u32,
            cin: g.cin as u32,
            h: g.h as u32,
            w: g.w as u32,
            cout: g.cout as u32,
            ho: g.ho as u32,
            wo: g.wo as u32,
            kh: g.kh as u32,
            kw: g.kw as u32,
            stride_h: g.stride.0 as u32,
            stride_w: g.stride.1 as u32,
            pad_h: g.pad.0 as u32,
            pad_w: g.pad.1 as u32,
            cout_pad: self.cout_pad as u32,
            in_c_offset: x.offset as u32,
            in_c_total: xs[1] as u32,
            out_c_offset: out.offset as u32,
            out_c_total: os[1] as u32,
            has_bias: self.bias.is_some() as u32,
            activation,
            alpha,
            qh: qh as u32,
            qw: qw as u32,
            _pad0: 0,
        };
        let groups = match algo {
            DeconvAlgo::Direct => grid_1d(pass.gpu(), g.n * g.cout * g.ho * g.wo, WORKGROUP)?,
            DeconvAlgo::RegisterTiled => grid_1d(
                pass.gpu(),
                (g.n * qh * qw).div_ceil(WORKGROUP as usize)
                    * g.cout.div_ceil(16)
                    * g.stride.0
                    * g.stride.1,
                1,
            )?,
            DeconvAlgo::Blocked => grid_1d(
                pass.gpu(),
                g.n * qh * qw.div_ceil(8) * g.cout.div_ceil(32) * g.stride.0 * g.stride.1,
                WORKGROUP,
            )?,
        };
        let bias = self.bias.as_ref().unwrap_or(&self.placeholder);
        pass.dispatch(
            algo.kernel(),
            &params,
            &[x.tensor, &self.wt, bias, out.tensor],
            groups,
        );
        Ok(())
    }
}
