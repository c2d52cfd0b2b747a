//! `dtp annotate` end to end on tiny synthetic videos (raw YUV4MPEG files
//! written here, so no encoder is needed) with the `file:` detector: sharded
//! runs merged give the one-machine directory byte for byte, a batch killed
//! mid-video and rerun gives the uninterrupted outputs, an unreadable video
//! is reported while the rest are annotated, a malformed det.txt line is
//! named; and the built-in HOG detector on a small crop of the demo clip
//! tracks exactly what its `dtp detect` detections replayed from a file do.

mod common;

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use dtp::data::timebase::TimeBase;

const W: u32 = 128;
const H: u32 = 72;

/// A YUV4MPEG2 file (8-bit 4:2:0) from luma planes; chroma is flat.
fn y4m_bytes(w: u32, h: u32, fps: u32, luma: &[Vec<u8>]) -> Vec<u8> {
    let mut v = format!("YUV4MPEG2 W{w} H{h} F{fps}:1 Ip A1:1 C420jpeg\n").into_bytes();
    let chroma = vec![128u8; (w as usize / 2) * (h as usize / 2) * 2];
    for y in luma {
        v.extend_from_slice(b"FRAME\n");
        v.extend_from_slice(y);
        v.extend_from_slice(&chroma);
    }
    v
}

/// A synthetic video: a moving gradient, so frames differ.
fn synthetic_video(fps: u32, frames: usize) -> Vec<u8> {
    let luma: Vec<Vec<u8>> = (0..frames)
        .map(|f| {
            (0..W * H)
                .map(|i| ((i % W + i / W + f as u32) % 256) as u8)
                .collect()
        })
        .collect();
    y4m_bytes(W, H, fps, &luma)
}

/// Small deterministic jitter in -0.3..0.3 px.
fn jitter(a: u64, b: u64, c: u64) -> f32 {
    let h = (a * 0x9E37_79B9 + b * 0x85EB_CA6B + c * 0xC2B2_AE35) % 1000;
    (h as f32 / 1000.0 - 0.5) * 0.6
}

/// Detections of scene `k` over `frames` frames (1-based), MOTChallenge text:
/// two pedestrians through the whole video (kept), one for 15 frames (too
/// short, dropped) and one 4 px high (40 px at 720, dropped). Pedestrian 1
/// is missed every 7th frame.
fn scene_detections(k: u64, frames: u32) -> String {
    let mut s = String::new();
    for f in 1..=frames {
        let t = f as f32 / frames as f32;
        let mut boxes = Vec::new();
        if f % 7 != 0 {
            boxes.push((1, 10.0 + 50.0 * t, 40.0, 6.0, 16.0));
        }
        if (5..=frames - 3).contains(&f) {
            boxes.push((2, 110.0 - 60.0 * t, 5.0, 6.0, 14.0));
        }
        if (10..25).contains(&f) {
            boxes.push((3, 80.0, 45.0 + 0.1 * f as f32, 6.0, 15.0));
        }
        boxes.push((4, 60.0 + 10.0 * t, 25.0, 2.0, 4.0));
        for (id, x, y, w, h) in boxes {
            let x = x + jitter(k, f as u64, id);
            let y = y + jitter(k + 7, f as u64, id);
            s.push_str(&format!("{f},-1,{x:.2},{y:.2},{w},{h},0.9,-1,-1,-1\n"));
        }
    }
    s
}

/// (stem, fps, frames) of the test videos.
const VIDEOS: [(&str, u32, u32); 5] = [
    ("a", 30, 80),
    ("b", 15, 45),
    ("c", 25, 90),
    ("d", 30, 100),
    ("e", 30, 60),
];

