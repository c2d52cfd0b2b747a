//! 2-D convolution (NCHW, PyTorch weight layout `[cout, cin, kh, kw]`).

use super::policy::{ConvShape, KernelPolicy};
use super::winograd;
use super::{check_slices, GeomParams, PackedConv};
use crate::engine::{grid_1d, Gpu, GpuTensor, Kernel, Pass, Shader, WORKGROUP};
use crate::error::{Error, Result};
use crate::ops::channels::{for_each_plane, Channels};
pub use crate::ops::channels::{packed_channels, Residual};
use crate::ops::shape::{check_bias, dims4, ConvGeom};
use crate::ops::Activation;
use crate::tensor::Tensor;

use super::policy::ConvAlgo;

pub const SHADER: Shader = Shader::new("conv2d.wgsl", include_str!("../../../shaders/conv2d.wgsl"));
/// One invocation per output element; the reference GPU convolution.
pub const CONV2D_DIRECT: Kernel = Kernel::new(&SHADER, "conv2d_direct");
/// One pixel per invocation, 16 channels per workgroup (CPU adapters).
pub const CONV2D_REGISTER_TILED: Kernel = Kernel::new(&SHADER, "conv2d_register_tiled");
/// Workgroup shared-memory tiles: what discrete GPUs want.
pub const CONV2D_WORKGROUP_TILED: Kernel = Kernel::new(&SHADER, "conv2d_workgroup_tiled");
/// 8 channels x 8 pixels per invocation (CPU adapters, few channels).
pub const CONV2D_BLOCKED: Kernel = Kernel::new(&SHADER, "conv2d_blocked");
/// 32 channels x 8 pixels per invocation (CPU adapters).
pub const CONV2D_BLOCKED_DEEP: Kernel = Kernel::new(&SHADER, "conv2d_blocked_deep");
/// 32 channels x 16 pixels per invocation (CPU adapters, wide maps).
pub const CONV2D_BLOCKED_WIDE: Kernel = Kernel::new(&SHADER, "conv2d_blocked_wide");
/// 1x1 stride-1 convolution as a GEMM: 32 channels x 16 pixels per invocation
/// (`GEMM_1X1`), the input read as vec4s.
pub const CONV2D_GEMM_1X1: Kernel = Kernel::new(&SHADER, "conv2d_gemm_1x1");
/// 1x1 GEMM with scalar input loads (maps of any size).
pub const CONV2D_GEMM_1X1_SCALAR: Kernel = Kernel::new(&SHADER, "conv2d_gemm_1x1_scalar");
/// The 1x1 GEMM with one weight matrix per image: the weight gradient's
/// GEMM over pixel splits (src/ops/conv/weight_grad.rs).
pub const CONV2D_GEMM_1X1_BATCHED: Kernel = Kernel::new(&SHADER, "conv2d_gemm_1x1_batched");
/// The zero-padded im2col column matrix of a chunk of images.
pub const CONV2D_IM2COL: Kernel = Kernel::new(&SHADER, "conv2d_im2col");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[
    CONV2D_DIRECT,
    CONV2D_REGISTER_TILED,
    CONV2D_WORKGROUP_TILED,
    CONV2D_BLOCKED,
    CONV2D_BLOCKED_DEEP,
    CONV2D_BLOCKED_WIDE,
    CONV2D_GEMM_1X1,
    CONV2D_GEMM_1X1_SCALAR,
    CONV2D_GEMM_1X1_BATCHED,
    CONV2D_IM2COL,
];

impl ConvAlgo {
    /// The kernel dispatched for this algorithm (for Winograd its GEMM).
    pub fn kernel(self) -> Kernel {
        match self {
            ConvAlgo::Direct => CONV2D_DIRECT,
            ConvAlgo::RegisterTiled => CONV2D_REGISTER_TILED,
            ConvAlgo::WorkgroupTiled => CONV2D_WORKGROUP_TILED,
            ConvAlgo::Blocked => CONV2D_BLOCKED,
            ConvAlgo::BlockedDeep => CONV2D_BLOCKED_DEEP,
            ConvAlgo::BlockedWide => CONV2D_BLOCKED_WIDE,
            // The GEMM, where the time goes; the transforms are labelled apart.
            ConvAlgo::Winograd => winograd::WINOGRAD_GEMM,
            ConvAlgo::Gemm1x1 => CONV2D_GEMM_1X1,
            ConvAlgo::Gemm1x1Scalar => CONV2D_GEMM_1X1_SCALAR,
            ConvAlgo::Im2colGemm => CONV2D_IM2COL,
        }
    }
}

