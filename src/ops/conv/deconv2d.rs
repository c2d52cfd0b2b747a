//! Transposed 2-D convolution (PyTorch `ConvTranspose2d`, weight layout
//! `[cin, cout, kh, kw]`, dilation 1; the GPU kernels take an output
//! padding, which is how a convolution's input gradient gets its size).

use super::conv2d::{ConvParams, DECONV_BLOCKED};
use super::PackedConv;
use crate::engine::{grid_1d, Gpu, GpuTensor, Kernel, Pass, Shader, WORKGROUP};
use crate::error::{Error, Result};
use crate::ops::channels::{for_each_plane, Channels};
use crate::ops::shape::{check_bias, dims4, ConvGeom};
use crate::ops::Activation;
use crate::tensor::Tensor;

use super::policy::DeconvAlgo;

pub const SHADER: Shader = Shader::new(
    "deconv2d.wgsl",
    include_str!("../../../shaders/deconv2d.wgsl"),
);
/// ConvTranspose2d, one invocation per output element (the reference).
pub const DECONV2D_DIRECT: Kernel = Kernel::new(&SHADER, "deconv2d_direct");
/// ConvTranspose2d split by output phase, 16 channels per workgroup.
pub const DECONV2D_REGISTER_TILED: Kernel = Kernel::new(&SHADER, "deconv2d_register_tiled");
/// ConvTranspose2d split by phase, 32 channels x 8 pixels per invocation.
pub const DECONV2D_BLOCKED: Kernel = Kernel::new(&SHADER, "deconv2d_blocked");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[DECONV2D_DIRECT, DECONV2D_REGISTER_TILED, DECONV2D_BLOCKED];

impl DeconvAlgo {
    /// The kernel dispatched for this algorithm.
    pub fn kernel(self) -> Kernel {
        match self {
            DeconvAlgo::Direct => DECONV2D_DIRECT,
            DeconvAlgo::RegisterTiled => DECONV2D_REGISTER_TILED,
            DeconvAlgo::Blocked => DECONV2D_BLOCKED,
        }
    }
}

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
    let g = ConvGeom::transposed(
        dims4("deconv2d", x.shape())?,
        dims4("deconv2d", weight.shape())?,
        stride,
        pad,
        (0, 0),
    )?;
    check_bias("deconv2d", bias.map(|b| b.shape()), g.cout)?;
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

/// A transposed convolution whose weights live on the device, transposed
/// to `[cin*kh*kw][cout_pad]` once at load time (or packed there on the
/// device by `TrainConv2d`). Clones share the device buffers.
#[derive(Clone)]
pub struct GpuDeconv2d {
    layer: PackedConv,
    /// Extra output rows and columns (see `with_output_padding`).
    pub output_padding: (usize, usize),
}

/// The packed weight, bias and sizes: `deconv.cout`, `deconv.stride`.
impl std::ops::Deref for GpuDeconv2d {
    type Target = PackedConv;
    fn deref(&self) -> &PackedConv {
        &self.layer
    }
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
        check_bias("deconv2d", bias.map(|b| b.shape()), cout)?;
        let taps = kh * kw;
        let wt = PackedConv::pack(gpu, cin * taps, cout, |row, co| {
            let (ci, t) = (row / taps, row % taps);
            weight.data()[(ci * cout + co) * taps + t]
        })?;
        Self::from_device(
            gpu,
            wt,
            bias.map(|b| gpu.upload(b)).transpose()?,
            [cin, cout, kh, kw],
            stride,
            pad,
        )
    }

    /// Over a packed weight already on the device (`PackedConv`'s layout);
    /// `weight_shape` is the PyTorch `[cin, cout, kh, kw]` it was packed from.
    pub fn from_device(
        gpu: &Gpu,
        wt: GpuTensor,
        bias: Option<GpuTensor>,
        weight_shape: [usize; 4],
        stride: (usize, usize),
        pad: (usize, usize),
    ) -> Result<Self> {
        let layer = PackedConv::from_device(
            "deconv2d",
            gpu,
            wt,
            bias,
            weight_shape,
            weight_shape,
            stride,
            pad,
        )?;
        Ok(GpuDeconv2d {
            layer,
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

    pub fn geom(&self, input: &[usize]) -> Result<ConvGeom> {
        let [n, _, h, w] = dims4("deconv2d", input)?;
        ConvGeom::transposed(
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
        let g = self.geom(&x.tensor.shape)?;
        // The deconv kernels still nest their ci, ky and kx loops: about two
        // of the driver's loop counts per iteration of each (6 per input
        // channel measured on a 1x1 convolution), bounded here by all kh x kw
        // taps although a phase visits fewer.
        pass.gpu().check_loop_count(
            "conv_transpose2d",
            &format!("a {}x{} layer with {} input channels", g.kh, g.kw, g.cin),
            2 * g.cin as u64 * (1 + g.kh + g.kh * g.kw) as u64,
        )?;
        let params = ConvParams::new(&g, self.cout_pad, x, out, None, self.bias.is_some(), act)?;
        let (qh, qw) = (params.qh as usize, params.qw as usize);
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
            // Each output phase is its own grid of qh x qw outputs.
            DeconvAlgo::Blocked => grid_1d(
                pass.gpu(),
                DECONV_BLOCKED.threads(g.n * qh * g.stride.0 * g.stride.1, qw, g.cout),
                WORKGROUP,
            )?,
        };
        let bias = self.bias.as_ref().unwrap_or(&self.placeholder);
        pass.add_flop(2.0 * g.macs() as f64);
        pass.dispatch(
            algo.kernel(),
            &params,
            &[x.tensor, &self.wt, bias, out.tensor],
            groups,
        );
        Ok(())
    }
}
