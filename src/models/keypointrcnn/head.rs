//! The keypoint branch of torchvision's `roi_heads`: MultiScaleRoIAlign
//! (14 x 14, 2 samples, levels `0`..`3`), `keypoint_head` (8 x [conv 3x3 pad
//! 1, 512 channels, ReLU]), `keypoint_predictor.kps_score_lowres`
//! (ConvTranspose2d 512 -> 17, kernel 4, stride 2, pad 1: 28 x 28) and the
//! bilinear x2 upsampling (`align_corners=False`) to 56 x 56 heatmaps; and
//! `heatmaps_to_keypoints`, which decodes them on the CPU.

use crate::engine::{Gpu, GpuTensor, Pass};
use crate::error::{Error, Result};
use crate::models::fasterrcnn::Conv;
use crate::models::Scope;
use crate::ops::conv::deconv2d::deconv2d_ref;
use crate::ops::detect::roi_align::{
    multiscale_roi_align, multiscale_roi_align_ref, RoiAlign, RoiLayout,
};
use crate::ops::image::resample::{resize, resize_bicubic_ref, resize_ref, Filter, FlowScale};
use crate::ops::{Activation, GpuConv2d, GpuDeconv2d, KernelPolicy};
use crate::tensor::Tensor;

/// COCO's person keypoints.
pub const KEYPOINTS: usize = 17;
/// Side of the heatmaps.
pub const HEATMAP: usize = 56;
/// RoIAlign's output side (`RoiAlign::keypointrcnn`).
const POOLED: usize = 14;
const LAYERS: usize = 8;
const CHANNELS: usize = 512;
/// Boxes per device pass: the 512-channel activations of 64 boxes take
/// 25 MiB, within every storage binding limit.
const BOXES_PER_PASS: usize = 64;

/// The host weights of the keypoint branch.
#[derive(Clone, Debug)]
pub struct KeypointHead {
    /// `keypoint_head.{0, 2, .., 14}`.
    pub convs: Vec<Conv>,
    /// `keypoint_predictor.kps_score_lowres`, `[512, 17, 4, 4]`.
    pub deconv_weight: Tensor,
    pub deconv_bias: Tensor,
}

impl KeypointHead {
    /// From the scope `roi_heads`.
    pub fn load(s: &Scope) -> Result<Self> {
        let mut convs = Vec::with_capacity(LAYERS);
        let mut cin = 256;
        for i in 0..LAYERS {
            let c = s.pp("keypoint_head").pp(2 * i);
            convs.push(Conv {
                weight: c.tensor("weight", &[CHANNELS, cin, 3, 3])?,
                bias: c.tensor("bias", &[CHANNELS])?,
                stride: 1,
                pad: 1,
            });
            cin = CHANNELS;
        }
        let d = s.pp("keypoint_predictor.kps_score_lowres");
        Ok(KeypointHead {
            convs,
            deconv_weight: d.tensor("weight", &[CHANNELS, KEYPOINTS, 4, 4])?,
            deconv_bias: d.tensor("bias", &[KEYPOINTS])?,
        })
    }

    /// CPU reference: heatmaps `[K, 17, 56, 56]` of `boxes` `[K, 4]` (K > 0,
    /// resized image's pixels) on the FPN levels (`[1, 256, H, W]`, `0`..`3`
    /// used).
    pub fn forward_cpu(
        &self,
        features: &[Tensor],
        boxes: &Tensor,
        resized: [usize; 2],
    ) -> Result<Tensor> {
        let levels: Vec<&Tensor> = features[..4].iter().collect();
        let mut x = multiscale_roi_align_ref(&levels, boxes, resized, &RoiAlign::keypointrcnn())?;
        for c in &self.convs {
            x = c.cpu(&x, Activation::Relu, None)?;
        }
        let low = deconv2d_ref(
            &x,
            &self.deconv_weight,
            Some(&self.deconv_bias),
            (2, 2),
            (1, 1),
        )?;
        resize_ref(&low, HEATMAP, HEATMAP, Filter::Bilinear, FlowScale::NONE)
    }

