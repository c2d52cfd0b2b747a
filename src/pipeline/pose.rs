//! `dtp pose`: Keypoint R-CNN's keypoint branch on the tracked boxes of a
//! video (backbone and FPN on each frame with tracks, the head with the
//! tracks' boxes as its RoIs; no RPN, no box head), as OpenPose-18 poses
//! per track and frame (data/poses.rs). A frame is the one the video's
//! timestamps say, never a count of decoded frames.

use std::collections::BTreeSet;
use std::path::PathBuf;

use crate::data::poses::{openpose_from_coco, Pose};
use crate::data::progress::Progress;
use crate::data::tracks::read_tracks;
use crate::data::video::{Decoded, VideoReader};
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::models::fasterrcnn::transform::Transform;
use crate::models::keypointrcnn::{GpuKeypointRcnn, KeypointOutputs, KeypointRcnn};
use crate::tensor::Tensor;

/// Where the model runs.
pub enum PoseModel<'a> {
    Cpu(&'a KeypointRcnn),
    Gpu(&'a Gpu, &'a GpuKeypointRcnn),
}

impl PoseModel<'_> {
    fn on_boxes(&self, image: &Tensor, boxes: &Tensor, t: &Transform) -> Result<KeypointOutputs> {
        match self {
            PoseModel::Cpu(m) => m.on_boxes_cpu(image, boxes, t),
            PoseModel::Gpu(gpu, m) => m.on_boxes(gpu, image, boxes, t),
        }
    }
}

pub struct PoseOptions {
    pub video: PathBuf,
    pub tracks: PathBuf,
    pub transform: Transform,
    /// Keypoints scoring under this are marked not found.
    pub min_score: f32,
}

/// The poses of every track at every frame it has a box in, by track then
/// frame. A tracked frame the video lacks or cannot decode, or a box that
/// is empty, not finite or outside the frame, is an error naming the
/// frame (0-based source frame) and the track.
pub fn run_poses(model: &PoseModel, opts: &PoseOptions) -> Result<Vec<Pose>> {
    let (tracks, track_size) = read_tracks(&opts.tracks)?;
    let mut reader = VideoReader::open(&opts.video)?;
    let info = reader.info().clone();
    let fps = info.frame_rate.ok_or_else(|| {
        Error::file(
            &opts.video,
            "the video has no frame rate: its frames cannot be given times",
        )
    })?;
    let (vw, vh) = (info.width, info.height);
    let (bw, bh) = track_size.unwrap_or((vw, vh));
    if (bw as f64 * vh as f64 / (bh as f64 * vw as f64) - 1.0).abs() > 0.01 {
        return Err(Error::file(
            &opts.tracks,
            format!(
                "the boxes are in a {bw}x{bh} image, another shape than the video's {vw}x{vh} \
                 ({}): the annotations are not of this video",
                opts.video.display()
            ),
        ));
    }
    let (sx, sy) = (vw as f64 / bw as f64, vh as f64 / bh as f64);
    let missing = |frame: u64, why: String| {
        let ids: Vec<String> = tracks[&frame]
            .iter()
            .map(|(id, _)| id.to_string())
            .collect();
        Error::file(
            &opts.tracks,
            format!(
                "source frame {frame} (0-based; tracks {}) {why} in {}",
                ids.join(", "),
                opts.video.display()
            ),
        )
    };
    let last = *tracks
        .keys()
        .next_back()
        .expect("read_tracks refuses empty files");
    if let Some(n) = info.frames.filter(|&n| last >= n) {
        return Err(missing(
            last,
            format!("is past the last frame, {} by the header,", n - 1),
        ));
    }
    let mut progress = Progress::new(Some(tracks.len() as u64));
    let mut seen = BTreeSet::new();
    let mut poses = Vec::new();
    loop {
        if !tracks.contains_key(&(reader.position() as u64)) {
            if !reader.skip_frame()? {
                break;
            }
            continue;
        }
        let frame = match reader.next_decoded()? {
            None => break,
            Some(Decoded::Corrupt { index, error }) => {
                if tracks.contains_key(&(index as u64)) {
                    return Err(missing(
                        index as u64,
                        format!("could not be decoded ({error})"),
                    ));
                }
                continue;
            }
            Some(Decoded::Frame(f)) => f,
        };
        let index = frame.index as u64;
        let Some(boxes) = tracks.get(&index) else {
            continue;
        };
        if !seen.insert(index) {
            continue;
        }
        let rows = frame_boxes(boxes, index, (sx, sy), (vw, vh), opts)?;
        let (w, h) = (vw as usize, vh as usize);
        let px = frame.image.as_raw();
        let image = Tensor::from_fn(&[3, h, w], |i| {
            let (c, p) = (i / (h * w), i % (h * w));
            px[p * 3 + c] as f32 / 255.0
        });
        let out = model.on_boxes(&image, &rows, &opts.transform)?;
        for ((id, _), kps) in boxes.iter().zip(&out.keypoints) {
            poses.push(Pose {
                track: *id,
                frame: index,
                time: index as f64 / fps,
                keypoints: openpose_from_coco(kps, opts.min_score)?,
            });
        }
        progress.update(seen.len() as u64, || {
            format!("frame {index}, {} poses", poses.len())
        });
        if seen.len() == tracks.len() {
            break;
        }
    }
    progress.finish();
    if let Some(&f) = tracks.keys().find(|f| !seen.contains(f)) {
        return Err(missing(f, "is not".into()));
    }
    poses.sort_by_key(|p| (p.track, p.frame));
    Ok(poses)
}

/// One frame's boxes as `[K, 4]` in video pixels, clipped to the frame.
fn frame_boxes(
    boxes: &[(i64, crate::trajectory::BBox)],
    frame: u64,
    (sx, sy): (f64, f64),
    (vw, vh): (u32, u32),
    opts: &PoseOptions,
) -> Result<Tensor> {
    let mut ids = BTreeSet::new();
    let mut data = Vec::with_capacity(boxes.len() * 4);
    for (id, b) in boxes {
        let bad = |why: &str| {
            Error::file(
                &opts.tracks,
                format!(
                    "track {id} at source frame {frame} (0-based): box ({}, {}, {}, {}) {why}",
                    b.x1, b.y1, b.x2, b.y2
                ),
            )
        };
        if !ids.insert(*id) {
            return Err(bad("is its second box in this frame"));
        }
        if !b.is_finite() || b.x2 <= b.x1 || b.y2 <= b.y1 {
            return Err(bad("is empty or not finite"));
        }
        let s = b.scaled(sx, sy);
        // The detector's own boxes are clipped to the image; so are these.
        let (x1, x2) = (s.x1.max(0.0), s.x2.min(vw as f32));
        let (y1, y2) = (s.y1.max(0.0), s.y2.min(vh as f32));
        if x2 - x1 < 1.0 || y2 - y1 < 1.0 {
            return Err(bad(&format!("lies outside the {vw}x{vh} frame")));
        }
        data.extend([x1, y1, x2, y2]);
    }
    Tensor::new(vec![boxes.len(), 4], data)
}
