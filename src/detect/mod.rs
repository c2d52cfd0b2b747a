//! Pedestrian detectors behind one interface ([`Detector`]): `hog` is the
//! built-in, weights-free default (OpenCV's HOG people detector, SVM shipped
//! in models/); `file` replays a MOTChallenge detection file, so any external
//! detector can feed the tracker; YOLOv3 and Faster R-CNN run on the engine.

pub mod fasterrcnn;
pub mod file;
pub mod hog;
pub mod yolo;

use std::path::{Path, PathBuf};

pub use fasterrcnn::{FasterRcnnDetector, FasterRcnnSettings};
pub use file::FileDetector;
pub use hog::{HogDetector, HogSettings};
pub use yolo::{YoloSettings, YoloV3Detector};

use crate::error::{Error, Result};
use crate::ops::Backend;

/// Something that finds pedestrians in frames, called once per frame in
/// order. Frames the caller decodes but does not detect on (dropped by the
/// 15 fps time base) are announced with [`Detector::skip_frame`], so that a
/// detector reading per-frame records stays in step with the video.
pub trait Detector {
    fn detect(&mut self, frame: &image::RgbImage) -> Result<Vec<Detection>>;

    /// The caller passed over one frame without detecting on it.
    fn skip_frame(&mut self) {}

    /// Seconds of the last `detect` by stage, where the detector splits
    /// them (Faster R-CNN); empty otherwise.
    fn stages(&self) -> Vec<(&'static str, f64)> {
        Vec::new()
    }
}

impl Detector for HogDetector<'_> {
    fn detect(&mut self, frame: &image::RgbImage) -> Result<Vec<Detection>> {
        HogDetector::detect(self, frame)
    }
}

/// Which detector, as given to `--detector`: `builtin` (or `hog`),
/// `file:det.txt`, `yolov3:W.safetensors`, `fasterrcnn:W.safetensors`.
#[derive(Clone, Debug, PartialEq)]
pub enum DetectorSpec {
    Builtin,
    File(PathBuf),
    YoloV3(PathBuf),
    /// The weights, the resize and the score threshold (the paper's when
    /// parsed; `--min-size`, `--max-size` and `--min-confidence` change them).
    FasterRcnn(PathBuf, FasterRcnnSettings),
}

impl DetectorSpec {
    /// The file it reads, if any: detections or weights.
    pub fn path(&self) -> Option<&std::path::Path> {
        match self {
            DetectorSpec::Builtin => None,
            DetectorSpec::File(p) | DetectorSpec::YoloV3(p) | DetectorSpec::FasterRcnn(p, _) => {
                Some(p)
            }
        }
    }
}

impl std::str::FromStr for DetectorSpec {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let path = |kind: &str, p: &str| {
            if p.is_empty() {
                Err(format!("`{kind}:` needs a path after the colon"))
            } else {
                Ok(PathBuf::from(p))
            }
        };
        match s.split_once(':') {
            None if s == "builtin" || s == "hog" => Ok(DetectorSpec::Builtin),
            Some(("file", p)) => path("file", p).map(DetectorSpec::File),
            Some(("yolov3", p)) => path("yolov3", p).map(DetectorSpec::YoloV3),
            Some(("fasterrcnn", p)) => path("fasterrcnn", p)
                .map(|w| DetectorSpec::FasterRcnn(w, FasterRcnnSettings::default())),
            _ => Err(format!(
                "unknown detector `{s}`: expected `builtin`, `file:det.txt`, \
                 `yolov3:W.safetensors` or `fasterrcnn:W.safetensors`"
            )),
        }
    }
}

impl std::fmt::Display for DetectorSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DetectorSpec::Builtin => write!(f, "builtin"),
            DetectorSpec::File(p) => write!(f, "file:{}", p.display()),
            DetectorSpec::YoloV3(p) => write!(f, "yolov3:{}", p.display()),
            DetectorSpec::FasterRcnn(p, s) if *s == FasterRcnnSettings::default() => {
                write!(f, "fasterrcnn:{}", p.display())
            }
            DetectorSpec::FasterRcnn(p, s) => write!(
                f,
                "fasterrcnn:{} (min_size {}, max_size {}, score > {})",
                p.display(),
                s.transform.min_size,
                s.transform.max_size,
                s.threshold
            ),
        }
    }
}

