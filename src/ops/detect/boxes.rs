//! Box ops of torchvision's two-stage detectors: the anchors of
//! `AnchorGenerator`, `BoxCoder.decode` fused with `clip_boxes_to_image`,
//! and `remove_small_boxes`. Boxes are `[N, 4]` rows of `x1, y1, x2, y2` in
//! pixels. Anchors and small-box removal run on the CPU (once per image
//! size, or on a few thousand boxes); decoding also has a kernel
//! (shaders/boxes.wgsl), since the RoI heads decode K x 91 boxes.

use crate::engine::{GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new("boxes.wgsl", include_str!("../../../shaders/boxes.wgsl"));
/// BoxCoder.decode fused with clipping (detection heads).
pub const BOX_DECODE: Kernel = Kernel::new(&SHADER, "box_decode");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[BOX_DECODE];

/// torchvision's `AnchorGenerator` settings: per feature level, the anchor
/// sizes (square roots of the areas) and the aspect ratios (height / width).
#[derive(Clone, Debug, PartialEq)]
pub struct AnchorSpec {
    pub sizes: Vec<Vec<f32>>,
    pub aspect_ratios: Vec<Vec<f32>>,
}

impl AnchorSpec {
    /// `fasterrcnn_resnet50_fpn`'s: sizes 32..512, one per FPN level, and
    /// aspect ratios 0.5, 1, 2 on every level.
    pub fn fasterrcnn() -> Self {
        AnchorSpec {
            sizes: [32.0, 64.0, 128.0, 256.0, 512.0]
                .iter()
                .map(|&s| vec![s])
                .collect(),
            aspect_ratios: vec![vec![0.5, 1.0, 2.0]; 5],
        }
    }

    /// Anchors per location on `level`.
    pub fn per_location(&self, level: usize) -> usize {
        self.sizes[level].len() * self.aspect_ratios[level].len()
    }
}

/// The zero-centred anchors of one level, as `generate_anchors` computes
/// them in f32: aspect-ratio-major, size-minor, `round([-w, -h, w, h] / 2)`
/// with ties to even as `torch.round`.
pub fn cell_anchors(sizes: &[f32], aspect_ratios: &[f32]) -> Vec<[f32; 4]> {
    let mut out = Vec::with_capacity(sizes.len() * aspect_ratios.len());
    for &r in aspect_ratios {
        let h_ratio = r.sqrt();
        let w_ratio = 1.0 / h_ratio;
        for &s in sizes {
            let (ws, hs) = (w_ratio * s, h_ratio * s);
            out.push([-ws, -hs, ws, hs].map(|v| (v / 2.0).round_ties_even()));
        }
    }
    out
}

/// The anchors of every level for a (padded) image of `image_hw` and the
/// feature maps of `feature_hw`, one `[H * W * A, 4]` tensor per level:
/// location-major (row by row), anchor-minor, shifted by the per-axis
/// stride `image // feature` (integer division, as torchvision).
pub fn anchors(
    spec: &AnchorSpec,
    image_hw: [usize; 2],
    feature_hw: &[[usize; 2]],
) -> Result<Vec<Tensor>> {
    if feature_hw.len() != spec.sizes.len() || spec.sizes.len() != spec.aspect_ratios.len() {
        return Err(Error::op(
            "anchors",
            format!(
                "{} feature maps for {} anchor sizes and {} aspect-ratio lists",
                feature_hw.len(),
                spec.sizes.len(),
                spec.aspect_ratios.len()
            ),
        ));
    }
    let mut levels = Vec::with_capacity(feature_hw.len());
    for (l, &[fh, fw]) in feature_hw.iter().enumerate() {
        if fh == 0 || fw == 0 || fh > image_hw[0] || fw > image_hw[1] {
            return Err(Error::op(
                "anchors",
                format!("feature map {l} is {fh}x{fw} for an image of {image_hw:?}"),
            ));
        }
        let (sy, sx) = (image_hw[0] / fh, image_hw[1] / fw);
        let base = cell_anchors(&spec.sizes[l], &spec.aspect_ratios[l]);
        let mut data = Vec::with_capacity(fh * fw * base.len() * 4);
        for y in 0..fh {
            for x in 0..fw {
                let (ox, oy) = ((x * sx) as f32, (y * sy) as f32);
                for b in &base {
                    data.extend_from_slice(&[ox + b[0], oy + b[1], ox + b[2], oy + b[3]]);
                }
            }
        }
        levels.push(Tensor::new(vec![fh * fw * base.len(), 4], data)?);
    }
    Ok(levels)
}

/// `BoxCoder`'s weights and its clamp of the log-size deltas.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoxCoder {
    /// `(wx, wy, ww, wh)`: the deltas are divided by these.
    pub weights: [f32; 4],
    /// `dw` and `dh` are clamped above at this (`log(1000 / 16)`).
    pub clamp: f32,
}

