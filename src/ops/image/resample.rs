//! Resizing: bilinear with half-pixel centres and no antialiasing (PyTorch
//! `F.interpolate(mode="bilinear", align_corners=False)`), and nearest
//! (`mode="nearest"`), to any output size. Channel 0 of the result is
//! multiplied by `u_scale` and channel 1 by `v_scale`, for flows. Bicubic
//! (`mode="bicubic"`, what Keypoint R-CNN's decoding resizes heatmaps with)
//! is CPU only: it runs on read-back heatmaps, one box at a time.

use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::channels::Channels;
use crate::ops::dispatch_linear;
use crate::ops::shape::dims4;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new(
    "resample.wgsl",
    include_str!("../../../shaders/resample.wgsl"),
);
pub const RESIZE_BILINEAR: Kernel = Kernel::new(&SHADER, "resize_bilinear");
pub const UPSAMPLE_NEAREST: Kernel = Kernel::new(&SHADER, "upsample_nearest");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[RESIZE_BILINEAR, UPSAMPLE_NEAREST];

/// How values are interpolated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Filter {
    Bilinear,
    Nearest,
}

/// Per-channel multipliers of a resize: `[u_scale, v_scale]` for channels 0
/// and 1, the rest unscaled.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlowScale(pub f32, pub f32);

impl FlowScale {
    pub const NONE: FlowScale = FlowScale(1.0, 1.0);

    fn of(self, c: usize) -> f64 {
        match c {
            0 => self.0 as f64,
            1 => self.1 as f64,
            _ => 1.0,
        }
    }
}

/// Source index and weight of the two bilinear neighbours along one axis,
/// with the coordinate in f32 as PyTorch computes it.
fn bilinear_taps(dst: usize, input: usize, output: usize) -> (usize, usize, f64) {
    let scale = input as f32 / output as f32;
    let src = (scale * (dst as f32 + 0.5) - 0.5).max(0.0);
    let i0 = (src as usize).min(input - 1);
    let i1 = (i0 + 1).min(input - 1);
    (i0, i1, (src - i0 as f32) as f64)
}

fn nearest_index(dst: usize, input: usize, output: usize) -> usize {
    let scale = input as f32 / output as f32;
    ((dst as f32 * scale).floor() as usize).min(input - 1)
}

/// CPU reference: resize `[N, C, H, W]` to `[N, C, ho, wo]`.
pub fn resize_ref(
    x: &Tensor,
    ho: usize,
    wo: usize,
    filter: Filter,
    scale: FlowScale,
) -> Result<Tensor> {
    let [n, c, h, w] = dims4("resize", x.shape())?;
    if h == 0 || w == 0 || ho == 0 || wo == 0 {
        return Err(Error::op(
            "resize",
            format!("cannot resize {:?} to {ho}x{wo}", x.shape()),
        ));
    }
    let mut out = Tensor::zeros(&[n, c, ho, wo]);
    for plane in 0..n * c {
        let src = &x.data()[plane * h * w..][..h * w];
        let s = scale.of(plane % c);
        for oy in 0..ho {
            for ox in 0..wo {
                let v = match filter {
                    Filter::Bilinear => {
                        let (y0, y1, ly) = bilinear_taps(oy, h, ho);
                        let (x0, x1, lx) = bilinear_taps(ox, w, wo);
                        let at = |y: usize, xx: usize| src[y * w + xx] as f64;
                        (1.0 - ly) * ((1.0 - lx) * at(y0, x0) + lx * at(y0, x1))
                            + ly * ((1.0 - lx) * at(y1, x0) + lx * at(y1, x1))
                    }
                    Filter::Nearest => {
                        src[nearest_index(oy, h, ho) * w + nearest_index(ox, w, wo)] as f64
                    }
                };
                out.data_mut()[(plane * ho + oy) * wo + ox] = (v * s) as f32;
            }
        }
    }
    Ok(out)
}

