//! The three ways `TrainConv2d` computes a convolution's weight gradient
//! (`WeightGradAlgo`), all the GEMM `dw[co, k] = sum over pixels of
//! dy[co, pixel] * im2col(x)[pixel, k]`: the split-K kernel over the
//! implicit im2col, the GEMM path (im2row and dy rows, then the batched 1x1
//! GEMM) and Winograd transposed; their plans, which depend on the shapes
//! alone so a step's reduction order never changes, and the scratch
//! buffers every layer of a step shares. This file declares
//! shaders/conv2d_grad.wgsl (its weight-gradient kernels, and the packing of
//! a master weight that grad.rs's `TrainConv2d` runs); Winograd's kernels
//! are in shaders/winograd.wgsl, the batched 1x1 GEMM in conv2d.wgsl.

use super::conv2d::{packed_channels, ConvParams, CONV2D_GEMM_1X1_BATCHED, GEMM_1X1};
use super::policy::{ConvShape, KernelPolicy, WeightGradAlgo};
use super::winograd;
use super::GeomParams;
use crate::engine::{grid_1d, Gpu, GpuTensor, Kernel, Pass, Shader, WORKGROUP};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::ops::shape::ConvGeom;

pub const SHADER: Shader = Shader::new(
    "conv2d_grad.wgsl",
    include_str!("../../../shaders/conv2d_grad.wgsl"),
);
/// Transpose and zero-pad a master conv weight into a packed layout.
pub const TRANSPOSE_PAD: Kernel = Kernel::new(&SHADER, "transpose_pad");
/// Weight gradient as a split-K GEMM, 16 channels x 8 taps per invocation.
pub const CONV2D_WEIGHT_GRAD: Kernel = Kernel::new(&SHADER, "conv2d_weight_grad");
/// Adds the partial weight gradients of pixel splits in split order.
pub const CONV_GRAD_SUM_SPLITS: Kernel = Kernel::new(&SHADER, "conv_grad_sum_splits");
/// The GEMM path's input rows: the input's taps per pixel (im2row).
pub const WEIGHT_GRAD_INPUT_ROWS: Kernel = Kernel::new(&SHADER, "weight_grad_input_rows");
/// The GEMM path's output-gradient rows: dy's channels per pixel.
pub const WEIGHT_GRAD_OUTPUT_ROWS: Kernel = Kernel::new(&SHADER, "weight_grad_output_rows");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[
    TRANSPOSE_PAD,
    CONV2D_WEIGHT_GRAD,
    CONV_GRAD_SUM_SPLITS,
    WEIGHT_GRAD_INPUT_ROWS,
    WEIGHT_GRAD_OUTPUT_ROWS,
];

/// Mirrors `ConvGradParams` in shaders/conv2d_grad.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ConvGradParams {
    pub geom: GeomParams,
    /// cin * kh * kw.
    pub k: u32,
    pub splits: u32,
    pub pixels_per_split: u32,
    /// transpose_pad: `[batches, rows, cols]` to `[batches, cols, rows_pad]`.
    pub batches: u32,
    pub rows: u32,
    pub cols: u32,
    pub rows_pad: u32,
    /// The GEMM path: the round's first split, the input rows' length (K
    /// rounded up to whole vec4s), the output-gradient rows' length, and
    /// whether `conv_grad_sum_splits` adds to what dw holds.
    pub split0: u32,
    pub k_pitch: u32,
    pub cout_pad: u32,
    pub accumulate: u32,
}

impl ConvGradParams {
    pub(crate) fn geometry(g: &ConvGeom) -> Self {
        ConvGradParams {
            geom: GeomParams::new(g),
            k: (g.cin * g.kh * g.kw) as u32,
            ..Default::default()
        }
    }
}