/// The detector `spec` names: HOG and YOLOv3 on `backend`, a file replayed.
pub fn open_detector<'g>(
    spec: &DetectorSpec,
    backend: Backend<'g>,
) -> Result<Box<dyn Detector + 'g>> {
    Ok(match spec {
        DetectorSpec::Builtin => Box::new(HogDetector::new(backend, HogSettings::default())?),
        DetectorSpec::YoloV3(w) => yolov3_detector(w, backend)?,
        DetectorSpec::FasterRcnn(w, s) => fasterrcnn_detector(w, *s, backend)?,
        DetectorSpec::File(p) => Box::new(FileDetector::open(p)?),
    })
}

/// The YOLOv3 detector on `backend` with weights from `weights`
/// (safetensors). The single place YOLOv3 is plugged into `dtp annotate`.
/// The network input is 416 x 416 (letterboxed).
pub fn yolov3_detector<'g>(weights: &Path, backend: Backend<'g>) -> Result<Box<dyn Detector + 'g>> {
    match backend {
        Backend::Gpu(gpu) => Ok(Box::new(YoloV3Detector::new(gpu, weights, 416)?)),
        Backend::Cpu => Err(Error::Invalid(format!(
            "--detector yolov3:{}: YOLOv3 runs on the GPU backend only (its CPU reference \
             takes minutes per frame)",
            weights.display()
        ))),
    }
}

/// The Faster R-CNN detector on `backend` (person, score > 0.6), weights
/// from torchvision's state dict in safetensors.
pub fn fasterrcnn_detector<'g>(
    weights: &Path,
    settings: FasterRcnnSettings,
    backend: Backend<'g>,
) -> Result<Box<dyn Detector + 'g>> {
    match backend {
        Backend::Gpu(gpu) => {
            let mut d = FasterRcnnDetector::new(gpu, weights)?;
            d.transform = settings.transform;
            d.threshold = settings.threshold;
            Ok(Box::new(d))
        }
        Backend::Cpu => Err(Error::Invalid(format!(
            "--detector fasterrcnn:{}: Faster R-CNN runs on the GPU backend only (its CPU \
             reference takes minutes per frame)",
            weights.display()
        ))),
    }
}

impl Detector for FasterRcnnDetector<'_> {
    fn detect(&mut self, frame: &image::RgbImage) -> Result<Vec<Detection>> {
        FasterRcnnDetector::detect(self, frame)
    }

    fn stages(&self) -> Vec<(&'static str, f64)> {
        let s = self.last_times();
        vec![
            ("transform", s.transform),
            ("backbone+fpn+rpn_head", s.features),
            ("proposals", s.proposals),
            ("box_head", s.box_head),
            ("detections", s.detections),
        ]
    }
}

impl Detector for YoloV3Detector<'_> {
    fn detect(&mut self, frame: &image::RgbImage) -> Result<Vec<Detection>> {
        YoloV3Detector::detect(self, frame)
    }
}

/// One detected box: top-left corner and size in pixels, and the detector's
/// confidence (for HOG the SVM score of the strongest window in the group).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detection {
    pub x: f32,
    pub y: f32,
    pub w: f32,
    pub h: f32,
    pub score: f32,
}

impl Detection {
    /// `[x1, y1, x2, y2]`.
    pub fn corners(&self) -> [f32; 4] {
        [self.x, self.y, self.x + self.w, self.y + self.h]
    }

    pub fn iou(&self, other: &Detection) -> f32 {
        let [ax1, ay1, ax2, ay2] = self.corners();
        let [bx1, by1, bx2, by2] = other.corners();
        let iw = (ax2.min(bx2) - ax1.max(bx1)).max(0.0);
        let ih = (ay2.min(by2) - ay1.max(by1)).max(0.0);
        let inter = iw * ih;
        let union = self.w * self.h + other.w * other.h - inter;
        if union > 0.0 {
            inter / union
        } else {
            0.0
        }
    }
}

/// An integer rectangle as OpenCV's `cv::Rect`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rect {
    pub x: i32,
    pub y: i32,
    pub w: i32,
    pub h: i32,
}