    /// Multiply-adds for `k` boxes.
    pub fn macs(&self, k: usize) -> u64 {
        let per_box: u64 = (0..LAYERS)
            .map(|i| {
                let cin = if i == 0 { 256 } else { CHANNELS };
                (CHANNELS * cin * 9 * POOLED * POOLED) as u64
            })
            .sum::<u64>()
            + (CHANNELS * KEYPOINTS * 16 * POOLED * POOLED) as u64;
        per_box * k as u64
    }
}

/// The keypoint branch on the device.
pub struct GpuKeypointHead {
    convs: Vec<GpuConv2d>,
    deconv: GpuDeconv2d,
}

impl GpuKeypointHead {
    pub fn new(gpu: &Gpu, h: &KeypointHead) -> Result<Self> {
        Ok(GpuKeypointHead {
            convs: h.convs.iter().map(|c| c.gpu(gpu)).collect::<Result<_>>()?,
            deconv: GpuDeconv2d::new(gpu, &h.deconv_weight, Some(&h.deconv_bias), (2, 2), (1, 1))?,
        })
    }

    /// Record the branch for `boxes` `[K, 4]` (0 < K <= 64): heatmaps
    /// `[K, 17, 56, 56]`.
    fn record_chunk(
        &self,
        pass: &mut Pass,
        features: &[GpuTensor],
        boxes: &Tensor,
        resized: [usize; 2],
    ) -> Result<GpuTensor> {
        let levels: Vec<&GpuTensor> = features[..4].iter().collect();
        let cfg = RoiAlign::keypointrcnn();
        let mut x = multiscale_roi_align(pass, &levels, boxes, resized, &cfg, RoiLayout::BoxMajor)?;
        let policy = KernelPolicy::for_gpu(pass.gpu())?;
        for c in &self.convs {
            let algo = c.choose(&policy, &x.shape)?;
            x = c.record(pass, &x, None, Activation::Relu, algo)?;
        }
        let low = self
            .deconv
            .record(pass, &x, Activation::None, policy.deconv())?;
        resize(
            pass,
            &low,
            HEATMAP,
            HEATMAP,
            Filter::Bilinear,
            FlowScale::NONE,
        )
    }

    /// Heatmaps `[K, 17, 56, 56]` of `boxes` `[K, 4]` (resized image's
    /// pixels) on the device FPN levels: the boxes in passes of at most 64.
    pub fn heatmaps(
        &self,
        gpu: &Gpu,
        features: &[GpuTensor],
        boxes: &Tensor,
        resized: [usize; 2],
    ) -> Result<Tensor> {
        let k = boxes.shape()[0];
        let per = KEYPOINTS * HEATMAP * HEATMAP;
        let mut out = Vec::with_capacity(k * per);
        for start in (0..k).step_by(BOXES_PER_PASS) {
            let end = (start + BOXES_PER_PASS).min(k);
            let chunk = Tensor::new(
                vec![end - start, 4],
                boxes.data()[start * 4..end * 4].to_vec(),
            )?;
            let mut pass = gpu.pass();
            let maps = self.record_chunk(&mut pass, features, &chunk, resized)?;
            let read = pass.finish(&[&maps])?;
            out.extend_from_slice(read[0].data());
        }
        Tensor::new(vec![k, KEYPOINTS, HEATMAP, HEATMAP], out)
    }
}

/// Keypoints of one box: `(x, y, score)` per keypoint, in the pixels its
/// box is in.
pub type BoxKeypoints = Vec<[f32; 3]>;

