//! `dtp pose` on the demo clip with the random-weight Keypoint R-CNN of
//! `python3 tools/keypointrcnn_reference.py` (skipped with a note when
//! absent): its poses.csv read back with `read_poses` against the model's
//! keypoint head run here on the same decoded frames and clipped boxes, in
//! OpenPose's order; and its errors naming the track and the frame.

mod common;

use std::path::{Path, PathBuf};

use dtp::data::poses::{openpose_from_coco, read_poses, DEFAULT_MIN_SCORE};
use dtp::data::video::VideoReader;
use dtp::models::fasterrcnn::transform::Transform;
use dtp::models::keypointrcnn::{GpuKeypointRcnn, KeypointRcnn};

/// A frame and its (track, box) pairs.
type FrameBoxes = (u64, Vec<(i64, [f32; 4])>);

const SIZES: [&str; 4] = ["--min-size", "160", "--max-size", "240"];

fn weights() -> Option<PathBuf> {
    let w =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/out/keypointrcnn/weights.safetensors");
    if w.exists() {
        Some(w)
    } else {
        common::missing_fixture(&format!(
            "no Keypoint R-CNN weights at {}; run `python3 tools/keypointrcnn_reference.py`",
            w.display()
        ));
        None
    }
}

fn clip() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo/vtest_clip.mp4")
}

fn pose(weights: &Path, tracks: &Path, out: &Path) -> std::process::Output {
    let mut args = vec![
        "pose".to_string(),
        "--video".into(),
        clip().to_str().unwrap().into(),
        "--tracks".into(),
        tracks.to_str().unwrap().into(),
        "--weights".into(),
        weights.to_str().unwrap().into(),
        "-o".into(),
        out.to_str().unwrap().into(),
    ];
    args.extend(SIZES.iter().map(|s| s.to_string()));
    common::dtp_output(&args)
}

#[test]
fn poses_are_the_keypoint_head_on_the_tracked_boxes() {
    let Some(weights) = weights() else { return };
    let tmp = common::temp_dir("pose", "parity");
    // Three pedestrians on MOT frames 2 and 4 (0-based 1 and 3); track 9's
    // box sticks out of the 768x576 frame on the left and is clipped.
    let tracks = tmp.join("tracks.txt");
    let rows = "2,1,238,199.9,68.3,135.7,1,-1,-1,-1\n\
                2,2,633,217,65,130,1,-1,-1,-1\n\
                4,2,630.5,216,66,131,1,-1,-1,-1\n\
                4,9,-20,300,60,150,1,-1,-1,-1\n";
    std::fs::write(&tracks, rows).unwrap();
    let out = tmp.join("poses.csv");
    common::stderr_ok(&pose(&weights, &tracks, &out));
    let poses = read_poses(&out).unwrap();
    assert_eq!(poses.len(), 4);

    // The same frames, decoded here, through the library's head.
    let gpu = common::gpu();
    let model = GpuKeypointRcnn::new(gpu, &KeypointRcnn::load(&weights).unwrap()).unwrap();
    let t = Transform {
        min_size: 160,
        max_size: 240,
    };
    let mut reader = VideoReader::open(clip()).unwrap();
    let fps = reader.info().frame_rate.unwrap();
    // (0-based frame, [(track, clipped box)]).
    let expected: [FrameBoxes; 2] = [
        (
            1,
            vec![
                (1, [238.0, 199.9, 306.3, 335.6]),
                (2, [633.0, 217.0, 698.0, 347.0]),
            ],
        ),
        (
            3,
            vec![
                (2, [630.5, 216.0, 696.5, 347.0]),
                (9, [0.0, 300.0, 40.0, 450.0]),
            ],
        ),
    ];
    let mut checked = 0;
    while let Some(frame) = reader.next_frame().unwrap() {
        let Some((f, boxes)) = expected.iter().find(|(f, _)| *f == frame.index as u64) else {
            continue;
        };
        let (w, h) = (frame.image.width() as usize, frame.image.height() as usize);
        let px = frame.image.as_raw();
        let image = dtp::Tensor::from_fn(&[3, h, w], |i| {
            px[(i % (h * w)) * 3 + i / (h * w)] as f32 / 255.0
        });
        let b: Vec<f32> = boxes.iter().flat_map(|(_, b)| *b).collect();
        let b = dtp::Tensor::new(vec![boxes.len(), 4], b).unwrap();
        let got = model.on_boxes(gpu, &image, &b, &t).unwrap();
        for ((id, _), kps) in boxes.iter().zip(&got.keypoints) {
            let want = openpose_from_coco(kps, DEFAULT_MIN_SCORE).unwrap();
            let p = poses.get(*id, *f).unwrap();
            assert!((p.time - *f as f64 / fps).abs() < 1e-6, "time {}", p.time);
            for (a, b) in p.keypoints.iter().zip(&want) {
                assert!(
                    (a.x - b.x).abs() <= 0.01 && (a.y - b.y).abs() <= 0.01,
                    "track {id} frame {f}: {a:?} against {b:?}"
                );
                assert!((a.score - b.score).abs() <= 1e-3, "{a:?} against {b:?}");
                assert_eq!(a.found, b.score >= DEFAULT_MIN_SCORE);
            }
            // The neck halves the shoulders (OpenPose 2 and 5).
            let (n, r, l) = (p.keypoints[1], p.keypoints[2], p.keypoints[5]);
            assert!((n.x - (r.x + l.x) / 2.0).abs() <= 0.01, "{n:?} {r:?} {l:?}");
            assert!((n.score - r.score.min(l.score)).abs() <= 1e-4);
            checked += 1;
        }
    }
    assert_eq!(checked, 4);
    std::fs::remove_dir_all(&tmp).ok();
}

