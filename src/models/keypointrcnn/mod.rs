//! Keypoint R-CNN as torchvision's `keypointrcnn_resnet50_fpn` (COCO person
//! keypoints), from its state dict under torchvision's names: Faster R-CNN
//! (`models::fasterrcnn`, the same transform, RPN and thresholds) with a box
//! predictor of 2 classes (background, person), and the keypoint branch
//! (head.rs) run on the final detections. `on_boxes` runs the branch on
//! boxes the caller gives (no RPN, no box head): what `dtp pose` does.

pub mod head;

use std::path::Path;

use self::head::{heatmaps_to_keypoints, BoxKeypoints, GpuKeypointHead, KeypointHead};
use super::fasterrcnn::transform::{self, Prepared, Transform};
use super::fasterrcnn::{self, check_image, FasterRcnn, GpuFasterRcnn, PREFIXES};
use super::weights::Weights;
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::tensor::Tensor;

/// Background and person.
pub const CLASSES: usize = 2;

/// The host weights of the whole model.
#[derive(Clone, Debug)]
pub struct KeypointRcnn {
    pub detector: FasterRcnn,
    pub head: KeypointHead,
}

/// What `dtp infer keypointrcnn` writes.
#[derive(Clone, Debug)]
pub struct KeypointOutputs {
    /// `[D, 4]` in the input image's pixels: the detections, best first, or
    /// the boxes given.
    pub boxes: Tensor,
    /// Detection scores and labels (person = 1); empty for given boxes.
    pub scores: Vec<f32>,
    pub labels: Vec<usize>,
    /// `[D, 17, 56, 56]`, the head's output.
    pub heatmaps: Tensor,
    /// Per box, 17 keypoints `(x, y, score)` in the input image's pixels;
    /// the score is the heatmap's value there (a logit, not a probability).
    pub keypoints: Vec<BoxKeypoints>,
}

impl KeypointRcnn {
    /// Load from safetensors or a PyTorch checkpoint with torchvision's
    /// names; a missing, misshapen or unused tensor is an error naming it.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        Weights::load(path, &PREFIXES, Self::from_weights).map(|(model, _)| model)
    }

    pub fn from_weights(w: &Weights) -> Result<Self> {
        let first = "roi_heads.keypoint_head.0.weight";
        // A Faster R-CNN file: said so before its 91 classes misfit.
        if w.contains("backbone.body.conv1.weight") && !w.contains(first) {
            return Err(Error::tensor(
                w.path(),
                first,
                "missing: a detector without a keypoint head, not a torchvision Keypoint R-CNN \
                 state dict",
            ));
        }
        Ok(KeypointRcnn {
            detector: FasterRcnn::from_weights_as(w, "Keypoint R-CNN", CLASSES)?,
            head: KeypointHead::load(&w.root().pp("roi_heads"))?,
        })
    }

    /// CPU reference of the whole model on `image` `[3, H, W]`.
    pub fn forward_cpu(&self, image: &Tensor, t: &Transform) -> Result<KeypointOutputs> {
        let s = self.detector.stages_cpu(image, t)?;
        let heatmaps = self.heatmaps_cpu(&s.features, &s.detections.boxes, &s.prepared)?;
        finish(
            s.detections.boxes,
            s.detections.scores,
            s.detections.labels,
            heatmaps,
            &s.prepared,
        )
    }

    /// CPU reference of the keypoint branch on `boxes` `[K, 4]` given in the
    /// input image's pixels.
    pub fn on_boxes_cpu(
        &self,
        image: &Tensor,
        boxes: &Tensor,
        t: &Transform,
    ) -> Result<KeypointOutputs> {
        check_image(image.shape(), Some(image))?;
        check_boxes(boxes)?;
        let p = t.prepare(image)?;
        let features = self.detector.features_cpu(&p)?;
        let mut resized = boxes.clone();
        transform::boxes_to_resized(&mut resized, &p);
        let heatmaps = self.heatmaps_cpu(&features, &resized, &p)?;
        finish(resized, vec![], vec![], heatmaps, &p)
    }

    fn heatmaps_cpu(&self, features: &[Tensor], boxes: &Tensor, p: &Prepared) -> Result<Tensor> {
        if boxes.shape()[0] == 0 {
            return Ok(no_heatmaps());
        }
        self.head.forward_cpu(features, boxes, p.resized)
    }

    /// Multiply-adds of the detector (with `proposals` RoIs) and of the
    /// keypoint branch on `boxes` boxes, for an `h x w` image.
    pub fn macs(&self, h: usize, w: usize, t: &Transform, proposals: usize, boxes: usize) -> u64 {
        self.detector.macs(h, w, t, proposals) + self.head.macs(boxes)
    }
}

/// `[K, 4]` boxes, finite.
pub fn check_boxes(boxes: &Tensor) -> Result<()> {
    if boxes.shape().len() != 2 || boxes.shape()[1] != 4 {
        return Err(Error::Invalid(format!(
            "boxes must be [K, 4] (x1, y1, x2, y2), got {:?}",
            boxes.shape()
        )));
    }
    super::check_finite("Keypoint R-CNN boxes", boxes)
}