impl BoxCoder {
    fn with_weights(weights: [f32; 4]) -> Self {
        BoxCoder {
            weights,
            clamp: (1000.0f64 / 16.0).ln() as f32,
        }
    }

    /// The RPN's coder: weights (1, 1, 1, 1).
    pub fn rpn() -> Self {
        Self::with_weights([1.0; 4])
    }

    /// The RoI heads' coder: weights (10, 10, 5, 5).
    pub fn roi_heads() -> Self {
        Self::with_weights([10.0, 10.0, 5.0, 5.0])
    }
}

/// Where the deltas of box `i` are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeltaLayout {
    /// `[N, 4 * classes]`: row `i` holds `classes` quadruples `dx, dy, dw,
    /// dh`, all decoded against box `i` (the RoI heads' `bbox_pred`).
    Rows { classes: usize },
    /// An RPN head's `bbox_pred` output `[A * 4, H, W]` (or `[1, A * 4, H,
    /// W]`), read in the anchors' order: box `(y * W + x) * A + a` has its
    /// quadruple at channels `4a..4a + 4` of pixel `(y, x)`. This is
    /// torchvision's `permute_and_flatten`, done by indexing.
    ConvHead { anchors: usize, h: usize, w: usize },
}

impl DeltaLayout {
    /// Boxes decoded per input box.
    fn classes(self) -> usize {
        match self {
            DeltaLayout::Rows { classes } => classes,
            DeltaLayout::ConvHead { .. } => 1,
        }
    }

    /// Element index of coordinate `k` of class `j`'s delta for box `i`.
    fn index(self, i: usize, j: usize, k: usize) -> usize {
        match self {
            DeltaLayout::Rows { classes } => (i * classes + j) * 4 + k,
            DeltaLayout::ConvHead { anchors, h, w } => {
                let (a, pix) = (i % anchors, i / anchors);
                ((a * 4 + k) * h + pix / w) * w + pix % w
            }
        }
    }

    /// Checks `deltas` against `n` boxes.
    fn check(self, deltas: &[usize], n: usize) -> Result<()> {
        let ok = match self {
            DeltaLayout::Rows { classes } => {
                classes > 0 && deltas == [n, 4 * classes]
                    || (n == 0 && deltas.len() == 2 && deltas[0] == 0)
            }
            DeltaLayout::ConvHead { anchors, h, w } => {
                let chw = [anchors * 4, h, w];
                n == anchors * h * w
                    && anchors > 0
                    && (deltas == chw || deltas == [1, chw[0], chw[1], chw[2]])
            }
        };
        if ok {
            Ok(())
        } else {
            Err(Error::op(
                "decode_boxes",
                format!("deltas of shape {deltas:?} do not fit {n} boxes as {self:?}"),
            ))
        }
    }
}

fn box_rows(op: &'static str, what: &str, shape: &[usize]) -> Result<usize> {
    match shape {
        [n, 4] => Ok(*n),
        _ => Err(Error::op(
            op,
            format!("{what} of shape {shape:?}, expected [N, 4]"),
        )),
    }
}

/// CPU reference of `BoxCoder.decode` (f64 arithmetic), then clipping to
/// `clip_hw = [height, width]` when given (`clip_boxes_to_image`). The
/// result is `[N, 4 * classes]` (`[N, 4]` for a conv head), class-minor as
/// the deltas; every decoded box is centre -/+ half its size (no -1).
pub fn decode_boxes_ref(
    deltas: &Tensor,
    boxes: &Tensor,
    layout: DeltaLayout,
    coder: &BoxCoder,
    clip_hw: Option<[usize; 2]>,
) -> Result<Tensor> {
    let n = box_rows("decode_boxes", "boxes", boxes.shape())?;
    layout.check(deltas.shape(), n)?;
    let classes = layout.classes();
    let (d, b) = (deltas.data(), boxes.data());
    let [wx, wy, ww, wh] = coder.weights.map(|v| v as f64);
    let clamp = coder.clamp as f64;
    let mut out = Vec::with_capacity(n * classes * 4);
    for i in 0..n {
        let bx = &b[i * 4..i * 4 + 4];
        let width = bx[2] as f64 - bx[0] as f64;
        let height = bx[3] as f64 - bx[1] as f64;
        let cx = bx[0] as f64 + 0.5 * width;
        let cy = bx[1] as f64 + 0.5 * height;
        for j in 0..classes {
            let t = |k: usize| d[layout.index(i, j, k)] as f64;
            let (dx, dy) = (t(0) / wx, t(1) / wy);
            let (dw, dh) = ((t(2) / ww).min(clamp), (t(3) / wh).min(clamp));
            let (pcx, pcy) = (dx * width + cx, dy * height + cy);
            let (hw, hh) = (0.5 * dw.exp() * width, 0.5 * dh.exp() * height);
            let mut q = [pcx - hw, pcy - hh, pcx + hw, pcy + hh];
            if let Some([h, w]) = clip_hw {
                let (h, w) = (h as f64, w as f64);
                q = [
                    q[0].clamp(0.0, w),
                    q[1].clamp(0.0, h),
                    q[2].clamp(0.0, w),
                    q[3].clamp(0.0, h),
                ];
            }
            out.extend(q.iter().map(|&v| v as f32));
        }
    }
    Tensor::new(vec![n, classes * 4], out)
}

