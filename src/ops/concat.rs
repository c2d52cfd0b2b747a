//! Channel concatenation and slicing: the host references, and a copy
//! kernel for the device where the producer cannot write into a channel
//! range itself (a training-mode batch norm or a ReLU: FPL's fusion of its
//! streams, and the split of the gradient in its backward). Convolutions
//! write straight into channel ranges of a shared tensor
//! (`channels::Channels`) instead, which the tests check against these.

use super::shape::dims4;
use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new("concat.wgsl", include_str!("../../shaders/concat.wgsl"));
/// A channel range of one tensor into a channel range of another.
pub const COPY_CHANNELS: Kernel = Kernel::new(&SHADER, "copy_channels");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[COPY_CHANNELS];

/// `torch.cat(parts, dim=1)` for NCHW tensors.
pub fn concat_channels_ref(parts: &[&Tensor]) -> Result<Tensor> {
    let first = parts
        .first()
        .ok_or_else(|| Error::op("concat", "nothing to concatenate"))?;
    let [n, _, h, w] = dims4("concat", first.shape())?;
    let mut total = 0;
    for p in parts {
        let [pn, pc, ph, pw] = dims4("concat", p.shape())?;
        if (pn, ph, pw) != (n, h, w) {
            return Err(Error::op(
                "concat",
                format!(
                    "shapes {:?} and {:?} differ outside the channel axis",
                    first.shape(),
                    p.shape()
                ),
            ));
        }
        total += pc;
    }
    let hw = h * w;
    let mut data = Vec::with_capacity(n * total * hw);
    for b in 0..n {
        for p in parts {
            let c = p.shape()[1];
            data.extend_from_slice(&p.data()[b * c * hw..][..c * hw]);
        }
    }
    Tensor::new(vec![n, total, h, w], data)
}

/// Channels `offset..offset + count` of an NCHW tensor.
pub fn slice_channels_ref(x: &Tensor, offset: usize, count: usize) -> Result<Tensor> {
    let [n, c, h, w] = dims4("slice", x.shape())?;
    if offset + count > c {
        return Err(Error::op(
            "slice",
            format!(
                "channels {offset}..{} of a {c}-channel tensor",
                offset + count
            ),
        ));
    }
    let hw = h * w;
    let mut data = Vec::with_capacity(n * count * hw);
    for b in 0..n {
        data.extend_from_slice(&x.data()[(b * c + offset) * hw..][..count * hw]);
    }
    Tensor::new(vec![n, count, h, w], data)
}

/// Mirrors `CopyChannelsParams` in shaders/concat.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CopyChannelsParams {
    pub len: u32,
    pub count: u32,
    pub hw: u32,
    pub src_channels: u32,
    pub src_offset: u32,
    pub dst_channels: u32,
    pub dst_offset: u32,
    pub _pad0: u32,
}

/// Copy channels `src_offset..+count` of `src` into `dst_offset..+count` of
/// `dst`; both NCHW with the same N, H and W.
fn copy_channels(
    pass: &mut Pass,
    src: &GpuTensor,
    src_offset: usize,
    dst: &GpuTensor,
    dst_offset: usize,
    count: usize,
) -> Result<()> {
    let [n, sc, h, w] = dims4("concat", &src.shape)?;
    let [dn, dc, dh, dw] = dims4("concat", &dst.shape)?;
    if (n, h, w) != (dn, dh, dw) || src_offset + count > sc || dst_offset + count > dc {
        return Err(Error::op(
            "concat",
            format!(
                "channels {src_offset}..{} of {:?} do not fit channels {dst_offset}..{} of {:?}",
                src_offset + count,
                src.shape,
                dst_offset + count,
                dst.shape
            ),
        ));
    }
    let len = n * count * h * w;
    let params = CopyChannelsParams {
        len: len as u32,
        count: count as u32,
        hw: (h * w) as u32,
        src_channels: sc as u32,
        src_offset: src_offset as u32,
        dst_channels: dc as u32,
        dst_offset: dst_offset as u32,
        _pad0: 0,
    };
    dispatch_linear(pass, COPY_CHANNELS, &params, &[src, dst], len)
}

/// `torch.cat(parts, dim=1)` on the device, one copy per part.
pub fn concat_channels(pass: &mut Pass, parts: &[&GpuTensor]) -> Result<GpuTensor> {
    let first = parts
        .first()
        .ok_or_else(|| Error::op("concat", "nothing to concatenate"))?;
    let [n, _, h, w] = dims4("concat", &first.shape)?;
    let mut total = 0;
    for p in parts {
        total += dims4("concat", &p.shape)?[1];
    }
    let out = pass.gpu().alloc(&[n, total, h, w])?;
    let mut offset = 0;
    for p in parts {
        let c = p.shape[1];
        copy_channels(pass, p, 0, &out, offset, c)?;
        offset += c;
    }
    Ok(out)
}

/// Channels `offset..offset + count` of an NCHW device tensor, as a tensor of its own.
pub fn slice_channels(
    pass: &mut Pass,
    x: &GpuTensor,
    offset: usize,
    count: usize,
) -> Result<GpuTensor> {
    let [n, _, h, w] = dims4("slice", &x.shape)?;
    let out = pass.gpu().alloc(&[n, count, h, w])?;
    copy_channels(pass, x, offset, &out, 0, count)?;
    Ok(out)
}
