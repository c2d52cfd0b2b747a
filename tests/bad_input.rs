//! Bad input that must be refused with a message that says what is wrong:
//! numeric options out of their range (through the CLI), and messages that
//! used to mislead.

mod common;

use common::dtp_output;

#[test]
fn numeric_options_out_of_range_are_refused_with_the_range() {
    // A command with its required arguments, none of them read: each case
    // fails in clap, before any work.
    const TRACK: &[&str] = &["track", "--detections", "d.txt", "-o", "t.txt"];
    const FORECAST: &[&str] = &[
        "forecast", "--video", "v.mp4", "--tracks", "t.txt", "-o", "f.csv",
    ];
    const FLOW: &[&str] = &["flow", "a.png", "b.png", "-o", "f.flo"];
    const DETECT: &[&str] = &["detect", "--video", "v.mp4", "-o", "d.txt"];
    const MOT_EVAL: &[&str] = &["mot-eval", "--gt", "g.txt", "--pred", "p.txt"];
    // (command, the options given, what the error must say)
    let cases: &[(&[&str], &[&str], &str)] = &[
        (TRACK, &["--fps", "1e9"], "from 0.1 to 1000"),
        (TRACK, &["--fps", "1e-300"], "from 0.1 to 1000"),
        (
            TRACK,
            &["--fps", "30", "--max-age", "4000000000"],
            "from 1 to 1000",
        ),
        (
            TRACK,
            &["--fps", "30", "--min-confidence", "NaN"],
            "NaN is out of range",
        ),
        (FLOW, &["--iterations", "1000000000"], "from 1 to 100"),
        (
            FORECAST,
            &["--fps", "1e308"],
            "1e308 is out of range: expected a number from 0.1 to 1000",
        ),
        (DETECT, &["--hit-threshold", "NaN"], "from -1000 to 1000"),
        (MOT_EVAL, &["--iou", "0"], "greater than 0 and at most 1"),
        (&["baselines"], &["--fps", "inf"], "from 0.1 to 1000"),
        (&["baselines"], &["--cv-steps", "10"], "from 1 to 9"),
        (
            &["bench", "resnet18"],
            &["--batch", "1000000"],
            "from 1 to 1024",
        ),
        (
            &["bench", "pipeline"],
            &["--pedestrians", "1,0"],
            "from 1 to 1000",
        ),
        (
            &["bench", "flownet2css"],
            &["--size", "384x99999999"],
            "both sides from 64 to 8192",
        ),
        (FORECAST, &["--frames", "0"], "from 1 to"),
        (&["demo"], &["--frames", "0"], "from 1 to"),
    ];
    for (command, options, want) in cases {
        let args = [*command, *options].concat();
        let out = dtp_output(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: `{want}` not in: {err}");
    }
}

#[test]
fn hog_parameters_are_named_one_at_a_time() {
    use dtp::detect::hog::{HogDetector, HogSettings};
    use dtp::ops::Backend;
    let nan = HogSettings {
        hit_threshold: f64::NAN,
        ..HogSettings::default()
    };
    let err = HogDetector::new(Backend::Cpu, nan)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("hit threshold must be a finite number, got NaN") && !err.contains("eps"),
        "{err}"
    );
    let eps = HogSettings {
        group_eps: -1.0,
        ..HogSettings::default()
    };
    let err = HogDetector::new(Backend::Cpu, eps)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("group eps") && err.contains("-1"), "{err}");
}

/// A safetensors file of one header (padded JSON) and `data` bytes.
fn safetensors_bytes(header: &str, data: usize) -> Vec<u8> {
    let mut h = header.as_bytes().to_vec();
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut b = (h.len() as u64).to_le_bytes().to_vec();
    b.extend(h);
    b.extend(vec![0u8; data]);
    b
}