/// The kernel for the layer `g` (of shape `s`): the policy's choice, except
/// that Winograd whose rows would not fit `scratch`'s budget gives the
/// choice without Winograd.
pub fn choose(
    gpu: &Gpu,
    policy: &KernelPolicy,
    g: &ConvGeom,
    s: &ConvShape,
    scratch: &WeightGradScratch,
) -> WeightGradAlgo {
    let algo = policy.weight_grad(s);
    if algo == WeightGradAlgo::Winograd && winograd_grad_plan(g, scratch.budget(gpu)).is_none() {
        let others = KernelPolicy {
            winograd: false,
            weight_grad: None,
            ..*policy
        };
        return others.weight_grad(s);
    }
    algo
}

/// Record dw (`dw`, `[cout, cin, kh, kw]`) of the layer `g` with `algo`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn record(
    pass: &mut Pass,
    g: &ConvGeom,
    algo: WeightGradAlgo,
    x: &GpuTensor,
    dy: &GpuTensor,
    dw: &GpuTensor,
    placeholder: &GpuTensor,
    scratch: &mut WeightGradScratch,
) -> Result<()> {
    match algo {
        WeightGradAlgo::SplitK => record_split_k(pass, g, x, dy, dw),
        WeightGradAlgo::Im2rowGemm => record_rows_gemm(pass, g, x, dy, dw, placeholder, scratch),
        WeightGradAlgo::Winograd => record_winograd(pass, g, x, dy, dw, placeholder, scratch),
    }
}

/// The weight-gradient GEMM aims for about this many invocations (16 x 8
/// blocks times pixel splits), enough to fill a device...
const WEIGHT_GRAD_INVOCATIONS: usize = 16384;
/// ...but never splits the pixels into ranges shorter than this...
const MIN_PIXELS_PER_SPLIT: usize = 64;
/// ...nor longer than this: one invocation loops over its range, and
/// lavapipe ends a kernel's loops after 65535 iterations (`Gpu::loop_limit`),
/// which conv1's weight gradient at batch 100 (1.25M pixels, 19 splits)
/// would pass.
const MAX_PIXELS_PER_SPLIT: usize = 32768;

/// `(splits, pixels per split)` of the weight-gradient GEMM: one split when
/// the 16 x 8 blocks alone fill the device (deep layers), many when the
/// pixels dominate (conv1 at batch 64: 802816 pixels, 444 blocks). Depends
/// on the shapes only, so a step's reduction order never changes.
fn weight_grad_splits(blocks: usize, pixels: usize) -> (usize, usize) {
    let wanted = WEIGHT_GRAD_INVOCATIONS.div_ceil(blocks.max(1));
    let most = pixels.div_ceil(MIN_PIXELS_PER_SPLIT).max(1);
    let per = pixels
        .div_ceil(wanted.clamp(1, most))
        .clamp(1, MAX_PIXELS_PER_SPLIT);
    (pixels.div_ceil(per).max(1), per)
}

/// The split-K kernel: pixel ranges whose partial sums are then added in
/// split order.
fn record_split_k(
    pass: &mut Pass,
    g: &ConvGeom,
    x: &GpuTensor,
    dy: &GpuTensor,
    dw: &GpuTensor,
) -> Result<()> {
    let k = g.cin * g.kh * g.kw;
    // conv2d_weight_grad's block: 16 output channels x 8 taps.
    let blocks = g.cout.div_ceil(16) * k.div_ceil(8);
    let (splits, per) = weight_grad_splits(blocks, g.n * g.ho * g.wo);
    let params = ConvGradParams {
        splits: splits as u32,
        pixels_per_split: per as u32,
        ..ConvGradParams::geometry(g)
    };
    let partial = if splits == 1 {
        dw.clone()
    } else {
        pass.gpu().alloc(&[splits, g.cout, k])?
    };
    dispatch_linear(
        pass,
        CONV2D_WEIGHT_GRAD,
        &params,
        &[&partial, x, dy],
        splits * blocks,
    )?;
    if splits > 1 {
        dispatch_linear(
            pass,
            CONV_GRAD_SUM_SPLITS,
            &params,
            &[dw, &partial],
            dw.len(),
        )?;
    }
    Ok(())
}