/// PyTorch's bicubic convolution constant.
const CUBIC_A: f32 = -0.75;

/// The four source indices (clamped to the border) and weights along one
/// axis of output index `dst`, in f32 as PyTorch's CPU kernel: source
/// position `scale * (dst + 0.5) - 0.5` unclamped, index its floor (at most
/// `input - 1`), `t` the rest clamped to 0..1.
fn bicubic_taps(dst: usize, input: usize, output: usize) -> ([usize; 4], [f32; 4]) {
    let scale = input as f32 / output as f32;
    let real = scale * (dst as f32 + 0.5) - 0.5;
    let index = (real.floor() as i64).min(input as i64 - 1);
    let t = (real - index as f32).clamp(0.0, 1.0);
    let near = |x: f32| ((CUBIC_A + 2.0) * x - (CUBIC_A + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((CUBIC_A * x - 5.0 * CUBIC_A) * x + 8.0 * CUBIC_A) * x - 4.0 * CUBIC_A;
    let weights = [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)];
    let idx = [0, 1, 2, 3].map(|j| (index - 1 + j).clamp(0, input as i64 - 1) as usize);
    (idx, weights)
}

/// CPU only: bicubic resize of `[N, C, H, W]` to `[N, C, ho, wo]` (PyTorch
/// `mode="bicubic", align_corners=False`), each output the weighted sum over
/// its 4 rows of the weighted sums over 4 columns, in f32 in PyTorch's order.
pub fn resize_bicubic_ref(x: &Tensor, ho: usize, wo: usize) -> Result<Tensor> {
    let [n, c, h, w] = dims4("resize", x.shape())?;
    if h == 0 || w == 0 || ho == 0 || wo == 0 {
        return Err(Error::op(
            "resize",
            format!("cannot resize {:?} to {ho}x{wo}", x.shape()),
        ));
    }
    let cols: Vec<_> = (0..wo).map(|o| bicubic_taps(o, w, wo)).collect();
    let rows: Vec<_> = (0..ho).map(|o| bicubic_taps(o, h, ho)).collect();
    let mut out = Tensor::zeros(&[n, c, ho, wo]);
    let mut across = vec![0f32; h * wo];
    for plane in 0..n * c {
        let src = &x.data()[plane * h * w..][..h * w];
        // Each source row interpolated across first: the sum PyTorch takes inside.
        for y in 0..h {
            for (ox, (xi, xw)) in cols.iter().enumerate() {
                let row = &src[y * w..][..w];
                let mut t = row[xi[0]] * xw[0];
                for j in 1..4 {
                    t += row[xi[j]] * xw[j];
                }
                across[y * wo + ox] = t;
            }
        }
        let dst = &mut out.data_mut()[plane * ho * wo..][..ho * wo];
        for (oy, (yi, yw)) in rows.iter().enumerate() {
            for ox in 0..wo {
                let mut v = across[yi[0] * wo + ox] * yw[0];
                for j in 1..4 {
                    v += across[yi[j] * wo + ox] * yw[j];
                }
                dst[oy * wo + ox] = v;
            }
        }
    }
    Ok(out)
}

/// Mirrors `ResampleParams` in shaders/resample.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ResampleParams {
    pub n: u32,
    pub c: u32,
    pub h: u32,
    pub w: u32,
    pub ho: u32,
    pub wo: u32,
    pub in_c_offset: u32,
    pub in_c_total: u32,
    pub out_c_offset: u32,
    pub out_c_total: u32,
    pub scale_y: f32,
    pub scale_x: f32,
    pub u_scale: f32,
    pub v_scale: f32,
    pub _pad0: u32,
    pub _pad1: u32,
}

