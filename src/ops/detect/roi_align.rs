//! RoIAlign as `torchvision.ops.roi_align`, and `MultiScaleRoIAlign`'s
//! level mapper (Feature Pyramid Networks, eq. 1). A feature map is `[C, H,
//! W]` (or `[1, C, H, W]`), boxes `[K, 4]` in image pixels; the result is
//! `[K, C, P, P]` (on the device also `[1, C * P * P, K, 1]`, see `RoiLayout`). Each bin averages `sampling_ratio^2` bilinear samples at
//! the centres of a regular sub-grid; a sample more than one pixel outside
//! the map counts as 0, one within a pixel of it is clamped onto the edge.
//! Sample coordinates are computed in f32 in torchvision's order, so both
//! paths pick the same pixels; the CPU reference sums in f64. The GPU path
//! (shaders/roi_align.wgsl) runs one dispatch per pyramid level over the
//! boxes mapped to it, each writing its rows of the one output.

use super::boxes::box_area;
use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::channels::for_each_plane;
use crate::ops::dispatch_linear;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new(
    "roi_align.wgsl",
    include_str!("../../../shaders/roi_align.wgsl"),
);
/// RoIAlign of one pyramid level's boxes.
pub const ROI_ALIGN: Kernel = Kernel::new(&SHADER, "roi_align");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[ROI_ALIGN];

/// `roi_align`'s settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RoiAlign {
    /// Output bins per side (7 in Faster R-CNN).
    pub output: usize,
    /// Samples per bin and axis; 0: `ceil(roi size / output)` per box.
    pub sampling_ratio: usize,
    /// Shift boxes by half a pixel (torchvision's `aligned=True`).
    pub aligned: bool,
}

impl RoiAlign {
    /// `MultiScaleRoIAlign(["0", "1", "2", "3"], 7, 2)`: 7 x 7, 2 x 2
    /// samples, `aligned=False`.
    pub fn fasterrcnn() -> Self {
        RoiAlign {
            output: 7,
            sampling_ratio: 2,
            aligned: false,
        }
    }

    /// Keypoint R-CNN's `MultiScaleRoIAlign(["0", "1", "2", "3"], 14, 2)`.
    pub fn keypointrcnn() -> Self {
        RoiAlign {
            output: 14,
            ..Self::fasterrcnn()
        }
    }
}

/// `[C, H, W]` of a feature map given as 3-D or as a batch of one.
fn chw(shape: &[usize]) -> Result<[usize; 3]> {
    match *shape {
        [c, h, w] | [1, c, h, w] if c > 0 && h > 0 && w > 0 => Ok([c, h, w]),
        _ => Err(Error::op(
            "roi_align",
            format!("feature map of shape {shape:?}, expected [C, H, W] or [1, C, H, W]"),
        )),
    }
}

fn box_count(shape: &[usize]) -> Result<usize> {
    match shape {
        [k, 4] => Ok(*k),
        _ => Err(Error::op(
            "roi_align",
            format!("boxes of shape {shape:?}, expected [K, 4]"),
        )),
    }
}

/// One box's geometry on a map: start, bin size and samples per bin, per
/// axis, in f32 as torchvision computes them.
struct Roi {
    start: [f32; 2],
    bin: [f32; 2],
    grid: [usize; 2],
}

impl Roi {
    fn new(b: &[f32], scale: f32, cfg: &RoiAlign) -> Roi {
        let off = if cfg.aligned { 0.5 } else { 0.0 };
        let (x1, y1) = (b[0] * scale - off, b[1] * scale - off);
        let (x2, y2) = (b[2] * scale - off, b[3] * scale - off);
        let (mut rw, mut rh) = (x2 - x1, y2 - y1);
        if !cfg.aligned {
            rw = rw.max(1.0);
            rh = rh.max(1.0);
        }
        let p = cfg.output as f32;
        let grid = |size: f32| match cfg.sampling_ratio {
            0 => (size / p).ceil() as usize,
            s => s,
        };
        Roi {
            start: [y1, x1],
            bin: [rh / p, rw / p],
            grid: [grid(rh), grid(rw)],
        }
    }

