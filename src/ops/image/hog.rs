//! HOG kernels (Dalal-Triggs as computed by OpenCV's `HOGDescriptor`, see
//! `../shared/data/hog/README.md`): the bit-exact pyramid resize, gradients,
//! block histograms with L2-Hys normalisation, and linear-SVM window scores.
//! Each GPU launcher sits beside its CPU reference; both do the same float
//! operations in the same order as OpenCV where the order matters.
//!
//! Per-pixel tensors have 4 channels so the GPU reads a pixel in one vec4
//! load: images `[H, W, 4]` holding (r, g, b, 0) as 0..255 f32, gradients
//! `[H, W, 4]` holding (mag*(1-frac), mag*frac, bin0, 0). OpenCV works in BGR,
//! which only matters for its channel tie-break, handled here. Block
//! histograms are `[rows, cols, 36]` with the 36 values bin-major, the 4 cells
//! inner (`9 x 4`); `window_descriptor` puts them in OpenCV's order (cells
//! outer) and `svm_table` permutes the SVM to match the GPU layout.

use image::RgbImage;

use super::border::reflect101;
use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new("hog.wgsl", include_str!("../../../shaders/hog.wgsl"));
pub const HOG_RESIZE: Kernel = Kernel::new(&SHADER, "hog_resize");
pub const HOG_GRADIENT: Kernel = Kernel::new(&SHADER, "hog_gradient");
pub const HOG_BLOCKS: Kernel = Kernel::new(&SHADER, "hog_blocks");
pub const SCORES_SHADER: Shader = Shader::new(
    "hog_scores.wgsl",
    include_str!("../../../shaders/hog_scores.wgsl"),
);
pub const HOG_BLOCK_DOTS: Kernel = Kernel::new(&SCORES_SHADER, "hog_block_dots");
pub const HOG_SCORES: Kernel = Kernel::new(&SCORES_SHADER, "hog_scores");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[
    HOG_RESIZE,
    HOG_GRADIENT,
    HOG_BLOCKS,
    HOG_BLOCK_DOTS,
    HOG_SCORES,
];

pub const NBINS: usize = 9;
pub const CELL: usize = 8;
pub const BLOCK: usize = 16;
pub const BLOCK_STRIDE: usize = 8;
pub const BLOCK_HIST: usize = 4 * NBINS;
pub const WIN_W: usize = 64;
pub const WIN_H: usize = 128;
/// Blocks per window along x and y.
pub const WIN_BLOCKS_X: usize = (WIN_W - BLOCK) / BLOCK_STRIDE + 1;
pub const WIN_BLOCKS_Y: usize = (WIN_H - BLOCK) / BLOCK_STRIDE + 1;
pub const DESCRIPTOR_LEN: usize = WIN_BLOCKS_X * WIN_BLOCKS_Y * BLOCK_HIST;

// Offsets into the constant table shared by the gradient and block kernels.
const GAUSS: usize = 0;
const ATAN: usize = 256;
pub const TABLE_LEN: usize = ATAN + 8;
/// Channels of every per-pixel tensor.
pub const PIXEL: usize = 4;

/// OpenCV's polynomial atan constants (degrees) as OpenCV computes them:
/// `0.9997878412794807f * (float)(180/CV_PI)` and so on. The literals are
/// the shortest ones for the same f32 values.
fn atan_consts() -> [f32; 4] {
    let k = (180.0 / std::f64::consts::PI) as f32;
    [
        0.999_787_87_f32 * k,
        -0.325_808_4_f32 * k,
        0.155_578_66_f32 * k,
        -0.044_326_555_f32 * k,
    ]
}

