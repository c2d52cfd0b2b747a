//! Convolutions: the forward kernels (direct, blocked, GEMM, Winograd), the
//! transposed convolution, the gradients training needs, and the policy
//! that picks a kernel per layer.

pub mod conv2d;
pub mod deconv2d;
pub mod grad;
pub mod policy;
pub mod weight_grad;
pub mod winograd;

use crate::engine::{Gpu, GpuTensor, Kernel};
use crate::error::{Error, Result};
use crate::ops::channels::{check_slice, packed_channels, Channels, Residual};
use crate::ops::placeholder;
use crate::ops::shape::{check_bias, ConvGeom};

/// The family's kernels, shader by shader.
pub const KERNELS: &[&[Kernel]] = &[
    conv2d::KERNELS,
    deconv2d::KERNELS,
    winograd::KERNELS,
    weight_grad::KERNELS,
];

/// A convolution's geometry as the convolution shaders read it: the leading
/// members of `ConvParams`, `ConvGradParams` and `WinogradParams`, whose
/// WGSL text tools/unrolled_wgsl.rs writes from one list (`GEOMETRY`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GeomParams {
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
}

impl GeomParams {
    pub fn new(g: &ConvGeom) -> Self {
        GeomParams {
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
        }
    }
}

/// What a convolution and a transposed convolution keep on the device: the
/// weight packed as `[cin * kh * kw, packed_channels(cout)]` (row
/// `(ci * kh + ky) * kw + kx` holds the `cout` weights of that input channel
/// and tap, zero padded, so any channel tile is whole vec4 loads), the bias
/// and the layer's sizes. `GpuConv2d` and `GpuDeconv2d` dereference to it.
#[derive(Clone)]
pub struct PackedConv {
    pub(crate) wt: GpuTensor,
    pub(crate) bias: Option<GpuTensor>,
    /// Bound where the bias or the residual is absent.
    pub(crate) placeholder: GpuTensor,
    pub cin: usize,
    pub cout: usize,
    pub kh: usize,
    pub kw: usize,
    pub(crate) cout_pad: usize,
    pub stride: (usize, usize),
    pub pad: (usize, usize),
}

impl PackedConv {
    /// Pack a host weight: row `row`, column `co` is `weight(row, co)`.
    pub(crate) fn pack(
        gpu: &Gpu,
        rows: usize,
        cout: usize,
        weight: impl Fn(usize, usize) -> f32,
    ) -> Result<GpuTensor> {
        let cout_pad = packed_channels(cout);
        let mut wt = vec![0f32; rows * cout_pad];
        for (row, packed) in wt.chunks_exact_mut(cout_pad).enumerate() {
            for (co, v) in packed[..cout].iter_mut().enumerate() {
                *v = weight(row, co);
            }
        }
        gpu.upload_slice(&[rows, cout_pad], &wt)
    }

    /// Over `wt` packed already (on the device by `TrainConv2d`, or by
    /// `pack`) for a layer of `cin` inputs, `cout` outputs and a `kh x kw`
    /// kernel; `weight_shape`, the PyTorch weight it was packed from, names
    /// it in errors.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn from_device(
        op: &'static str,
        gpu: &Gpu,
        wt: GpuTensor,
        bias: Option<GpuTensor>,
        [cin, cout, kh, kw]: [usize; 4],
        weight_shape: [usize; 4],
        stride: (usize, usize),
        pad: (usize, usize),
    ) -> Result<Self> {
        let rows = cin * kh * kw;
        let cout_pad = packed_channels(cout);
        if wt.shape != [rows, cout_pad] {
            return Err(Error::op(
                op,
                format!(
                    "packed weight of shape {:?}, expected [{rows}, {cout_pad}] for a \
                     {weight_shape:?} weight",
                    wt.shape
                ),
            ));
        }
        check_bias(op, bias.as_ref().map(|b| b.shape.as_slice()), cout)?;
        Ok(PackedConv {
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
        })
    }
}

/// That the input, output and residual slices fit `g` and the residual is
/// not the output; the residual's channels.
pub(crate) fn check_slices<'t>(
    g: &ConvGeom,
    x: &Channels,
    out: &Channels,
    residual: Option<Residual<'t>>,
) -> Result<Option<Channels<'t>>> {
    let op = g.op();
    check_slice(op, "input", x, g.cin, None)?;
    check_slice(op, "output", out, g.cout, Some([g.n, g.ho, g.wo]))?;
    let res = residual.map(|r| r.channels());
    if let Some(r) = res {
        check_slice(op, "residual", &r, g.cout, Some([g.n, g.ho, g.wo]))?;
        if r.tensor.buffer == out.tensor.buffer {
            return Err(Error::op(
                op,
                "the residual must be a different tensor from the output",
            ));
        }
    }
    Ok(res)
}
