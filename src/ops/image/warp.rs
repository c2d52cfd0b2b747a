//! Backward warping by a flow field (the public port's `Resample2d` with
//! kernel 1) and the per-pixel L2 norm over channels (`ChannelNorm`).

use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::channels::Channels;
use crate::ops::dispatch_linear;
use crate::ops::shape::dims4;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new("warp.wgsl", include_str!("../../../shaders/warp.wgsl"));
pub const WARP: Kernel = Kernel::new(&SHADER, "warp");
pub const CHANNEL_NORM: Kernel = Kernel::new(&SHADER, "channel_norm");
/// Warp, scaled flow and difference norm: the FlowNetS input.
pub const STAGE_INPUT: Kernel = Kernel::new(&SHADER, "stage_input");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[WARP, CHANNEL_NORM, STAGE_INPUT];

/// CPU reference: `img` `[N, C, H, W]` sampled at `(x + u, y + v)` with
/// `flow` `[N, 2, H, W]`; bilinear with each neighbour index clamped to the
/// image, written exactly as Resample2d's CUDA kernel (in f64).
pub fn warp_ref(img: &Tensor, flow: &Tensor) -> Result<Tensor> {
    let [n, c, h, w] = dims4("warp", img.shape())?;
    if flow.shape() != [n, 2, h, w] {
        return Err(Error::op(
            "warp",
            format!(
                "flow shape {:?}, expected [{n}, 2, {h}, {w}] for an image of shape {:?}",
                flow.shape(),
                img.shape()
            ),
        ));
    }
    let hw = h * w;
    let mut out = Tensor::zeros(img.shape());
    let (id, fd) = (img.data(), flow.data());
    let clampi = |v: f64, hi: usize| -> usize { v.clamp(0.0, (hi - 1) as f64) as usize };
    for b in 0..n {
        for y in 0..h {
            for x in 0..w {
                let pix = y * w + x;
                let xf = x as f64 + fd[(b * 2) * hw + pix] as f64;
                let yf = y as f64 + fd[(b * 2 + 1) * hw + pix] as f64;
                let (ax, ay) = (xf - xf.floor(), yf - yf.floor());
                let (xl, xr) = (clampi(xf.floor(), w), clampi(xf.floor() + 1.0, w));
                let (yt, yb) = (clampi(yf.floor(), h), clampi(yf.floor() + 1.0, h));
                for ch in 0..c {
                    let s = &id[(b * c + ch) * hw..][..hw];
                    let v = (1.0 - ax) * (1.0 - ay) * s[yt * w + xl] as f64
                        + ax * (1.0 - ay) * s[yt * w + xr] as f64
                        + (1.0 - ax) * ay * s[yb * w + xl] as f64
                        + ax * ay * s[yb * w + xr] as f64;
                    out.data_mut()[(b * c + ch) * hw + pix] = v as f32;
                }
            }
        }
    }
    Ok(out)
}

/// CPU reference: `[N, C, H, W] -> [N, 1, H, W]`, the L2 norm over channels.
pub fn channel_norm_ref(x: &Tensor) -> Result<Tensor> {
    let [n, c, h, w] = dims4("channel_norm", x.shape())?;
    let hw = h * w;
    let mut out = Tensor::zeros(&[n, 1, h, w]);
    for b in 0..n {
        for pix in 0..hw {
            let s: f64 = (0..c)
                .map(|ch| (x.data()[(b * c + ch) * hw + pix] as f64).powi(2))
                .sum();
            out.data_mut()[b * hw + pix] = s.sqrt() as f32;
        }
    }
    Ok(out)
}

/// Mirrors `WarpParams` in shaders/warp.wgsl (shared by both kernels).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct WarpParams {
    pub n: u32,
    pub c: u32,
    pub h: u32,
    pub w: u32,
    pub src_c_offset: u32,
    pub src_c_total: u32,
    pub aux_c_offset: u32,
    pub aux_c_total: u32,
    pub out_c_offset: u32,
    pub out_c_total: u32,
    pub flow_scale: f32,
    pub has_aux: u32,
    pub flow_div: f32,
    pub _pad0: u32,
    pub _pad1: u32,
    pub _pad2: u32,
}