/// The GEMM path aims for about this many GEMM invocations (32 x 16 blocks
/// times pixel splits), enough to keep every core of a CPU adapter busy...
const ROWS_GEMM_INVOCATIONS: usize = 4096;
/// ...with splits of at least this many pixels, so that writing and adding
/// each split's partial dw stays small beside its GEMM...
const MIN_ROWS_PER_SPLIT: usize = 256;
/// ...and at most this many: the GEMM loops over a split's pixels, and
/// lavapipe ends a kernel's loops after 65535 iterations.
const MAX_ROWS_PER_SPLIT: usize = 32768;
/// By default the rows of one round (of splits) take at most this much
/// memory each (or the adapter's largest binding, if smaller): a batch's
/// im2row is 2.8 GB at conv1, batch 64, so rounds reuse one scratch buffer.
const ROWS_BYTES: u64 = 128 << 20;

/// How the GEMM path cuts a layer's pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RowsPlan {
    /// Pixels per split (the GEMM's K).
    pub per_split: usize,
    pub splits: usize,
    /// Splits per round, whose rows fit the scratch budget at once.
    pub per_round: usize,
    /// Input rows' length: K rounded up to whole vec4s.
    pub k_pitch: usize,
}

/// The GEMM path's plan for `g` when each set of rows may take `budget`
/// bytes; depends on the shapes alone, so a step's reduction order never
/// changes.
pub fn rows_plan(g: &ConvGeom, budget: u64) -> Result<RowsPlan> {
    let k = g.cin * g.kh * g.kw;
    let k_pitch = k.next_multiple_of(4);
    let row_bytes = (k_pitch.max(packed_channels(g.cout)) * 4) as u64;
    let most = (budget / row_bytes) as usize;
    if most == 0 {
        return Err(Error::op(
            "conv2d_backward_weight",
            format!("one pixel's {k} taps do not fit a storage binding of {budget} bytes"),
        ));
    }
    let pixels = g.n * g.ho * g.wo;
    let blocks = k_pitch.div_ceil(GEMM_1X1.pixels) * g.cout.div_ceil(GEMM_1X1.channels);
    let wanted = ROWS_GEMM_INVOCATIONS.div_ceil(blocks).max(1);
    // Splits short enough that a round holds `wanted` of them where the
    // budget allows: a round's GEMM is one dispatch, its splits its
    // parallelism.
    let per_split = pixels
        .div_ceil(wanted)
        .min(most / wanted)
        .max(MIN_ROWS_PER_SPLIT)
        .min(pixels)
        .min(MAX_ROWS_PER_SPLIT)
        .min(most)
        .max(1);
    let splits = pixels.div_ceil(per_split);
    Ok(RowsPlan {
        per_split,
        splits,
        per_round: (most / per_split).clamp(1, splits),
        k_pitch,
    })
}

/// Device buffers for the GEMM path's rows, shared by every layer of a
/// training step: a pass keeps each buffer it binds alive until it is
/// submitted, so buffers of their own per layer would add up to gigabytes
/// at batch 64. Dispatches in one pass run in order, so reuse is safe.
pub struct WeightGradScratch {
    input_rows: Option<GpuTensor>,
    output_rows: Option<GpuTensor>,
    /// Winograd's per-point products of every split.
    products: Option<GpuTensor>,
    /// Bytes each set of rows may take (then capped by the binding limit).
    budget: u64,
}

impl Default for WeightGradScratch {
    fn default() -> Self {
        Self::with_budget(ROWS_BYTES)
    }
}

impl WeightGradScratch {
    /// Rows of at most `bytes` each: a layer then runs in more, smaller
    /// rounds, for devices short of memory (and for tests of the rounds).
    pub fn with_budget(bytes: u64) -> Self {
        WeightGradScratch {
            input_rows: None,
            output_rows: None,
            products: None,
            budget: bytes,
        }
    }