/// `clip_boxes_to_image`: every `x` into `[0, w]`, every `y` into `[0, h]`;
/// `boxes` is `[N, 4k]`.
pub fn clip_boxes(boxes: &mut Tensor, hw: [usize; 2]) {
    let (h, w) = (hw[0] as f32, hw[1] as f32);
    for (i, v) in boxes.data_mut().iter_mut().enumerate() {
        *v = if i % 2 == 0 {
            v.clamp(0.0, w)
        } else {
            v.clamp(0.0, h)
        };
    }
}

/// `remove_small_boxes`: indices (ascending) of the boxes whose width and
/// height are both at least `min_size`.
pub fn remove_small_boxes(boxes: &Tensor, min_size: f32) -> Result<Vec<usize>> {
    let n = box_rows("remove_small_boxes", "boxes", boxes.shape())?;
    let b = boxes.data();
    Ok((0..n)
        .filter(|&i| {
            let r = &b[i * 4..i * 4 + 4];
            r[2] - r[0] >= min_size && r[3] - r[1] >= min_size
        })
        .collect())
}

/// `box_area` in f32, as torchvision: `(x2 - x1) * (y2 - y1)`.
pub fn box_area(r: &[f32]) -> f32 {
    (r[2] - r[0]) * (r[3] - r[1])
}

/// Mirrors `BoxDecodeParams` in shaders/boxes.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BoxDecodeParams {
    /// Input boxes.
    pub n: u32,
    /// Decoded boxes per input box (1 for a conv head).
    pub classes: u32,
    /// Anchors per location for a conv-head layout; 0 for rows.
    pub head_anchors: u32,
    pub head_h: u32,
    pub head_w: u32,
    /// 1: clip to `clip_h x clip_w`.
    pub clip: u32,
    pub clip_h: f32,
    pub clip_w: f32,
    pub wx: f32,
    pub wy: f32,
    pub ww: f32,
    pub wh: f32,
    pub clamp: f32,
    pub _pad0: u32,
    pub _pad1: u32,
    pub _pad2: u32,
}

