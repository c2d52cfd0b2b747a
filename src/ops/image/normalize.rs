//! FlowNet2's input normalisation: subtract the per-channel mean over both
//! frames and all pixels (per sample), divide by `rgb_max` (255).

use crate::engine::{grid_1d, GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::channels::Channels;
use crate::ops::dispatch_linear;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new(
    "normalize.wgsl",
    include_str!("../../../shaders/normalize.wgsl"),
);
pub const CHANNEL_MEAN: Kernel = Kernel::new(&SHADER, "channel_mean");
pub const NORMALIZE_FRAMES: Kernel = Kernel::new(&SHADER, "normalize_frames");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[CHANNEL_MEAN, NORMALIZE_FRAMES];

/// `[N, 3, 2, H, W]`, or an error naming the expected layout.
pub fn frame_pair_dims(shape: &[usize]) -> Result<[usize; 3]> {
    match shape {
        [n, 3, 2, h, w] if *n > 0 && *h > 0 && *w > 0 => Ok([*n, *h, *w]),
        _ => Err(Error::op(
            "normalize",
            format!("expected frame pairs [N, 3, 2, H, W] (RGB, two frames), got {shape:?}"),
        )),
    }
}

/// CPU reference: `[N, 3, 2, H, W]` -> `[N, 6, H, W]`, x0's three channels
/// then x1's, each `(v - mean) / rgb_max`, the mean in f64.
pub fn normalize_ref(x: &Tensor, rgb_max: f32) -> Result<Tensor> {
    let [n, h, w] = frame_pair_dims(x.shape())?;
    let hw = h * w;
    let mut out = Tensor::zeros(&[n, 6, h, w]);
    for b in 0..n {
        for c in 0..3 {
            let plane = &x.data()[(b * 3 + c) * 2 * hw..][..2 * hw];
            let mean = (plane.iter().map(|&v| v as f64).sum::<f64>() / plane.len() as f64) as f32;
            for f in 0..2 {
                let dst = &mut out.data_mut()[(b * 6 + f * 3 + c) * hw..][..hw];
                for (d, &v) in dst.iter_mut().zip(&plane[f * hw..][..hw]) {
                    *d = (v - mean) / rgb_max;
                }
            }
        }
    }
    Ok(out)
}

/// Mirrors `NormalizeParams` in shaders/normalize.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct NormalizeParams {
    pub n: u32,
    pub h: u32,
    pub w: u32,
    pub out_c_offset: u32,
    pub out_c_total: u32,
    pub rgb_max: f32,
    pub _pad0: u32,
    pub _pad1: u32,
}

/// The `[N * 3]` channel means of frame pairs `[N, 3, 2, H, W]` (or the same
/// memory as `[N, 6, H, W]`, channel `c * 2 + f`).
pub fn channel_means(pass: &mut Pass, frames: &GpuTensor, n: usize) -> Result<GpuTensor> {
    let means = pass.gpu().alloc(&[n * 3])?;
    channel_means_into(pass, frames, &means)?;
    Ok(means)
}

/// `channel_means` into an existing `[N * 3]` tensor.
pub fn channel_means_into(pass: &mut Pass, frames: &GpuTensor, means: &GpuTensor) -> Result<()> {
    let (len, n) = (frames.len(), means.len() / 3);
    if n == 0 || !means.len().is_multiple_of(3) || !len.is_multiple_of(6 * n) {
        return Err(Error::op(
            "normalize",
            format!(
                "{len} values are not {} frame pairs of 3 channels",
                means.len() as f64 / 3.0
            ),
        ));
    }
    let params = NormalizeParams {
        n: n as u32,
        h: 1,
        w: (len / (6 * n)) as u32,
        ..Default::default()
    };
    let groups = grid_1d(pass.gpu(), n * 3, 1)?;
    pass.dispatch(CHANNEL_MEAN, &params, &[frames, means], groups);
    Ok(())
}

/// Write the normalised frames (x0 then x1, 6 channels) into `out`.
/// `frames` is `[N, 3, 2, H, W]` or its `[N, 6, H, W]` view; `means` from
/// `channel_means`.
pub fn normalize_into(
    pass: &mut Pass,
    frames: &GpuTensor,
    means: &GpuTensor,
    out: Channels,
    rgb_max: f32,
) -> Result<()> {
    let os = &out.tensor.shape;
    let (n, h, w) = match os.as_slice() {
        [n, c, h, w] if out.count == 6 && out.offset + 6 <= *c => (*n, *h, *w),
        _ => {
            return Err(Error::op(
                "normalize",
                format!(
                    "output channels {}..{} of {os:?} cannot hold two RGB frames",
                    out.offset,
                    out.offset + out.count
                ),
            ))
        }
    };
    if frames.len() != n * 6 * h * w || means.len() != n * 3 {
        return Err(Error::op(
            "normalize",
            format!(
                "frames of shape {:?} and means of shape {:?} do not fit an output of {os:?}",
                frames.shape, means.shape
            ),
        ));
    }
    let params = NormalizeParams {
        n: n as u32,
        h: h as u32,
        w: w as u32,
        out_c_offset: out.offset as u32,
        out_c_total: os[1] as u32,
        rgb_max,
        ..Default::default()
    };
    dispatch_linear(
        pass,
        NORMALIZE_FRAMES,
        &params,
        &[frames, means, out.tensor],
        n * 6 * h * w,
    )
}