/// Videos and detections in `dir/videos` and `dir/dets`, and the list.
fn make_inputs(dir: &Path) -> PathBuf {
    let (vids, dets) = (dir.join("videos"), dir.join("dets"));
    std::fs::create_dir_all(&vids).unwrap();
    std::fs::create_dir_all(&dets).unwrap();
    let mut list = String::from("# test videos\n");
    for (k, (stem, fps, frames)) in VIDEOS.iter().enumerate() {
        std::fs::write(
            vids.join(format!("{stem}.y4m")),
            synthetic_video(*fps, *frames as usize),
        )
        .unwrap();
        std::fs::write(
            dets.join(format!("{stem}.txt")),
            scene_detections(k as u64, *frames),
        )
        .unwrap();
        list.push_str(&format!("videos/{stem}.y4m\n"));
    }
    let path = dir.join("list.txt");
    std::fs::write(&path, list).unwrap();
    path
}

/// Every file of a directory (not starting with '.', so temporaries are
/// left out) with its bytes.
fn tree(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), p))
        .filter(|(n, _)| !n.starts_with('.'))
        .map(|(n, p)| (n, std::fs::read(p).unwrap()))
        .collect()
}

fn assert_same_tree(a: &Path, b: &Path) {
    let (ta, tb) = (tree(a), tree(b));
    assert_eq!(
        ta.keys().collect::<Vec<_>>(),
        tb.keys().collect::<Vec<_>>(),
        "{} and {} hold different files",
        a.display(),
        b.display()
    );
    for (name, bytes) in &ta {
        assert!(
            bytes == &tb[name],
            "{name} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap()
}

fn batch(dir: &Path, list: &Path, out: &str, extra: &[&str]) -> Output {
    let dets = format!("file:{}", dir.join("dets").display());
    let out = dir.join(out);
    let mut args = vec![
        "annotate",
        "--videos",
        list.to_str().unwrap(),
        "--out-dir",
        out.to_str().unwrap(),
        "--detector",
        &dets,
    ];
    args.extend_from_slice(extra);
    common::dtp_output(&args)
}

#[test]
fn two_shards_merged_match_one_machine() {
    let dir = common::temp_dir("annotate", "shards");
    let list = make_inputs(&dir);
    let err = common::stderr_ok(&batch(&dir, &list, "one", &[]));
    assert!(err.contains("5 videos"), "{err}");
    let s = summary(&dir.join("one"));
    assert_eq!(s["done"], 5);
    assert!(s["failed"].as_array().unwrap().is_empty());
    // Per video: the two long pedestrians kept, the short and the small one not.
    for (stem, fps, frames) in VIDEOS {
        let v: serde_json::Value = serde_json::from_slice(
            &std::fs::read(dir.join(format!("one/{stem}.summary.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(v["frames"], frames, "{stem}");
        assert_eq!(v["tracks_kept"], 2, "{stem}: {v}");
        assert!(v["tracks"].as_u64().unwrap() >= 3, "{stem}: {v}");
        assert!(v["samples"].as_u64().unwrap() > 0, "{stem}: {v}");
        // Tracked on the frames of the 15 fps time base only: a 30 fps
        // video's even (0-based) frames, i.e. odd MOT frames.
        let tb = TimeBase::new(fps as f64).unwrap();
        let kept = |f: u32| !tb.steps_of_frame(f as u64 - 1).is_empty();
        assert_eq!(
            v["tracked_frames"],
            (1..=frames).filter(|&f| kept(f)).count()
        );
        let tracks = std::fs::read_to_string(dir.join(format!("one/{stem}.txt"))).unwrap();
        let frames: Vec<u32> = tracks
            .lines()
            .map(|l| l.split(',').next().unwrap().parse().unwrap())
            .collect();
        assert!(frames.iter().all(|&f| kept(f)), "{stem}");
        if fps == 30 {
            assert!(frames.iter().all(|f| f % 2 == 1), "{stem}");
        }
    }
    let csv = std::fs::read_to_string(dir.join("one/samples.csv")).unwrap();
    assert_eq!(
        csv.lines().count() as u64,
        1 + s["samples"].as_u64().unwrap()
    );

    let e0 = common::stderr_ok(&batch(&dir, &list, "s0", &["--shard", "0/2"]));
    let e1 = common::stderr_ok(&batch(&dir, &list, "s1", &["--shard", "1/2"]));
    assert!(
        e0.contains("3 videos") && e1.contains("2 videos"),
        "{e0}\n{e1}"
    );
    // Round-robin: shard 1 holds the 2nd and 4th videos only.
    assert!(dir.join("s1/b.txt").is_file() && !dir.join("s1/a.txt").exists());
    assert!(!dir.join("s0/summary.json").exists());
    let (s0, s1, merged) = (dir.join("s0"), dir.join("s1"), dir.join("merged"));
    common::dtp_ok(&[
        "annotate",
        "merge",
        "--videos",
        list.to_str().unwrap(),
        "--out-dir",
        s0.to_str().unwrap(),
        "--out-dir",
        s1.to_str().unwrap(),
        "-o",
        merged.to_str().unwrap(),
    ]);
    assert_same_tree(&dir.join("one"), &merged);

    // Merging one shard alone names what is missing.
    let out = common::dtp_output(&[
        "annotate",
        "merge",
        "--videos",
        list.to_str().unwrap(),
        "--out-dir",
        s0.to_str().unwrap(),
        "-o",
        dir.join("partial").to_str().unwrap(),
    ]);
    let err = common::stderr_failed(&out);
    assert!(err.contains("2 of 5 videos not annotated yet"), "{err}");

    // The single-video form writes the same tracks and samples.
    let t = dir.join("single.txt");
    let samples = dir.join("single.csv");
    common::dtp_ok(&[
        "annotate",
        "--video",
        dir.join("videos/d.y4m").to_str().unwrap(),
        "--detector",
        &format!("file:{}", dir.join("dets/d.txt").display()),
        "-o",
        t.to_str().unwrap(),
        "--samples",
        samples.to_str().unwrap(),
    ]);
    assert_eq!(
        std::fs::read(&t).unwrap(),
        std::fs::read(dir.join("one/d.txt")).unwrap()
    );
    assert_eq!(
        std::fs::read(&samples).unwrap(),
        std::fs::read(dir.join("one/d.samples.csv")).unwrap()
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn killed_mid_video_and_rerun_gives_the_uninterrupted_outputs() {
    let dir = common::temp_dir("annotate", "resume");
    let list = make_inputs(&dir);
    // The second video becomes a named pipe the test feeds by hand, so the
    // kill lands while the batch is inside it, whatever the machine's speed.
    let second = dir.join("videos/b.y4m");
    let bytes = std::fs::read(&second).unwrap();
    std::fs::remove_file(&second).unwrap();
    let made = Command::new("mkfifo")
        .arg(&second)
        .status()
        .expect("mkfifo");
    assert!(made.success());
    let out = dir.join("run");
    let dets = format!("file:{}", dir.join("dets").display());
    let mut child = common::dtp_command()
        .args(["annotate", "--videos", list.to_str().unwrap()])
        .args(["--out-dir", out.to_str().unwrap(), "--detector", &dets])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !out.join("a.summary.json").exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "first video never finished"
        );
        assert!(child.try_wait().unwrap().is_none(), "the batch ended early");
        std::thread::sleep(Duration::from_millis(5));
    }
    {
        // Opening blocks until the batch opens the pipe; then half the video.
        let mut pipe = std::fs::OpenOptions::new()
            .write(true)
            .open(&second)
            .unwrap();
        pipe.write_all(&bytes[..bytes.len() / 2]).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        assert!(
            child.try_wait().unwrap().is_none(),
            "the batch left the video early"
        );
        child.kill().unwrap();
        child.wait().unwrap();
    }
    assert!(!out.join("b.summary.json").exists() && !out.join("c.txt").exists());
    // Leftovers of an unlucky moment: a temporary and tracks without a summary.
    std::fs::write(out.join(".b.txt.tmp99-0"), "junk").unwrap();
    std::fs::write(out.join("b.txt"), "junk").unwrap();
    std::fs::remove_file(&second).unwrap();
    std::fs::write(&second, &bytes).unwrap();
    let a_before = std::fs::metadata(out.join("a.summary.json"))
        .unwrap()
        .modified()
        .unwrap();

    let err = common::stderr_ok(&batch(&dir, &list, "run", &[]));
    assert!(err.contains("1 already done, 4 to do"), "{err}");
    let a_after = std::fs::metadata(out.join("a.summary.json"))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(a_before, a_after, "a finished video was redone");
    common::stderr_ok(&batch(&dir, &list, "reference", &[]));
    assert_same_tree(&dir.join("reference"), &out);
    // A third run finds everything done.
    let err = common::stderr_ok(&batch(&dir, &list, "run", &[]));
    assert!(err.contains("5 already done, 0 to do"), "{err}");
    assert_same_tree(&dir.join("reference"), &out);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_unreadable_video_is_reported_and_the_batch_goes_on() {
    let dir = common::temp_dir("annotate", "unreadable");
    let list = make_inputs(&dir);
    std::fs::write(dir.join("videos/junk.y4m"), vec![0x5Au8; 5000]).unwrap();
    std::fs::write(dir.join("dets/junk.txt"), "").unwrap();
    std::fs::write(dir.join("dets/gone.txt"), "").unwrap();
    let text = std::fs::read_to_string(&list).unwrap();
    let text = text.replace(
        "videos/b.y4m\n",
        "videos/b.y4m\nvideos/junk.y4m\nvideos/gone.mp4\n",
    );
    std::fs::write(&list, text).unwrap();
    let out = batch(&dir, &list, "out", &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("junk.y4m") && err.contains("gone.mp4"),
        "{err}"
    );
    assert!(err.contains("2 video(s) failed"), "{err}");
    let s = summary(&dir.join("out"));
    assert_eq!(
        (s["videos"].as_u64(), s["done"].as_u64()),
        (Some(7), Some(5))
    );
    let failed = s["failed"].as_array().unwrap();
    assert_eq!(failed.len(), 2);
    assert_eq!(failed[0]["video"], "videos/junk.y4m");
    assert!(
        failed[1]["error"].as_str().unwrap().contains("gone.mp4"),
        "{s}"
    );
    for stem in ["a", "b", "c", "d", "e"] {
        assert!(
            dir.join(format!("out/{stem}.summary.json")).is_file(),
            "{stem}"
        );
    }
    assert!(dir.join("out/junk.failed.json").is_file());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_malformed_det_line_names_file_and_line() {
    let dir = common::temp_dir("annotate", "malformed");
    let video = dir.join("v.y4m");
    std::fs::write(&video, synthetic_video(30, 4)).unwrap();
    let det = dir.join("det.txt");
    std::fs::write(
        &det,
        "1,-1,1,2,3,4,0.9,-1,-1,-1\n\n3,-1,1,2,x,4,0.9,-1,-1,-1\n",
    )
    .unwrap();
    let out = common::dtp_output(&[
        "annotate",
        "--video",
        video.to_str().unwrap(),
        "--detector",
        &format!("file:{}", det.display()),
        "-o",
        dir.join("t.txt").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains(&format!("{}:3:", det.display())) && err.contains("field 5"),
        "{err}"
    );
    assert!(!dir.join("t.txt").exists());
    // YOLOv3 weights that are not there are named.
    let out = common::dtp_output(&[
        "annotate",
        "--video",
        video.to_str().unwrap(),
        "--detector",
        "yolov3:w.safetensors",
        "-o",
        dir.join("t.txt").to_str().unwrap(),
    ]);
    let err = common::stderr_failed(&out);
    assert!(err.contains("w.safetensors"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn builtin_detector_tracks_what_its_detections_replayed_do() {
    // Six frames of the demo clip (768x576, 10 fps), cropped to 256x256
    // around pedestrians, as a raw video.
    let dir = common::temp_dir("annotate", "hog");
    let clip = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo/vtest_clip.mp4");
    let mut reader = dtp::data::video::VideoReader::open(&clip).unwrap();
    let (cw, ch, x0, y0) = (256u32, 256u32, 180u32, 120u32);
    let mut luma = Vec::new();
    for _ in 0..6 {
        let f = reader.next_frame().unwrap().unwrap().image;
        let mut y = Vec::with_capacity((cw * ch) as usize);
        for r in 0..ch {
            for c in 0..cw {
                let p = f.get_pixel(x0 + c, y0 + r).0;
                y.push((0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32) as u8);
            }
        }
        luma.push(y);
    }
    let video = dir.join("crop.y4m");
    std::fs::write(&video, y4m_bytes(cw, ch, 10, &luma)).unwrap();
    let det = dir.join("det.txt");
    common::dtp_ok(&[
        "detect",
        "--video",
        video.to_str().unwrap(),
        "--backend",
        "cpu",
        "-o",
        det.to_str().unwrap(),
    ]);
    let dets = std::fs::read_to_string(&det).unwrap();
    assert!(
        dets.lines().count() >= 3,
        "too few HOG detections to test with:\n{dets}"
    );
    let run = |detector: &str, out: &Path| {
        common::dtp_ok(&[
            "annotate",
            "--video",
            video.to_str().unwrap(),
            "--detector",
            detector,
            "--backend",
            "cpu",
            "--min-steps",
            "1",
            "-o",
            out.to_str().unwrap(),
        ])
    };
    let (a, b) = (dir.join("builtin.txt"), dir.join("file.txt"));
    run("builtin", &a);
    run(&format!("file:{}", det.display()), &b);
    let tracks = std::fs::read_to_string(&a).unwrap();
    assert!(!tracks.is_empty(), "no tracks from {dets}");
    assert_eq!(tracks, std::fs::read_to_string(&b).unwrap());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn skipping_frames_keeps_the_reader_in_step() {
    use dtp::data::video::VideoReader;
    let dir = common::temp_dir("annotate", "skip");
    let video = dir.join("v.y4m");
    std::fs::write(&video, synthetic_video(30, 7)).unwrap();
    let all: Vec<_> = VideoReader::open(&video)
        .unwrap()
        .map(|f| f.unwrap().image)
        .collect();
    assert_eq!(all.len(), 7);
    let mut r = VideoReader::open(&video).unwrap();
    for (i, image) in all.iter().enumerate() {
        assert_eq!(r.position(), i);
        if i % 3 == 1 {
            assert!(r.skip_frame().unwrap());
        } else {
            let f = r.next_frame().unwrap().unwrap();
            assert_eq!(f.index, i);
            assert!(&f.image == image, "frame {i} differs after skips");
        }
    }
    assert!(!r.skip_frame().unwrap() && r.next_frame().unwrap().is_none());
    std::fs::remove_dir_all(&dir).ok();
}

/// The batch ETA after the first of several videos: the finished video is
/// counted once (it was counted twice, which gave ETA 0:00:00 for two).
#[test]
fn batch_eta_is_not_zero_after_the_first_video() {
    use dtp::annotate::batch::BatchProgress;
    let mut p = BatchProgress::new(2);
    p.start("a");
    p.frame(50, Some(100));
    assert_eq!(p.fraction(), 0.25);
    p.frame(100, Some(100));
    p.finish_video();
    assert_eq!(p.fraction(), 0.5);
    // 10 s for one video of two: 10 s to go.
    assert_eq!(p.eta(10.0), Some(10.0));
    assert!(p.status(10.0).contains("ETA 0:00:10"), "{}", p.status(10.0));
    p.start("b");
    assert_eq!(p.eta(10.0), Some(10.0));
    p.frame(30, Some(100));
    assert!((p.fraction() - 0.65).abs() < 1e-12);
    assert_eq!(p.frames, 130);
    let mut three = BatchProgress::new(3);
    three.start("a");
    three.frame(10, None);
    assert_eq!(three.eta(5.0), None);
    three.finish_video();
    assert_eq!(three.eta(5.0), Some(10.0));
}
