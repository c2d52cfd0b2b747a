//! Channel concatenation and slicing on the host. On the device no copy
//! kernel exists: producers write straight into channel ranges of a shared
//! tensor (`channels::Channels`), which the tests check against these.

use super::shape::dims4;
use crate::error::{Error, Result};
use crate::tensor::Tensor;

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