/// Resize a channel range of `x` into a channel range of `out`, whose
/// spatial size is the target.
pub fn resize_into(
    pass: &mut Pass,
    x: Channels,
    out: Channels,
    filter: Filter,
    scale: FlowScale,
) -> Result<()> {
    let [n, xc, h, w] = dims4("resize", &x.tensor.shape)?;
    let [on, oc, ho, wo] = dims4("resize", &out.tensor.shape)?;
    if on != n
        || x.count != out.count
        || x.offset + x.count > xc
        || out.offset + out.count > oc
        || h * w * ho * wo == 0
    {
        return Err(Error::op(
            "resize",
            format!(
                "channels {}..{} of {:?} cannot be resized into channels {}..{} of {:?}",
                x.offset,
                x.offset + x.count,
                x.tensor.shape,
                out.offset,
                out.offset + out.count,
                out.tensor.shape
            ),
        ));
    }
    if x.tensor.buffer == out.tensor.buffer {
        return Err(Error::op(
            "resize",
            "the output must be a different tensor from the input",
        ));
    }
    let params = ResampleParams {
        n: n as u32,
        c: x.count as u32,
        h: h as u32,
        w: w as u32,
        ho: ho as u32,
        wo: wo as u32,
        in_c_offset: x.offset as u32,
        in_c_total: xc as u32,
        out_c_offset: out.offset as u32,
        out_c_total: oc as u32,
        scale_y: h as f32 / ho as f32,
        scale_x: w as f32 / wo as f32,
        u_scale: scale.0,
        v_scale: scale.1,
        _pad0: 0,
        _pad1: 0,
    };
    let kernel = match filter {
        Filter::Bilinear => RESIZE_BILINEAR,
        Filter::Nearest => UPSAMPLE_NEAREST,
    };
    let len = n * x.count * ho * wo;
    dispatch_linear(pass, kernel, &params, &[x.tensor, out.tensor], len)
}

/// Resize all of `x` into a new `[N, C, ho, wo]` tensor.
pub fn resize(
    pass: &mut Pass,
    x: &GpuTensor,
    ho: usize,
    wo: usize,
    filter: Filter,
    scale: FlowScale,
) -> Result<GpuTensor> {
    let [n, c, _, _] = dims4("resize", &x.shape)?;
    let out = pass.gpu().alloc(&[n, c, ho, wo])?;
    resize_into(pass, Channels::all(x), Channels::all(&out), filter, scale)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bicubic_matches_pytorch_on_a_small_map() {
        // F.interpolate((arange(12.) ** 2).reshape(1, 1, 3, 4), size=(5, 7),
        // mode="bicubic", align_corners=False), torch 2.16, to 5 decimals:
        // the border clamps and the overshoot of A = -0.75 included.
        let want = [
            -1.55902, -1.59421, -1.42037, -0.563, 1.27324, 3.85524, 5.57989, 2.40198, 3.6142,
            5.82281, 8.66902, 12.4941, 17.11087, 20.08293, 15.10706, 18.39021, 23.97694, 30.125,
            37.25193, 45.24681, 50.28981, 45.09217, 50.44624, 59.41109, 68.861, 79.28979, 90.66278,
            97.77673, 66.84517, 73.44663, 84.44626, 95.88501, 108.30264, 121.71039, 130.07176,
        ];
        let x = Tensor::from_fn(&[1, 1, 3, 4], |i| (i * i) as f32);
        let y = resize_bicubic_ref(&x, 5, 7).unwrap();
        for (i, (g, w)) in y.data().iter().zip(want).enumerate() {
            assert!((g - w).abs() < 1e-4, "{i}: {g} against {w}");
        }
    }

    #[test]
    fn bicubic_weights_sum_to_one_and_identity_is_exact() {
        for (dst, input, output) in [(0, 56, 131), (7, 56, 57), (130, 56, 131), (3, 5, 5)] {
            let (_, w) = bicubic_taps(dst, input, output);
            assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6, "{w:?}");
        }
        let x = Tensor::random(&[2, 3, 5, 7], 3, -1.0, 1.0);
        let y = resize_bicubic_ref(&x, 5, 7).unwrap();
        assert_eq!(x.data(), y.data());
    }
}
