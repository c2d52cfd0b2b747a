//! Winograd F(4x4, 3x3) for 3x3 stride-1 convolutions (Lavin & Gray, 2015):
//! each 4x4 output tile is `AT [(G g GT) . (BT d B)] A` over a 6x6 input
//! tile `d`, so one output tile costs 36 multiplies per (input, output)
//! channel pair instead of 144. The work is three dispatches
//! (shaders/winograd.wgsl): the input transform, 36 independent
//! [tiles x cin] x [cin x cout] GEMMs (one per transform point), and the
//! output transform with the usual bias, residual and activation epilogue.
//! The weight transform `G g GT` runs here on the CPU, once, at load, or
//! on the device (`winograd_weights`) for weights that change every step
//! (`TrainConv2d`).
//!
//! The interpolation points are 0, 1, -1, 2, -2 and infinity; the float32
//! error this adds is measured in tests/winograd.rs.

use super::{check_slices, GeomParams};
use crate::engine::{grid_1d, Gpu, GpuTensor, Kernel, Pass, Shader, WORKGROUP};
use crate::error::{Error, Result};
use crate::ops::channels::{packed_channels, Channels, Residual};
use crate::ops::shape::ConvGeom;
use crate::ops::Activation;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new(
    "winograd.wgsl",
    include_str!("../../../shaders/winograd.wgsl"),
);
/// Winograd F(4x4, 3x3): 6x6 input tiles to the 36 transform points.
pub const WINOGRAD_INPUT: Kernel = Kernel::new(&SHADER, "winograd_input");
/// Winograd: one [tiles x cin] x [cin x cout] GEMM per transform point.
pub const WINOGRAD_GEMM: Kernel = Kernel::new(&SHADER, "winograd_gemm");
/// Winograd's GEMM with 4 tiles per invocation, for layers of few tiles.
pub const WINOGRAD_GEMM_SMALL: Kernel = Kernel::new(&SHADER, "winograd_gemm_small");
/// Winograd: 4x4 output tiles from the GEMM products, with the epilogue.
pub const WINOGRAD_OUTPUT: Kernel = Kernel::new(&SHADER, "winograd_output");
/// Winograd's weight transform on the device (the twin of `transform_weights`).
pub const WINOGRAD_WEIGHTS: Kernel = Kernel::new(&SHADER, "winograd_weights");
/// The weight gradient's transformed input, as rows of channels per tile.
pub const WINOGRAD_INPUT_ROWS: Kernel = Kernel::new(&SHADER, "winograd_input_rows");
/// The weight gradient's transformed output gradient, rows per tile.
pub const WINOGRAD_GRAD_OUTPUT_ROWS: Kernel = Kernel::new(&SHADER, "winograd_grad_output_rows");
/// The weight gradient `GT M G` from the per-point products.
pub const WINOGRAD_GRAD_WEIGHTS: Kernel = Kernel::new(&SHADER, "winograd_grad_weights");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[
    WINOGRAD_INPUT,
    WINOGRAD_GEMM,
    WINOGRAD_GEMM_SMALL,
    WINOGRAD_OUTPUT,
    WINOGRAD_WEIGHTS,
    WINOGRAD_INPUT_ROWS,
    WINOGRAD_GRAD_OUTPUT_ROWS,
    WINOGRAD_GRAD_WEIGHTS,
];

/// Output tile side (m in F(m x m, 3 x 3)).
pub const TILE: usize = 4;
/// Input tile side, m + r - 1: also the number of transform points per side.
pub const POINTS: usize = 6;
/// Tiles per GEMM invocation (the tile count is padded to a multiple).
pub const TILE_BLOCK: usize = 8;
/// Tiles per invocation of the small-map GEMM (`winograd_gemm_small`), for
/// layers of at most this many tiles (a 7x7 or 8x6 map at batch 1:
/// ResNet-18's layer4, FlowNet's conv6_1), where padding to `TILE_BLOCK`
/// would double the GEMM's work.
pub const SMALL_TILE_BLOCK: usize = 4;
/// Output channels per thread of both Winograd GEMMs (tools/unrolled_wgsl.rs
/// writes them with it, the dispatch counts with it).
pub const GEMM_CHANNELS: usize = 32;

/// Input transform BT (6 x 6).
pub const BT: [[f64; 6]; 6] = [
    [4.0, 0.0, -5.0, 0.0, 1.0, 0.0],
    [0.0, -4.0, -4.0, 1.0, 1.0, 0.0],
    [0.0, 4.0, -4.0, -1.0, 1.0, 0.0],
    [0.0, -2.0, -1.0, 2.0, 1.0, 0.0],
    [0.0, 2.0, -1.0, -2.0, 1.0, 0.0],
    [0.0, 4.0, 0.0, -5.0, 0.0, 1.0],
];