/// The constants both backends read: the block's Gaussian weights (sigma 4,
/// centre 8), the atan polynomial, degree-to-radian and radian-to-bin
/// scales, and the atan epsilon. Computed here in f32 exactly as OpenCV
/// computes them, so the GPU does not depend on its own `exp`. (The sqrt
/// gamma of 0..255 is computed in place: f32 sqrt is correctly rounded on
/// the CPU, and within an ulp on GPUs, far inside the descriptor tolerance.)
pub fn tables() -> Vec<f32> {
    let mut t = vec![0f32; TABLE_LEN];
    let sigma = 4.0f32;
    let scale = 1.0f32 / (sigma * sigma * 2.0);
    for i in 0..BLOCK {
        for j in 0..BLOCK {
            let di = (i as f32 - 8.0) * (i as f32 - 8.0);
            let dj = (j as f32 - 8.0) * (j as f32 - 8.0);
            t[GAUSS + i * BLOCK + j] = (-(di + dj) * scale).exp();
        }
    }
    let p = atan_consts();
    t[ATAN..ATAN + 4].copy_from_slice(&p);
    t[ATAN + 4] = (std::f64::consts::PI / 180.0) as f32;
    t[ATAN + 5] = (NBINS as f64 / std::f64::consts::PI) as f32;
    t[ATAN + 6] = f64::EPSILON as f32;
    t
}

/// `cv::cartToPolar`'s angle in radians: the vectorised polynomial atan2.
fn fast_atan(y: f32, x: f32, t: &[f32]) -> f32 {
    let (ax, ay) = (x.abs(), y.abs());
    let c = ax.min(ay) / (ax.max(ay) + t[ATAN + 6]);
    let cc = c * c;
    let mut a = cc
        .mul_add(t[ATAN + 3], t[ATAN + 2])
        .mul_add(cc, t[ATAN + 1])
        .mul_add(cc, t[ATAN])
        * c;
    if ax < ay {
        a = 90.0 - a;
    }
    if x < 0.0 {
        a = 180.0 - a;
    }
    if y < 0.0 {
        a = 360.0 - a;
    }
    a * t[ATAN + 4]
}

/// An RGB image as the `[H, W, 4]` f32 tensor the kernels read.
pub fn image_tensor(img: &RgbImage) -> Tensor {
    let (w, h) = img.dimensions();
    Tensor::new(vec![h as usize, w as usize, PIXEL], image_values(img)).expect("w*h*4 values")
}

/// The values of `image_tensor`: (r, g, b, 0) per pixel.
pub fn image_values(img: &RgbImage) -> Vec<f32> {
    img.as_raw()
        .chunks_exact(3)
        .flat_map(|p| [p[0] as f32, p[1] as f32, p[2] as f32, 0.0])
        .collect()
}

fn dims3(op: &'static str, shape: &[usize], c: usize) -> Result<(usize, usize)> {
    match shape {
        [h, w, cc] if *cc == c => Ok((*h, *w)),
        _ => Err(Error::op(
            op,
            format!("expected an [H, W, {c}] tensor, got {shape:?}"),
        )),
    }
}

// ---------------------------------------------------------------------------
// Resize (cv::resize with INTER_LINEAR_EXACT on 8-bit images)

/// Per destination index along one axis: the two source indices and the
/// 8-bit weight `w` of the second (the first gets 256 - w). OpenCV computes
/// the position in IEEE doubles as `(d + 0.5) / (dst/src) - 0.5`, rounds the
/// fraction to 1/256 half-to-even, and clamps to the edge pixels.
pub fn linear_exact_coeffs(src: usize, dst: usize) -> Vec<[u32; 3]> {
    let scale = 1.0 / (dst as f64 / src as f64);
    (0..dst)
        .map(|d| {
            let f = scale * (d as f64 + 0.5) - 0.5;
            let i = f.floor();
            let ii = i as i64;
            if ii < 0 || src < 2 {
                [0, 0, 0]
            } else if ii >= src as i64 - 1 {
                [src as u32 - 1, src as u32 - 1, 0]
            } else {
                let w = ((f - i) * 256.0).round_ties_even() as u32;
                [ii as u32, ii as u32 + 1, w]
            }
        })
        .collect()
}

