//! The main job's inputs and outputs through `pipeline::run` (and the `dtp`
//! binary for the command line): videos made here with the crate's own
//! encoder, folders of images, rendering to MP4 and back, and bad input —
//! no video stream, truncated and corrupt videos, tracks beyond the video,
//! boxes outside the image, short tracks, weights of another model. No DTP
//! weights are used (so no flow is computed and each test takes seconds);
//! the device side of DTP is tests/forecaster.rs.

mod common;

use std::path::{Path, PathBuf};

use common::gpu;
use dtp::data::video::{Decoded, VideoReader};
use dtp::data::video_writer::VideoWriter;
use dtp::models::weights::{save, SaveDtype};
use dtp::models::DtpModel;
use dtp::pipeline::run::{run, RunOptions, RunSummary};
use dtp::pipeline::source::OnCorrupt;
use dtp::{Error, Tensor};
use image::{Rgb, RgbImage};

/// Frame `i` of the synthetic clip: a gradient and a bright square moving right.
fn frame(i: usize, w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let inside = x >= 2 * i as u32 && x < 2 * i as u32 + 12 && (10..30).contains(&y);
        if inside {
            Rgb([250, 250, 250])
        } else {
            Rgb([(x * 2) as u8, (y * 3) as u8, 60])
        }
    })
}

fn write_clip(path: &Path, frames: usize, w: u32, h: u32, fps: u32, encoder: &str) {
    let mut v = VideoWriter::create_with(path, w, h, fps, encoder).unwrap();
    for i in 0..frames {
        v.write(&frame(i, w, h)).unwrap();
    }
    assert_eq!(v.finish().unwrap(), frames);
}

/// MOTChallenge lines for pedestrians `(id, first frame (1-based), frames, x, y)`,
/// each walking 2 px a frame, 10x30 boxes.
fn write_mot(path: &Path, peds: &[(i64, u64, u64, f32, f32)]) {
    let mut s = String::new();
    for &(id, first, n, x, y) in peds {
        for k in 0..n {
            let f = first + k;
            s += &format!("{f},{id},{},{y},10,30,1,-1,-1,-1\n", x + 2.0 * k as f32);
        }
    }
    std::fs::write(path, s).unwrap();
}

fn opts(video: &Path, tracks: &Path) -> RunOptions {
    RunOptions::new(video, tracks)
}

fn run_ok(o: &RunOptions) -> RunSummary {
    run(Some(gpu()), o, None).unwrap_or_else(|e| panic!("run failed: {e}"))
}

fn run_err(o: &RunOptions) -> Error {
    match run(Some(gpu()), o, None) {
        Err(e) => e,
        Ok(s) => panic!("expected an error, got {} steps", s.steps),
    }
}

