//! `poses.csv`, what `dtp pose` writes and FPL's pose stream reads: per
//! tracked pedestrian and frame, 18 keypoints in OpenPose's COCO order
//! (docs/keypointrcnn.md, "poses.csv"). The mapping from Keypoint R-CNN's
//! COCO-17 order, the writer and the reader live here.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// OpenPose-COCO's 18 keypoints, in its order (the column prefixes).
pub const OPENPOSE: [&str; 18] = [
    "nose",
    "neck",
    "r_shoulder",
    "r_elbow",
    "r_wrist",
    "l_shoulder",
    "l_elbow",
    "l_wrist",
    "r_hip",
    "r_knee",
    "r_ankle",
    "l_hip",
    "l_knee",
    "l_ankle",
    "r_eye",
    "l_eye",
    "r_ear",
    "l_ear",
];

/// For each OpenPose keypoint, its COCO-17 index (nose 0, l_eye 1, r_eye
/// 2, l_ear 3, r_ear 4, l/r shoulder 5/6, elbow 7/8, wrist 9/10, hip 11/12,
/// knee 13/14, ankle 15/16); `None` for the neck, the shoulders' midpoint.
const FROM_COCO: [Option<usize>; 18] = [
    Some(0),
    None,
    Some(6),
    Some(8),
    Some(10),
    Some(5),
    Some(7),
    Some(9),
    Some(12),
    Some(14),
    Some(16),
    Some(11),
    Some(13),
    Some(15),
    Some(2),
    Some(1),
    Some(4),
    Some(3),
];

/// The score under which `dtp pose` marks a keypoint not found: Keypoint
/// R-CNN's scores are heatmap logits, and 2 is the threshold Detectron's
/// keypoint visualiser draws from.
pub const DEFAULT_MIN_SCORE: f32 = 2.0;

/// One keypoint in frame pixels; `found` is false when its score is under
/// the writer's threshold (x and y are still the head's best guess).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    pub score: f32,
    pub found: bool,
}

/// One pedestrian in one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Pose {
    pub track: i64,
    /// Source frame, 0-based, from the frame's timestamp.
    pub frame: u64,
    /// Seconds from the video's start: frame / frame rate.
    pub time: f64,
    pub keypoints: [Keypoint; 18],
}

/// COCO-17 keypoints `(x, y, score)` in OpenPose's 18, the neck the
/// shoulders' midpoint with the lower of their scores.
pub fn openpose_from_coco(coco: &[[f32; 3]], min_score: f32) -> Result<[Keypoint; 18]> {
    if coco.len() != 17 {
        return Err(Error::Invalid(format!(
            "{} keypoints, expected COCO's 17",
            coco.len()
        )));
    }
    let point = |[x, y, score]: [f32; 3]| Keypoint {
        x,
        y,
        score,
        found: score >= min_score,
    };
    Ok(FROM_COCO.map(|i| match i {
        Some(i) => point(coco[i]),
        None => {
            let (l, r) = (coco[5], coco[6]);
            point([(l[0] + r[0]) / 2.0, (l[1] + r[1]) / 2.0, l[2].min(r[2])])
        }
    }))
}

/// The header line (without its newline).
pub fn header() -> String {
    let mut h = String::from("track,frame,time");
    for name in OPENPOSE {
        h.push_str(&format!(",{name}_x,{name}_y,{name}_score,{name}_found"));
    }
    h
}

/// The whole file: header, then one row per pose in the given order.
pub fn poses_csv(poses: &[Pose]) -> String {
    let mut s = header();
    s.push('\n');
    for p in poses {
        s.push_str(&format!("{},{},{:.6}", p.track, p.frame, p.time));
        for k in &p.keypoints {
            s.push_str(&format!(
                ",{:.2},{:.2},{:.4},{}",
                k.x, k.y, k.score, k.found as u8
            ));
        }
        s.push('\n');
    }
    s
}

/// A poses file read back, indexed by track and frame.
#[derive(Clone, Debug)]
pub struct Poses {
    path: PathBuf,
    by_key: BTreeMap<(i64, u64), Pose>,
}

impl Poses {
    /// The pose of `track` at source frame `frame`; an error naming the
    /// file, the track and the frame when the file has none.
    pub fn get(&self, track: i64, frame: u64) -> Result<&Pose> {
        self.by_key.get(&(track, frame)).ok_or_else(|| {
            let mut frames = self
                .by_key
                .range((track, 0)..=(track, u64::MAX))
                .map(|(k, _)| k.1);
            let span = match (frames.next(), frames.next_back()) {
                (Some(a), Some(b)) => format!("track {track} has frames {a}..={b}"),
                (Some(a), None) => format!("track {track} has frame {a} only"),
                _ => format!("no row has track {track}"),
            };
            Error::file(
                &self.path,
                format!("no pose for track {track} at frame {frame} ({span})"),
            )
        })
    }

    /// Every pose, by track then frame.
    pub fn iter(&self) -> impl Iterator<Item = &Pose> {
        self.by_key.values()
    }

    /// The poses of `track`, by frame.
    pub fn track(&self, track: i64) -> impl Iterator<Item = &Pose> {
        self.by_key
            .range((track, 0)..=(track, u64::MAX))
            .map(|(_, p)| p)
    }

    pub fn len(&self) -> usize {
        self.by_key.len()
    }

    pub fn is_empty(&self) -> bool {
        self.by_key.is_empty()
    }
}