/// The coefficient table the GPU resize reads: x entries then y entries,
/// `i0 * 512 + w` each (exact in f32). The kernel takes the second tap as
/// `min(i0 + 1, src - 1)`, which is `linear_exact_coeffs`'s wherever its
/// weight is not 0.
pub fn resize_table(src_w: usize, src_h: usize, dst_w: usize, dst_h: usize) -> Vec<f32> {
    linear_exact_coeffs(src_w, dst_w)
        .into_iter()
        .chain(linear_exact_coeffs(src_h, dst_h))
        .map(|[i0, _, w]| (i0 * 512 + w) as f32)
        .collect()
}

fn check_resize(sw: usize, sh: usize, dw: usize, dh: usize) -> Result<()> {
    if sw == 0 || sh == 0 || dw == 0 || dh == 0 {
        return Err(Error::op(
            "hog_resize",
            format!("cannot resize {sw}x{sh} to {dw}x{dh}"),
        ));
    }
    Ok(())
}

/// CPU reference: OpenCV's bit-exact bilinear resize of an 8-bit RGB image
/// (horizontal pass first, then vertical, `(v + 2^15) >> 16`).
pub fn resize_linear_exact_ref(img: &RgbImage, dw: usize, dh: usize) -> Result<RgbImage> {
    let (sw, sh) = (img.width() as usize, img.height() as usize);
    check_resize(sw, sh, dw, dh)?;
    let cx = linear_exact_coeffs(sw, dw);
    let cy = linear_exact_coeffs(sh, dh);
    let src = img.as_raw();
    let hrow = |y: usize, x: usize, c: usize| -> u32 {
        let [x0, x1, w] = cx[x];
        src[(y * sw + x0 as usize) * 3 + c] as u32 * (256 - w)
            + src[(y * sw + x1 as usize) * 3 + c] as u32 * w
    };
    let mut out = vec![0u8; dw * dh * 3];
    for (y, &[y0, y1, wy]) in cy.iter().enumerate() {
        for x in 0..dw {
            for c in 0..3 {
                let v = hrow(y0 as usize, x, c) * (256 - wy) + hrow(y1 as usize, x, c) * wy;
                out[(y * dw + x) * 3 + c] = ((v + (1 << 15)) >> 16) as u8;
            }
        }
    }
    Ok(RgbImage::from_raw(dw as u32, dh as u32, out).expect("sized above"))
}

/// Mirrors `HogParams` in shaders/hog.wgsl; one struct for its kernels.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct HogParams {
    pub src_w: u32,
    pub src_h: u32,
    pub w: u32,
    pub h: u32,
    pub nbx: u32,
    pub nby: u32,
    pub _pad: [u32; 2],
}

/// GPU resize of `src` ([H, W, 4]) to `dw` x `dh`; `table` is `resize_table`.
pub fn resize_linear_exact(
    pass: &mut Pass,
    src: &GpuTensor,
    table: &GpuTensor,
    dw: usize,
    dh: usize,
) -> Result<GpuTensor> {
    let (sh, sw) = dims3("hog_resize", &src.shape, PIXEL)?;
    check_resize(sw, sh, dw, dh)?;
    let out = pass.gpu().alloc(&[dh, dw, PIXEL])?;
    resize_into(pass, src, table, &out)?;
    Ok(out)
}

/// Like `resize_linear_exact`, into an existing `[dh, dw, 4]` tensor.
pub fn resize_into(
    pass: &mut Pass,
    src: &GpuTensor,
    table: &GpuTensor,
    out: &GpuTensor,
) -> Result<()> {
    let (sh, sw) = dims3("hog_resize", &src.shape, PIXEL)?;
    let (dh, dw) = dims3("hog_resize", &out.shape, PIXEL)?;
    check_resize(sw, sh, dw, dh)?;
    if table.len() != dw + dh {
        return Err(Error::op(
            "hog_resize",
            format!(
                "coefficient table has {} values, {dw}x{dh} needs {}",
                table.len(),
                dw + dh
            ),
        ));
    }
    let params = HogParams {
        src_w: sw as u32,
        src_h: sh as u32,
        w: dw as u32,
        h: dh as u32,
        ..Default::default()
    };
    dispatch_linear(pass, HOG_RESIZE, &params, &[out, src, table], dw * dh)
}

