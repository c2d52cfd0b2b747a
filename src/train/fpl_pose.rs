//! FPL's pose stream (docs/fpl.md, "Pose") from `dtp pose` files: per
//! observed step, the 18 OpenPose keypoints relative to the hip midpoint
//! over the neck-hip distance, as FPL normalises OpenPose's output
//! (`models::fpl::normalise_pose`).
//!
//! - A step's frame is the source frame the 15 fps time base keeps for it
//!   (`data::timebase::frame_of_step`, at the video's frame rate).
//! - A keypoint `dtp pose` did not find (score under its threshold) is 0,
//!   the hip midpoint: FPL fed OpenPose's zeros for missing joints, and 0 is
//!   where an unknown joint says least after normalisation.
//! - A frame without a found neck or both hips has no scale: every value
//!   of it is 0.
//! - A sample's track must be in the poses file at every observed step;
//!   a missing one is an error naming the samples file, line, poses file,
//!   track and frame. JAAD samples name tracks by ped id (`0_1_3b`), which
//!   `dtp pose` numbers 1 + their index in the annotation file
//!   (`data::tracks::jaad_boxes`); `JaadIds` maps them.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use super::data::TrainSample;
use crate::data::poses::Poses;
use crate::data::timebase::frame_of_step;
use crate::error::{Error, Result};
use crate::models::fpl::{pose_stream, POSE_DIM};
use crate::trajectory::PAST;

/// JAAD ped ids to `dtp pose`'s track numbers, per video.
#[derive(Clone, Debug, Default)]
pub struct JaadIds(pub HashMap<String, HashMap<String, i64>>);

impl JaadIds {
    /// From an annotations folder: a track's number is 1 + its index in
    /// its video's file, as `dtp pose --tracks video.xml` numbers them.
    pub fn read(dir: &Path) -> Result<JaadIds> {
        let jaad = crate::data::jaad::read_jaad_dir(dir)?;
        let mut map = HashMap::new();
        for v in &jaad.videos {
            let ids = v
                .tracks
                .iter()
                .enumerate()
                .map(|(i, t)| (t.track.id.clone(), i as i64 + 1))
                .collect();
            map.insert(v.name.clone(), ids);
        }
        Ok(JaadIds(map))
    }
}

