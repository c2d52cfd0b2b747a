//! Output sizes, shared by the CPU references and the GPU launchers so the
//! two cannot disagree.

use crate::error::{Error, Result};

/// Output length of a convolution or pooling window along one axis
/// (PyTorch's formula, dilation 1, floor rounding).
pub fn window_out(
    op: &'static str,
    input: usize,
    kernel: usize,
    stride: usize,
    pad: usize,
) -> Result<usize> {
    if stride == 0 || kernel == 0 {
        return Err(Error::op(
            op,
            format!("kernel {kernel} and stride {stride} must be positive"),
        ));
    }
    let padded = input + 2 * pad;
    if padded < kernel {
        return Err(Error::op(
            op,
            format!("input of {input} (padded {padded}) is smaller than the kernel {kernel}"),
        ));
    }
    Ok((padded - kernel) / stride + 1)
}

/// The geometry of one 2-D convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dGeom {
    pub n: usize,
    pub cin: usize,
    pub h: usize,
    pub w: usize,
    pub cout: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: (usize, usize),
    pub pad: (usize, usize),
    pub ho: usize,
    pub wo: usize,
}

impl Conv2dGeom {
    pub fn new(
        input: [usize; 4],
        weight: [usize; 4],
        stride: (usize, usize),
        pad: (usize, usize),
    ) -> Result<Self> {
        let [n, cin, h, w] = input;
        let [cout, wcin, kh, kw] = weight;
        if cin != wcin {
            return Err(Error::op(
                "conv2d",
                format!("input has {cin} channels but the weight expects {wcin}"),
            ));
        }
        let ho = window_out("conv2d", h, kh, stride.0, pad.0)?;
        let wo = window_out("conv2d", w, kw, stride.1, pad.1)?;
        Ok(Conv2dGeom {
            n,
            cin,
            h,
            w,
            cout,
            kh,
            kw,
            stride,
            pad,
            ho,
            wo,
        })
    }

    pub fn output_shape(&self) -> [usize; 4] {
        [self.n, self.cout, self.ho, self.wo]
    }

    /// Multiply-adds of the whole convolution.
    pub fn macs(&self) -> u64 {
        (self.n * self.cout * self.ho * self.wo) as u64 * (self.cin * self.kh * self.kw) as u64
    }
}

/// Shape as exactly four dimensions, or an error naming the op.
pub fn dims4(op: &'static str, shape: &[usize]) -> Result<[usize; 4]> {
    shape.try_into().map_err(|_| {
        Error::op(
            op,
            format!("expected a 4-D NCHW tensor, got shape {shape:?}"),
        )
    })
}