// ---------------------------------------------------------------------------
// Gradient

/// CPU reference of `HOGDescriptor::computeGradient` with gamma correction
/// and no padding: per pixel `[mag*(1-frac), mag*frac, bin0, 0]` in an
/// `[H, W, 4]` tensor (the second bin is `bin0 + 1` modulo 9).
pub fn gradient_ref(img: &RgbImage) -> Result<Tensor> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w < 2 || h < 2 {
        return Err(Error::op(
            "hog_gradient",
            format!("image of {w}x{h} is too small for central differences"),
        ));
    }
    let t = tables();
    let src = img.as_raw();
    let px = |x: usize, y: usize, c: usize| (src[(y * w + x) * 3 + c] as f32).sqrt();
    // OpenCV's SIMD loop covers x < 4*floor(w/4); the scalar tail breaks ties
    // the other way (see README step 2).
    let simd_end = w / 4 * 4;
    let mut out = vec![0f32; w * h * PIXEL];
    for y in 0..h {
        let (ym, yp) = (reflect101(y as isize - 1, h), reflect101(y as isize + 1, h));
        for x in 0..w {
            let (xm, xp) = (reflect101(x as isize - 1, w), reflect101(x as isize + 1, w));
            // Channels in OpenCV's BGR order: rgb index 2, 1, 0.
            let d = |c: usize| {
                let dx = px(xp, y, c) - px(xm, y, c);
                let dy = px(x, yp, c) - px(x, ym, c);
                (dx, dy, dx * dx + dy * dy)
            };
            let (b, g, r) = (d(2), d(1), d(0));
            let (dx, dy) = if x < simd_end {
                let gr = if r.2 > g.2 { r } else { g };
                let best = if r.2.max(g.2) > b.2 { gr } else { b };
                (best.0, best.1)
            } else {
                let mut best = r;
                if best.2 < g.2 {
                    best = g;
                }
                if best.2 < b.2 {
                    best = b;
                }
                (best.0, best.1)
            };
            let mag = dx.mul_add(dx, dy * dy).sqrt();
            let a = fast_atan(dy, dx, &t) * t[ATAN + 5] - 0.5;
            let hidx = a.floor();
            let frac = a - hidx;
            let mut bin = hidx as i32;
            if bin < 0 {
                bin += NBINS as i32;
            } else if bin >= NBINS as i32 {
                bin -= NBINS as i32;
            }
            let o = (y * w + x) * PIXEL;
            out[o] = mag * (1.0 - frac);
            out[o + 1] = mag * frac;
            out[o + 2] = bin as f32;
        }
    }
    Tensor::new(vec![h, w, PIXEL], out)
}

/// GPU gradient of an `[H, W, 4]` image tensor; `tables` holds `tables()`.
pub fn gradient(pass: &mut Pass, img: &GpuTensor, tables: &GpuTensor) -> Result<GpuTensor> {
    let (h, w) = dims3("hog_gradient", &img.shape, PIXEL)?;
    let out = pass.gpu().alloc(&[h, w, PIXEL])?;
    gradient_into(pass, img, tables, &out)?;
    Ok(out)
}

pub fn gradient_into(
    pass: &mut Pass,
    img: &GpuTensor,
    tables: &GpuTensor,
    out: &GpuTensor,
) -> Result<()> {
    let (h, w) = dims3("hog_gradient", &img.shape, PIXEL)?;
    if out.shape != img.shape {
        return Err(Error::op(
            "hog_gradient",
            format!("output {:?} for an image {:?}", out.shape, img.shape),
        ));
    }
    if w < 2 || h < 2 {
        return Err(Error::op(
            "hog_gradient",
            format!("image of {w}x{h} is too small for central differences"),
        ));
    }
    let params = HogParams {
        w: w as u32,
        h: h as u32,
        ..Default::default()
    };
    dispatch_linear(pass, HOG_GRADIENT, &params, &[out, img, tables], w * h)
}

