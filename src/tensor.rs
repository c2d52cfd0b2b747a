//! A plain host tensor: row-major f32 data with a shape. The CPU reference
//! path computes on these, and they are what goes to and comes from the GPU.

use crate::error::{Error, Result};

#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    shape: Vec<usize>,
    data: Vec<f32>,
}

impl Tensor {
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Result<Self> {
        let n: usize = shape.iter().product();
        if n != data.len() {
            return Err(Error::Invalid(format!(
                "tensor of shape {shape:?} needs {n} values, got {}",
                data.len()
            )));
        }
        Ok(Tensor { shape, data })
    }

    pub fn zeros(shape: &[usize]) -> Self {
        Tensor {
            shape: shape.to_vec(),
            data: vec![0.0; shape.iter().product()],
        }
    }

    pub fn from_fn(shape: &[usize], mut f: impl FnMut(usize) -> f32) -> Self {
        let n = shape.iter().product();
        Tensor {
            shape: shape.to_vec(),
            data: (0..n).map(&mut f).collect(),
        }
    }

    /// Uniform values in `[lo, hi)` from a seeded generator, for tests and benchmarks.
    pub fn random(shape: &[usize], seed: u64, lo: f32, hi: f32) -> Self {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        Tensor::from_fn(shape, |_| rng.gen_range(lo..hi))
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn data(&self) -> &[f32] {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn reshape(mut self, shape: &[usize]) -> Result<Self> {
        let n: usize = shape.iter().product();
        if n != self.data.len() {
            return Err(Error::Invalid(format!(
                "cannot reshape {:?} to {shape:?}",
                self.shape
            )));
        }
        self.shape = shape.to_vec();
        Ok(self)
    }

    /// Index of the first non-finite value, if any.
    pub fn first_non_finite(&self) -> Option<usize> {
        self.data.iter().position(|v| !v.is_finite())
    }

    /// Multi-index of a flat position, for error messages.
    pub fn unravel(&self, mut flat: usize) -> Vec<usize> {
        let mut idx = vec![0; self.shape.len()];
        for (i, &d) in self.shape.iter().enumerate().rev() {
            idx[i] = flat % d.max(1);
            flat /= d.max(1);
        }
        idx
    }
}

/// Comparison of a result against a reference: the relative L2 error and the
/// element that differs most, so a failing test says where to look.
#[derive(Debug, Clone)]
pub struct Comparison {
    pub rel_l2: f64,
    pub worst_index: usize,
    pub worst_value: f32,
    pub worst_reference: f32,
}

impl std::fmt::Display for Comparison {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "relative L2 error {:.3e}; worst element {} is {} against reference {}",
            self.rel_l2, self.worst_index, self.worst_value, self.worst_reference
        )
    }
}

/// Relative L2 error `|a - r| / |r|`; a NaN anywhere makes it infinite.
pub fn compare(actual: &[f32], reference: &[f32]) -> Comparison {
    assert_eq!(actual.len(), reference.len(), "compare: length mismatch");
    let (mut num, mut den) = (0.0f64, 0.0f64);
    let (mut worst, mut worst_d) = (0usize, -1.0f64);
    for (i, (&a, &r)) in actual.iter().zip(reference).enumerate() {
        let d = (a as f64 - r as f64).abs();
        let d = if d.is_nan() { f64::INFINITY } else { d };
        num += d * d;
        den += (r as f64) * (r as f64);
        if d > worst_d {
            worst_d = d;
            worst = i;
        }
    }
    let rel_l2 = if den > 0.0 {
        (num / den).sqrt()
    } else {
        num.sqrt()
    };
    Comparison {
        rel_l2,
        worst_index: worst,
        worst_value: actual.get(worst).copied().unwrap_or(0.0),
        worst_reference: reference.get(worst).copied().unwrap_or(0.0),
    }
}