/// Decode `deltas` against `boxes` `[N, 4]` on the device (see
/// `decode_boxes_ref`); one invocation per decoded box.
pub fn decode_boxes(
    pass: &mut Pass,
    deltas: &GpuTensor,
    boxes: &GpuTensor,
    layout: DeltaLayout,
    coder: &BoxCoder,
    clip_hw: Option<[usize; 2]>,
) -> Result<GpuTensor> {
    let n = box_rows("decode_boxes", "boxes", &boxes.shape)?;
    layout.check(&deltas.shape, n)?;
    let classes = layout.classes();
    let (head_anchors, head_h, head_w) = match layout {
        DeltaLayout::Rows { .. } => (0, 0, 0),
        DeltaLayout::ConvHead { anchors, h, w } => (anchors, h, w),
    };
    let [clip_h, clip_w] = clip_hw.unwrap_or([0, 0]);
    let params = BoxDecodeParams {
        n: n as u32,
        classes: classes as u32,
        head_anchors: head_anchors as u32,
        head_h: head_h as u32,
        head_w: head_w as u32,
        clip: clip_hw.is_some() as u32,
        clip_h: clip_h as f32,
        clip_w: clip_w as f32,
        wx: coder.weights[0],
        wy: coder.weights[1],
        ww: coder.weights[2],
        wh: coder.weights[3],
        clamp: coder.clamp,
        ..Default::default()
    };
    let out = pass.gpu().alloc(&[n, classes * 4])?;
    if n > 0 {
        dispatch_linear(
            pass,
            BOX_DECODE,
            &params,
            &[deltas, boxes, &out],
            n * classes,
        )?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cell_anchors_are_torchvisions() {
        // torchvision: AnchorGenerator(((32,),), ((0.5, 1.0, 2.0),)).cell_anchors[0]
        let a = cell_anchors(&[32.0], &[0.5, 1.0, 2.0]);
        assert_eq!(
            a,
            vec![
                [-23.0, -11.0, 23.0, 11.0],
                [-16.0, -16.0, 16.0, 16.0],
                [-11.0, -23.0, 11.0, 23.0]
            ]
        );
        let a = cell_anchors(&[512.0], &[0.5, 1.0, 2.0]);
        assert_eq!(a[0], [-362.0, -181.0, 362.0, 181.0]);
    }

    #[test]
    fn anchors_are_location_major_with_integer_strides() {
        let spec = AnchorSpec {
            sizes: vec![vec![32.0]],
            aspect_ratios: vec![vec![0.5, 1.0, 2.0]],
        };
        // 100 // 3 = 33 per row, 70 // 2 = 35 per column.
        let a = anchors(&spec, [70, 100], &[[2, 3]]).unwrap();
        assert_eq!(a[0].shape(), &[18, 4]);
        let row = |i: usize| a[0].data()[i * 4..i * 4 + 4].to_vec();
        assert_eq!(row(0), vec![-23.0, -11.0, 23.0, 11.0]);
        assert_eq!(row(4), vec![33.0 - 16.0, -16.0, 33.0 + 16.0, 16.0]);
        // Location (y 1, x 2), anchor 2.
        assert_eq!(
            row(17),
            vec![66.0 - 11.0, 35.0 - 23.0, 66.0 + 11.0, 35.0 + 23.0]
        );
        assert!(anchors(&spec, [70, 100], &[[2, 3], [1, 1]]).is_err());
    }

    #[test]
    fn decode_matches_hand_computed_boxes() {
        // Box (0, 0, 10, 20): centre (5, 10), size 10 x 20.
        let boxes = Tensor::new(vec![1, 4], vec![0.0, 0.0, 10.0, 20.0]).unwrap();
        let ln2 = 2f32.ln();
        // dx 0.1 -> centre x 6; dy -0.5 -> centre y 0; dw ln 2 -> width 20; dh 0.
        let deltas = Tensor::new(vec![1, 4], vec![0.1, -0.5, ln2, 0.0]).unwrap();
        let rows = DeltaLayout::Rows { classes: 1 };
        let d = decode_boxes_ref(&deltas, &boxes, rows, &BoxCoder::rpn(), None).unwrap();
        let want = [-4.0, -10.0, 16.0, 10.0];
        for (a, b) in d.data().iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{:?} vs {want:?}", d.data());
        }
        let d = decode_boxes_ref(&deltas, &boxes, rows, &BoxCoder::rpn(), Some([8, 12])).unwrap();
        assert_eq!(d.data(), &[0.0, 0.0, 12.0, 8.0]);
        // Weights (10, 10, 5, 5): dx 1 is a tenth of the width; dw 100 clamps
        // at log(1000/16), a width of 62.5 x 10.
        let deltas = Tensor::new(
            vec![1, 8],
            vec![0.0; 4]
                .into_iter()
                .chain([1.0, 0.0, 100.0, 0.0])
                .collect(),
        )
        .unwrap();
        let d = decode_boxes_ref(
            &deltas,
            &boxes,
            DeltaLayout::Rows { classes: 2 },
            &BoxCoder::roi_heads(),
            None,
        )
        .unwrap();
        let want = [0.0, 0.0, 10.0, 20.0, 6.0 - 312.5, 0.0, 6.0 + 312.5, 20.0];
        for (a, b) in d.data().iter().zip(want) {
            assert!((a - b).abs() < 1e-3, "{:?} vs {want:?}", d.data());
        }
    }

    #[test]
    fn conv_head_layout_is_permute_and_flatten() {
        // A = 2, H = 1, W = 2: box (x 1, anchor 1) reads channels 4..8 at x 1.
        let (a, h, w) = (2, 1, 2);
        let deltas = Tensor::from_fn(&[a * 4, h, w], |i| i as f32);
        let layout = DeltaLayout::ConvHead { anchors: a, h, w };
        assert_eq!(
            (0..4).map(|k| layout.index(3, 0, k)).collect::<Vec<_>>(),
            vec![9, 11, 13, 15]
        );
        let boxes = Tensor::zeros(&[4, 4]);
        assert!(decode_boxes_ref(&deltas, &boxes, layout, &BoxCoder::rpn(), None).is_ok());
        let boxes = Tensor::zeros(&[3, 4]);
        assert!(decode_boxes_ref(&deltas, &boxes, layout, &BoxCoder::rpn(), None).is_err());
    }

    #[test]
    fn small_boxes_are_removed() {
        let b = Tensor::new(
            vec![3, 4],
            vec![0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.5, 2.0, 2.0, 2.0, 3.0, 4.0],
        )
        .unwrap();
        assert_eq!(remove_small_boxes(&b, 1.0).unwrap(), vec![0, 2]);
        assert_eq!(remove_small_boxes(&b, 0.5).unwrap(), vec![0, 1, 2]);
    }
}