    /// Coordinate of sample `i` of bin `bin_index` along `axis` (0: y, 1: x).
    fn sample(&self, axis: usize, bin_index: usize, i: usize) -> f32 {
        self.start[axis]
            + bin_index as f32 * self.bin[axis]
            + (i as f32 + 0.5) * self.bin[axis] / self.grid[axis] as f32
    }
}

/// One bilinear sample with torchvision's border rules: the four plane
/// offsets and their f32 weights (all 0 more than a pixel outside).
fn taps(h: usize, w: usize, y: f32, x: f32) -> ([usize; 4], [f32; 4]) {
    if y < -1.0 || y > h as f32 || x < -1.0 || x > w as f32 {
        return ([0; 4], [0.0; 4]);
    }
    let axis = |v: f32, n: usize| -> (usize, usize, f32) {
        let v = v.max(0.0);
        let lo = v as usize;
        if lo >= n - 1 {
            (n - 1, n - 1, 0.0)
        } else {
            (lo, lo + 1, v - lo as f32)
        }
    };
    let (y0, y1, ly) = axis(y, h);
    let (x0, x1, lx) = axis(x, w);
    let (hy, hx) = (1.0 - ly, 1.0 - lx);
    (
        [y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1],
        [hy * hx, hy * lx, ly * hx, ly * lx],
    )
}

/// CPU reference: RoIAlign of `boxes` on one feature map at `spatial_scale`
/// (map pixels per image pixel). As torchvision, the samples of a box are
/// computed once and applied to every channel; sums are f64. Boxes run on
/// all cores.
pub fn roi_align_ref(
    feature: &Tensor,
    boxes: &Tensor,
    spatial_scale: f32,
    cfg: &RoiAlign,
) -> Result<Tensor> {
    let [c, h, w] = chw(feature.shape())?;
    let k = box_count(boxes.shape())?;
    check_boxes(boxes)?;
    let p = cfg.output;
    let mut out = vec![0f32; k * c * p * p];
    let f = feature.data();
    for_each_plane(&mut out, c * p * p, |r, row| {
        let roi = Roi::new(&boxes.data()[r * 4..r * 4 + 4], spatial_scale, cfg);
        let count = (roi.grid[0] * roi.grid[1]).max(1) as f64;
        for ph in 0..p {
            for pw in 0..p {
                let mut samples = Vec::with_capacity(roi.grid[0] * roi.grid[1]);
                for iy in 0..roi.grid[0] {
                    let y = roi.sample(0, ph, iy);
                    for ix in 0..roi.grid[1] {
                        samples.push(taps(h, w, y, roi.sample(1, pw, ix)));
                    }
                }
                for ch in 0..c {
                    let plane = &f[ch * h * w..(ch + 1) * h * w];
                    let sum: f64 = samples
                        .iter()
                        .map(|(pos, wt)| {
                            (0..4)
                                .map(|t| wt[t] as f64 * plane[pos[t]] as f64)
                                .sum::<f64>()
                        })
                        .sum();
                    row[(ch * p + ph) * p + pw] = (sum / count) as f32;
                }
            }
        }
    });
    Tensor::new(vec![k, c, p, p], out)
}

fn check_boxes(boxes: &Tensor) -> Result<()> {
    if let Some(i) = boxes.first_non_finite() {
        return Err(Error::op(
            "roi_align",
            format!("box {} is not finite", i / 4),
        ));
    }
    Ok(())
}

/// The scale of a feature map against the image, as torchvision infers it:
/// `2^round(log2(feature_h / image_h))` (the height alone, in f32).
pub fn infer_scale(feature_h: usize, image_h: usize) -> f32 {
    let approx = feature_h as f32 / image_h as f32;
    2f32.powf(approx.log2().round_ties_even())
}

