//! FlowNet's correlation layer (the `Correlation` CUDA module of the public
//! PyTorch port with kernel 1, stride1 1, pad = max displacement): for each
//! displacement (dy outer, dx inner, both `-max..=max` in steps of
//! `stride2`), the channel-mean of `a[c, y, x] * b[c, y + dy, x + dx]`, zero
//! outside `b`.

use crate::engine::{grid_1d, GpuTensor, Kernel, Pass, Shader};
use crate::error::Result;
use crate::ops::channels::check_slice;
use crate::ops::channels::Channels;
use crate::ops::shape::CorrelationGeom;
use crate::ops::Activation;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new(
    "correlation.wgsl",
    include_str!("../../../shaders/correlation.wgsl"),
);
pub const CORRELATION: Kernel = Kernel::new(&SHADER, "correlation");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[CORRELATION];

/// Displacements per dx group in the shader (`DX_GROUP`).
const DX_GROUP: usize = 7;

/// CPU reference with f64 accumulation; `[N, C, H, W]` x2 -> `[N, grid^2, H, W]`.
pub fn correlation_ref(a: &Tensor, b: &Tensor, max_disp: usize, stride2: usize) -> Result<Tensor> {
    let g = CorrelationGeom::new(a.shape(), b.shape(), max_disp, stride2)?;
    let (h, w, hw) = (g.h, g.w, g.h * g.w);
    let r = (max_disp / stride2) as isize;
    let mut out = Tensor::zeros(&g.output_shape());
    let (ad, bd) = (a.data(), b.data());
    crate::ops::channels::for_each_plane(out.data_mut(), hw, |idx, dst| {
        let (img, d) = (idx / g.channels(), idx % g.channels());
        let dy = (d / g.grid) as isize - r;
        let dx = (d % g.grid) as isize - r;
        let (dy, dx) = (dy * stride2 as isize, dx * stride2 as isize);
        for y in 0..h {
            let y2 = y as isize + dy;
            for x in 0..w {
                let x2 = x as isize + dx;
                let mut s = 0f64;
                if y2 >= 0 && (y2 as usize) < h && x2 >= 0 && (x2 as usize) < w {
                    let o2 = y2 as usize * w + x2 as usize;
                    for c in 0..g.c {
                        let base = (img * g.c + c) * hw;
                        s += ad[base + y * w + x] as f64 * bd[base + o2] as f64;
                    }
                }
                dst[y * w + x] = (s / g.c as f64) as f32;
            }
        }
    });
    Ok(out)
}

/// Mirrors `CorrelationParams` in shaders/correlation.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CorrelationParams {
    pub n: u32,
    pub c: u32,
    pub h: u32,
    pub w: u32,
    pub grid: u32,
    pub stride2: u32,
    pub radius: u32,
    pub out_c_offset: u32,
    pub out_c_total: u32,
    pub activation: u32,
    pub alpha: f32,
    pub _pad0: u32,
}

/// Correlate `a` with `b` (whole tensors, same shape) into a channel range
/// of `out`, with `act` applied (FlowNetC fuses its LeakyReLU here).
pub fn correlation_into(
    pass: &mut Pass,
    a: &GpuTensor,
    b: &GpuTensor,
    out: Channels,
    max_disp: usize,
    stride2: usize,
    act: Activation,
) -> Result<()> {
    let g = CorrelationGeom::new(&a.shape, &b.shape, max_disp, stride2)?;
    check_slice(
        "correlation",
        "output",
        &out,
        g.channels(),
        Some([g.n, g.h, g.w]),
    )?;
    let (activation, alpha) = act.code();
    let params = CorrelationParams {
        n: g.n as u32,
        c: g.c as u32,
        h: g.h as u32,
        w: g.w as u32,
        grid: g.grid as u32,
        stride2: stride2 as u32,
        radius: (max_disp / stride2) as u32,
        out_c_offset: out.offset as u32,
        out_c_total: out.tensor.shape[1] as u32,
        activation,
        alpha,
        _pad0: 0,
    };
    let groups = g.n * (g.h * g.w).div_ceil(64) * g.grid * g.grid.div_ceil(DX_GROUP);
    let grid = grid_1d(pass.gpu(), groups, 1)?;
    pass.dispatch(CORRELATION, &params, &[a, b, out.tensor], grid);
    Ok(())
}

/// Correlate into a new `[N, grid^2, H, W]` tensor.
pub fn correlation(
    pass: &mut Pass,
    a: &GpuTensor,
    b: &GpuTensor,
    max_disp: usize,
    stride2: usize,
    act: Activation,
) -> Result<GpuTensor> {
    let g = CorrelationGeom::new(&a.shape, &b.shape, max_disp, stride2)?;
    let out = pass.gpu().alloc(&g.output_shape())?;
    correlation_into(pass, a, b, Channels::all(&out), max_disp, stride2, act)?;
    Ok(out)
}