/// CPU reference: direct convolution with f64 accumulation.
pub fn conv2d_ref(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: (usize, usize),
    pad: (usize, usize),
) -> Result<Tensor> {
    let g = ConvGeom::new(
        dims4("conv2d", x.shape())?,
        dims4("conv2d", weight.shape())?,
        stride,
        pad,
    )?;
    check_bias("conv2d", bias.map(|b| b.shape()), g.cout)?;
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

/// The output block one thread of a register-blocked kernel computes:
/// `pixels` consecutive outputs of a row (of a whole map for the 1x1 GEMM,
/// of a phase row for the deconvolution) by `channels` output channels.
/// tools/unrolled_wgsl.rs writes each generated kernel from its block and
/// the dispatches count threads from the same one (tests/shaders.rs checks
/// the shaders hold what it writes), so the two cannot disagree.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Block {
    pub pixels: usize,
    pub channels: usize,
}

impl Block {
    /// Threads for `rows` rows of `row_len` outputs and `cout` channels.
    pub fn threads(self, rows: usize, row_len: usize, cout: usize) -> usize {
        rows * row_len.div_ceil(self.pixels) * cout.div_ceil(self.channels)
    }
}

pub const BLOCKED: Block = Block {
    pixels: 8,
    channels: 8,
};
pub const BLOCKED_DEEP: Block = Block {
    pixels: 8,
    channels: 32,
};
pub const BLOCKED_WIDE: Block = Block {
    pixels: 16,
    channels: 32,
};
/// Both 1x1 GEMMs (vec4 and scalar), and im2col's multiply.
pub const GEMM_1X1: Block = Block {
    pixels: 16,
    channels: 32,
};
pub const DECONV_BLOCKED: Block = Block {
    pixels: 8,
    channels: 32,
};

/// The uniform parameters of every kernel in conv2d.wgsl and deconv2d.wgsl
/// (`ConvParams` there).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ConvParams {
    pub geom: GeomParams,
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
    /// Rows and columns of one output phase of a transposed convolution
    /// (see deconv2d.wgsl).
    pub qh: u32,
    pub qw: u32,
    /// The first image of a chunk (the im2col path runs a batch in chunks
    /// whose column matrix fits one storage binding); 0 elsewhere.
    pub img0: u32,
    /// The im2col column matrix's row length: ho * wo rounded up to a
    /// multiple of 4, so its 1x1 GEMM reads whole vec4s; 0 elsewhere.
    pub col_pitch: u32,
}

impl ConvParams {
    /// The parameters of `g` reading `x` and writing `out` (plus `residual`
    /// in the epilogue), after checking that each slice fits `g`; the packed
    /// weight rows are `cout_pad` long.
    pub(crate) fn new(
        g: &ConvGeom,
        cout_pad: usize,
        x: Channels,
        out: Channels,
        residual: Option<Residual>,
        has_bias: bool,
        act: Activation,
    ) -> Result<Self> {
        let res = check_slices(g, &x, &out, residual)?;
        let (activation, alpha) = act.code();
        Ok(ConvParams {
            geom: GeomParams::new(g),
            cout_pad: cout_pad as u32,
            in_c_offset: x.offset as u32,
            in_c_total: x.tensor.shape[1] as u32,
            out_c_offset: out.offset as u32,
            out_c_total: out.tensor.shape[1] as u32,
            has_bias: has_bias as u32,
            has_residual: residual.map_or(0, |r| r.code()),
            activation,
            alpha,
            res_c_offset: res.map_or(0, |r| r.offset as u32),
            res_c_total: res.map_or(0, |r| r.tensor.shape[1] as u32),
            qh: g.ho.div_ceil(g.stride.0) as u32,
            qw: g.wo.div_ceil(g.stride.1) as u32,
            img0: 0,
            col_pitch: 0,
        })
    }
}

