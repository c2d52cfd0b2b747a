//! Dense matmul, used to measure the attainable arithmetic rate of an adapter.

use crate::engine::{grid_1d, AdapterChoice, Gpu, GpuTensor, Kernel, Pass, Shader, WORKGROUP};
use crate::error::{Error, Result};
use crate::ops::KernelPolicy;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new("matmul.wgsl", include_str!("../../../shaders/matmul.wgsl"));
pub const MATMUL_REGISTER_TILED: Kernel = Kernel::new(&SHADER, "matmul_register_tiled");
pub const MATMUL_SMALL_TILE: Kernel = Kernel::new(&SHADER, "matmul_small_tile");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[MATMUL_REGISTER_TILED, MATMUL_SMALL_TILE];

/// CPU reference: `C = A B` with A `[m, k]`, B `[k, n]`.
pub fn matmul_ref(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (m, k, n) = match (a.shape(), b.shape()) {
        ([m, k], [k2, n]) if k == k2 => (*m, *k, *n),
        (x, y) => {
            return Err(Error::op(
                "matmul",
                format!("shapes {x:?} and {y:?} do not multiply"),
            ))
        }
    };
    let mut c = Tensor::zeros(&[m, n]);
    for i in 0..m {
        let mut row = vec![0f64; n];
        for kk in 0..k {
            let av = a.data()[i * k + kk] as f64;
            for (r, &bv) in row.iter_mut().zip(&b.data()[kk * n..(kk + 1) * n]) {
                *r += av * bv as f64;
            }
        }
        for (d, r) in c.data_mut()[i * n..(i + 1) * n].iter_mut().zip(row) {
            *d = r as f32;
        }
    }
    Ok(c)
}

/// Transpose `[m, k]` to `[k, m]`, the layout the GPU kernel wants for A.
pub fn transpose(a: &Tensor) -> Result<Tensor> {
    let [m, k]: [usize; 2] = a
        .shape()
        .try_into()
        .map_err(|_| Error::op("transpose", format!("expected 2-D, got {:?}", a.shape())))?;
    Ok(Tensor::from_fn(&[k, m], |i| a.data()[(i % m) * k + i / m]))
}

/// Mirrors `MatmulParams` in shaders/matmul.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct MatmulParams {
    pub m: u32,
    pub n: u32,
    pub k: u32,
    pub _pad: u32,
}

/// Register tile of the matmul kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MatmulTile {
    /// 8 x 8 per invocation: for GPUs with large register files.
    Large,
    /// One column per invocation, 16 rows per workgroup: for CPU adapters.
    Small,
}

impl MatmulTile {
    /// By the adapter type the convolutions' kernel table uses (so
    /// `DTP_KERNEL_TABLE` steers it too).
    pub fn for_adapter(gpu: &Gpu) -> Result<Self> {
        Ok(match KernelPolicy::for_gpu(gpu)?.adapter {
            AdapterChoice::Cpu => MatmulTile::Small,
            AdapterChoice::Gpu => MatmulTile::Large,
        })
    }
}

/// `C = A B` from `at` = A transposed (`[k, m]`) and `b` (`[k, n]`); m and n multiples of 4.
pub fn matmul(pass: &mut Pass, at: &GpuTensor, b: &GpuTensor) -> Result<GpuTensor> {
    let tile = MatmulTile::for_adapter(pass.gpu())?;
    matmul_with(pass, at, b, tile)
}

pub fn matmul_with(
    pass: &mut Pass,
    at: &GpuTensor,
    b: &GpuTensor,
    tile: MatmulTile,
) -> Result<GpuTensor> {
    let (k, m, n) = match (at.shape.as_slice(), b.shape.as_slice()) {
        ([k, m], [k2, n]) if k == k2 && m % 4 == 0 && n % 4 == 0 => (*k, *m, *n),
        (x, y) => {
            return Err(Error::op(
                "matmul",
                format!(
                    "A^T {x:?} and B {y:?}: need [k, m] and [k, n] with m and n multiples of 4"
                ),
            ))
        }
    };
    pass.gpu()
        .check_loop_count("matmul", &format!("A^T [{k}, {m}]"), k as u64 + 16)?;
    let c = pass.gpu().alloc(&[m, n])?;
    let params = MatmulParams {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        _pad: 0,
    };
    let (kernel, tiles) = match tile {
        MatmulTile::Large => (MATMUL_REGISTER_TILED, m.div_ceil(8) * n.div_ceil(8)),
        MatmulTile::Small => (MATMUL_SMALL_TILE, 0),
    };
    let groups = match tile {
        MatmulTile::Large => grid_1d(pass.gpu(), tiles, WORKGROUP)?,
        MatmulTile::Small => grid_1d(
            pass.gpu(),
            n.div_ceil(WORKGROUP as usize) * m.div_ceil(16),
            1,
        )?,
    };
    pass.dispatch(kernel, &params, &[at, b, &c], groups);
    Ok(c)
}

/// Multiply-adds of an `m x k` by `k x n` product.
pub fn macs(m: usize, k: usize, n: usize) -> u64 {
    (m * k * n) as u64
}