// ---------------------------------------------------------------------------
// Blocks

/// Blocks (16x16 at stride 8) that fit in a `w` x `h` image: (columns, rows).
pub fn block_grid(w: usize, h: usize) -> Result<(usize, usize)> {
    if w < BLOCK || h < BLOCK {
        return Err(Error::op(
            "hog_blocks",
            format!("image of {w}x{h} is smaller than one {BLOCK}x{BLOCK} block"),
        ));
    }
    Ok((
        (w - BLOCK) / BLOCK_STRIDE + 1,
        (h - BLOCK) / BLOCK_STRIDE + 1,
    ))
}

/// The cells pixel `j` of a block votes into along one axis, with weights
/// (cell coordinate `(j+0.5)/8 - 0.5`, votes outside the block dropped).
fn cell_votes(j: usize) -> [(usize, f32); 2] {
    let c = (j as f32 + 0.5) / CELL as f32 - 0.5;
    let c0 = c.floor();
    let f = c - c0;
    match c0 as i32 {
        -1 => [(0, f), (0, 0.0)],
        0 => [(0, 1.0 - f), (1, f)],
        _ => [(1, 1.0 - f), (1, 0.0)],
    }
}

fn normalize_l2hys(hist: &mut [f32]) {
    let sum: f32 = hist.iter().map(|v| v * v).sum();
    let scale = 1.0 / (sum.sqrt() + hist.len() as f32 * 0.1);
    let mut sum2 = 0f32;
    for v in hist.iter_mut() {
        *v = (*v * scale).min(0.2);
        sum2 += *v * *v;
    }
    let scale = 1.0 / (sum2.sqrt() + 1e-3);
    for v in hist.iter_mut() {
        *v *= scale;
    }
}

/// CPU reference: the L2-Hys-normalised 36-bin histogram of every block,
/// `[rows, cols, 36]`, bin-major with the cells (top-left, bottom-left,
/// top-right, bottom-right) inner.
pub fn blocks_ref(grad: &Tensor) -> Result<Tensor> {
    let (h, w) = dims3("hog_blocks", grad.shape(), PIXEL)?;
    let (nbx, nby) = block_grid(w, h)?;
    let t = tables();
    let g = grad.data();
    let mut out = vec![0f32; nbx * nby * BLOCK_HIST];
    for by in 0..nby {
        for bx in 0..nbx {
            let hist = &mut out[(by * nbx + bx) * BLOCK_HIST..][..BLOCK_HIST];
            for i in 0..BLOCK {
                let vy = cell_votes(i);
                for j in 0..BLOCK {
                    let vx = cell_votes(j);
                    let o = ((by * BLOCK_STRIDE + i) * w + bx * BLOCK_STRIDE + j) * PIXEL;
                    let (a0, a1, b0) = (g[o], g[o + 1], g[o + 2] as usize);
                    let b1 = if b0 + 1 == NBINS { 0 } else { b0 + 1 };
                    let gw = t[GAUSS + i * BLOCK + j];
                    for &(cx, wx) in &vx {
                        for &(cy, wy) in &vy {
                            if wx == 0.0 || wy == 0.0 {
                                continue;
                            }
                            let wgt = gw * (wx * wy);
                            let cell = cx * 2 + cy;
                            hist[b0 * 4 + cell] += a0 * wgt;
                            hist[b1 * 4 + cell] += a1 * wgt;
                        }
                    }
                }
            }
            normalize_l2hys(hist);
        }
    }
    Tensor::new(vec![nby, nbx, BLOCK_HIST], out)
}

