//! `dtp eval` on a synthetic JAAD video: a clip made with the crate's encoder
//! and a hand-written JAAD XML for it. Without DTP weights it gives CV and
//! CA rows, which must equal `dtp baselines`'s on the same annotations.

mod common;

use std::path::Path;

use dtp::data::video_writer::VideoWriter;
use image::{Rgb, RgbImage};

type Boxes = common::JaadBoxes;
use common::{dtp_json as dtp, jaad_xml};

fn rows(v: &serde_json::Value) -> Vec<(String, u64, f64, f64)> {
    v["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["method"].as_str().unwrap().to_string(),
                r["samples"].as_u64().unwrap(),
                r["mse"].as_f64().unwrap(),
                r["de15"].as_f64().unwrap(),
            )
        })
        .collect()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn eval_matches_baselines_on_a_synthetic_jaad_video() {
    let dir = common::temp_dir("eval", "jaad");
    let (ann, vids) = (dir.join("annotations"), dir.join("videos"));
    std::fs::create_dir_all(&ann).unwrap();
    std::fs::create_dir_all(&vids).unwrap();
    // 64 frames at 30 fps, 160x90; a test-split number (250-346).
    let (w, h, frames) = (160u32, 90u32, 64u32);
    let mut v = VideoWriter::create(vids.join("video_0300.mp4"), w, h, 30).unwrap();
    for i in 0..frames {
        v.write(&RgbImage::from_fn(w, h, |x, y| {
            Rgb([(x + i) as u8, y as u8, 90])
        }))
        .unwrap();
    }
    v.finish().unwrap();
    // An accelerating walker over the whole clip, one that is occluded for
    // a while (the protocol drops those boxes), a `ped` track (not
    // evaluated by default) and one too small (<= 50 px at 720).
    let walk = |f: u32, x0: f32, y0: f32, hgt: f32| {
        let t = f as f32;
        let x = x0 + 0.4 * t + 0.004 * t * t;
        (f, x, y0 + 0.05 * t, x + 10.0, y0 + hgt + 0.1 * t, false)
    };
    let a: Boxes = (0..frames).map(|f| walk(f, 10.0, 20.0, 30.0)).collect();
    let mut b: Boxes = (0..frames).map(|f| walk(f, 80.0, 30.0, 25.0)).collect();
    for bx in &mut b[30..36] {
        bx.5 = true;
    }
    let c: Boxes = (0..frames).map(|f| walk(f, 40.0, 10.0, 20.0)).collect();
    let small: Boxes = (0..frames).map(|f| walk(f, 120.0, 50.0, 5.0)).collect();
    let xml = jaad_xml(
        "video_0300",
        frames,
        w,
        h,
        &[
            ("pedestrian", "0_300_1", a),
            ("pedestrian", "0_300_2", b),
            ("ped", "0_300_3", c),
            ("pedestrian", "0_300_4", small),
        ],
    );
    std::fs::write(ann.join("video_0300.xml"), xml).unwrap();

    let eval = dtp(&[
        "eval",
        "--jaad-annotations",
        s(&ann),
        "--videos",
        s(&vids),
        "--json",
    ]);
    let base = dtp(&["baselines", "--jaad", s(&ann), "--json"]);
    let (er, br) = (rows(&eval), rows(&base));
    eprintln!("eval {er:?}\nbaselines {br:?}");
    assert_eq!(eval["videos_run"], 1);
    assert_eq!(eval["samples"], eval["forecast"], "every sample forecast");
    // Track a: 32 steps give 32 - 24 = 8 samples; b loses steps 15..=17.
    assert!(eval["samples"].as_u64().unwrap() >= 8);
    assert_eq!(er.len(), 2, "no DTP row without weights");
    for (e, b) in er.iter().zip(&br) {
        assert_eq!((&e.0, e.1), (&b.0, b.1));
        assert!(e.2 > 0.0, "{e:?}");
        for (x, y) in [(e.2, b.2), (e.3, b.3)] {
            assert!((x - y).abs() <= 1e-9 * y.abs().max(1.0), "{e:?} vs {b:?}");
        }
    }

    // A video missing for the split is a clear error.
    let empty = dir.join("none");
    std::fs::create_dir_all(&empty).unwrap();
    let out = common::dtp_command()
        .args(["eval", "--jaad-annotations", s(&ann), "--videos", s(&empty)])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("video_0300.mp4"), "{stderr}");

    // --flow without DTP weights would have no effect: refused.
    let out = common::dtp_command()
        .args(["eval", "--jaad-annotations", s(&ann), "--videos", s(&vids)])
        .args(["--flow", "farneback"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("--flow farneback has no effect"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
