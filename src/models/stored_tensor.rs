//! One tensor in place in a weights file's bytes, as safetensors and
//! PyTorch checkpoints both describe it: nothing is copied until a tensor is
//! asked for.

use std::borrow::Cow;

use safetensors::tensor::Dtype;

/// `strides` in elements, `start` the byte of element [0, 0, ...].
/// Safetensors tensors are contiguous; a PyTorch tensor may be any view of
/// its storage.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StoredTensor {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub strides: Vec<usize>,
    pub start: usize,
}

impl StoredTensor {
    /// A row-major tensor starting at byte `start`.
    pub fn contiguous(dtype: Dtype, shape: Vec<usize>, start: usize) -> StoredTensor {
        let strides = contiguous_strides(&shape);
        StoredTensor {
            dtype,
            shape,
            strides,
            start,
        }
    }

    /// The tensor's bytes in row-major order: a slice of the file where the
    /// layout is contiguous, else gathered element by element. Bounds were
    /// checked when the file was read.
    pub fn raw<'a>(&self, bytes: &'a [u8]) -> Cow<'a, [u8]> {
        let size = self.dtype.size();
        let numel: usize = self.shape.iter().product();
        let contiguous = self
            .shape
            .iter()
            .zip(self.strides.iter().zip(contiguous_strides(&self.shape)))
            .all(|(&d, (&s, c))| d <= 1 || s == c);
        // An empty tensor's offset may point anywhere: PyTorch never reads it.
        if numel == 0 {
            return Cow::Borrowed(&[]);
        }
        if contiguous {
            return Cow::Borrowed(&bytes[self.start..self.start + numel * size]);
        }
        let mut out = Vec::with_capacity(numel * size);
        let mut index = vec![0usize; self.shape.len()];
        for _ in 0..numel {
            let elem: usize = index.iter().zip(&self.strides).map(|(i, s)| i * s).sum();
            let at = self.start + elem * size;
            out.extend_from_slice(&bytes[at..at + size]);
            for d in (0..index.len()).rev() {
                index[d] += 1;
                if index[d] < self.shape[d] {
                    break;
                }
                index[d] = 0;
            }
        }
        Cow::Owned(out)
    }
}

fn contiguous_strides(shape: &[usize]) -> Vec<usize> {
    let mut strides = vec![1; shape.len()];
    for d in (0..shape.len().saturating_sub(1)).rev() {
        strides[d] = strides[d + 1] * shape[d + 1];
    }
    strides
}