pub fn blocks(pass: &mut Pass, grad: &GpuTensor, tables: &GpuTensor) -> Result<GpuTensor> {
    let (h, w) = dims3("hog_blocks", &grad.shape, PIXEL)?;
    let (nbx, nby) = block_grid(w, h)?;
    let out = pass.gpu().alloc(&[nby, nbx, BLOCK_HIST])?;
    blocks_into(pass, grad, tables, &out)?;
    Ok(out)
}

pub fn blocks_into(
    pass: &mut Pass,
    grad: &GpuTensor,
    tables: &GpuTensor,
    out: &GpuTensor,
) -> Result<()> {
    let (h, w) = dims3("hog_blocks", &grad.shape, PIXEL)?;
    let (nbx, nby) = block_grid(w, h)?;
    if out.shape != [nby, nbx, BLOCK_HIST] {
        return Err(Error::op(
            "hog_blocks",
            format!(
                "output {:?}, expected [{nby}, {nbx}, {BLOCK_HIST}]",
                out.shape
            ),
        ));
    }
    let params = HogParams {
        w: w as u32,
        h: h as u32,
        nbx: nbx as u32,
        nby: nby as u32,
        ..Default::default()
    };
    dispatch_linear(pass, HOG_BLOCKS, &params, &[out, grad, tables], nbx * nby)
}

// ---------------------------------------------------------------------------
// Windows

/// Windows (64x128 at stride 8) over a block grid: (columns, rows); zero when
/// the image is smaller than a window.
pub fn window_grid(nbx: usize, nby: usize) -> (usize, usize) {
    (
        (nbx + 1).saturating_sub(WIN_BLOCKS_X),
        (nby + 1).saturating_sub(WIN_BLOCKS_Y),
    )
}

/// The descriptor of the window whose top-left block is (`bx`, `by`): blocks
/// by column first, then row, each with its 36 values (OpenCV's order).
pub fn window_descriptor(hist: &Tensor, bx: usize, by: usize) -> Result<Vec<f32>> {
    let (nby, nbx) = dims3("hog_descriptor", hist.shape(), BLOCK_HIST)?;
    if bx + WIN_BLOCKS_X > nbx || by + WIN_BLOCKS_Y > nby {
        return Err(Error::op(
            "hog_descriptor",
            format!("window at block ({bx}, {by}) does not fit a {nbx}x{nby} block grid"),
        ));
    }
    let mut d = Vec::with_capacity(DESCRIPTOR_LEN);
    for i in 0..WIN_BLOCKS_X {
        for j in 0..WIN_BLOCKS_Y {
            let o = ((by + j) * nbx + bx + i) * BLOCK_HIST;
            let b = &hist.data()[o..o + BLOCK_HIST];
            // Bin-major (9 x 4) to OpenCV's cell-major (4 x 9).
            d.extend((0..BLOCK_HIST).map(|e| b[(e % NBINS) * 4 + e / NBINS]));
        }
    }
    Ok(d)
}

fn check_svm(svm: &[f32]) -> Result<()> {
    if svm.len() != DESCRIPTOR_LEN + 1 {
        return Err(Error::op(
            "hog_scores",
            format!(
                "SVM has {} coefficients, expected {} weights and a bias",
                svm.len(),
                DESCRIPTOR_LEN
            ),
        ));
    }
    Ok(())
}

/// CPU reference: `dot(w, descriptor) + bias` for every window, row-major
/// (x fastest), accumulated in f64 as OpenCV does; `svm` in OpenCV's order.
pub fn scores_ref(hist: &Tensor, svm: &[f32]) -> Result<Vec<f64>> {
    let svm = &svm_table(svm)?;
    let (nby, nbx) = dims3("hog_scores", hist.shape(), BLOCK_HIST)?;
    let (nwx, nwy) = window_grid(nbx, nby);
    let h = hist.data();
    let mut out = Vec::with_capacity(nwx * nwy);
    for wy in 0..nwy {
        for wx in 0..nwx {
            let mut s = svm[DESCRIPTOR_LEN] as f64;
            for i in 0..WIN_BLOCKS_X {
                for j in 0..WIN_BLOCKS_Y {
                    let o = ((wy + j) * nbx + wx + i) * BLOCK_HIST;
                    let wo = (i * WIN_BLOCKS_Y + j) * BLOCK_HIST;
                    s += (0..BLOCK_HIST)
                        .map(|k| h[o + k] as f64 * svm[wo + k] as f64)
                        .sum::<f64>();
                }
            }
            out.push(s);
        }
    }
    Ok(out)
}