fn no_heatmaps() -> Tensor {
    Tensor::zeros(&[0, head::KEYPOINTS, head::HEATMAP, head::HEATMAP])
}

/// Decode the heatmaps of `boxes` (resized image's pixels) and map boxes
/// and keypoints back to the input image.
fn finish(
    mut boxes: Tensor,
    scores: Vec<f32>,
    labels: Vec<usize>,
    heatmaps: Tensor,
    p: &Prepared,
) -> Result<KeypointOutputs> {
    let mut keypoints = if boxes.shape()[0] == 0 {
        vec![]
    } else {
        heatmaps_to_keypoints(&heatmaps, &boxes)?
    };
    for k in keypoints.iter_mut().flatten() {
        (k[0], k[1]) = transform::point_to_original(k[0], k[1], p);
    }
    transform::boxes_to_original(&mut boxes, p);
    Ok(KeypointOutputs {
        boxes,
        scores,
        labels,
        heatmaps,
        keypoints,
    })
}

/// The model on the device.
pub struct GpuKeypointRcnn {
    pub detector: GpuFasterRcnn,
    head: GpuKeypointHead,
}

impl GpuKeypointRcnn {
    pub fn new(gpu: &Gpu, m: &KeypointRcnn) -> Result<Self> {
        Ok(GpuKeypointRcnn {
            detector: GpuFasterRcnn::new(gpu, &m.detector)?,
            head: GpuKeypointHead::new(gpu, &m.head)?,
        })
    }

    /// The whole model: the detector's two submissions, then the keypoint
    /// branch on its detections over the FPN levels still on the device.
    pub fn forward(&self, gpu: &Gpu, image: &Tensor, t: &Transform) -> Result<KeypointOutputs> {
        let (s, _) = self.detector.stages(gpu, image, t, false)?;
        let d = s.detections;
        let heatmaps = if d.boxes.shape()[0] == 0 {
            no_heatmaps()
        } else {
            self.head
                .heatmaps(gpu, &s.features, &d.boxes, s.prepared.resized)?
        };
        finish(d.boxes, d.scores, d.labels, heatmaps, &s.prepared)
    }

    /// The keypoint branch on `boxes` `[K, 4]` in the input image's pixels:
    /// backbone and FPN in one submission, then the branch.
    pub fn on_boxes(
        &self,
        gpu: &Gpu,
        image: &Tensor,
        boxes: &Tensor,
        t: &Transform,
    ) -> Result<KeypointOutputs> {
        check_image(image.shape(), Some(image))?;
        check_boxes(boxes)?;
        let p = t.prepare(image)?;
        let mut resized = boxes.clone();
        transform::boxes_to_resized(&mut resized, &p);
        if resized.shape()[0] == 0 {
            return finish(resized, vec![], vec![], no_heatmaps(), &p);
        }
        let x = gpu.upload(&p.tensor)?;
        let mut pass = gpu.pass();
        let features = self.detector.record_features(&mut pass, &x)?;
        pass.submit()?;
        let heatmaps = self.head.heatmaps(gpu, &features, &resized, p.resized)?;
        finish(resized, vec![], vec![], heatmaps, &p)
    }
}

/// Write `out` as safetensors: `boxes` `[D, 4]`, `keypoints` `[D, 17, 3]`
/// (x, y and torchvision's visibility 1), `keypoints_scores` `[D, 17]`,
/// `heatmaps` `[D, 17, 56, 56]` (f32), and for detections `scores` (f32)
/// and `labels` (int64).
pub fn save_outputs(path: &Path, out: &KeypointOutputs, detections: bool) -> Result<()> {
    use fasterrcnn::f32_bytes;
    use safetensors::tensor::Dtype;
    let d = out.boxes.shape()[0];
    let n = head::KEYPOINTS;
    let xyv: Vec<f32> = out
        .keypoints
        .iter()
        .flatten()
        .flat_map(|k| [k[0], k[1], 1.0])
        .collect();
    let scores: Vec<f32> = out.keypoints.iter().flatten().map(|k| k[2]).collect();
    let mut named: Vec<fasterrcnn::Named> = vec![
        (
            "boxes".into(),
            Dtype::F32,
            vec![d, 4],
            f32_bytes(out.boxes.data()),
        ),
        (
            "keypoints".into(),
            Dtype::F32,
            vec![d, n, 3],
            f32_bytes(&xyv),
        ),
        (
            "keypoints_scores".into(),
            Dtype::F32,
            vec![d, n],
            f32_bytes(&scores),
        ),
        (
            "heatmaps".into(),
            Dtype::F32,
            out.heatmaps.shape().to_vec(),
            f32_bytes(out.heatmaps.data()),
        ),
    ];
    if detections {
        named.push(("scores".into(), Dtype::F32, vec![d], f32_bytes(&out.scores)));
        let labels: Vec<u8> = out
            .labels
            .iter()
            .flat_map(|&v| (v as i64).to_le_bytes())
            .collect();
        named.push(("labels".into(), Dtype::I64, vec![d], labels));
    }
    fasterrcnn::write_named(path, &named)
}