/// torchvision's `heatmaps_to_keypoints`: each box's heatmaps `[K, 17, 56,
/// 56]` resized bicubically to `ceil(w) x ceil(h)` of its box (w, h at least
/// 1), the first maximum of each, its pixel centre mapped back into the box,
/// and the resized map's value there as the score.
pub fn heatmaps_to_keypoints(maps: &Tensor, boxes: &Tensor) -> Result<Vec<BoxKeypoints>> {
    let (k, n) = match *maps.shape() {
        [k, n, h, w] if h > 0 && w > 0 => (k, n),
        ref s => {
            return Err(Error::op(
                "heatmaps_to_keypoints",
                format!("heatmaps of shape {s:?}, expected [K, N, H, W]"),
            ))
        }
    };
    if boxes.shape() != [k, 4] {
        return Err(Error::op(
            "heatmaps_to_keypoints",
            format!("{k} heatmaps but boxes of shape {:?}", boxes.shape()),
        ));
    }
    let [h, w] = [maps.shape()[2], maps.shape()[3]];
    let per = n * h * w;
    (0..k)
        .map(|i| {
            let b = &boxes.data()[i * 4..i * 4 + 4];
            let width = (b[2] - b[0]).max(1.0);
            let height = (b[3] - b[1]).max(1.0);
            let (wc, hc) = (width.ceil() as usize, height.ceil() as usize);
            let (wcorr, hcorr) = (width / wc as f32, height / hc as f32);
            let one = Tensor::new(
                vec![1, n, h, w],
                maps.data()[i * per..(i + 1) * per].to_vec(),
            )?;
            let map = resize_bicubic_ref(&one, hc, wc)?;
            Ok(map
                .data()
                .chunks(hc * wc)
                .map(|plane| {
                    let (pos, score) = first_max(plane);
                    let (xi, yi) = (pos % wc, pos / wc);
                    let x = (xi as f32 + 0.5) * wcorr + b[0];
                    let y = (yi as f32 + 0.5) * hcorr + b[1];
                    [x, y, score]
                })
                .collect())
        })
        .collect()
}

/// Index and value of the first maximum (`torch.argmax`); NaN counts as the
/// maximum, as in torch.
fn first_max(v: &[f32]) -> (usize, f32) {
    let mut best = (0, v[0]);
    for (i, &x) in v.iter().enumerate().skip(1) {
        if best.1.is_nan() {
            break;
        }
        if x > best.1 || x.is_nan() {
            best = (i, x);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_peak_decodes_to_its_place_in_the_box() {
        // One keypoint map with its maximum at heatmap pixel (y 10, x 40):
        // in a 56 x 56 box at (100, 200) the resize is the identity.
        let mut m = Tensor::zeros(&[1, 1, 56, 56]);
        m.data_mut()[10 * 56 + 40] = 3.0;
        let b = Tensor::new(vec![1, 4], vec![100.0, 200.0, 156.0, 256.0]).unwrap();
        let k = heatmaps_to_keypoints(&m, &b).unwrap();
        assert_eq!(k[0], vec![[140.5, 210.5, 3.0]]);
        // A box twice the size puts it near 2 x 40.5 (bicubic's peak may
        // fall on either of the two pixels that cover it).
        let b = Tensor::new(vec![1, 4], vec![0.0, 0.0, 112.0, 112.0]).unwrap();
        let [x, y, s] = heatmaps_to_keypoints(&m, &b).unwrap()[0][0];
        assert!(
            (x - 81.0).abs() <= 1.0 && (y - 21.0).abs() <= 1.0,
            "{x}, {y}"
        );
        assert!(s > 2.0 && s < 4.0, "{s}");
    }

    #[test]
    fn ties_take_the_first_and_small_boxes_grow_to_a_pixel() {
        assert_eq!(first_max(&[1.0, 3.0, 3.0, 2.0]), (1, 3.0));
        // A box under a pixel wide becomes one pixel: one output, at its centre.
        let m = Tensor::random(&[1, 2, 56, 56], 5, -1.0, 1.0);
        let b = Tensor::new(vec![1, 4], vec![10.0, 20.0, 10.25, 20.5]).unwrap();
        let k = heatmaps_to_keypoints(&m, &b).unwrap();
        for p in &k[0] {
            assert_eq!((p[0], p[1]), (10.5, 20.5));
        }
    }
}
