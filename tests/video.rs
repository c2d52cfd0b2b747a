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
            eprintln!("skipped: no ffmpeg command line to make test videos");
            false
        }
    }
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
    if !ffmpeg(&[
        "-f",
        "lavfi",
        "-i",
        "testsrc=size=64x48:rate=10",
        "-frames:v",
        "7",
        "-c:v",
        "mpeg4",
        v.to_str().unwrap(),
    ]) {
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
    if !ffmpeg(&[
        "-f",
        "lavfi",
        "-i",
        "testsrc=size=64x48:rate=10",
        "-frames:v",
        "5",
        "-c:v",
        "png",
        v.to_str().unwrap(),
    ]) {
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