/// A sample's pose stream `[POSE_DIM][PAST]` (`models::fpl::pose_stream`)
/// from its video's poses (`fps` the video's frame rate).
pub fn sample_pose(
    poses: &Poses,
    fps: f64,
    sample: &TrainSample,
    samples_file: &Path,
    ids: &JaadIds,
) -> Result<[[f32; PAST]; POSE_DIM]> {
    let at_line = |msg: String| Error::line(samples_file, sample.line, msg);
    let track = match sample.track.parse::<i64>() {
        Ok(t) => t,
        Err(_) => *ids
            .0
            .get(&sample.video)
            .and_then(|m| m.get(&sample.track))
            .ok_or_else(|| {
                at_line(format!(
                    "track `{}` of video {} is not a number, and no JAAD annotations name it \
                     (JAAD tracks need --jaad-annotations, whose order numbers dtp pose's tracks)",
                    sample.track, sample.video
                ))
            })?,
    };
    let observed = (0..PAST)
        .map(|i| {
            let step = sample.step + i as u64 + 1 - PAST as u64;
            let frame = frame_of_step(step, fps, 15.0);
            poses
                .get(track, frame)
                .map_err(|e| at_line(format!("step {step} of the sample: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(pose_stream(
        &observed.try_into().expect("one pose per observed step"),
    ))
}

/// The poses files of `videos` (name -> frame rate): `DIR/<video>.csv`.
pub fn read_pose_files(dir: &Path, videos: &[String]) -> Result<BTreeMap<String, Poses>> {
    videos
        .iter()
        .map(|v| {
            let path = dir.join(format!("{v}.csv"));
            if !path.is_file() {
                return Err(Error::file(
                    &path,
                    format!(
                        "no poses for video {v}: make them with `dtp pose --video ... -o {}`",
                        path.display()
                    ),
                ));
            }
            Ok((v.clone(), crate::data::poses::read_poses(&path)?))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::poses::{poses_csv, read_poses, Keypoint, Pose};
    use crate::models::fpl::{normalise_pose, L_HIP, NECK, R_HIP};
    use crate::trajectory::{BBox, CORRECTION_DIM, FUTURE};
    use glam::Vec2;

    fn pose(track: i64, frame: u64, dx: f32) -> Pose {
        let mut keypoints = [Keypoint {
            x: 0.0,
            y: 0.0,
            score: 5.0,
            found: true,
        }; 18];
        for (j, k) in keypoints.iter_mut().enumerate() {
            k.x = 100.0 + dx + j as f32;
            k.y = 200.0 + 2.0 * j as f32;
        }
        // Hips at (110, 220) on average, neck 30 px above them.
        keypoints[R_HIP] = Keypoint {
            x: 105.0 + dx,
            y: 220.0,
            ..keypoints[0]
        };
        keypoints[L_HIP] = Keypoint {
            x: 115.0 + dx,
            y: 220.0,
            ..keypoints[0]
        };
        keypoints[NECK] = Keypoint {
            x: 110.0 + dx,
            y: 190.0,
            ..keypoints[0]
        };
        keypoints[3].found = false;
        Pose {
            track,
            frame,
            time: frame as f64 / 30.0,
            keypoints,
        }
    }

    fn sample(track: &str, step: u64) -> TrainSample {
        TrainSample {
            line: 4,
            video: "video_0001".into(),
            track: track.into(),
            step,
            boxes: [BBox::new(0.0, 0.0, 10.0, 60.0); PAST],
            target: [0.0; CORRECTION_DIM],
            past: [Vec2::ZERO; PAST],
            future: [Vec2::ZERO; FUTURE],
        }
    }

    #[test]
    fn a_pose_is_relative_to_the_hips_over_the_neck_distance() {
        let p = pose(1, 0, 0.0);
        let v = normalise_pose(&p);
        // The neck is one scale above the hip midpoint.
        assert_eq!((v[2 * NECK], v[2 * NECK + 1]), (0.0, -1.0));
        assert_eq!((v[2 * R_HIP], v[2 * L_HIP]), (-5.0 / 30.0, 5.0 / 30.0));
        assert_eq!((v[6], v[7]), (0.0, 0.0), "a keypoint not found is 0");
        let mut no_neck = p.clone();
        no_neck.keypoints[NECK].found = false;
        assert!(normalise_pose(&no_neck).iter().all(|&x| x == 0.0));
    }

    #[test]
    fn every_observed_step_needs_its_frame_and_jaad_ids_map_to_numbers() {
        let dir = std::env::temp_dir().join(format!("dtp-fpl-pose-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("video_0001.csv");
        // Track 2 at 30 fps: steps 0..=20 are frames 0, 2, .., 40; track
        // 3 has only 8 frames, fewer than the 10 steps a sample observes.
        let mut all: Vec<Pose> = (0..=40).map(|f| pose(2, f, f as f32)).collect();
        all.extend((0..8).map(|f| pose(3, 2 * f, 0.0)));
        std::fs::write(&path, poses_csv(&all)).unwrap();
        let poses = read_poses(&path).unwrap();
        let s = Path::new("samples.csv");
        let none = JaadIds::default();
        let p = sample_pose(&poses, 30.0, &sample("2", 20), s, &none).unwrap();
        // Translation does not change a normalised pose.
        assert_eq!(p[2 * NECK + 1], [-1.0; PAST]);
        let e = sample_pose(&poses, 30.0, &sample("3", 12), s, &none)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("samples.csv") && e.contains("track 3") && e.contains("frame 16"),
            "{e}"
        );
        let e = sample_pose(&poses, 30.0, &sample("0_1_3b", 20), s, &none)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("0_1_3b") && e.contains("--jaad-annotations"),
            "{e}"
        );
        let ids = JaadIds(HashMap::from([(
            "video_0001".to_string(),
            HashMap::from([("0_1_3b".to_string(), 2)]),
        )]));
        assert_eq!(
            sample_pose(&poses, 30.0, &sample("0_1_3b", 20), s, &ids).unwrap(),
            p
        );
        let e = read_pose_files(&dir, &["video_0002".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("video_0002.csv") && e.contains("dtp pose"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
