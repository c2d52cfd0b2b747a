//! 2-D convolution (NCHW, PyTorch weight layout `[cout, cin, kh, kw]`).

use super::shape::{dims4, Conv2dGeom};
use super::{placeholder, Activation};
use crate::engine::{grid_1d, AdapterChoice, Gpu, GpuTensor, Kernel, Pass, WORKGROUP};
use crate::error::{Error, Result};
use crate::tensor::Tensor;

/// CPU reference: direct convolution with f64 accumulation.
pub fn conv2d_ref(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: (usize, usize),
    pad: (usize, usize),
) -> Result<Tensor> {
    let g = Conv2dGeom::new(
        dims4("conv2d", x.shape())?,
        dims4("conv2d", weight.shape())?,
        stride,
        pad,
    )?;
    if let Some(b) = bias {
        if b.shape() != [g.cout] {
            return Err(Error::op(
                "conv2d",
                format!("bias shape {:?}, expected [{}]", b.shape(), g.cout),
            ));
        }
    }
    let mut out = Tensor::zeros(&g.output_shape());
    let plane = g.ho * g.wo;
    let (xd, wd) = (x.data(), weight.data());
    // One output plane (image, channel) at a time; planes split across threads.
    let compute_plane = |idx: usize, dst: &mut [f32]| {
        let (img, co) = (idx / g.cout, idx % g.cout);
        let mut acc = vec![0f64; plane];
        for ci in 0..g.cin {
            let src = &xd[(img * g.cin + ci) * g.h * g.w..][..g.h * g.w];
            for ky in 0..g.kh {
                for kx in 0..g.kw {
                    let wv = wd[((co * g.cin + ci) * g.kh + ky) * g.kw + kx] as f64;
                    for oy in 0..g.ho {
                        let iy = (oy * g.stride.0 + ky) as isize - g.pad.0 as isize;
                        if iy < 0 || iy >= g.h as isize {
                            continue;
                        }
                        let row = &src[iy as usize * g.w..][..g.w];
                        let arow = &mut acc[oy * g.wo..][..g.wo];
                        for (ox, a) in arow.iter_mut().enumerate() {
                            let ix = (ox * g.stride.1 + kx) as isize - g.pad.1 as isize;
                            if ix >= 0 && (ix as usize) < g.w {
                                *a += wv * row[ix as usize] as f64;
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
    };
    for_each_plane(out.data_mut(), plane, compute_plane);
    Ok(out)
}

/// Run `f(plane_index, plane)` over the planes of `data`, on all cores.
pub(crate) fn for_each_plane(data: &mut [f32], plane: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    if plane == 0 {
        return;
    }
    let planes = data.len() / plane;
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(planes.max(1));
    let per = planes.div_ceil(threads);
    std::thread::scope(|s| {
        for (t, chunk) in data.chunks_mut(per * plane).enumerate() {
            let f = &f;
            s.spawn(move || {
                for (i, p) in chunk.chunks_mut(plane).enumerate() {
                    f(t * per + i, p);
                }
            });
        }
    });
}

/// Which GPU convolution kernel to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvAlgo {
    Direct,
    RegisterTiled,
    WorkgroupTiled,
    /// 8 channels x 8 pixels per invocation (CPU adapters, few channels).
    Blocked,
    /// 32 channels x 8 pixels per invocation (CPU adapters).
    BlockedDeep,
    /// 32 channels x 16 pixels per invocation (CPU adapters, wide maps).
    BlockedWide,
}

impl ConvAlgo {
    /// Register tiling on CPU adapters, shared-memory tiling on real GPUs;
    /// `DTP_CONV_KERNEL=direct|register|workgroup` overrides (for benchmarks).
    pub fn for_adapter(gpu: &Gpu) -> ConvAlgo {
        match std::env::var("DTP_CONV_KERNEL").as_deref() {
            Ok("direct") => return ConvAlgo::Direct,
            Ok("register") => return ConvAlgo::RegisterTiled,
            Ok("workgroup") => return ConvAlgo::WorkgroupTiled,
            Ok("blocked") => return ConvAlgo::Blocked,
            Ok("deep") => return ConvAlgo::BlockedDeep,
            Ok("wide") => return ConvAlgo::BlockedWide,
            _ => {}
        }
        match gpu.kind {
            AdapterChoice::Cpu => ConvAlgo::RegisterTiled,
            AdapterChoice::Gpu => ConvAlgo::WorkgroupTiled,
        }
    }

    /// The kernel for a convolution with `cout` output channels and output
    /// rows `wo` wide: on CPU adapters the register-blocked kernels (8
    /// channels per invocation when there are fewer than 32, as in FlowNet's
    /// flow predictions, else 32; 16 pixels on rows of at least 32, else 8),
    /// on GPUs workgroup tiling; `DTP_CONV_KERNEL` overrides as for
    /// `for_adapter`.
    pub fn for_layer(gpu: &Gpu, cout: usize, wo: usize) -> ConvAlgo {
        if std::env::var("DTP_CONV_KERNEL").is_ok() {
            return Self::for_adapter(gpu);
        }
        match gpu.kind {
            AdapterChoice::Cpu if cout < 32 => ConvAlgo::Blocked,
            AdapterChoice::Cpu if wo >= 32 => ConvAlgo::BlockedWide,
            AdapterChoice::Cpu => ConvAlgo::BlockedDeep,
            AdapterChoice::Gpu => ConvAlgo::WorkgroupTiled,
        }
    }

    pub fn kernel(self) -> Kernel {
        match self {
            ConvAlgo::Direct => Kernel::Conv2dDirect,
            ConvAlgo::RegisterTiled => Kernel::Conv2dRegisterTiled,
            ConvAlgo::WorkgroupTiled => Kernel::Conv2dWorkgroupTiled,
            ConvAlgo::Blocked => Kernel::Conv2dBlocked,
            ConvAlgo::BlockedDeep => Kernel::Conv2dBlockedDeep,
            ConvAlgo::BlockedWide => Kernel::Conv2dBlockedWide,
        }
    }
}

/// Mirrors `Conv2dParams` in shaders/conv2d.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Conv2dParams {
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
    pub has_residual: u32,
    pub activation: u32,
    pub alpha: f32,
    pub res_c_offset: u32,
    pub res_c_total: u32,
}

/// A channel range of an NCHW device tensor: lets a convolution read part of
/// a concatenation or write into one without copies.
#[derive(Clone, Copy, Debug)]
pub struct Channels<'a> {
    pub tensor: &'a GpuTensor,
    pub offset: usize,
    pub count: usize,
}

impl<'a> Channels<'a> {
    pub fn all(tensor: &'a GpuTensor) -> Self {
        Channels {
            tensor,
            offset: 0,
            count: tensor.shape.get(1).copied().unwrap_or(0),
        }
    }

    pub fn range(tensor: &'a GpuTensor, offset: usize, count: usize) -> Self {
        Channels {
            tensor,
            offset,
            count,
        }
    }
}

/// A tensor (channel range) of the output's shape added in the epilogue.
#[derive(Clone, Copy, Debug)]
pub enum Residual<'a> {
    /// Added before the activation, as in a ResNet block.
    BeforeActivation(Channels<'a>),
    /// Added after it: Darknet's `[shortcut]` after a leaky convolution.
    AfterActivation(Channels<'a>),
}

impl<'a> Residual<'a> {
    fn channels(&self) -> Channels<'a> {
        match *self {
            Residual::BeforeActivation(c) | Residual::AfterActivation(c) => c,
        }
    }

    /// The `has_residual` code of the WGSL epilogue.
    fn code(&self) -> u32 {
        match self {
            Residual::BeforeActivation(_) => 1,
            Residual::AfterActivation(_) => 2,
        }
    }
}

/// Output channels rounded up to a multiple of every kernel's channel tile
/// (16, 32 and 64): the row length of the packed conv and deconv weights.
pub fn packed_channels(c: usize) -> usize {
    c.div_ceil(64) * 64
}

/// That `wt` is a packed weight of `rows` rows of `packed_channels(cout)`
/// (from a `weight_shape` weight) and `bias`, if any, has `cout` values.
pub(crate) fn check_packed(
    op: &'static str,
    wt: &GpuTensor,
    bias: Option<&GpuTensor>,
    rows: usize,
    cout: usize,
    weight_shape: [usize; 4],
) -> Result<()> {
    let cols = packed_channels(cout);
    if wt.shape != [rows, cols] {
        return Err(Error::op(
            op,
            format!(
                "packed weight of shape {:?}, expected [{rows}, {cols}] for a {weight_shape:?} weight",
                wt.shape
            ),
        ));
    }
    match bias {
        Some(b) if b.shape != [cout] => Err(Error::op(
            op,
            format!("bias shape {:?}, expected [{cout}]", b.shape),
        )),
        _ => Ok(()),
    }
}

/// A convolution whose weights live on the device, transposed to
/// `[cin*kh*kw][cout_pad]` once at load time (or packed there on the device
/// by `TrainConv2d`).
pub struct GpuConv2d {
    wt: GpuTensor,
    bias: Option<GpuTensor>,
    placeholder: GpuTensor,
    pub cout: usize,
    pub cin: usize,
    pub kh: usize,
    pub kw: usize,
    cout_pad: usize,
    pub stride: (usize, usize),
    pub pad: (usize, usize),
}

impl GpuConv2d {
    pub fn new(
        gpu: &Gpu,
        weight: &Tensor,
        bias: Option<&Tensor>,
        stride: (usize, usize),
        pad: (usize, usize),
    ) -> Result<Self> {
        let [cout, cin, kh, kw] = dims4("conv2d", weight.shape())?;
        if let Some(b) = bias {
            if b.shape() != [cout] {
                return Err(Error::op(
                    "conv2d",
                    format!("bias shape {:?}, expected [{cout}]", b.shape()),
                ));
            }
        }
        let cout_pad = packed_channels(cout);
        let k = cin * kh * kw;
        let mut wt = vec![0f32; k * cout_pad];
        for co in 0..cout {
            for kk in 0..k {
                wt[kk * cout_pad + co] = weight.data()[co * k + kk];
            }
        }
        Ok(GpuConv2d {
            wt: gpu.upload_slice(&[k, cout_pad], &wt)?,
            bias: bias.map(|b| gpu.upload(b)).transpose()?,
            placeholder: placeholder(gpu)?,
            cout,
            cin,
            kh,
            kw,
            cout_pad,
            stride,
            pad,
        })
    }

    /// Over a packed weight already on the device: `wt` is
    /// `[cin * kh * kw, packed_channels(cout)]`, the transpose of the
    /// PyTorch `weight_shape` `[cout, cin, kh, kw]`, zero padded.
    pub fn from_device(
        gpu: &Gpu,
        wt: GpuTensor,
        bias: Option<GpuTensor>,
        weight_shape: [usize; 4],
        stride: (usize, usize),
        pad: (usize, usize),
    ) -> Result<Self> {
        let [cout, cin, kh, kw] = weight_shape;
        let cout_pad = packed_channels(cout);
        check_packed(
            "conv2d",
            &wt,
            bias.as_ref(),
            cin * kh * kw,
            cout,
            weight_shape,
        )?;
        Ok(GpuConv2d {
            wt,
            bias,
            placeholder: placeholder(gpu)?,
            cout,
            cin,
            kh,
            kw,
            cout_pad,
            stride,
            pad,
        })
    }

    pub fn geom(&self, input: &[usize]) -> Result<Conv2dGeom> {
        let [n, _, h, w] = dims4("conv2d", input)?;
        Conv2dGeom::new(
            [n, self.cin, h, w],
            [self.cout, self.cin, self.kh, self.kw],
            self.stride,
            self.pad,
        )
    }

    /// Convolve `x` into a new tensor; `residual` (same shape as the output)
    /// is added before the activation.
    pub fn record(
        &self,
        pass: &mut Pass,
        x: &GpuTensor,
        residual: Option<&GpuTensor>,
        act: Activation,
        algo: ConvAlgo,
    ) -> Result<GpuTensor> {
        let g = self.geom(&x.shape)?;
        if x.shape[1] != self.cin {
            return Err(Error::op(
                "conv2d",
                format!(
                    "input has {} channels but the weight expects {}",
                    x.shape[1], self.cin
                ),
            ));
        }
        let out = pass.gpu().alloc(&g.output_shape())?;
        self.record_into(
            pass,
            Channels::all(x),
            Channels::all(&out),
            residual.map(|r| Residual::BeforeActivation(Channels::all(r))),
            act,
            algo,
        )?;
        Ok(out)
    }

    /// Convolve a channel range of `x` into a channel range of `out`.
    pub fn record_into(
        &self,
        pass: &mut Pass,
        x: Channels,
        out: Channels,
        residual: Option<Residual>,
        act: Activation,
        algo: ConvAlgo,
    ) -> Result<()> {
        let xs = dims4("conv2d", &x.tensor.shape)?;
        let os = dims4("conv2d", &out.tensor.shape)?;
        if x.count != self.cin || x.offset + x.count > xs[1] {
            return Err(Error::op(
                "conv2d",
                format!(
                    "input channels {}..{} of a {}-channel tensor, weight expects {}",
                    x.offset,
                    x.offset + x.count,
                    xs[1],
                    self.cin
                ),
            ));
        }
        let g = Conv2dGeom::new(
            [xs[0], self.cin, xs[2], xs[3]],
            [self.cout, self.cin, self.kh, self.kw],
            self.stride,
            self.pad,
        )?;
        if out.count != self.cout
            || out.offset + out.count > os[1]
            || os[0] != g.n
            || os[2] != g.ho
            || os[3] != g.wo
        {
            return Err(Error::op(
                "conv2d",
                format!(
                    "output channels {}..{} of shape {:?} cannot hold a result of shape {:?}",
                    out.offset,
                    out.offset + out.count,
                    os,
                    g.output_shape()
                ),
            ));
        }
        let res = residual.map(|r| r.channels());
        if let Some(r) = res {
            let rs = dims4("conv2d", &r.tensor.shape)?;
            if r.count != self.cout
                || r.offset + r.count > rs[1]
                || [rs[0], rs[2], rs[3]] != [g.n, g.ho, g.wo]
            {
                return Err(Error::op(
                    "conv2d",
                    format!(
                        "residual channels {}..{} of shape {:?} do not fit a result of shape {:?}",
                        r.offset,
                        r.offset + r.count,
                        rs,
                        g.output_shape()
                    ),
                ));
            }
            if r.tensor.buffer == out.tensor.buffer {
                return Err(Error::op(
                    "conv2d",
                    "the residual must be a different tensor from the output",
                ));
            }
        }
        let (activation, alpha) = act.code();
        let params = Conv2dParams {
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
            has_residual: residual.map_or(0, |r| r.code()),
            activation,
            alpha,
            res_c_offset: res.map_or(0, |r| r.offset as u32),
            res_c_total: res.map_or(0, |r| r.tensor.shape[1] as u32),
        };
        let pixels = g.n * g.ho * g.wo;
        let groups = match algo {
            ConvAlgo::Direct => grid_1d(pass.gpu(), pixels * g.cout, WORKGROUP)?,
            // One workgroup per 64 pixels x 16 channels.
            ConvAlgo::RegisterTiled => grid_1d(
                pass.gpu(),
                pixels.div_ceil(WORKGROUP as usize) * self.cout.div_ceil(16),
                1,
            )?,
            ConvAlgo::Blocked => grid_1d(
                pass.gpu(),
                g.n * g.ho * g.wo.div_ceil(8) * self.cout.div_ceil(8),
                WORKGROUP,
            )?,
            ConvAlgo::BlockedDeep => grid_1d(
                pass.gpu(),
                g.n * g.ho * g.wo.div_ceil(8) * self.cout.div_ceil(32),
                WORKGROUP,
            )?,
            ConvAlgo::BlockedWide => grid_1d(
                pass.gpu(),
                g.n * g.ho * g.wo.div_ceil(16) * self.cout.div_ceil(32),
                WORKGROUP,
            )?,
            // One workgroup per 64 x 64 tile.
            ConvAlgo::WorkgroupTiled => grid_1d(
                pass.gpu(),
                pixels.div_ceil(64) * self.cout_pad.div_ceil(64),
                1,
            )?,
        };
        let bias = self.bias.as_ref().unwrap_or(&self.placeholder);
        let residual = res.map_or(&self.placeholder, |r| r.tensor);
        pass.dispatch(
            algo.kernel(),
            &params,
            &[x.tensor, &self.wt, bias, residual, out.tensor],
            groups,
        );
        Ok(())
    }
}