/// `LevelMapper`: which pyramid level a box is pooled from,
/// `floor(4 + log2(sqrt(area) / 224) + 1e-6)` clamped to `[k_min, k_max]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LevelMapper {
    pub k_min: i32,
    pub k_max: i32,
    /// Canonical box size (224) and the level it maps to (4).
    pub canonical_scale: f32,
    pub canonical_level: f32,
    pub eps: f32,
}

impl LevelMapper {
    /// The mapper for maps at `scales` (e.g. 1/4 .. 1/32: levels 2..5).
    pub fn from_scales(scales: &[f32]) -> Result<LevelMapper> {
        let (Some(&first), Some(&last)) = (scales.first(), scales.last()) else {
            return Err(Error::op("multiscale_roi_align", "no feature maps"));
        };
        Ok(LevelMapper {
            k_min: -first.log2() as i32,
            k_max: -last.log2() as i32,
            canonical_scale: 224.0,
            canonical_level: 4.0,
            eps: 1e-6,
        })
    }

    /// The 0-based map index of each box (`level - k_min`), in f32 as torchvision.
    pub fn levels(&self, boxes: &Tensor) -> Result<Vec<usize>> {
        box_count(boxes.shape())?;
        Ok(boxes
            .data()
            .chunks(4)
            .map(|b| {
                let s = box_area(b).sqrt();
                let k = (self.canonical_level + (s / self.canonical_scale).log2() + self.eps)
                    .floor()
                    .clamp(self.k_min as f32, self.k_max as f32);
                // NaN (a negative area) lands on the first map, as the cast does.
                (k as i32 - self.k_min).max(0) as usize
            })
            .collect())
    }
}

/// Scales of `features` (`[C, H, W]` shapes) for an image of `image_hw`
/// (the resized size before padding, as torchvision's `image_sizes`).
pub fn level_scales(feature_shapes: &[&[usize]], image_hw: [usize; 2]) -> Result<Vec<f32>> {
    feature_shapes
        .iter()
        .map(|s| Ok(infer_scale(chw(s)?[1], image_hw[0])))
        .collect()
}

/// CPU reference of `MultiScaleRoIAlign`: each box pooled from the map the
/// level mapper picks, at that map's inferred scale.
pub fn multiscale_roi_align_ref(
    features: &[&Tensor],
    boxes: &Tensor,
    image_hw: [usize; 2],
    cfg: &RoiAlign,
) -> Result<Tensor> {
    let shapes: Vec<&[usize]> = features.iter().map(|f| f.shape()).collect();
    let scales = level_scales(&shapes, image_hw)?;
    let mapper = LevelMapper::from_scales(&scales)?;
    let levels = mapper.levels(boxes)?;
    let c = chw(features[0].shape())?[0];
    let (k, p) = (box_count(boxes.shape())?, cfg.output);
    let mut out = Tensor::zeros(&[k, c, p, p]);
    let row = c * p * p;
    for (l, (f, &scale)) in features.iter().zip(&scales).enumerate() {
        if chw(f.shape())?[0] != c {
            return Err(Error::op(
                "multiscale_roi_align",
                "feature maps differ in channels",
            ));
        }
        let idx: Vec<usize> = (0..k).filter(|&i| levels[i] == l).collect();
        if idx.is_empty() {
            continue;
        }
        let sub: Vec<f32> = idx
            .iter()
            .flat_map(|&i| boxes.data()[i * 4..i * 4 + 4].to_vec())
            .collect();
        let pooled = roi_align_ref(f, &Tensor::new(vec![idx.len(), 4], sub)?, scale, cfg)?;
        for (j, &i) in idx.iter().enumerate() {
            out.data_mut()[i * row..(i + 1) * row]
                .copy_from_slice(&pooled.data()[j * row..(j + 1) * row]);
        }
    }
    Ok(out)
}

/// Channels per invocation (`CB` in shaders/roi_align.wgsl).
const CHANNEL_BLOCK: usize = 16;