/// Weight transform G (6 x 3).
pub const G: [[f64; 3]; 6] = [
    [1.0 / 4.0, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// Output transform AT (4 x 6).
pub const AT: [[f64; 6]; 4] = [
    [1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
    [0.0, 1.0, -1.0, 2.0, -2.0, 0.0],
    [0.0, 1.0, 1.0, 4.0, 4.0, 0.0],
    [0.0, 1.0, -1.0, 8.0, -8.0, 1.0],
];

/// Whether a convolution of this shape can run as Winograd F(4x4, 3x3).
pub fn applies(kh: usize, kw: usize, stride: (usize, usize)) -> bool {
    kh == 3 && kw == 3 && stride == (1, 1)
}

/// `G g GT` of every 3x3 filter of `weight` `[cout, cin, 3, 3]`, in f64,
/// laid out `[36 points][cin][packed_channels(cout)]` (zero padded) so each
/// point's GEMM reads whole vec4s of output channels.
pub fn transform_weights(weight: &Tensor) -> Result<Vec<f32>> {
    let s = weight.shape();
    if s.len() != 4 || s[2] != 3 || s[3] != 3 {
        return Err(Error::op(
            "winograd",
            format!("weight of shape {s:?}, expected [cout, cin, 3, 3]"),
        ));
    }
    let (cout, cin) = (s[0], s[1]);
    let cp = packed_channels(cout);
    let mut u = vec![0f32; POINTS * POINTS * cin * cp];
    for co in 0..cout {
        for ci in 0..cin {
            let g = &weight.data()[(co * cin + ci) * 9..][..9];
            // t = G g (6 x 3), then t GT (6 x 6).
            let mut t = [[0f64; 3]; 6];
            for (i, row) in t.iter_mut().enumerate() {
                for (j, v) in row.iter_mut().enumerate() {
                    *v = (0..3).map(|k| G[i][k] * g[k * 3 + j] as f64).sum();
                }
            }
            for i in 0..POINTS {
                for j in 0..POINTS {
                    let v: f64 = (0..3).map(|k| t[i][k] * G[j][k]).sum();
                    u[((i * POINTS + j) * cin + ci) * cp + co] = v as f32;
                }
            }
        }
    }
    Ok(u)
}

/// The uniform parameters of every kernel in winograd.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct WinogradParams {
    pub geom: GeomParams,
    pub cout_pad: u32,
    pub in_c_offset: u32,
    pub in_c_total: u32,
    pub out_c_offset: u32,
    pub out_c_total: u32,
    pub has_bias: u32,
    pub has_residual: u32,
    pub activation: u32,
    pub alpha: f32,
    pub res_c_offset: u32,
    pub res_c_total: u32,
    /// Tile rows and columns per image, their product times n, and that
    /// rounded up to a multiple of the GEMM's tile block (`tile_block`).
    pub tiles_h: u32,
    pub tiles_w: u32,
    pub tiles: u32,
    pub tiles_pad: u32,
    /// The first transform point of the weight chunk a GEMM dispatch reads,
    /// and how many the chunk holds.
    pub point0: u32,
    pub points: u32,
    /// winograd_weights: 1 to transform the flipped, transposed master
    /// (`Filters::FlippedTransposed`).
    pub flip: u32,
    /// The weight gradient: the transformed rows' length (cin rounded up to
    /// whole vec4s) and how many splits of the tiles it sums.
    pub row_pitch: u32,
    pub splits: u32,
    pub _pad1: u32,
    pub _pad2: u32,
    pub _pad3: u32,
}

/// Which filters of a master weight `[cout, cin, 3, 3]` the device weight
/// transform writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Filters {
    /// The convolution's own, for its forward.
    Forward,
    /// `W'[ci][co][ky][kx] = W[co][ci][2 - ky][2 - kx]`: the filters of the
    /// 3x3 stride-1 convolution (cin and cout swapped, padding 2 - pad) of
    /// dy that is the input gradient.
    FlippedTransposed,
}

/// Transformed weights on the device, split by transform point into
/// chunks that each fit one storage binding (FlowNet's 1024 x 1024 conv6_1
/// needs 151 MB, lavapipe binds 128 MB).
pub struct WinogradWeights {
    /// (first point, `[points * cin, packed_channels(cout)]`).
    chunks: Vec<(usize, GpuTensor)>,
    cin: usize,
    cout: usize,
    max_binding: u64,
}

impl WinogradWeights {
    /// From a host weight `[cout, cin, 3, 3]`, transformed here.
    pub fn new(gpu: &Gpu, weight: &Tensor) -> Result<Self> {
        let u = transform_weights(weight)?;
        let (cout, cin) = (weight.shape()[0], weight.shape()[1]);
        let size = cin * packed_channels(cout);
        Self::with_chunks(gpu, cin, cout, |t0, count| {
            gpu.upload_slice(
                &[count * cin, packed_channels(cout)],
                &u[t0 * size..(t0 + count) * size],
            )
        })
    }

    /// For a layer of `cin` inputs and `cout` outputs, allocated only:
    /// `record_transform` fills them from a master weight on the device.
    pub fn on_device(gpu: &Gpu, cin: usize, cout: usize) -> Result<Self> {
        Self::with_chunks(gpu, cin, cout, |_, count| {
            gpu.alloc(&[count * cin, packed_channels(cout)])
        })
    }

    /// The chunks `make(first point, points)` returns, as many points each
    /// as fit one storage binding.
    fn with_chunks(
        gpu: &Gpu,
        cin: usize,
        cout: usize,
        make: impl Fn(usize, usize) -> Result<GpuTensor>,
    ) -> Result<Self> {
        if cin == 0 || cout == 0 {
            return Err(Error::op(
                "winograd",
                format!("a layer of {cin} inputs and {cout} outputs has no filters"),
            ));
        }
        let max_binding = gpu.max_binding();
        let per_point = (cin * packed_channels(cout) * 4) as u64;
        let step = ((max_binding / per_point) as usize).clamp(1, POINTS * POINTS);
        let chunks = (0..POINTS * POINTS)
            .step_by(step)
            .map(|t0| Ok((t0, make(t0, step.min(POINTS * POINTS - t0))?)))
            .collect::<Result<_>>()?;
        Ok(WinogradWeights {
            chunks,
            cin,
            cout,
            max_binding,
        })
    }

    /// The chunks: (first transform point, `[points * cin,
    /// packed_channels(cout)]`), together `transform_weights`' layout.
    pub fn chunks(&self) -> &[(usize, GpuTensor)] {
        &self.chunks
    }

    /// Record `G g GT` of `filters` of the device weight `master` into the
    /// chunks: `master` is `[cout, cin, 3, 3]` of this layer for
    /// `Filters::Forward`, `[cin, cout, 3, 3]` (the convolution whose input
    /// gradient this layer is) for `Filters::FlippedTransposed`.
    pub fn record_transform(
        &self,
        pass: &mut Pass,
        master: &GpuTensor,
        filters: Filters,
    ) -> Result<()> {
        let expected = match filters {
            Filters::Forward => [self.cout, self.cin, 3, 3],
            Filters::FlippedTransposed => [self.cin, self.cout, 3, 3],
        };
        if master.shape != expected {
            return Err(Error::op(
                "winograd",
                format!(
                    "master weight of shape {:?}, expected {expected:?} for {filters:?} filters \
                     of a {} -> {} layer",
                    master.shape, self.cin, self.cout
                ),
            ));
        }
        let cout_pad = packed_channels(self.cout);
        for (t0, chunk) in &self.chunks {
            let p = WinogradParams {
                geom: GeomParams {
                    cin: self.cin as u32,
                    cout: self.cout as u32,
                    ..Default::default()
                },
                cout_pad: cout_pad as u32,
                point0: *t0 as u32,
                points: (chunk.shape[0] / self.cin) as u32,
                flip: (filters == Filters::FlippedTransposed) as u32,
                ..Default::default()
            };
            let gpu = pass.gpu();
            let groups = grid_1d(gpu, self.cin * cout_pad, WORKGROUP)?;
            pass.dispatch(WINOGRAD_WEIGHTS, &p, &[master, chunk], groups);
        }
        Ok(())
    }

    /// Whether the transformed input and the GEMM products of `g` each fit
    /// one storage binding (else the direct kernels run).
    pub fn fits(&self, g: &ConvGeom) -> bool {
        let (_, _, _, tiles_pad) = tile_counts(g);
        let points = (POINTS * POINTS) as u64;
        let v = points * (g.cin * tiles_pad) as u64 * 4;
        let m = points * (tiles_pad * packed_channels(g.cout)) as u64 * 4;
        v.max(m) <= self.max_binding
    }
}

/// Tiles of `g`: (rows, columns per image, all, padded).
pub fn tile_counts(g: &ConvGeom) -> (usize, usize, usize, usize) {
    let (th, tw) = (g.ho.div_ceil(TILE), g.wo.div_ceil(TILE));
    let tiles = g.n * th * tw;
    let block = tile_block(tiles);
    (th, tw, tiles, tiles.div_ceil(block) * block)
}

/// Tiles per GEMM invocation for a layer of `tiles` tiles.
pub fn tile_block(tiles: usize) -> usize {
    if tiles <= SMALL_TILE_BLOCK {
        SMALL_TILE_BLOCK
    } else {
        TILE_BLOCK
    }
}

/// Record the Winograd dispatches of `g` with transformed weights `u`:
/// the input transform, a GEMM per weight chunk, the output transform; `bias` and `residual` are the epilogue's
/// buffers (the placeholder where absent, as for the direct kernels).
#[allow(clippy::too_many_arguments)]
pub(crate) fn record(
    pass: &mut Pass,
    g: &ConvGeom,
    u: &WinogradWeights,
    bias: Option<&GpuTensor>,
    placeholder: &GpuTensor,
    x: Channels,
    out: Channels,
    residual: Option<Residual>,
    act: Activation,
) -> Result<()> {
    if !applies(g.kh, g.kw, g.stride) {
        return Err(Error::op(
            "conv2d",
            format!(
                "Winograd F(4x4, 3x3) needs a 3x3 stride-1 convolution, not {}x{} stride {:?}",
                g.kh, g.kw, g.stride
            ),
        ));
    }
    if (u.cin, u.cout) != (g.cin, g.cout) {
        return Err(Error::op(
            "conv2d",
            format!(
                "Winograd weights of a {} -> {} layer given a {} -> {} convolution",
                u.cin, u.cout, g.cin, g.cout
            ),
        ));
    }
    let res = check_slices(g, &x, &out, residual)?;
    let cout_pad = packed_channels(g.cout);
    let (th, tw, tiles, tiles_pad) = tile_counts(g);
    let points = POINTS * POINTS;
    let (activation, alpha) = act.code();
    let p = WinogradParams {
        geom: GeomParams::new(g),
        cout_pad: cout_pad as u32,
        in_c_offset: x.offset as u32,
        in_c_total: x.tensor.shape[1] as u32,
        out_c_offset: out.offset as u32,
        out_c_total: out.tensor.shape[1] as u32,
        has_bias: bias.is_some() as u32,
        has_residual: residual.map_or(0, |r| r.code()),
        activation,
        alpha,
        res_c_offset: res.map_or(0, |r| r.offset as u32),
        res_c_total: res.map_or(0, |r| r.tensor.shape[1] as u32),
        tiles_h: th as u32,
        tiles_w: tw as u32,
        tiles: tiles as u32,
        tiles_pad: tiles_pad as u32,
        ..Default::default()
    };
    let gpu = pass.gpu();
    // Transformed input [36][cin][tiles_pad] and the GEMM products
    // [36][tiles_pad][cout_pad]: padded, so the GEMM has no bounds checks.
    let v = pass.scratch("winograd input tiles", &[points, g.cin, tiles_pad])?;
    let m = pass.scratch("winograd products", &[points, tiles_pad, cout_pad])?;
    pass.dispatch(
        WINOGRAD_INPUT,
        &p,
        &[x.tensor, &v],
        grid_1d(gpu, tiles_pad * g.cin, WORKGROUP)?,
    );
    let block = tile_block(tiles);
    let gemm = if block == SMALL_TILE_BLOCK {
        WINOGRAD_GEMM_SMALL
    } else {
        WINOGRAD_GEMM
    };
    for (t0, chunk) in &u.chunks {
        let count = chunk.shape[0] / g.cin;
        let p = WinogradParams {
            point0: *t0 as u32,
            points: count as u32,
            ..p
        };
        pass.dispatch(
            gemm,
            &p,
            &[&v, chunk, &m],
            grid_1d(
                gpu,
                count * (tiles_pad / block) * cout_pad.div_ceil(GEMM_CHANNELS),
                WORKGROUP,
            )?,
        );
    }
    let bias = bias.unwrap_or(placeholder);
    let residual = res.map_or(placeholder, |r| r.tensor);
    pass.dispatch(
        WINOGRAD_OUTPUT,
        &p,
        &[&m, bias, residual, out.tensor],
        grid_1d(gpu, tiles * g.cout.div_ceil(4), WORKGROUP)?,
    );
    Ok(())
}
