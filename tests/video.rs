//! The FFmpeg video reader: frames, indices and timestamps of small videos
//! made with the `ffmpeg` command line (skipped when it is not installed),
//! the errors for missing, non-video and corrupt files, and, when
//! `tools/opencv_reference.py` has run, the same pixels as `ffmpeg -i V %06d.png`.

mod common;

use std::path::Path;
use std::process::Command;

use dtp::data::video::VideoReader;
use dtp::Error;

/// Run the ffmpeg CLI; false (with a note) when it is not installed.
fn ffmpeg(args: &[&str]) -> bool {
    match Command::new("ffmpeg")
        .args(["-v", "error", "-y"])
        .args(args)
        .status()
    {
        Ok(s) => {
            assert!(s.success(), "ffmpeg {args:?} failed");
            true
        }
        Err(_) => {
            common::skip("no ffmpeg command line to make test videos");
            false
        }
    }
}

/// `frames` frames of FFmpeg's moving test pattern, 64x48 at 10 fps, in
/// `codec`; false when there is no ffmpeg command line.
fn testsrc_video(path: &Path, frames: u32, codec: &str) -> bool {
    ffmpeg(&[
        "-f",
        "lavfi",
        "-i",
        "testsrc=size=64x48:rate=10",
        "-frames:v",
        &frames.to_string(),
        "-c:v",
        codec,
        path.to_str().unwrap(),
    ])
}