/// Mirrors `RoiAlignParams` in shaders/roi_align.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RoiAlignParams {
    /// Boxes in this dispatch (the length of the row list).
    pub count: u32,
    pub c: u32,
    pub h: u32,
    pub w: u32,
    /// Output bins per side.
    pub pooled: u32,
    /// Samples per bin and axis; 0: adaptive.
    pub sampling_ratio: u32,
    pub aligned: u32,
    pub spatial_scale: f32,
    /// Boxes in the whole output (K).
    pub total: u32,
    /// 1: the output is `[C * P * P, K]`.
    pub channel_major: u32,
    pub _pad0: u32,
    pub _pad1: u32,
}

/// How the pooled boxes lie in memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RoiLayout {
    /// `[K, C, P, P]`, torchvision's.
    BoxMajor,
    /// `[1, C * P * P, K, 1]`: the boxes are the pixels of one map, so a
    /// fully connected layer over them is a 1x1 convolution, a GEMM with the
    /// boxes as its long side (not K maps of one pixel each).
    ChannelMajor,
}

impl RoiLayout {
    fn shape(self, k: usize, c: usize, p: usize) -> Vec<usize> {
        match self {
            RoiLayout::BoxMajor => vec![k, c, p, p],
            RoiLayout::ChannelMajor => vec![1, c * p * p, k, 1],
        }
    }
}

/// RoIAlign on the device of the boxes `rows` (indices into `boxes`, as u32
/// bits in an f32 tensor) on one map, each written to its row of `out`
/// (`[K, C, P, P]`, or its column of `[1, C * P * P, K, 1]` in `layout`).
#[allow(clippy::too_many_arguments)]
pub fn roi_align_rows(
    pass: &mut Pass,
    feature: &GpuTensor,
    boxes: &GpuTensor,
    rows: &GpuTensor,
    spatial_scale: f32,
    cfg: &RoiAlign,
    layout: RoiLayout,
    out: &GpuTensor,
) -> Result<()> {
    let [c, h, w] = chw(&feature.shape)?;
    let k = box_count(&boxes.shape)?;
    let p = cfg.output;
    let want = layout.shape(k, c, p);
    if out.shape != want {
        return Err(Error::op(
            "roi_align",
            format!("output of shape {:?}, expected {want:?}", out.shape),
        ));
    }
    let count = rows.len();
    let params = RoiAlignParams {
        count: count as u32,
        c: c as u32,
        h: h as u32,
        w: w as u32,
        pooled: p as u32,
        sampling_ratio: cfg.sampling_ratio as u32,
        aligned: cfg.aligned as u32,
        spatial_scale,
        total: k as u32,
        channel_major: (layout == RoiLayout::ChannelMajor) as u32,
        _pad0: 0,
        _pad1: 0,
    };
    if count > 0 {
        dispatch_linear(
            pass,
            ROI_ALIGN,
            &params,
            &[feature, boxes, rows, out],
            count * c.div_ceil(CHANNEL_BLOCK) * p * p,
        )?;
    }
    Ok(())
}

/// Upload row indices as the u32 bits of an f32 tensor.
fn upload_rows(pass: &Pass, rows: &[usize]) -> Result<GpuTensor> {
    let bits: Vec<f32> = rows.iter().map(|&r| f32::from_bits(r as u32)).collect();
    pass.gpu().upload_slice(&[rows.len()], &bits)
}

/// RoIAlign of all `boxes` on one map, on the device.
pub fn roi_align(
    pass: &mut Pass,
    feature: &GpuTensor,
    boxes: &Tensor,
    spatial_scale: f32,
    cfg: &RoiAlign,
) -> Result<GpuTensor> {
    let [c, _, _] = chw(&feature.shape)?;
    let k = box_count(boxes.shape())?;
    check_boxes(boxes)?;
    let out = pass.gpu().alloc(&[k, c, cfg.output, cfg.output])?;
    let dev_boxes = pass.gpu().upload(boxes)?;
    let rows = upload_rows(pass, &(0..k).collect::<Vec<_>>())?;
    let layout = RoiLayout::BoxMajor;
    roi_align_rows(
        pass,
        feature,
        &dev_boxes,
        &rows,
        spatial_scale,
        cfg,
        layout,
        &out,
    )?;
    Ok(out)
}

