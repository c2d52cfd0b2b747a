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

/// The geometry of one 2-D convolution or, with `transposed`, of one
/// ConvTranspose2d. The weight is `[cout, cin, kh, kw]` for a convolution
/// and `[cin, cout, kh, kw]` for a transposed one, as in PyTorch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeom {
    pub transposed: bool,
    pub n: usize,
    pub cin: usize,
    pub h: usize,
    pub w: usize,
    pub cout: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: (usize, usize),
    pub pad: (usize, usize),
    /// Extra output rows and columns at the bottom and right (transposed
    /// only; zero for a convolution).
    pub output_padding: (usize, usize),
    pub ho: usize,
    pub wo: usize,
}

impl ConvGeom {
    /// A convolution.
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
        Ok(ConvGeom {
            transposed: false,
            n,
            cin,
            h,
            w,
            cout,
            kh,
            kw,
            stride,
            pad,
            output_padding: (0, 0),
            ho: window_out("conv2d", h, kh, stride.0, pad.0)?,
            wo: window_out("conv2d", w, kw, stride.1, pad.1)?,
        })
    }

    /// A transposed convolution with `output_padding` extra rows and columns.
    pub fn transposed(
        input: [usize; 4],
        weight: [usize; 4],
        stride: (usize, usize),
        pad: (usize, usize),
        output_padding: (usize, usize),
    ) -> Result<Self> {
        let [n, cin, h, w] = input;
        let [wcin, cout, kh, kw] = weight;
        if cin != wcin {
            return Err(Error::op(
                "deconv2d",
                format!(
                    "input has {cin} channels but the weight [cin, cout, kh, kw] expects {wcin}"
                ),
            ));
        }
        Ok(ConvGeom {
            transposed: true,
            n,
            cin,
            h,
            w,
            cout,
            kh,
            kw,
            stride,
            pad,
            output_padding,
            ho: deconv_out("deconv2d", h, kh, stride.0, pad.0, output_padding.0)?,
            wo: deconv_out("deconv2d", w, kw, stride.1, pad.1, output_padding.1)?,
        })
    }

    /// The op's name in errors.
    pub fn op(&self) -> &'static str {
        if self.transposed {
            "deconv2d"
        } else {
            "conv2d"
        }
    }

    pub fn output_shape(&self) -> [usize; 4] {
        [self.n, self.cout, self.ho, self.wo]
    }

    /// An error naming `op` unless `shape` is this convolution's output
    /// shape (what an output gradient must have).
    pub fn expect_output(&self, op: &'static str, shape: &[usize]) -> Result<()> {
        if shape != self.output_shape() {
            return Err(Error::op(
                op,
                format!(
                    "output gradient of shape {shape:?}, but a [{}, {}, {}, {}] input and a \
                     {}x{} kernel with stride {:?} and padding {:?} give {:?}",
                    self.n,
                    self.cin,
                    self.h,
                    self.w,
                    self.kh,
                    self.kw,
                    self.stride,
                    self.pad,
                    self.output_shape()
                ),
            ));
        }
        Ok(())
    }

    /// Multiply-adds of the whole convolution; for a transposed one those
    /// that land inside the output (taps cropped by the padding are not
    /// counted).
    pub fn macs(&self) -> u64 {
        if !self.transposed {
            return (self.n * self.cout * self.ho * self.wo) as u64
                * (self.cin * self.kh * self.kw) as u64;
        }
        let taps = |out: usize, k: usize, s: usize, p: usize, inp: usize| -> u64 {
            let mut t = 0u64;
            for o in 0..out {
                for kk in 0..k {
                    let v = o as isize + p as isize - kk as isize;
                    if v >= 0 && (v as usize).is_multiple_of(s) && (v as usize / s) < inp {
                        t += 1;
                    }
                }
            }
            t
        };
        let ty = taps(self.ho, self.kh, self.stride.0, self.pad.0, self.h);
        let tx = taps(self.wo, self.kw, self.stride.1, self.pad.1, self.w);
        (self.n * self.cin * self.cout) as u64 * ty * tx
    }
}

/// That `bias`, if given, has the shape `[cout]`.
pub fn check_bias(op: &'static str, bias: Option<&[usize]>, cout: usize) -> Result<()> {
    match bias {
        Some(shape) if shape != [cout] => Err(Error::op(
            op,
            format!("bias shape {shape:?}, expected [{cout}]"),
        )),
        _ => Ok(()),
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

/// Output length of a transposed convolution along one axis (PyTorch's
/// formula with dilation 1): `(input - 1) * stride + kernel - 2 * pad +
/// output_padding`, where the output padding (less than the stride) picks
/// one of the `stride` input sizes a convolution maps to `input`.
pub fn deconv_out(
    op: &'static str,
    input: usize,
    kernel: usize,
    stride: usize,
    pad: usize,
    output_padding: usize,
) -> Result<usize> {
    if stride == 0 || kernel == 0 || input == 0 {
        return Err(Error::op(
            op,
            format!("input {input}, kernel {kernel} and stride {stride} must be positive"),
        ));
    }
    if output_padding >= stride {
        return Err(Error::op(
            op,
            format!("output padding {output_padding} must be smaller than the stride {stride}"),
        ));
    }
    let full = (input - 1) * stride + kernel + output_padding;
    if full <= 2 * pad {
        return Err(Error::op(
            op,
            format!("padding {pad} leaves no output for input {input} and kernel {kernel}"),
        ));
    }
    Ok(full - 2 * pad)
}

/// The geometry of a FlowNet correlation with kernel 1, stride 1 on the
/// first input and zero padding equal to the maximum displacement, so the
/// output has the input's spatial size.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CorrelationGeom {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub max_disp: usize,
    pub stride2: usize,
    /// Displacements per axis: `2 * max_disp / stride2 + 1`.
    pub grid: usize,
}

impl CorrelationGeom {
    pub fn new(a: &[usize], b: &[usize], max_disp: usize, stride2: usize) -> Result<Self> {
        let [n, c, h, w] = dims4("correlation", a)?;
        if a != b {
            return Err(Error::op(
                "correlation",
                format!("the two feature maps differ in shape: {a:?} and {b:?}"),
            ));
        }
        if stride2 == 0 || !max_disp.is_multiple_of(stride2) {
            return Err(Error::op(
                "correlation",
                format!("max displacement {max_disp} must be a multiple of the stride {stride2}"),
            ));
        }
        if c == 0 || h == 0 || w == 0 {
            return Err(Error::op("correlation", format!("empty feature map {a:?}")));
        }
        Ok(CorrelationGeom {
            n,
            c,
            h,
            w,
            max_disp,
            stride2,
            grid: 2 * (max_disp / stride2) + 1,
        })
    }

    pub fn channels(&self) -> usize {
        self.grid * self.grid
    }

    pub fn output_shape(&self) -> [usize; 4] {
        [self.n, self.channels(), self.h, self.w]
    }

    pub fn macs(&self) -> u64 {
        (self.n * self.channels() * self.h * self.w) as u64 * self.c as u64
    }
}

/// The nearest multiple of 64 (at least 64; halves round up), the size
/// FlowNet2 runs at.
pub fn nearest_multiple_of_64(x: usize) -> usize {
    (((x + 32) / 64).max(1)) * 64
}