#[test]
fn bad_tracks_are_errors_naming_track_and_frame() {
    let Some(weights) = weights() else { return };
    let tmp = common::temp_dir("pose", "bad");
    let out = tmp.join("poses.csv");
    let cases = [
        // The clip has 40 frames: MOT frame 41 is 0-based frame 40.
        (
            "past",
            "41,7,10,10,50,100,1,-1,-1,-1\n",
            &["frame 40", "tracks 7", "past"][..],
        ),
        (
            "outside",
            "3,5,900,10,50,100,1,-1,-1,-1\n",
            &["track 5", "frame 2", "outside"][..],
        ),
        (
            "empty",
            "3,6,100,10,0,100,1,-1,-1,-1\n",
            &["track 6", "frame 2", "empty"][..],
        ),
    ];
    for (name, rows, says) in cases {
        let tracks = tmp.join(format!("{name}.txt"));
        std::fs::write(&tracks, rows).unwrap();
        let err = common::stderr_failed(&pose(&weights, &tracks, &out));
        for s in says {
            assert!(err.contains(s), "{name}: `{s}` not in {err}");
        }
        assert!(!out.exists(), "{name}: an output was written");
    }
    // A raw video has no frame count in its header: a frame past its end
    // is found missing at the end, and still named.
    let y4m = tmp.join("three.y4m");
    let mut bytes = b"YUV4MPEG2 W64 H48 F10:1 Ip A1:1 C420jpeg\n".to_vec();
    for i in 0..3u8 {
        bytes.extend_from_slice(b"FRAME\n");
        bytes.extend(std::iter::repeat_n(40 * i + 20, 64 * 48));
        bytes.extend(std::iter::repeat_n(128u8, 64 * 48 / 2));
    }
    std::fs::write(&y4m, bytes).unwrap();
    let tracks = tmp.join("late.txt");
    std::fs::write(&tracks, "5,4,10,10,20,30,1,-1,-1,-1\n").unwrap();
    let mut args = vec!["pose", "--video", y4m.to_str().unwrap(), "--tracks"];
    args.extend([
        tracks.to_str().unwrap(),
        "--weights",
        weights.to_str().unwrap(),
    ]);
    args.extend(["-o", out.to_str().unwrap()]);
    let err = common::stderr_failed(&common::dtp_output(&args));
    assert!(
        err.contains("frame 4") && err.contains("tracks 4") && err.contains("is not in"),
        "{err}"
    );
    assert!(!out.exists());
    std::fs::remove_dir_all(&tmp).ok();
}