/// Mirrors `HogScoreParams` in shaders/hog_scores.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct HogScoreParams {
    pub nbx: u32,
    pub nby: u32,
    pub nwx: u32,
    pub nwy: u32,
    pub out_offset: u32,
    pub _pad: [u32; 3],
}

/// Values in the SVM tensor the score kernel reads: the 3781 coefficients
/// padded to whole vec4s.
pub const SVM_TABLE_LEN: usize = (DESCRIPTOR_LEN + 1).div_ceil(4) * 4;

/// The SVM in the block-histogram layout (bin-major per block), then the
/// bias, zero-padded to `SVM_TABLE_LEN`: what the score kernel reads.
pub fn svm_table(svm: &[f32]) -> Result<Vec<f32>> {
    check_svm(svm)?;
    let mut t = vec![0f32; SVM_TABLE_LEN];
    for (blk, w) in svm[..DESCRIPTOR_LEN].chunks_exact(BLOCK_HIST).enumerate() {
        for cell in 0..4 {
            for bin in 0..NBINS {
                t[blk * BLOCK_HIST + bin * 4 + cell] = w[cell * NBINS + bin];
            }
        }
    }
    t[DESCRIPTOR_LEN] = svm[DESCRIPTOR_LEN];
    Ok(t)
}

/// The scratch `scores_into` needs for a block grid: each block dotted with
/// each of the window's 105 block-weights.
pub fn dots_shape(nbx: usize, nby: usize) -> [usize; 2] {
    [WIN_BLOCKS_X * WIN_BLOCKS_Y, nbx * nby]
}

/// GPU window scores of one block grid, written to `out[offset..offset+n]`;
/// `svm` holds `svm_table`, `dots` has `dots_shape`. Returns n.
pub fn scores_into(
    pass: &mut Pass,
    hist: &GpuTensor,
    svm: &GpuTensor,
    dots: &GpuTensor,
    out: &GpuTensor,
    offset: usize,
) -> Result<usize> {
    let (nby, nbx) = dims3("hog_scores", &hist.shape, BLOCK_HIST)?;
    if dots.shape != dots_shape(nbx, nby) {
        return Err(Error::op(
            "hog_scores",
            format!(
                "block-dot scratch {:?}, expected {:?}",
                dots.shape,
                dots_shape(nbx, nby)
            ),
        ));
    }
    if svm.len() != SVM_TABLE_LEN {
        return Err(Error::op(
            "hog_scores",
            format!(
                "SVM tensor has {} values, expected {SVM_TABLE_LEN}",
                svm.len()
            ),
        ));
    }
    let (nwx, nwy) = window_grid(nbx, nby);
    let n = nwx * nwy;
    if offset + n > out.len() {
        return Err(Error::op(
            "hog_scores",
            format!(
                "{n} scores at offset {offset} overflow a buffer of {}",
                out.len()
            ),
        ));
    }
    if n == 0 {
        return Ok(0);
    }
    let params = HogScoreParams {
        nbx: nbx as u32,
        nby: nby as u32,
        nwx: nwx as u32,
        nwy: nwy as u32,
        out_offset: offset as u32,
        _pad: [0; 3],
    };
    dispatch_linear(pass, HOG_BLOCK_DOTS, &params, &[dots, hist, svm], nbx * nby)?;
    dispatch_linear(pass, HOG_SCORES, &params, &[out, dots, svm], n)?;
    Ok(n)
}