#[test]
fn safetensors_header_errors_name_the_tensor_and_what_is_wrong() {
    use dtp::models::Weights;
    let cases = [
        (
            r#"{"ok":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"conv.weight":{"dtype":"F32","shape":[2,3],"data_offsets":[8,24]}}"#,
            24,
            "tensor `conv.weight`: shape [2, 3] of F32 needs 24 bytes, its data_offsets [8, 24] hold 16",
        ),
        (
            r#"{"big":{"dtype":"F64","shape":[4294967296,4294967296],"data_offsets":[0,8]}}"#,
            8,
            "tensor `big`: shape [4294967296, 4294967296] of F64 is too large",
        ),
        (
            r#"{"gap":{"dtype":"U8","shape":[4],"data_offsets":[4,8]}}"#,
            8,
            "tensor `gap`: data_offsets [4, 8] must start where the previous tensor ends, at byte 0",
        ),
    ];
    for (header, data, want) in cases {
        let err = Weights::from_bytes("bad.safetensors", safetensors_bytes(header, data))
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("bad.safetensors")
                && err.contains(want)
                && !err.contains("TensorInvalidInfo"),
            "{header}: {err}"
        );
    }
}

#[test]
fn an_unknown_label_is_named_with_the_known_ones() {
    let dir = common::temp_dir("bad_input", "labels");
    let walk: common::JaadBoxes = (0..40)
        .map(|f| (f, 100.0 + f as f32, 200.0, 160.0 + f as f32, 400.0, false))
        .collect();
    let xml = common::jaad_xml(
        "video_0300",
        40,
        1920,
        1080,
        &[
            ("pedestrian", "0_300_1", walk.clone()),
            ("ped", "0_300_2", walk),
        ],
    );
    std::fs::write(dir.join("video_0300.xml"), xml).unwrap();
    let out = dtp_output(&[
        "baselines",
        "--jaad",
        dir.to_str().unwrap(),
        "--labels",
        "nosuch",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("unknown label `nosuch`")
            && err.contains("ped, pedestrian")
            && !err.contains("shorter"),
        "{err}"
    );
    // A known label still works.
    let out = dtp_output(&[
        "baselines",
        "--jaad",
        dir.to_str().unwrap(),
        "--labels",
        "ped",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn jaad_original_size_other_than_the_videos_is_named() {
    use dtp::data::video_writer::VideoWriter;
    use image::{Rgb, RgbImage};
    let dir = common::temp_dir("bad_input", "original_size");
    let (w, h, frames) = (160u32, 90u32, 8u32);
    let video = dir.join("video_0300.mp4");
    let mut v = VideoWriter::create(&video, w, h, 30).unwrap();
    for i in 0..frames {
        v.write(&RgbImage::from_fn(w, h, |x, y| {
            Rgb([(x + i) as u8, y as u8, 90])
        }))
        .unwrap();
    }
    v.finish().unwrap();
    let boxes: common::JaadBoxes = (0..frames)
        .map(|f| (f, 10.0 + f as f32, 20.0, 30.0 + f as f32, 60.0, false))
        .collect();
    let forecast = |xml_w: u32, xml_h: u32| {
        let xml = common::jaad_xml(
            "video_0300",
            frames,
            xml_w,
            xml_h,
            &[("pedestrian", "a", boxes.clone())],
        );
        let tracks = dir.join(format!("{xml_w}x{xml_h}.xml"));
        std::fs::write(&tracks, xml).unwrap();
        let out = dir.join("f.csv");
        dtp_output(&[
            "forecast",
            "--video",
            video.to_str().unwrap(),
            "--tracks",
            tracks.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ])
    };
    // The same shape (a resized copy): a warning naming both sizes.
    let out = forecast(320, 180);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("original_size 320x180 differs from the video's 160x90"),
        "{err}"
    );
    // Another shape: an error naming both.
    let out = forecast(160, 160);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("160x160.xml")
            && err.contains("original_size 160x160 has another shape than the video's 160x90"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
