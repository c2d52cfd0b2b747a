//! torchvision's `GeneralizedRCNNTransform` at inference, on the CPU (it is
//! 3 x H x W elementwise work): normalise with the ImageNet mean and std,
//! resize bilinearly so the short side is `min_size` and the long side at
//! most `max_size`, zero-pad bottom and right to a multiple of 32; and the
//! mapping of the final boxes back to the input image.

use crate::error::{Error, Result};
use crate::ops::image::resample::{resize_ref, Filter, FlowScale};
use crate::tensor::Tensor;

const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];
/// The padded sides are multiples of this (`size_divisible`).
pub const DIVISIBLE: usize = 32;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Transform {
    pub min_size: usize,
    pub max_size: usize,
}

impl Default for Transform {
    /// torchvision's defaults for `fasterrcnn_resnet50_fpn`.
    fn default() -> Self {
        Transform {
            min_size: 800,
            max_size: 1333,
        }
    }
}

/// The network's input and the sizes on the way to it.
#[derive(Clone, Debug)]
pub struct Prepared {
    /// `[1, 3, Hp, Wp]`, normalised, resized and padded.
    pub tensor: Tensor,
    /// The input image's `[h, w]`.
    pub original: [usize; 2],
    /// `[h, w]` after resizing (before padding): the RPN clips to this.
    pub resized: [usize; 2],
}

impl Transform {
    /// The resized `[h, w]` of an `h x w` image: torchvision computes the
    /// scale in Python floats (f64) outside scripting, and
    /// `F.interpolate(recompute_scale_factor=True)` floors `side * scale`.
    pub fn resized_size(&self, h: usize, w: usize) -> [usize; 2] {
        let (lo, hi) = (h.min(w) as f64, h.max(w) as f64);
        let scale = (self.min_size as f64 / lo).min(self.max_size as f64 / hi);
        [h, w].map(|s| ((s as f64 * scale).floor() as usize).max(1))
    }

    /// `image` is `[3, H, W]`, RGB in 0..1 (checked by the caller).
    pub fn prepare(&self, image: &Tensor) -> Result<Prepared> {
        let [c, h, w] = match image.shape() {
            &[c, h, w] => [c, h, w],
            s => {
                return Err(Error::op(
                    "fasterrcnn transform",
                    format!("image of shape {s:?}"),
                ))
            }
        };
        let mut x = image.clone().reshape(&[1, c, h, w])?;
        for (ch, plane) in x.data_mut().chunks_mut(h * w).enumerate() {
            for v in plane {
                *v = (*v - MEAN[ch]) / STD[ch];
            }
        }
        let [rh, rw] = self.resized_size(h, w);
        // The resize's sampling ratio is in/out, as torchvision's with the
        // recomputed scale factor.
        let r = resize_ref(&x, rh, rw, Filter::Bilinear, FlowScale::NONE)?;
        let (ph, pw) = (
            rh.div_ceil(DIVISIBLE) * DIVISIBLE,
            rw.div_ceil(DIVISIBLE) * DIVISIBLE,
        );
        let mut padded = Tensor::zeros(&[1, c, ph, pw]);
        for ch in 0..c {
            for y in 0..rh {
                let src = &r.data()[(ch * rh + y) * rw..][..rw];
                padded.data_mut()[(ch * ph + y) * pw..][..rw].copy_from_slice(src);
            }
        }
        Ok(Prepared {
            tensor: padded,
            original: [h, w],
            resized: [rh, rw],
        })
    }
}

/// `resize_boxes` from the resized image back to the original: x by
/// `w / rw`, y by `h / rh` (ratios in f32).
pub fn boxes_to_original(boxes: &mut Tensor, p: &Prepared) {
    let ry = p.original[0] as f32 / p.resized[0] as f32;
    let rx = p.original[1] as f32 / p.resized[1] as f32;
    for (i, v) in boxes.data_mut().iter_mut().enumerate() {
        *v *= if i % 2 == 0 { rx } else { ry };
    }
}

/// `resize_boxes` from the input image to the resized one (the boxes a
/// caller gives in frame pixels, for the keypoint head): x by `rw / w`, y
/// by `rh / h` (ratios in f32, as torchvision's).
pub fn boxes_to_resized(boxes: &mut Tensor, p: &Prepared) {
    let ry = p.resized[0] as f32 / p.original[0] as f32;
    let rx = p.resized[1] as f32 / p.original[1] as f32;
    for (i, v) in boxes.data_mut().iter_mut().enumerate() {
        *v *= if i % 2 == 0 { rx } else { ry };
    }
}

/// `resize_keypoints` back to the input image: points `(x, y)` scaled as
/// `boxes_to_original` scales boxes.
pub fn point_to_original(x: f32, y: f32, p: &Prepared) -> (f32, f32) {
    let ry = p.original[0] as f32 / p.resized[0] as f32;
    let rx = p.original[1] as f32 / p.resized[1] as f32;
    (x * rx, y * ry)
}