#[test]
fn renders_an_mp4_that_decodes_back() {
    let dir = common::temp_dir("pipeline", "render");
    // A folder of odd-sized images: the yuv420p output is padded to even.
    let (w, h) = (81, 45);
    let clip = dir.join("frames");
    std::fs::create_dir_all(&clip).unwrap();
    for i in 0..12 {
        frame(i, w, h)
            .save(clip.join(format!("f{i:03}.png")))
            .unwrap();
    }
    let tracks = dir.join("t.txt");
    write_mot(&tracks, &[(1, 1, 12, 5.0, 8.0)]);
    let out = dir.join("out.mp4");
    let s = run_ok(&RunOptions {
        render: Some(out.clone()),
        fps: Some(15.0),
        ..opts(&clip, &tracks)
    });
    assert_eq!(s.steps, 12);
    assert_eq!(s.rendered, Some(12));
    // 10 boxes give the first forecast at the 10th step.
    assert_eq!(s.forecasts.len(), 3);
    let mut r = VideoReader::open(&out).unwrap();
    assert_eq!((r.info().width, r.info().height), (82, 46));
    assert_eq!(r.info().codec, "h264");
    assert_eq!(r.info().frame_rate, Some(15.0));
    let frames: Vec<_> = r.by_ref().collect::<Result<_, _>>().unwrap();
    assert_eq!(frames.len(), 12);
    // The last frame has the CV forecast (green) drawn to the right of the
    // box, where the clip itself has no green-dominant pixel.
    let last = &frames[11].image;
    let green = last
        .pixels()
        .filter(|p| p[1] > 150 && p[0] < 110 && p[2] < 110)
        .count();
    assert!(green > 5, "no CV forecast drawn ({green} green pixels)");
    let first_green = frames[0]
        .image
        .pixels()
        .filter(|p| p[1] > 150 && p[0] < 110 && p[2] < 110)
        .count();
    // Legend only in the first frame (no forecast yet).
    assert!(first_green < green, "{first_green} vs {green}");

    // The same run to PNGs.
    let pngs = dir.join("pngs");
    let s = run_ok(&RunOptions {
        render: Some(pngs.clone()),
        fps: Some(15.0),
        ..opts(&clip, &tracks)
    });
    assert_eq!(s.rendered, Some(12));
    let img = image::open(pngs.join("step_00011.png")).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (w, h));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn no_video_stream_and_non_videos_are_clear_errors() {
    let dir = common::temp_dir("pipeline", "nostream");
    let tracks = dir.join("t.txt");
    write_mot(&tracks, &[(1, 1, 3, 5.0, 8.0)]);
    // Audio only: a WAV file of silence.
    let wav = dir.join("audio.wav");
    let samples = 8000u32;
    let mut b = Vec::new();
    b.extend(b"RIFF");
    b.extend((36 + 2 * samples).to_le_bytes());
    b.extend(b"WAVEfmt ");
    b.extend(16u32.to_le_bytes());
    b.extend(1u16.to_le_bytes()); // PCM
    b.extend(1u16.to_le_bytes()); // mono
    b.extend(8000u32.to_le_bytes());
    b.extend(16000u32.to_le_bytes());
    b.extend(2u16.to_le_bytes());
    b.extend(16u16.to_le_bytes());
    b.extend(b"data");
    b.extend((2 * samples).to_le_bytes());
    b.extend(vec![0u8; 2 * samples as usize]);
    std::fs::write(&wav, b).unwrap();
    let e = run_err(&opts(&wav, &tracks)).to_string();
    assert!(
        e.contains("audio.wav") && e.contains("no video stream"),
        "{e}"
    );

    let text = dir.join("notes.txt");
    std::fs::write(&text, "not a video\n").unwrap();
    let e = run_err(&opts(&text, &tracks)).to_string();
    assert!(e.contains("notes.txt") && e.contains("cannot open"), "{e}");

    let e = run_err(&opts(&dir.join("missing.mp4"), &tracks)).to_string();
    assert!(e.contains("missing.mp4"), "{e}");

    // And through the binary: an exit status and the message, no panic.
    let out = common::dtp_command()
        .args(["forecast", "--video"])
        .arg(&wav)
        .arg("--tracks")
        .arg(&tracks)
        .arg("-o")
        .arg(dir.join("f.csv"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("no video stream"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!dir.join("f.csv").exists());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn truncated_videos() {
    let dir = common::temp_dir("pipeline", "trunc");
    let tracks = dir.join("t.txt");
    write_mot(&tracks, &[(1, 1, 20, 5.0, 8.0)]);
    // MP4 keeps its index at the end: half a file cannot be opened.
    let mp4 = dir.join("v.mp4");
    write_clip(&mp4, 20, 64, 48, 15, "libx264");
    let bytes = std::fs::read(&mp4).unwrap();
    let cut = dir.join("cut.mp4");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = run_err(&opts(&cut, &tracks)).to_string();
    assert!(e.contains("cut.mp4") && e.contains("cannot open"), "{e}");

    // AVI streams: the frames before the cut decode; the cut one is corrupt
    // (stop: an error naming it; skip: a warning), then a warning says the
    // video is shorter than its header.
    let avi = dir.join("v.avi");
    write_clip(&avi, 20, 64, 48, 15, "png");
    let bytes = std::fs::read(&avi).unwrap();
    let cut = dir.join("cut.avi");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = run_err(&opts(&cut, &tracks));
    let Error::Video {
        frame: Some(bad), ..
    } = e
    else {
        panic!("wrong error: {e}")
    };
    assert!(bad > 3 && bad < 19, "{e}");
    assert!(e.to_string().contains("cut.avi"), "{e}");
    let s = run_ok(&RunOptions {
        on_corrupt: OnCorrupt::Skip,
        ..opts(&cut, &tracks)
    });
    assert_eq!(s.steps, bad as u64 + 1);
    assert!(
        s.warnings
            .iter()
            .any(|w| w.contains("cut.avi") && w.contains("its header says 20")),
        "{:?}",
        s.warnings
    );
    // The track's boxes after the cut are reported as beyond the video.
    assert!(
        s.warnings.iter().any(|w| w.contains("ignored")),
        "{:?}",
        s.warnings
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// PNG frames in AVI: a damaged one cannot be concealed, the decoder must refuse it.
fn corrupt_png_avi(dir: &Path, frames: usize, bad: usize) -> PathBuf {
    let v = dir.join("png.avi");
    write_clip(&v, frames, 64, 48, 15, "png");
    let mut bytes = std::fs::read(&v).unwrap();
    let sig = b"\x89PNG\r\n\x1a\n";
    let starts: Vec<usize> = (0..bytes.len() - sig.len())
        .filter(|&i| &bytes[i..i + sig.len()] == sig)
        .collect();
    assert_eq!(starts.len(), frames, "expected one PNG per frame");
    for b in &mut bytes[starts[bad]..starts[bad] + 40] {
        *b = 0xEE;
    }
    std::fs::write(&v, &bytes).unwrap();
    v
}

#[test]
fn corrupt_frames_stop_or_are_skipped() {
    let dir = common::temp_dir("pipeline", "corrupt");
    let v = corrupt_png_avi(&dir, 12, 3);
    // Every index comes out once, in order; frame 3 is lost (and with frame
    // threads the one after it may be lost too); every decoded frame is the
    // one its index says (its square is at x = 2 * index).
    let mut r = VideoReader::open(&v).unwrap();
    let mut indices = Vec::new();
    let mut lost = Vec::new();
    while let Some(d) = r.next_decoded().unwrap() {
        match d {
            Decoded::Frame(f) => {
                let x = (0..64).find(|&x| f.image.get_pixel(x, 20)[2] > 200);
                assert_eq!(x, Some(2 * f.index as u32), "frame {} is another", f.index);
                indices.push(f.index);
            }
            Decoded::Corrupt { index, error } => {
                assert!(error.to_string().contains(&format!("(frame {index})")));
                indices.push(index);
                lost.push(index);
            }
        }
    }
    assert_eq!(indices, (0..12).collect::<Vec<_>>());
    assert!(lost.first() == Some(&3) && lost.len() <= 2, "lost {lost:?}");

    let tracks = dir.join("t.txt");
    write_mot(&tracks, &[(1, 1, 12, 5.0, 8.0)]);
    match run_err(&opts(&v, &tracks)) {
        e @ Error::Video { frame: Some(3), .. } => {
            assert!(e.to_string().contains("png.avi (frame 3)"), "{e}")
        }
        e => panic!("wrong error: {e}"),
    }
    let s = run_ok(&RunOptions {
        on_corrupt: OnCorrupt::Skip,
        ..opts(&v, &tracks)
    });
    // Every step happens; CV and CA go on through the lost frame.
    assert_eq!(s.steps, 12);
    assert_eq!(s.forecasts.len(), 3);
    assert!(
        s.warnings
            .iter()
            .any(|w| w.contains("(frame 3)") && w.contains("skipped")),
        "{:?}",
        s.warnings
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn folders_of_numbered_images() {
    let dir = common::temp_dir("pipeline", "folder");
    let imgs = dir.join("img1");
    std::fs::create_dir_all(&imgs).unwrap();
    for i in 0..12 {
        frame(i, 64, 48)
            .save(imgs.join(format!("{:06}.png", i + 1)))
            .unwrap();
    }
    std::fs::write(imgs.join("README.txt"), "not an image").unwrap();
    let tracks = dir.join("t.txt");
    write_mot(&tracks, &[(1, 1, 12, 5.0, 8.0)]);
    let e = run_err(&opts(&imgs, &tracks)).to_string();
    assert!(e.contains("--fps"), "{e}");
    let folder = RunOptions {
        fps: Some(30.0),
        ..opts(&imgs, &tracks)
    };
    let s = run_ok(&folder);
    // 30 fps: the even frames.
    assert_eq!(s.steps, 6);
    let s = run_ok(&RunOptions {
        fps: Some(15.0),
        ..opts(&imgs, &tracks)
    });
    assert_eq!(s.steps, 12);
    assert_eq!(s.forecasts.len(), 3);
    let cv: Vec<f32> = s.forecasts[0].cv.iter().map(|p| p.x).collect();
    // 2 px a frame at 64 px wide is 40 px a step at 1280.
    assert!((cv[1] - cv[0] - 40.0).abs() < 1e-3, "{cv:?}");
    // Slower than 2.5 fps: every step from the first frame to the last
    // exists (frames repeat), none silently missing.
    for (fps, steps) in [(2.0, 87), (1.0, 173)] {
        let s = run_ok(&RunOptions {
            fps: Some(fps),
            ..opts(&imgs, &tracks)
        });
        assert_eq!(s.steps, steps, "{fps} fps");
        let mut seen: Vec<u64> = s.forecasts.iter().map(|f| f.step).collect();
        seen.dedup();
        assert!(!seen.is_empty(), "{fps} fps: no forecasts");
        assert_eq!(
            seen,
            (seen[0]..=*seen.last().unwrap()).collect::<Vec<_>>(),
            "{fps} fps"
        );
    }

    // A missing number and an unreadable image are corrupt frames.
    std::fs::remove_file(imgs.join("000005.png")).unwrap();
    std::fs::write(imgs.join("000008.png"), "garbage").unwrap();
    let fifteen = RunOptions {
        fps: Some(15.0),
        ..opts(&imgs, &tracks)
    };
    let e = run_err(&fifteen).to_string();
    assert!(
        e.contains("(frame 4)") && e.contains("no image numbered 5"),
        "{e}"
    );
    let s = run_ok(&RunOptions {
        on_corrupt: OnCorrupt::Skip,
        ..fifteen
    });
    assert_eq!(s.steps, 12);
    let lost: Vec<&String> = s
        .warnings
        .iter()
        .filter(|w| w.contains("skipped"))
        .collect();
    assert_eq!(lost.len(), 2, "{lost:?}");
    assert!(lost[1].contains("(frame 7)") && lost[1].contains("000008.png"));

    // Another size mid-way is an error naming the file.
    frame(0, 32, 32).save(imgs.join("000005.png")).unwrap();
    let e = run_err(&RunOptions {
        on_corrupt: OnCorrupt::Skip,
        fps: Some(15.0),
        ..opts(&imgs, &tracks)
    })
    .to_string();
    assert!(e.contains("000005.png is 32x32"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn tracks_beyond_the_video_outside_the_image_and_short() {
    let dir = common::temp_dir("pipeline", "tracks");
    let clip = dir.join("clip.mp4");
    write_clip(&clip, 12, 64, 48, 15, "libx264");
    let tracks = dir.join("t.txt");
    write_mot(
        &tracks,
        &[
            // Runs past the video's 12 frames.
            (1, 1, 20, 5.0, 8.0),
            // Partly outside (left edge), then wholly outside (right).
            (2, 1, 12, -4.0, 10.0),
            (3, 1, 12, 70.0, 10.0),
            // 9 boxes: too short for the 10 past centroids.
            (4, 4, 9, 20.0, 12.0),
        ],
    );
    let s = run_ok(&opts(&clip, &tracks));
    assert_eq!(s.steps, 12);
    let ids = |step: u64| -> Vec<i64> {
        let mut v: Vec<i64> = s
            .forecasts
            .iter()
            .filter(|f| f.step == step)
            .map(|f| f.id)
            .collect();
        v.sort();
        v
    };
    // Clamped or outside, the boxes still give centroids for CV and CA;
    // none gets DTP without weights; the short track gets nothing.
    assert_eq!(ids(9), [1, 2, 3]);
    assert_eq!(ids(11), [1, 2, 3]);
    assert!(s.forecasts.iter().all(|f| f.dtp.is_none()));
    let joined = s.warnings.join("\n");
    assert!(
        joined.contains("frames 12..=19 (0-based)") && joined.contains("ends after 12 frames"),
        "{joined}"
    );
    assert!(
        joined
            .contains("12 boxes lie wholly outside the image (the first: pedestrian 3 at frame 0)"),
        "{joined}"
    );
    // --frames stops on purpose: no warning about the boxes after it.
    let s = run_ok(&RunOptions {
        max_frames: Some(6),
        ..opts(&clip, &tracks)
    });
    assert_eq!(s.steps, 6);
    assert!(
        !s.warnings.join("\n").contains("ignored"),
        "{:?}",
        s.warnings
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn weights_of_another_model_name_the_tensor() {
    let dir = common::temp_dir("pipeline", "weights");
    let t = Tensor::zeros(&[64, 6, 7, 7]);
    // A FlowNet2-CSS tensor name.
    let flownet = dir.join("flownet.safetensors");
    save(
        &flownet,
        &[("flownetc.conv1.0.weight".into(), &t)],
        SaveDtype::F32,
    )
    .unwrap();
    let e = DtpModel::load(&flownet).unwrap_err().to_string();
    assert!(
        e.contains("flownet.safetensors") && e.contains("conv1.weight"),
        "{e}"
    );
    // The right first tensor name with an odd channel count (3 is RGB).
    let odd = dir.join("odd.safetensors");
    save(
        &odd,
        &[("conv1.weight".into(), &Tensor::zeros(&[64, 5, 7, 7]))],
        SaveDtype::F32,
    )
    .unwrap();
    let e = DtpModel::load(&odd).unwrap_err().to_string();
    assert!(
        e.contains("tensor `conv1.weight`") && e.contains("[64, 5, 7, 7]"),
        "{e}"
    );
    // Not safetensors at all.
    let junk = dir.join("junk.safetensors");
    std::fs::write(&junk, "hello").unwrap();
    let e = DtpModel::load(&junk).unwrap_err().to_string();
    assert!(e.contains("junk.safetensors"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_writer_falls_back_to_mpeg4_and_checks_its_input() {
    let dir = common::temp_dir("pipeline", "writer");
    let v = dir.join("m.avi");
    write_clip(&v, 5, 33, 21, 15, "mpeg4");
    let mut r = VideoReader::open(&v).unwrap();
    assert_eq!(r.info().codec, "mpeg4");
    assert_eq!((r.info().width, r.info().height), (34, 22));
    assert_eq!(r.by_ref().count(), 5);

    let bad = dir.join("x.mp4");
    let e = VideoWriter::create_with(&bad, 8, 8, 15, "no-such-encoder")
        .err()
        .expect("an unknown encoder")
        .to_string();
    assert!(e.contains("x.mp4") && e.contains("no-such-encoder"), "{e}");
    let mut w = VideoWriter::create(&bad, 8, 8, 15).unwrap();
    w.write(&frame(0, 8, 8)).unwrap();
    let e = w.write(&frame(0, 9, 8)).unwrap_err().to_string();
    assert!(e.contains("(frame 1)") && e.contains("9x8"), "{e}");
    // Dropped unfinished: neither the file nor its temporary is left.
    drop(w);
    let left: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, [std::ffi::OsString::from("m.avi")]);
    std::fs::remove_dir_all(&dir).ok();
}

/// The case: bytes 61409..64409 of the demo clip overwritten (one
/// H.264 packet lost). `dtp forecast` stops naming the frame by default;
/// with `--on-corrupt skip` every later step shows its own frame, not the
/// next one (as when frames were counted rather than timed).
#[test]
fn a_lost_packet_shifts_no_later_frame_through_the_command_line() {
    let dir = common::temp_dir("pipeline_input", "lost-packet");
    let clip = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/demo/vtest_clip.mp4");
    let tracks = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/demo/tracks.txt");
    let mut bytes = std::fs::read(clip).unwrap();
    for (i, b) in bytes[61409..64409].iter_mut().enumerate() {
        *b = (i as u32).wrapping_mul(2654435761).to_le_bytes()[3];
    }
    let bad = dir.join("c.mp4");
    std::fs::write(&bad, &bytes).unwrap();
    let forecast = |video: &Path, render: &Path, extra: &[&str]| {
        let mut args = vec![
            "forecast".to_string(),
            "--video".into(),
            video.display().to_string(),
            "--tracks".into(),
            tracks.into(),
            "-o".into(),
            dir.join("f.csv").display().to_string(),
            "--render".into(),
            render.display().to_string(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        common::dtp_output(&args)
    };
    let out = forecast(&bad, &dir.join("stop"), &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("c.mp4 (frame 4)"), "{err}");

    let intact = dir.join("intact");
    let skipped = dir.join("skip");
    let out = forecast(Path::new(clip), &intact, &[]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = forecast(&bad, &skipped, &["--on-corrupt", "skip"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("frame 4"), "{err}");
    let step = |d: &Path, s: usize| image::open(d.join(format!("step_{s:05}.png"))).unwrap();
    let diff = |a: &image::DynamicImage, b: &image::DynamicImage| {
        let (a, b) = (a.to_rgb8(), b.to_rgb8());
        let sum: u64 = a
            .iter()
            .zip(b.iter())
            .map(|(x, y)| x.abs_diff(*y) as u64)
            .sum();
        sum as f64 / a.len() as f64
    };
    // 40 frames at 10 fps: steps 0..=58 in both runs.
    let count = |d: &Path| std::fs::read_dir(d).unwrap().count();
    assert_eq!(count(&skipped), count(&intact));
    // The frames after the lost packet decode with artifacts (their
    // reference is gone), so no step equals the intact one; but each is
    // nearest its own step of the intact run, not a later one, as it was
    // when a count of decoded frames gave frame k+1 to step k.
    for s in [30, 40, 48, 56] {
        let got = step(&skipped, s);
        let same = diff(&got, &step(&intact, s));
        for t in s - 2..=s + 2 {
            let other = diff(&got, &step(&intact, t));
            assert!(
                same <= other,
                "step {s}: {same:.2} from its own frame, {other:.2} from step {t}'s"
            );
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