/// Bytes of one image's im2col column matrix (rows padded to vec4s).
fn im2col_bytes(g: &ConvGeom) -> u64 {
    (g.cin * g.kh * g.kw * (g.ho * g.wo).next_multiple_of(4) * 4) as u64
}

/// A convolution whose weights live on the device, transposed to
/// `[cin*kh*kw][cout_pad]` once at load time (or packed there on the device
/// by `TrainConv2d`).
pub struct GpuConv2d {
    layer: PackedConv,
    /// `G g GT` of a 3x3 weight for Winograd (3x3 stride-1 layers: made
    /// at load from host weights, or filled on the device by `TrainConv2d`).
    winograd: Option<winograd::WinogradWeights>,
    /// The adapter's largest storage binding, which bounds im2col chunks.
    max_binding: u64,
}

/// The packed weight, bias and sizes: `conv.cout`, `conv.stride`.
impl std::ops::Deref for GpuConv2d {
    type Target = PackedConv;
    fn deref(&self) -> &PackedConv {
        &self.layer
    }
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
        check_bias("conv2d", bias.map(|b| b.shape()), cout)?;
        let k = cin * kh * kw;
        let wt = PackedConv::pack(gpu, k, cout, |kk, co| weight.data()[co * k + kk])?;
        let mut conv = Self::from_device(
            gpu,
            wt,
            bias.map(|b| gpu.upload(b)).transpose()?,
            [cout, cin, kh, kw],
            stride,
            pad,
        )?;
        if winograd::applies(kh, kw, stride) {
            conv.winograd = Some(winograd::WinogradWeights::new(gpu, weight)?);
        }
        Ok(conv)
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
        let layer = PackedConv::from_device(
            "conv2d",
            gpu,
            wt,
            bias,
            [cin, cout, kh, kw],
            weight_shape,
            stride,
            pad,
        )?;
        Ok(GpuConv2d {
            layer,
            winograd: None,
            max_binding: gpu.max_binding(),
        })
    }

    /// The same layer with Winograd weights that the caller fills on the
    /// device (`WinogradWeights::record_transform`) before each forward, so
    /// the policy may choose Winograd; an error unless 3x3 stride 1.
    pub(crate) fn with_device_winograd(mut self, gpu: &Gpu) -> Result<Self> {
        if !winograd::applies(self.kh, self.kw, self.stride) {
            return Err(Error::op(
                "conv2d",
                format!(
                    "Winograd needs a 3x3 stride-1 layer, not {}x{} stride {:?}",
                    self.kh, self.kw, self.stride
                ),
            ));
        }
        self.winograd = Some(winograd::WinogradWeights::on_device(
            gpu, self.cin, self.cout,
        )?);
        Ok(self)
    }

    /// The Winograd weights, where the layer has them.
    pub(crate) fn winograd_weights(&self) -> Option<&winograd::WinogradWeights> {
        self.winograd.as_ref()
    }

    pub fn geom(&self, input: &[usize]) -> Result<ConvGeom> {
        let [n, _, h, w] = dims4("conv2d", input)?;
        ConvGeom::new(
            [n, self.cin, h, w],
            [self.cout, self.cin, self.kh, self.kw],
            self.stride,
            self.pad,
        )
    }

    /// What the kernel choice sees of this layer on an input of shape `input`.
    pub fn shape(&self, input: &[usize]) -> Result<ConvShape> {
        let g = self.geom(input)?;
        Ok(ConvShape {
            n: g.n,
            cin: g.cin,
            cout: g.cout,
            ho: g.ho,
            wo: g.wo,
            kh: g.kh,
            kw: g.kw,
            stride: g.stride,
            pad: g.pad,
            im2col_fits: self.im2col_fits(&g),
            winograd_weights: self.winograd.as_ref().is_some_and(|u| u.fits(&g)),
        })
    }

    /// The kernel `policy` chooses for this layer on an input of shape `input`.
    pub fn choose(&self, policy: &KernelPolicy, input: &[usize]) -> Result<ConvAlgo> {
        Ok(policy.conv(&self.shape(input)?))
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
        let g = self.geom(&x.tensor.shape)?;
        // Every kernel's K loop runs cin * kh * kw times at most.
        pass.gpu().check_loop_count(
            "conv2d",
            &format!("a {}x{} layer with {} input channels", g.kh, g.kw, g.cin),
            (g.cin * g.kh * g.kw) as u64,
        )?;
        pass.add_flop(2.0 * g.macs() as f64);
        if algo == ConvAlgo::Winograd {
            let u = self.winograd.as_ref().ok_or_else(|| {
                Error::op(
                    "conv2d",
                    format!(
                        "Winograd needs a 3x3 stride-1 layer with transformed weights (loaded \
                         from the host, or made on the device for training); this is {}x{} \
                         stride {:?}{}",
                        self.kh,
                        self.kw,
                        self.stride,
                        if winograd::applies(self.kh, self.kw, self.stride) {
                            " with weights packed on the device only"
                        } else {
                            ""
                        }
                    ),
                )
            })?;
            return winograd::record(
                pass,
                &g,
                u,
                self.bias.as_ref(),
                &self.placeholder,
                x,
                out,
                residual,
                act,
            );
        }
        if algo == ConvAlgo::Im2colGemm {
            return self.record_im2col(pass, &g, x, out, residual, act);
        }
        // Winograd and im2col returned above; the other kernels that cover
        // only some shapes are refused here, naming what they need.
        if !algo.applies(&self.shape(&x.tensor.shape)?) {
            let need = match algo {
                ConvAlgo::BlockedWide => "output rows of a multiple of 4 pixels",
                ConvAlgo::Gemm1x1 => {
                    "a 1x1 stride-1 unpadded convolution on maps of a multiple of 4 pixels"
                }
                _ => "a 1x1 stride-1 unpadded convolution",
            };
            return Err(Error::op(
                "conv2d",
                format!(
                    "{algo:?} needs {need}; this is {}x{} stride {:?} pad {:?} on {}x{} \
                     (output {}x{})",
                    self.kh, self.kw, self.stride, self.pad, g.h, g.w, g.ho, g.wo
                ),
            ));
        }
        let params = ConvParams::new(
            &g,
            self.cout_pad,
            x,
            out,
            residual,
            self.bias.is_some(),
            act,
        )?;
        let pixels = g.n * g.ho * g.wo;
        let groups = match algo {
            ConvAlgo::Direct => grid_1d(pass.gpu(), pixels * g.cout, WORKGROUP)?,
            // One workgroup per 64 pixels x 16 channels.
            ConvAlgo::RegisterTiled => grid_1d(
                pass.gpu(),
                pixels.div_ceil(WORKGROUP as usize) * self.cout.div_ceil(16),
                1,
            )?,
            ConvAlgo::Blocked | ConvAlgo::BlockedDeep | ConvAlgo::BlockedWide => {
                let block = match algo {
                    ConvAlgo::Blocked => BLOCKED,
                    ConvAlgo::BlockedDeep => BLOCKED_DEEP,
                    _ => BLOCKED_WIDE,
                };
                grid_1d(
                    pass.gpu(),
                    block.threads(g.n * g.ho, g.wo, self.cout),
                    WORKGROUP,
                )?
            }
            // One workgroup per 64 x 64 tile.
            ConvAlgo::WorkgroupTiled => grid_1d(
                pass.gpu(),
                pixels.div_ceil(64) * self.cout_pad.div_ceil(64),
                1,
            )?,
            ConvAlgo::Gemm1x1 | ConvAlgo::Gemm1x1Scalar => grid_1d(
                pass.gpu(),
                GEMM_1X1.threads(g.n, g.ho * g.wo, self.cout),
                WORKGROUP,
            )?,
            ConvAlgo::Winograd | ConvAlgo::Im2colGemm => unreachable!("recorded above"),
        };
        let bias = self.bias.as_ref().unwrap_or(&self.placeholder);
        let residual = residual.map_or(&self.placeholder, |r| r.channels().tensor);
        pass.dispatch(
            algo.kernel(),
            &params,
            &[x.tensor, &self.wt, bias, residual, out.tensor],
            groups,
        );
        Ok(())
    }

    /// Images per chunk of the im2col path: as many as fit one storage
    /// binding's column matrix `[images][cin * kh * kw][ho * wo]`; 0 when
    /// not even one does.
    fn im2col_images(&self, g: &ConvGeom) -> usize {
        (self.max_binding / im2col_bytes(g).max(1)).min(g.n as u64) as usize
    }

    /// Cap the im2col path's column matrix at `bytes` (it defaults to the
    /// adapter's largest storage binding): a batch then runs in more,
    /// smaller chunks, for devices short of memory.
    pub fn limit_im2col_bytes(&mut self, bytes: u64) {
        self.max_binding = self.max_binding.min(bytes);
    }

    fn im2col_fits(&self, g: &ConvGeom) -> bool {
        im2col_bytes(g) <= self.max_binding
    }

    /// The explicit-GEMM path: per chunk of images, `conv2d_im2col` writes
    /// the zero-padded column matrix, then the 1x1 GEMM kernel multiplies
    /// it by the packed weights (whose rows are already im2col's order) with
    /// the usual epilogue, into images `img0..` of the output.
    fn record_im2col(
        &self,
        pass: &mut Pass,
        g: &ConvGeom,
        x: Channels,
        out: Channels,
        residual: Option<Residual>,
        act: Activation,
    ) -> Result<()> {
        let chunk = self.im2col_images(g);
        if chunk == 0 {
            return Err(Error::op(
                "conv2d",
                format!(
                    "Im2colGemm: the column matrix of one image ({} x {} floats) does not fit a \
                     storage binding",
                    g.cin * g.kh * g.kw,
                    g.ho * g.wo
                ),
            ));
        }
        let params = ConvParams::new(g, self.cout_pad, x, out, residual, self.bias.is_some(), act)?;
        let k = g.cin * g.kh * g.kw;
        let pitch = (g.ho * g.wo).next_multiple_of(4);
        let columns = pass.scratch("im2col columns", &[chunk, k, pitch])?;
        let bias = self.bias.as_ref().unwrap_or(&self.placeholder);
        let res = residual.map_or(&self.placeholder, |r| r.channels().tensor);
        for img0 in (0..g.n).step_by(chunk) {
            let images = chunk.min(g.n - img0);
            let gather = ConvParams {
                geom: GeomParams {
                    n: images as u32,
                    ..params.geom
                },
                img0: img0 as u32,
                col_pitch: pitch as u32,
                ..params
            };
            pass.dispatch(
                CONV2D_IM2COL,
                &gather,
                &[x.tensor, &columns],
                grid_1d(pass.gpu(), images * k * g.ho * g.wo.div_ceil(16), WORKGROUP)?,
            );
            // The same layer as a 1x1 convolution of the columns, whose
            // "maps" are rows of `pitch` (h = 1, w = pitch) and whose
            // output maps are ho x wo.
            let multiply = ConvParams {
                geom: GeomParams {
                    n: images as u32,
                    cin: k as u32,
                    h: 1,
                    w: pitch as u32,
                    kh: 1,
                    kw: 1,
                    stride_h: 1,
                    stride_w: 1,
                    pad_h: 0,
                    pad_w: 0,
                    ..params.geom
                },
                in_c_offset: 0,
                in_c_total: k as u32,
                img0: img0 as u32,
                ..params
            };
            // The vec4 kernel stores vec4s of the output maps, so only maps
            // of 4k pixels; its column rows are whole vec4s either way.
            let kernel = if (g.ho * g.wo).is_multiple_of(4) {
                CONV2D_GEMM_1X1
            } else {
                CONV2D_GEMM_1X1_SCALAR
            };
            pass.dispatch(
                kernel,
                &multiply,
                &[&columns, &self.wt, bias, res, out.tensor],
                grid_1d(
                    pass.gpu(),
                    GEMM_1X1.threads(images, pitch, self.cout),
                    WORKGROUP,
                )?,
            );
        }
        Ok(())
    }
}