    /// Bytes a set of rows may take on `gpu`.
    fn budget(&self, gpu: &Gpu) -> u64 {
        self.budget.min(gpu.max_binding())
    }

    /// At least `len` floats of `slot`, grown (replaced) when too small.
    fn buffer(slot: &mut Option<GpuTensor>, gpu: &Gpu, len: usize) -> Result<GpuTensor> {
        if let Some(t) = slot.as_ref().filter(|t| t.len() >= len) {
            return Ok(t.clone());
        }
        let t = gpu.alloc(&[len])?;
        *slot = Some(t.clone());
        Ok(t)
    }
}

/// The GEMM path (`WeightGradAlgo::Im2rowGemm`): per round of pixel
/// splits, the input's taps and dy's channels written as rows per pixel,
/// then the batched 1x1 GEMM, whose "image" s is split s (its weights
/// split s's dy rows), into partial sums that `conv_grad_sum_splits` adds
/// to dw in split order.
fn record_rows_gemm(
    pass: &mut Pass,
    g: &ConvGeom,
    x: &GpuTensor,
    dy: &GpuTensor,
    dw: &GpuTensor,
    placeholder: &GpuTensor,
    scratch: &mut WeightGradScratch,
) -> Result<()> {
    let gpu = pass.gpu();
    let plan = rows_plan(g, scratch.budget(gpu))?;
    gpu.check_loop_count(
        "conv2d_backward_weight",
        &format!("a split of {} pixels", plan.per_split),
        plan.per_split as u64,
    )?;
    let k = g.cin * g.kh * g.kw;
    let cout_pad = packed_channels(g.cout);
    let rows = plan.per_round * plan.per_split;
    let input_rows = WeightGradScratch::buffer(&mut scratch.input_rows, gpu, rows * plan.k_pitch)?;
    let output_rows = WeightGradScratch::buffer(&mut scratch.output_rows, gpu, rows * cout_pad)?;
    let partial = if plan.splits == 1 {
        dw.clone()
    } else {
        gpu.alloc(&[plan.per_round, g.cout, k])?
    };
    for split0 in (0..plan.splits).step_by(plan.per_round) {
        let splits = plan.per_round.min(plan.splits - split0);
        let params = ConvGradParams {
            splits: splits as u32,
            pixels_per_split: plan.per_split as u32,
            split0: split0 as u32,
            k_pitch: plan.k_pitch as u32,
            cout_pad: cout_pad as u32,
            accumulate: (split0 > 0) as u32,
            ..ConvGradParams::geometry(g)
        };
        let rows = splits * plan.per_split;
        dispatch_linear(
            pass,
            WEIGHT_GRAD_INPUT_ROWS,
            &params,
            &[&input_rows, x],
            rows * plan.k_pitch.div_ceil(16),
        )?;
        dispatch_linear(
            pass,
            WEIGHT_GRAD_OUTPUT_ROWS,
            &params,
            &[&output_rows, dy],
            rows * cout_pad / 16,
        )?;
        // Split s as an "image": its per_split pixels' rows of taps times
        // their dy rows, into split s's partial dw [cout][K].
        BatchedGemm {
            images: splits,
            reduce: plan.per_split,
            row_pitch: plan.k_pitch,
            stored: k,
            cout: g.cout,
        }
        .record(pass, &input_rows, &output_rows, placeholder, &partial)?;
        if plan.splits > 1 {
            dispatch_linear(
                pass,
                CONV_GRAD_SUM_SPLITS,
                &params,
                &[dw, &partial],
                dw.len(),
            )?;
        }
    }
    Ok(())
}