/// `[n, h, w]` shared by every range, or an error naming `op`.
fn same_grid(op: &'static str, ranges: &[(&str, &Channels)]) -> Result<[usize; 3]> {
    let mut grid = None;
    for (what, r) in ranges {
        let s = dims4(op, &r.tensor.shape)?;
        if r.offset + r.count > s[1] {
            return Err(Error::op(
                op,
                format!(
                    "{what} channels {}..{} exceed a {}-channel tensor",
                    r.offset,
                    r.offset + r.count,
                    s[1]
                ),
            ));
        }
        let g = [s[0], s[2], s[3]];
        match grid {
            None => grid = Some(g),
            Some(first) if first != g => {
                return Err(Error::op(
                    op,
                    format!(
                        "{what} has shape {s:?}, not the batch and size {first:?} of the others"
                    ),
                ))
            }
            _ => {}
        }
    }
    Ok(grid.expect("at least one range"))
}

/// A dispatch may not read and write one buffer through different bindings.
fn distinct(op: &'static str, out: &Channels, inputs: &[&Channels]) -> Result<()> {
    if inputs.iter().any(|i| i.tensor.buffer == out.tensor.buffer) {
        return Err(Error::op(
            op,
            "the output must be a different tensor from the inputs",
        ));
    }
    Ok(())
}

fn params(
    [n, h, w]: [usize; 3],
    c: usize,
    src: &Channels,
    aux: Option<&Channels>,
    out: &Channels,
    flow_scale: f32,
) -> WarpParams {
    WarpParams {
        n: n as u32,
        c: c as u32,
        h: h as u32,
        w: w as u32,
        src_c_offset: src.offset as u32,
        src_c_total: src.tensor.shape[1] as u32,
        aux_c_offset: aux.map_or(0, |a| a.offset as u32),
        aux_c_total: aux.map_or(1, |a| a.tensor.shape[1] as u32),
        out_c_offset: out.offset as u32,
        out_c_total: out.tensor.shape[1] as u32,
        flow_scale,
        has_aux: aux.is_some() as u32,
        flow_div: 1.0,
        ..Default::default()
    }
}

/// Warp `src` by `flow_scale * flow` (2 channels) into `out` (as many
/// channels as `src`).
pub fn warp_into(
    pass: &mut Pass,
    src: Channels,
    flow: Channels,
    out: Channels,
    flow_scale: f32,
) -> Result<()> {
    let grid = same_grid(
        "warp",
        &[("image", &src), ("flow", &flow), ("output", &out)],
    )?;
    if flow.count != 2 || out.count != src.count {
        return Err(Error::op(
            "warp",
            format!(
                "needs a 2-channel flow and an output of the image's {} channels, got {} and {}",
                src.count, flow.count, out.count
            ),
        ));
    }
    distinct("warp", &out, &[&src, &flow])?;
    let p = params(grid, src.count, &src, Some(&flow), &out, flow_scale);
    let n = grid.iter().product();
    dispatch_linear(pass, WARP, &p, &[src.tensor, flow.tensor, out.tensor], n)
}

/// Warp a whole image tensor by a whole flow tensor into a new tensor.
pub fn warp(pass: &mut Pass, img: &GpuTensor, flow: &GpuTensor) -> Result<GpuTensor> {
    let out = pass.gpu().alloc(&img.shape)?;
    warp_into(
        pass,
        Channels::all(img),
        Channels::all(flow),
        Channels::all(&out),
        1.0,
    )?;
    Ok(out)
}