/// `MultiScaleRoIAlign` on the device: the level mapper on the CPU, then one
/// dispatch per level over its boxes, all into one output in `layout`.
pub fn multiscale_roi_align(
    pass: &mut Pass,
    features: &[&GpuTensor],
    boxes: &Tensor,
    image_hw: [usize; 2],
    cfg: &RoiAlign,
    layout: RoiLayout,
) -> Result<GpuTensor> {
    let shapes: Vec<&[usize]> = features.iter().map(|f| f.shape.as_slice()).collect();
    let scales = level_scales(&shapes, image_hw)?;
    let mapper = LevelMapper::from_scales(&scales)?;
    check_boxes(boxes)?;
    let levels = mapper.levels(boxes)?;
    let c = chw(&features[0].shape)?[0];
    let k = levels.len();
    let out = pass.gpu().alloc(&layout.shape(k, c, cfg.output))?;
    let dev_boxes = pass.gpu().upload(boxes)?;
    for (l, (f, &scale)) in features.iter().zip(&scales).enumerate() {
        if chw(&f.shape)?[0] != c {
            return Err(Error::op(
                "multiscale_roi_align",
                "feature maps differ in channels",
            ));
        }
        let rows: Vec<usize> = (0..k).filter(|&i| levels[i] == l).collect();
        if rows.is_empty() {
            continue;
        }
        let rows = upload_rows(pass, &rows)?;
        roi_align_rows(pass, f, &dev_boxes, &rows, scale, cfg, layout, &out)?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(h: usize, w: usize) -> Tensor {
        // value = 10 y + x
        Tensor::from_fn(&[1, h, w], |i| (10 * (i / w) + i % w) as f32)
    }

    #[test]
    fn a_linear_map_pools_to_bin_centres() {
        // On value = 10y + x, bilinear sampling is exact, so each bin is the
        // value at its centre. Box (1, 1)-(4.5, 4.5) at scale 1, 7 bins of 0.5.
        let f = ramp(8, 8);
        let b = Tensor::new(vec![1, 4], vec![1.0, 1.0, 4.5, 4.5]).unwrap();
        let out = roi_align_ref(&f, &b, 1.0, &RoiAlign::fasterrcnn()).unwrap();
        for ph in 0..7 {
            for pw in 0..7 {
                let (y, x) = (1.25 + 0.5 * ph as f32, 1.25 + 0.5 * pw as f32);
                let got = out.data()[ph * 7 + pw];
                assert!((got - (10.0 * y + x)).abs() < 1e-4, "bin {ph},{pw}: {got}");
            }
        }
    }

    #[test]
    fn borders_follow_torchvision() {
        // A 2x2 map [[1, 2], [3, 4]], one bin (output 1), one sample.
        let f = Tensor::new(vec![1, 2, 2], vec![1.0, 2.0, 3.0, 4.0]).unwrap();
        let cfg = RoiAlign {
            output: 1,
            sampling_ratio: 1,
            aligned: false,
        };
        let pool = |b: [f32; 4]| {
            let b = Tensor::new(vec![1, 4], b.to_vec()).unwrap();
            roi_align_ref(&f, &b, 1.0, &cfg).unwrap().data()[0]
        };
        // Sample at (-0.5, -0.5): clamped to (0, 0).
        assert_eq!(pool([-1.0, -1.0, 0.0, 0.0]), 1.0);
        // Sample at (-1.5, 0.5) (box height 1 at y -2..-1): outside, 0.
        assert_eq!(pool([0.0, -2.0, 1.0, -1.0]), 0.0);
        // Sample at (2.0, 1.5): y = H is still inside, clamped to row 1;
        // x 1.5 clamps to the last column: 4.
        assert_eq!(pool([1.0, 1.5, 2.0, 2.5]), 4.0);
        // A degenerate box grows to 1x1: sample (0.5, 0.5) = 2.5.
        assert_eq!(pool([0.0, 0.0, 0.0, 0.0]), 2.5);
        // Half-way between columns of row 0: 1.5 at (0, 0.5) with a box of
        // height 1 centred at y 0.
        assert_eq!(pool([0.0, -0.5, 1.0, 0.5]), 1.5);
        // aligned=True shifts by half a pixel: box (0.5,0.5)-(1.5,1.5) samples (0.5, 0.5).
        let cfg = RoiAlign {
            aligned: true,
            ..cfg
        };
        let b = Tensor::new(vec![1, 4], vec![0.5, 0.5, 1.5, 1.5]).unwrap();
        assert_eq!(roi_align_ref(&f, &b, 1.0, &cfg).unwrap().data()[0], 2.5);
    }

    #[test]
    fn level_mapper_is_torchvisions() {
        let scales = level_scales(
            &[&[1, 50, 60], &[1, 25, 30], &[1, 13, 15], &[1, 7, 8]],
            [200, 240],
        )
        .unwrap();
        assert_eq!(scales, vec![0.25, 0.125, 0.0625, 0.03125]);
        let m = LevelMapper::from_scales(&scales).unwrap();
        assert_eq!((m.k_min, m.k_max), (2, 5));
        // sqrt(area) 224 -> level 4 (index 2); 112 -> 3; 111 -> 2; 448 -> 5;
        // tiny -> 2; huge -> 5.
        let b = Tensor::new(
            vec![6, 4],
            [
                [0.0, 0.0, 224.0, 224.0],
                [0.0, 0.0, 112.0, 112.0],
                [0.0, 0.0, 111.0, 111.0],
                [10.0, 10.0, 458.0, 458.0],
                [0.0, 0.0, 1.0, 1.0],
                [0.0, 0.0, 5000.0, 5000.0],
            ]
            .concat(),
        )
        .unwrap();
        assert_eq!(m.levels(&b).unwrap(), vec![2, 1, 0, 3, 0, 3]);
    }

    #[test]
    fn multiscale_picks_each_boxs_level() {
        let f0 = Tensor::from_fn(&[2, 16, 16], |i| i as f32);
        let f1 = Tensor::from_fn(&[2, 8, 8], |i| -(i as f32));
        let b = Tensor::new(vec![2, 4], vec![0.0, 0.0, 40.0, 40.0, 0.0, 0.0, 60.0, 63.0]).unwrap();
        let cfg = RoiAlign::fasterrcnn();
        // Image 64x64: scales 1/4 and 1/8 (levels 2, 3). Sides of 40 and
        // about 61 both map to level 2 (below 112); a side of 120 to level 3.
        let out = multiscale_roi_align_ref(&[&f0, &f1], &b, [64, 64], &cfg).unwrap();
        let single = roi_align_ref(&f0, &b, 0.25, &cfg).unwrap();
        assert_eq!(out.data(), single.data());
        let b = Tensor::new(
            vec![2, 4],
            vec![0.0, 0.0, 40.0, 40.0, 0.0, 0.0, 120.0, 120.0],
        )
        .unwrap();
        let out = multiscale_roi_align_ref(&[&f0, &f1], &b, [64, 64], &cfg).unwrap();
        let row = 2 * 49;
        let first = roi_align_ref(&f0, &b, 0.25, &cfg).unwrap();
        let second = roi_align_ref(&f1, &b, 0.125, &cfg).unwrap();
        assert_eq!(&out.data()[..row], &first.data()[..row]);
        assert_eq!(&out.data()[row..], &second.data()[row..]);
    }
}
