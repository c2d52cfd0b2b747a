//! Parts of NCHW tensors that several ops work on: a channel range of a
//! device tensor (convolutions, correlation, warp, resample, normalize) and
//! the planes of a host one (the CPU references, on all cores), and the
//! per-channel layout that batch norm and bias gradients reduce over; the
//! checks and the epilogue's residual that conv2d and winograd share.

use super::shape::dims4;
use crate::engine::GpuTensor;
use crate::error::{Error, Result};

/// A channel range of an NCHW device tensor: lets a convolution read part of
/// a concatenation or write into one without copies.
#[derive(Clone, Copy, Debug)]
pub struct Channels<'a> {
    pub tensor: &'a GpuTensor,
    pub offset: usize,
    pub count: usize,
}

impl<'a> Channels<'a> {
    pub fn all(tensor: &'a GpuTensor) -> Self {
        Channels {
            tensor,
            offset: 0,
            count: tensor.shape.get(1).copied().unwrap_or(0),
        }
    }

    pub fn range(tensor: &'a GpuTensor, offset: usize, count: usize) -> Self {
        Channels {
            tensor,
            offset,
            count,
        }
    }
}

/// Run `f(plane_index, plane)` over the planes of `data`, on all cores.
pub(crate) fn for_each_plane(data: &mut [f32], plane: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    if plane == 0 {
        return;
    }
    let planes = data.len() / plane;
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(planes.max(1));
    let per = planes.div_ceil(threads);
    std::thread::scope(|s| {
        for (t, chunk) in data.chunks_mut(per * plane).enumerate() {
            let f = &f;
            s.spawn(move || {
                for (i, p) in chunk.chunks_mut(plane).enumerate() {
                    f(t * per + i, p);
                }
            });
        }
    });
}

/// (images, channels, values per channel and image) of an `[N, C, H, W]` or
/// `[N, C]` tensor.
pub(crate) fn channel_layout(op: &'static str, shape: &[usize]) -> Result<(usize, usize, usize)> {
    match *shape {
        [n, c] => Ok((n, c, 1)),
        [n, c, h, w] => Ok((n, c, h * w)),
        _ => Err(Error::op(
            op,
            format!("expected an [N, C, H, W] or [N, C] tensor, got shape {shape:?}"),
        )),
    }
}

/// That `c` is `count` channels inside its 4-D tensor and, with `nhw`,
/// that the tensor has that batch and spatial size.
pub(crate) fn check_slice(
    op: &'static str,
    what: &str,
    c: &Channels,
    count: usize,
    nhw: Option<[usize; 3]>,
) -> Result<()> {
    let [n, total, h, w] = dims4(op, &c.tensor.shape)?;
    let end = c.offset + c.count;
    if c.count == count && end <= total && nhw.is_none_or(|e| e == [n, h, w]) {
        return Ok(());
    }
    let msg = match nhw {
        Some([n, h, w]) => format!(
            "{what} channels {}..{end} of shape {:?} cannot hold a result of shape {:?}",
            c.offset,
            c.tensor.shape,
            [n, count, h, w]
        ),
        None => format!(
            "{what} has {} channels ({}..{end} of a {total}-channel tensor) but the weight \
             expects {count}",
            c.count, c.offset
        ),
    };
    Err(Error::op(op, msg))
}

/// A tensor (channel range) of the output's shape added in the epilogue.
#[derive(Clone, Copy, Debug)]
pub enum Residual<'a> {
    /// Added before the activation, as in a ResNet block.
    BeforeActivation(Channels<'a>),
    /// Added after it: Darknet's `[shortcut]` after a leaky convolution.
    AfterActivation(Channels<'a>),
}

impl<'a> Residual<'a> {
    pub(crate) fn channels(&self) -> Channels<'a> {
        match *self {
            Residual::BeforeActivation(c) | Residual::AfterActivation(c) => c,
        }
    }

    /// The `has_residual` code of the WGSL epilogue.
    pub(crate) fn code(&self) -> u32 {
        match self {
            Residual::BeforeActivation(_) => 1,
            Residual::AfterActivation(_) => 2,
        }
    }
}

/// Output channels rounded up to a multiple of every kernel's channel tile
/// (16, 32 and 64): the row length of the packed conv and deconv weights.
pub fn packed_channels(c: usize) -> usize {
    c.div_ceil(64) * 64
}