/// OpenCV's `cvRound` on doubles: to nearest, ties to even.
pub(crate) fn cv_round(v: f64) -> i32 {
    v.round_ties_even() as i32
}

/// `SimilarRects(eps)`: all four edges within `eps * (min w + min h) / 2`.
fn similar(a: &Rect, b: &Rect, eps: f64) -> bool {
    let delta = eps * (a.w.min(b.w) + a.h.min(b.h)) as f64 * 0.5;
    let close = |d: i32| (d.abs() as f64) <= delta;
    close(a.x - b.x)
        && close(a.y - b.y)
        && close(a.x + a.w - b.x - b.w)
        && close(a.y + a.h - b.y - b.h)
}

fn find(parent: &mut [usize], mut i: usize) -> usize {
    while parent[i] != i {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    i
}

/// `HOGDescriptor::groupRectangles`: cluster by the transitive closure of
/// `similar`, average each cluster (rounded), keep its best score, keep
/// clusters of more than `threshold` members, and drop a cluster lying inside
/// a stronger one (grown by `eps` of its size).
pub fn group_rectangles(
    rects: &[Rect],
    scores: &[f64],
    threshold: usize,
    eps: f64,
) -> Vec<(Rect, f64)> {
    if threshold == 0 {
        return rects.iter().copied().zip(scores.iter().copied()).collect();
    }
    let n = rects.len();
    let mut parent: Vec<usize> = (0..n).collect();
    for i in 0..n {
        for j in i + 1..n {
            if similar(&rects[i], &rects[j], eps) {
                let (a, b) = (find(&mut parent, i), find(&mut parent, j));
                if a != b {
                    parent[a.max(b)] = a.min(b);
                }
            }
        }
    }
    // Cluster index per root, in order of first appearance.
    let mut label = vec![usize::MAX; n];
    let mut sums: Vec<([f64; 4], usize, f64)> = Vec::new();
    for i in 0..n {
        let root = find(&mut parent, i);
        if label[root] == usize::MAX {
            label[root] = sums.len();
            sums.push(([0.0; 4], 0, f64::MIN));
        }
        let c = &mut sums[label[root]];
        let r = rects[i];
        c.0[0] += r.x as f64;
        c.0[1] += r.y as f64;
        c.0[2] += r.w as f64;
        c.0[3] += r.h as f64;
        c.1 += 1;
        c.2 = c.2.max(scores[i]);
    }
    let avg: Vec<(Rect, usize, f64)> = sums
        .iter()
        .map(|(s, count, best)| {
            let k = 1.0 / *count as f64;
            (
                Rect {
                    x: cv_round(s[0] * k),
                    y: cv_round(s[1] * k),
                    w: cv_round(s[2] * k),
                    h: cv_round(s[3] * k),
                },
                *count,
                *best,
            )
        })
        .collect();
    let mut out = Vec::new();
    for (i, &(r1, n1, best)) in avg.iter().enumerate() {
        if n1 <= threshold {
            continue;
        }
        let inside = avg.iter().enumerate().any(|(j, &(r2, n2, _))| {
            if j == i || n2 <= threshold {
                return false;
            }
            let dx = cv_round(r2.w as f64 * eps);
            let dy = cv_round(r2.h as f64 * eps);
            r1.x >= r2.x - dx
                && r1.y >= r2.y - dy
                && r1.x + r1.w <= r2.x + r2.w + dx
                && r1.y + r1.h <= r2.y + r2.h + dy
                && (n2 > n1.max(3) || n1 < 3)
        });
        if !inside {
            out.push((r1, best));
        }
    }
    out
}

/// Intersect with the image and drop empty rectangles (OpenCV's clipObjects).
pub fn clip_to_image(found: Vec<(Rect, f64)>, width: u32, height: u32) -> Vec<(Rect, f64)> {
    found
        .into_iter()
        .filter_map(|(r, s)| {
            let x1 = r.x.max(0);
            let y1 = r.y.max(0);
            let x2 = (r.x + r.w).min(width as i32);
            let y2 = (r.y + r.h).min(height as i32);
            (x2 > x1 && y2 > y1).then_some((
                Rect {
                    x: x1,
                    y: y1,
                    w: x2 - x1,
                    h: y2 - y1,
                },
                s,
            ))
        })
        .collect()
}