#[test]
fn missing_and_non_video_files_are_clear_errors() {
    let dir = common::temp_dir("video", "bad");
    let missing = dir.join("nope.avi");
    match VideoReader::open(&missing) {
        Err(Error::Io { path, .. }) => assert_eq!(path, missing),
        Err(e) => panic!("wrong error for a missing file: {e}"),
        Ok(_) => panic!("opened a missing file"),
    }
    let junk = dir.join("junk.avi");
    std::fs::write(&junk, vec![0x5Au8; 4096]).unwrap();
    let e = VideoReader::open(&junk)
        .err()
        .expect("opened junk as a video")
        .to_string();
    assert!(e.contains("junk.avi"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn decodes_frames_with_indices_and_timestamps() {
    let dir = common::temp_dir("video", "ok");
    let v = dir.join("t.avi");
    if !testsrc_video(&v, 7, "mpeg4") {
        return;
    }
    let mut r = VideoReader::open(&v).unwrap();
    assert_eq!((r.info().width, r.info().height), (64, 48));
    assert_eq!(r.info().frame_rate, Some(10.0));
    let frames: Vec<_> = r.by_ref().collect::<Result<_, _>>().unwrap();
    assert_eq!(frames.len(), 7);
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.index, i);
        assert_eq!(f.image.dimensions(), (64, 48));
        let t = f.timestamp.expect("AVI frames have timestamps");
        assert!((t - i as f64 * 0.1).abs() < 1e-6, "frame {i} at {t}");
    }
    // testsrc moves: consecutive frames differ.
    assert_ne!(frames[0].image, frames[1].image);
    assert!(r.next_frame().unwrap().is_none(), "frames after the end");

    // Audio only: no video stream.
    let a = dir.join("a.wav");
    assert!(ffmpeg(&[
        "-f",
        "lavfi",
        "-i",
        "sine=duration=0.2",
        a.to_str().unwrap()
    ]));
    let e = VideoReader::open(&a)
        .err()
        .expect("opened audio as video")
        .to_string();
    assert!(e.contains("no video stream"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Byte offsets of each PNG image inside a file.
fn png_starts(bytes: &[u8]) -> Vec<usize> {
    let sig = b"\x89PNG\r\n\x1a\n";
    (0..bytes.len().saturating_sub(sig.len()))
        .filter(|&i| &bytes[i..i + sig.len()] == sig)
        .collect()
}

#[test]
fn a_corrupt_packet_is_an_error_naming_its_frame() {
    let dir = common::temp_dir("video", "corrupt");
    let v = dir.join("png.avi");
    // PNG frames: a damaged one cannot be concealed, the decoder must refuse it.
    if !testsrc_video(&v, 5, "png") {
        return;
    }
    let mut bytes = std::fs::read(&v).unwrap();
    let starts = png_starts(&bytes);
    assert_eq!(starts.len(), 5, "expected one PNG per frame");
    // Overwrite the signature and header of the third frame.
    for b in &mut bytes[starts[2]..starts[2] + 40] {
        *b = 0xEE;
    }
    std::fs::write(&v, &bytes).unwrap();
    let mut r = VideoReader::open(&v).unwrap();
    let mut got = 0;
    let err = loop {
        match r.next_frame() {
            Ok(Some(_)) => got += 1,
            Ok(None) => panic!("decoded {got} frames of a corrupt video without an error"),
            Err(e) => break e,
        }
    };
    assert_eq!(got, 2, "frames before the damaged one");
    match &err {
        Error::Video { path, frame, .. } => {
            assert_eq!(path, &v);
            assert_eq!(*frame, Some(2), "{err}");
        }
        e => panic!("wrong error: {e}"),
    }
    assert!(err.to_string().contains("frame 2"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn same_pixels_as_the_ffmpeg_command_line() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let frames = root.join("tools/out/opencv/frames");
    let video = Path::new("/usr/share/doc/opencv-doc/examples/data/vtest.avi");
    if !video.exists() || !frames.join("000003.png").exists() {
        common::missing_fixture(
            "needs vtest.avi (opencv-doc) and tools/opencv_reference.py's frames",
        );
        return;
    }
    let mut r = VideoReader::open(video).unwrap();
    assert_eq!((r.info().width, r.info().height), (768, 576));
    for i in 1..=3 {
        let f = r.next_frame().unwrap().unwrap();
        let png = image::open(frames.join(format!("{i:06}.png")))
            .unwrap()
            .to_rgb8();
        let diff = f
            .image
            .as_raw()
            .iter()
            .zip(png.as_raw())
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(diff, 0, "frame {i}: {diff} values differ from ffmpeg's PNG");
    }
}

/// (pts, byte position of the data, size) of each video packet, from ffprobe.
fn packets(v: &Path) -> Vec<(i64, usize, usize)> {
    let out = Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v", "-show_packets"])
        .args(["-show_entries", "packet=pts,pos,size", "-of", "csv=p=0"])
        .arg(v)
        .output()
        .expect("ffprobe comes with ffmpeg");
    assert!(out.status.success(), "ffprobe {v:?} failed");
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let n = |i: usize| f[i].trim().parse::<i64>().unwrap();
            // ffprobe writes the fields in its own order: pts, size, pos.
            (n(0), n(2) as usize, n(1) as usize)
        })
        .collect()
}

/// A copy of `src` whose frames `lost` (0-based, presentation order) have
/// their packet data overwritten: the container keeps their timestamps, the
/// decoder drops them (with or without an error), as with bytes lost on disk.
fn lose_frames(src: &Path, dst: &Path, lost: &[usize]) {
    let mut pk = packets(src);
    pk.sort_by_key(|p| p.0);
    let mut bytes = std::fs::read(src).unwrap();
    for &i in lost {
        let (_, pos, size) = pk[i];
        bytes[pos..pos + size].fill(0xFF);
    }
    std::fs::write(dst, bytes).unwrap();
}

/// Every frame of `v` as (index, image, or None when lost).
fn decode_all(v: &Path) -> Vec<(usize, Option<image::RgbImage>)> {
    use dtp::data::video::Decoded;
    let mut r = VideoReader::open(v).unwrap();
    let mut out = Vec::new();
    while let Some(d) = r.next_decoded().unwrap() {
        out.push(match d {
            Decoded::Frame(f) => (f.index, Some(f.image)),
            Decoded::Corrupt { index, .. } => (index, None),
        });
    }
    out
}

#[test]
fn lost_frames_keep_every_later_frame_in_place() {
    let dir = common::temp_dir("video", "lost");
    let src = "testsrc=size=64x48:rate=10";
    // Intra-only MP4 (H.264) and AVI (MPEG-4): a lost packet loses only its
    // frame; and H.264 with B-frames (decode order != presentation order),
    // whose non-reference B-frames can be lost alone.
    let clips = [
        (
            "intra.mp4",
            vec!["-c:v", "libx264", "-g", "1"],
            vec![vec![0], vec![9], vec![19], vec![0, 1, 7, 18, 19]],
        ),
        (
            "intra.avi",
            vec!["-c:v", "mpeg4", "-g", "1"],
            vec![vec![0], vec![9], vec![19], vec![0, 1, 7, 18, 19]],
        ),
        (
            "bframes.mp4",
            vec![
                "-c:v",
                "libx264",
                "-bf",
                "2",
                "-x264-params",
                "b-pyramid=none",
                "-g",
                "20",
            ],
            vec![vec![2], vec![2, 11]],
        ),
    ];
    for (name, codec, cases) in clips {
        let v = dir.join(name);
        let mut args = vec!["-f", "lavfi", "-i", src, "-frames:v", "20"];
        args.extend(codec);
        args.push(v.to_str().unwrap());
        if !ffmpeg(&args) {
            return;
        }
        let reference = decode_all(&v);
        assert_eq!(reference.len(), 20, "{name}");
        for lost in cases {
            let bad = dir.join(format!("lost_{name}"));
            lose_frames(&v, &bad, &lost);
            let got = decode_all(&bad);
            let indices: Vec<usize> = got.iter().map(|g| g.0).collect();
            assert_eq!(
                indices,
                (0..20).collect::<Vec<_>>(),
                "{name} losing {lost:?}"
            );
            for (i, image) in got {
                match image {
                    None => assert!(
                        lost.contains(&i),
                        "{name} losing {lost:?}: frame {i} lost too"
                    ),
                    Some(img) => {
                        assert!(
                            !lost.contains(&i),
                            "{name} losing {lost:?}: frame {i} came out"
                        );
                        assert!(
                            img == *reference[i].1.as_ref().unwrap(),
                            "{name} losing {lost:?}: frame {i} has another frame's pixels"
                        );
                    }
                }
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_variable_frame_rate_holds_the_frame_until_the_next_timestamp() {
    let dir = common::temp_dir("video", "vfr");
    for name in ["vfr.mp4", "vfr.avi"] {
        let v = dir.join(name);
        let codec = if name.ends_with("mp4") {
            "libx264"
        } else {
            "mpeg4"
        };
        // 30 fps with source frames 5, 6 and 7 left out: timestamps jump
        // from 4/30 s to 8/30 s, and no packet exists in between.
        if !ffmpeg(&[
            "-f",
            "lavfi",
            "-i",
            "testsrc=size=64x48:rate=30",
            "-vf",
            "select='not(between(n\\,5\\,7))'",
            "-fps_mode",
            "passthrough",
            "-frames:v",
            "17",
            "-c:v",
            codec,
            v.to_str().unwrap(),
        ]) {
            return;
        }
        let mut r = VideoReader::open(&v).unwrap();
        assert_eq!(r.info().frame_rate, Some(30.0), "{name}");
        let frames: Vec<_> = r.by_ref().collect::<Result<_, _>>().unwrap();
        let indices: Vec<usize> = frames.iter().map(|f| f.index).collect();
        assert_eq!(indices, (0..20).collect::<Vec<_>>(), "{name}");
        for i in 5..=7 {
            assert!(
                frames[i].image == frames[4].image,
                "{name}: frame {i} holds frame 4"
            );
        }
        assert!(frames[8].image != frames[4].image, "{name}");
        let t = frames[8].timestamp.unwrap();
        assert!((t - 8.0 / 30.0).abs() < 1e-3, "{name}: frame 8 at {t}");
        assert_eq!(r.held_frames(), [5, 6, 7], "{name}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_image_is_not_a_video() {
    let dir = common::temp_dir("video", "png");
    let png = dir.join("one.png");
    image::RgbImage::new(8, 6).save(&png).unwrap();
    let e = VideoReader::open(&png)
        .err()
        .expect("opened a PNG as a video")
        .to_string();
    assert!(e.contains("one.png") && e.contains("folder"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
