//! Faster R-CNN pedestrian detection (the paper's second annotator):
//! torchvision's `fasterrcnn_resnet50_fpn` on the frame as an RGB image in
//! 0..1 (short side resized to 800, long side at most 1333), keeping the
//! person class (COCO id 1) with a score above 0.6.

use std::path::Path;

use image::RgbImage;

use super::Detection;
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::models::fasterrcnn::transform::Transform;
use crate::models::fasterrcnn::{FasterRcnn, GpuFasterRcnn, StageTimes};
use crate::tensor::Tensor;

/// COCO's category id of a person in torchvision's detection models.
pub const PERSON: usize = 1;
/// The paper's score threshold.
pub const THRESHOLD: f32 = 0.6;

/// What `--detector fasterrcnn:W` can be given besides the weights.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FasterRcnnSettings {
    pub transform: Transform,
    /// Person detections scoring at most this are dropped.
    pub threshold: f32,
}

impl Default for FasterRcnnSettings {
    /// torchvision's resize and the paper's threshold.
    fn default() -> Self {
        FasterRcnnSettings {
            transform: Transform::default(),
            threshold: THRESHOLD,
        }
    }
}

pub struct FasterRcnnDetector<'g> {
    gpu: &'g Gpu,
    model: GpuFasterRcnn,
    pub transform: Transform,
    pub threshold: f32,
}

impl<'g> FasterRcnnDetector<'g> {
    pub fn new(gpu: &'g Gpu, weights: &Path) -> Result<Self> {
        let model = GpuFasterRcnn::new(gpu, &FasterRcnn::load(weights)?)?;
        Ok(FasterRcnnDetector {
            gpu,
            model,
            transform: Transform::default(),
            threshold: THRESHOLD,
        })
    }

    /// The stages of the last `detect` (the frame's conversion to a tensor
    /// is in `transform`'s share only as far as the model's own prepare).
    pub fn last_times(&self) -> StageTimes {
        self.model.last_times()
    }

    pub fn detect(&mut self, frame: &RgbImage) -> Result<Vec<Detection>> {
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        if w == 0 || h == 0 {
            return Err(Error::Invalid(format!("cannot detect on a {w}x{h} frame")));
        }
        let px = frame.as_raw();
        // HWC bytes to CHW in 0..1.
        let image = Tensor::from_fn(&[3, h, w], |i| {
            let (c, p) = (i / (h * w), i % (h * w));
            px[p * 3 + c] as f32 / 255.0
        });
        let d = self.model.detect(self.gpu, &image, &self.transform)?;
        Ok(d.labels
            .iter()
            .zip(&d.scores)
            .zip(d.boxes.data().chunks(4))
            .filter(|((&l, &s), _)| l == PERSON && s > self.threshold)
            .map(|((_, &score), b)| Detection {
                x: b[0],
                y: b[1],
                w: b[2] - b[0],
                h: b[3] - b[1],
                score,
            })
            .collect())
    }
}