/// `out` (one channel) = the L2 norm over channels of `a - b`, or of `a`.
pub fn channel_norm_into(
    pass: &mut Pass,
    a: Channels,
    b: Option<Channels>,
    out: Channels,
) -> Result<()> {
    let mut ranges = vec![("input", &a), ("output", &out)];
    if let Some(b) = &b {
        ranges.push(("subtrahend", b));
    }
    let grid = same_grid("channel_norm", &ranges)?;
    if out.count != 1 || b.as_ref().is_some_and(|b| b.count != a.count) {
        return Err(Error::op(
            "channel_norm",
            format!(
                "needs a 1-channel output and inputs of equal channels, got {} and {:?}",
                out.count,
                b.as_ref().map(|b| b.count)
            ),
        ));
    }
    distinct("channel_norm", &out, &[&a])?;
    if let Some(b) = &b {
        distinct("channel_norm", &out, &[b])?;
    }
    let p = params(grid, a.count, &a, b.as_ref(), &out, 0.0);
    let aux = b.map_or(a.tensor, |b| b.tensor);
    let n = grid.iter().product();
    dispatch_linear(pass, CHANNEL_NORM, &p, &[a.tensor, aux, out.tensor], n)
}

/// The channel L2 norm of a whole tensor into a new `[N, 1, H, W]` tensor.
pub fn channel_norm(pass: &mut Pass, x: &GpuTensor) -> Result<GpuTensor> {
    let [n, _, h, w] = dims4("channel_norm", &x.shape)?;
    let out = pass.gpu().alloc(&[n, 1, h, w])?;
    channel_norm_into(pass, Channels::all(x), None, Channels::all(&out))?;
    Ok(out)
}

/// The FlowNetS input after a stage, written into `out` from its offset:
/// `warp(x1, flow)` (c channels), `flow / flow_div` (2), and
/// `|x0 - warp(x1, flow)|` (1), where `frames` holds x0 then x1 (c channels
/// each) and `flow` is in pixels.
pub fn stage_input_into(
    pass: &mut Pass,
    frames: Channels,
    flow: Channels,
    out: Channels,
    flow_div: f32,
) -> Result<()> {
    let grid = same_grid(
        "stage_input",
        &[("frames", &frames), ("flow", &flow), ("output", &out)],
    )?;
    let c = frames.count / 2;
    if !frames.count.is_multiple_of(2) || flow.count != 2 || out.count != c + 3 {
        return Err(Error::op(
            "stage_input",
            format!(
                "needs two frames of c channels, a 2-channel flow and c + 3 output channels, got {}, {} and {}",
                frames.count, flow.count, out.count
            ),
        ));
    }
    distinct("stage_input", &out, &[&frames, &flow])?;
    let mut p = params(grid, c, &frames, Some(&flow), &out, 1.0);
    p.flow_div = flow_div;
    let n = grid.iter().product();
    dispatch_linear(
        pass,
        STAGE_INPUT,
        &p,
        &[frames.tensor, flow.tensor, out.tensor],
        n,
    )
}

/// CPU reference of `stage_input_into` for whole tensors: `x` `[N, 2c, H, W]`
/// (x0 then x1) and `flow` `[N, 2, H, W]` in pixels -> `[N, 2c + c + 3, H, W]`,
/// the concatenation `[x0, x1, w, flow / flow_div, |x0 - w|]`.
pub fn stage_input_ref(x: &Tensor, flow: &Tensor, flow_div: f32) -> Result<Tensor> {
    let [n, c2, h, w] = dims4("stage_input", x.shape())?;
    let c = c2 / 2;
    let x0 = crate::ops::concat::slice_channels_ref(x, 0, c)?;
    let x1 = crate::ops::concat::slice_channels_ref(x, c, c)?;
    let warped = warp_ref(&x1, flow)?;
    let mut diff = x0.clone();
    for (d, v) in diff.data_mut().iter_mut().zip(warped.data()) {
        *d -= v;
    }
    let norm = channel_norm_ref(&diff)?;
    let mut scaled = flow.clone();
    scaled.data_mut().iter_mut().for_each(|v| *v /= flow_div);
    let out = crate::ops::concat::concat_channels_ref(&[x, &warped, &scaled, &norm])?;
    debug_assert_eq!(out.shape(), [n, 2 * c + c + 3, h, w]);
    Ok(out)
}