/// One dispatch of conv2d_gemm_1x1_batched as both GEMM weight-gradient
/// paths use it: `images` independent products, image i of `rows`
/// `[reduce][row_pitch]` (its "input channels" x "pixels") times its
/// weights `[reduce][cout_pad]`, writing `[cout][stored]` (the first
/// `stored` of a row's values) to image i of `out`.
struct BatchedGemm {
    images: usize,
    reduce: usize,
    row_pitch: usize,
    stored: usize,
    cout: usize,
}

impl BatchedGemm {
    fn record(
        &self,
        pass: &mut Pass,
        rows: &GpuTensor,
        weights: &GpuTensor,
        placeholder: &GpuTensor,
        out: &GpuTensor,
    ) -> Result<()> {
        // Each image as a 1x1 convolution of `reduce` channels over one row
        // of row_pitch pixels, whose output row holds `stored` of them.
        let params = ConvParams {
            geom: GeomParams {
                n: self.images as u32,
                cin: self.reduce as u32,
                h: 1,
                w: self.row_pitch as u32,
                cout: self.cout as u32,
                ho: 1,
                wo: self.stored as u32,
                kh: 1,
                kw: 1,
                stride_h: 1,
                stride_w: 1,
                pad_h: 0,
                pad_w: 0,
            },
            cout_pad: packed_channels(self.cout) as u32,
            in_c_total: self.reduce as u32,
            out_c_total: self.cout as u32,
            ..Default::default()
        };
        let groups = grid_1d(
            pass.gpu(),
            GEMM_1X1.threads(self.images, self.row_pitch, self.cout),
            WORKGROUP,
        )?;
        pass.dispatch(
            CONV2D_GEMM_1X1_BATCHED,
            &params,
            &[rows, weights, placeholder, placeholder, out],
            groups,
        );
        Ok(())
    }
}

/// Winograd's weight gradient splits the tiles into runs of at least this
/// many (its GEMM's K), aiming for `ROWS_GEMM_INVOCATIONS` over the 36
/// points' GEMMs together.
const MIN_TILES_PER_SPLIT: usize = 16;

/// How Winograd's weight gradient cuts a layer's tiles.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WinogradGradPlan {
    pub tiles_per_split: usize,
    pub splits: usize,
    /// `splits * tiles_per_split`: the tiles past the layer's are zero.
    pub tiles_pad: usize,
    /// cin rounded up to whole vec4s: the transformed input's rows.
    pub row_pitch: usize,
}

/// The plan for a 3x3 stride-1 layer `g` whose transformed rows and
/// products may each take `budget` bytes; None where they would not fit
/// (the other kernels run then).
pub fn winograd_grad_plan(g: &ConvGeom, budget: u64) -> Option<WinogradGradPlan> {
    if !winograd::applies(g.kh, g.kw, g.stride) {
        return None;
    }
    let (_, _, tiles, _) = winograd::tile_counts(g);
    let points = winograd::POINTS * winograd::POINTS;
    let row_pitch = g.cin.next_multiple_of(4);
    let blocks = points * row_pitch.div_ceil(GEMM_1X1.pixels) * g.cout.div_ceil(GEMM_1X1.channels);
    let wanted = ROWS_GEMM_INVOCATIONS.div_ceil(blocks).max(1);
    let tiles_per_split = tiles.div_ceil(wanted).clamp(
        MIN_TILES_PER_SPLIT.min(tiles),
        tiles.min(MAX_ROWS_PER_SPLIT),
    );
    let splits = tiles.div_ceil(tiles_per_split);
    let tiles_pad = splits * tiles_per_split;
    let rows = points * tiles_pad * row_pitch.max(packed_channels(g.cout)) * 4;
    let products = points * splits * g.cout * g.cin * 4;
    (rows.max(products) as u64 <= budget).then_some(WinogradGradPlan {
        tiles_per_split,
        splits,
        tiles_pad,
        row_pitch,
    })
}