/// Read a poses file: the header must be `header()`'s; a malformed field
/// or a (track, frame) given twice is an error naming its line.
pub fn read_poses(path: impl AsRef<Path>) -> Result<Poses> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h.trim_end() == header() => {}
        _ => {
            return Err(Error::file(
                path,
                "not a poses file: line 1 must be the header `track,frame,time,nose_x,...` \
                 (docs/keypointrcnn.md)",
            ))
        }
    }
    let mut by_key = BTreeMap::new();
    for (i, line) in lines {
        let line_no = i + 1;
        let bad = |what: String| Error::file(path, format!("line {line_no}: {what}"));
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.trim_end().split(',').collect();
        if fields.len() != 3 + 4 * 18 {
            return Err(bad(format!(
                "{} fields, expected {}",
                fields.len(),
                3 + 4 * 18
            )));
        }
        let num = |j: usize| -> Result<f64> {
            fields[j]
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad(format!("field {} `{}` is not a number", j + 1, fields[j])))
        };
        let track: i64 = fields[0]
            .parse()
            .map_err(|_| bad(format!("track `{}` is not an integer", fields[0])))?;
        let frame: u64 = fields[1]
            .parse()
            .map_err(|_| bad(format!("frame `{}` is not a frame number", fields[1])))?;
        let mut keypoints = [Keypoint {
            x: 0.0,
            y: 0.0,
            score: 0.0,
            found: false,
        }; 18];
        for (k, kp) in keypoints.iter_mut().enumerate() {
            let j = 3 + 4 * k;
            *kp = Keypoint {
                x: num(j)? as f32,
                y: num(j + 1)? as f32,
                score: num(j + 2)? as f32,
                found: match fields[j + 3] {
                    "1" => true,
                    "0" => false,
                    f => return Err(bad(format!("{}_found `{f}` must be 0 or 1", OPENPOSE[k]))),
                },
            };
        }
        let pose = Pose {
            track,
            frame,
            time: num(2)?,
            keypoints,
        };
        if by_key.insert((track, frame), pose).is_some() {
            return Err(bad(format!("track {track} at frame {frame} given twice")));
        }
    }
    Ok(Poses {
        path: path.to_path_buf(),
        by_key,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn coco() -> Vec<[f32; 3]> {
        (0..17)
            .map(|i| [10.0 * i as f32, 100.0 + i as f32, i as f32 * 0.5])
            .collect()
    }

    #[test]
    fn coco_maps_to_openpose_with_the_neck_between_the_shoulders() {
        let k = openpose_from_coco(&coco(), 2.0).unwrap();
        // r_shoulder is COCO 6, l_ear COCO 3, r_eye COCO 2.
        assert_eq!((k[2].x, k[2].score), (60.0, 3.0));
        assert_eq!((k[17].x, k[16].x, k[14].x), (30.0, 40.0, 20.0));
        // Neck: shoulders 5 and 6 at x 50, 60, scores 2.5, 3.
        assert_eq!((k[1].x, k[1].y, k[1].score), (55.0, 105.5, 2.5));
        // Nose (score 0) and l_eye (0.5) are under 2; l_shoulder (2.5) is not.
        assert!(!k[0].found && !k[15].found && k[5].found && k[1].found);
        assert!(openpose_from_coco(&coco()[..16], 2.0).is_err());
    }

    #[test]
    fn written_poses_read_back_and_a_missing_one_names_file_track_and_frame() {
        let dir = std::env::temp_dir().join(format!("dtp-poses-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("poses.csv");
        let kp = openpose_from_coco(&coco(), 2.0).unwrap();
        let poses = vec![
            Pose {
                track: 3,
                frame: 10,
                time: 10.0 / 30.0,
                keypoints: kp,
            },
            Pose {
                track: 3,
                frame: 12,
                time: 0.4,
                keypoints: kp,
            },
        ];
        std::fs::write(&path, poses_csv(&poses)).unwrap();
        let read = read_poses(&path).unwrap();
        assert_eq!(read.len(), 2);
        let frames: Vec<u64> = read.track(3).map(|p| p.frame).collect();
        assert_eq!(frames, [10, 12]);
        assert_eq!(read.track(2).count(), 0);
        let p = read.get(3, 12).unwrap();
        assert_eq!((p.frame, p.time), (12, 0.4));
        for (a, b) in p.keypoints.iter().zip(&kp) {
            assert!((a.x - b.x).abs() < 0.01 && (a.score - b.score).abs() < 1e-4);
            assert_eq!(a.found, b.found);
        }
        let err = read.get(3, 11).unwrap_err().to_string();
        assert!(
            err.contains("poses.csv") && err.contains("track 3") && err.contains("frame 11"),
            "{err}"
        );
        let err = read.get(4, 10).unwrap_err().to_string();
        assert!(err.contains("track 4") && err.contains("frame 10"), "{err}");

        // A bad flag and a repeated row are errors naming their line.
        let text = poses_csv(&poses);
        // Row 1's last field, l_ear_found, set to 2.
        let first = text.lines().nth(1).unwrap();
        let flag = text.replacen(first, &format!("{}2", &first[..first.len() - 1]), 1);
        std::fs::write(&path, &flag).unwrap();
        let err = read_poses(&path).unwrap_err().to_string();
        assert!(err.contains("line 2") && err.contains("_found"), "{err}");
        let row = text.lines().nth(1).unwrap();
        std::fs::write(&path, format!("{text}{row}\n")).unwrap();
        let err = read_poses(&path).unwrap_err().to_string();
        assert!(err.contains("line 4") && err.contains("twice"), "{err}");
        std::fs::write(&path, "frame,id\n").unwrap();
        assert!(read_poses(&path)
            .unwrap_err()
            .to_string()
            .contains("header"));
        std::fs::remove_dir_all(&dir).ok();
    }
}