/// Winograd's weight gradient (`WeightGradAlgo::Winograd`): the input's
/// tiles transformed (`BT d B`) and dy's (`A dy AT`) as rows per tile, the
/// 36 points' sums over the tiles as the batched 1x1 GEMM (one "image" per
/// point and split of the tiles, its weights that split's dy rows), then
/// `GT M G` of the split-ordered sums.
fn record_winograd(
    pass: &mut Pass,
    g: &ConvGeom,
    x: &GpuTensor,
    dy: &GpuTensor,
    dw: &GpuTensor,
    placeholder: &GpuTensor,
    scratch: &mut WeightGradScratch,
) -> Result<()> {
    const OP: &str = "conv2d_backward_weight";
    let gpu = pass.gpu();
    let plan = winograd_grad_plan(g, scratch.budget(gpu)).ok_or_else(|| {
        Error::op(
            OP,
            format!(
                "Winograd needs a 3x3 stride-1 layer whose transformed tiles fit {} bytes; \
                 this is {}x{} stride {:?} on [{}, {}, {}, {}]",
                scratch.budget(gpu),
                g.kh,
                g.kw,
                g.stride,
                g.n,
                g.cin,
                g.h,
                g.w
            ),
        )
    })?;
    gpu.check_loop_count(
        OP,
        &format!("a split of {} tiles", plan.tiles_per_split),
        plan.tiles_per_split as u64,
    )?;
    let points = winograd::POINTS * winograd::POINTS;
    let cout_pad = packed_channels(g.cout);
    let (th, tw, tiles, _) = winograd::tile_counts(g);
    let input_rows = WeightGradScratch::buffer(
        &mut scratch.input_rows,
        gpu,
        points * plan.tiles_pad * plan.row_pitch,
    )?;
    let output_rows = WeightGradScratch::buffer(
        &mut scratch.output_rows,
        gpu,
        points * plan.tiles_pad * cout_pad,
    )?;
    let products = WeightGradScratch::buffer(
        &mut scratch.products,
        gpu,
        points * plan.splits * g.cout * g.cin,
    )?;
    let params = winograd::WinogradParams {
        geom: GeomParams::new(g),
        cout_pad: cout_pad as u32,
        in_c_total: g.cin as u32,
        tiles_h: th as u32,
        tiles_w: tw as u32,
        tiles: tiles as u32,
        tiles_pad: plan.tiles_pad as u32,
        row_pitch: plan.row_pitch as u32,
        splits: plan.splits as u32,
        ..Default::default()
    };
    dispatch_linear(
        pass,
        winograd::WINOGRAD_INPUT_ROWS,
        &params,
        &[x, &input_rows],
        plan.tiles_pad * g.cin,
    )?;
    dispatch_linear(
        pass,
        winograd::WINOGRAD_GRAD_OUTPUT_ROWS,
        &params,
        &[dy, &output_rows],
        plan.tiles_pad * cout_pad,
    )?;
    // Point t, split s as "image" t * splits + s: its tiles' rows of
    // transformed input channels times their transformed dy rows, into
    // that point and split's products [cout][cin].
    BatchedGemm {
        images: points * plan.splits,
        reduce: plan.tiles_per_split,
        row_pitch: plan.row_pitch,
        stored: g.cin,
        cout: g.cout,
    }
    .record(pass, &input_rows, &output_rows, placeholder, &products)?;
    dispatch_linear(
        pass,
        winograd::WINOGRAD_GRAD_WEIGHTS,
        &params,
        &[&products, dw],
        g.cout * g.cin,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weight_grad_splits_cover_the_pixels_within_the_loop_limit() {
        // conv1 of the 9-flow model at batch 64 and 100, a deep layer, a tiny one.
        for (blocks, pixels) in [(444, 802_816), (444, 1_254_400), (18_432, 200_704), (1, 10)] {
            let (splits, per) = weight_grad_splits(blocks, pixels);
            assert!(splits * per >= pixels && (splits - 1) * per < pixels);
            assert!(
                per <= MAX_PIXELS_PER_SPLIT,
                "{blocks} blocks, {pixels} pixels: {per}"
            );
        }
    }
}
