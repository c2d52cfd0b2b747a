//! No output may overwrite an input: every subcommand that writes files is
//! run with an output naming one of its inputs (directly, through a symlink
//! and through a hard link), and must refuse before any work, naming both
//! options, with the input's bytes unchanged. `DTP_TEST_BIN=old/dtp` runs
//! the same walk against another binary.
//!
//! | subcommand | outputs | compared against |
//! |---|---|---|
//! | infer | -o | --weights, --input, --cfg |
//! | convert darknet | -o | --weights, --cfg |
//! | detect | -o, --render's NNNNNN.png | --video, --detector's file |
//! | track | -o | --detections |
//! | pose | -o | --video, --tracks, --weights |
//! | forecast | -o, --tracks-out, --jsonl, --render (video, or its step_N.png) | --video, --tracks, --detector's file, --dtp-weights, --flow's weights |
//! | annotate --video | -o, --samples | --video, --detector's file |
//! | annotate --videos (batch) | --out-dir's <stem>.txt, .samples.csv, .summary.json, .failed.json, samples.csv, summary.json | the list, each listed video, `file:DIR`'s <stem>.txt, the weights |
//! | annotate merge | -o | (a shard's --out-dir is refused as -o already) |
//! | flow | -o, --viz | FIRST, SECOND, --weights |
//! | dataset | --out | --jaad |
//! | train | -o's best/checkpoint.safetensors, log.jsonl, loss.png, test.json, validation_tracks.csv (train/val/test.csv with --jaad-annotations) | --samples, --val-samples, --test-samples, --init's file, --flow's weights |
//! | train step | -o | --weights, --batch |
//! | train score | -o | --weights, --samples, --flow's weights |
//! | demo | -o's vtest_heldout.mp4, forecasts.csv, tracks.txt, strip.png, frames/step_N.png | --dtp-weights |

mod common;

use std::path::{Path, PathBuf};

const KEEP: &[u8] = b"an input that must survive\n";

/// One run that names an input as an output.
struct Case {
    what: &'static str,
    args: Vec<String>,
    /// The input that must survive, and the option it was given to.
    input: PathBuf,
    input_option: &'static str,
}

fn file(dir: &Path, name: &str) -> PathBuf {
    let p = dir.join(name);
    if let Some(parent) = p.parent() {
        std::fs::create_dir_all(parent).unwrap();
    }
    std::fs::write(&p, KEEP).unwrap();
    p
}

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

fn args(list: &[&str]) -> Vec<String> {
    list.iter().map(|a| a.to_string()).collect()
}

fn cases(dir: &Path) -> Vec<Case> {
    let mut out = Vec::new();
    let mut add = |what, a: Vec<String>, input: &Path, input_option| {
        out.push(Case {
            what,
            args: a,
            input: input.to_path_buf(),
            input_option,
        })
    };
    let w = file(dir, "weights.safetensors");
    let x = file(dir, "input.safetensors");
    let cfg = file(dir, "net.cfg");
    let video = file(dir, "clip.mp4");
    let tracks = file(dir, "tracks.txt");
    let dets = file(dir, "det.txt");
    let csv = file(dir, "samples.csv");
    let png = file(dir, "first.png");
    let batch = file(dir, "batch.safetensors");
    let fresh = s(&dir.join("fresh.out"));

    for (option, input) in [("--weights", &w), ("--input", &x)] {
        let mut a = args(&["infer", "resnet18", "--weights", &s(&w), "--input", &s(&x)]);
        a.extend(args(&["--output", &s(input)]));
        add("infer", a, input, option);
    }
    let a = args(&["infer", "yolov3", "--weights", &s(&w), "--input", &s(&x)]);
    let mut a = a;
    a.extend(args(&["--cfg", &s(&cfg), "--output", &s(&cfg)]));
    add("infer --cfg", a, &cfg, "--cfg");
    // The same file through a symlink and through a hard link.
    let link = dir.join("link.safetensors");
    std::os::unix::fs::symlink(&x, &link).unwrap();
    let hard = dir.join("hard.safetensors");
    std::fs::hard_link(&x, &hard).unwrap();
    for (what, o) in [
        ("infer, -o a symlink", &link),
        ("infer, -o a hard link", &hard),
    ] {
        let a = args(&["infer", "resnet18", "--weights", &s(&w), "--input", &s(&x)]);
        let mut a = a;
        a.extend(args(&["--output", &s(o)]));
        add(what, a, &x, "--input");
    }
    for (option, input) in [
        ("--video", &video),
        ("--tracks", &tracks),
        ("--weights", &w),
    ] {
        let mut a = args(&["pose", "--video", &s(&video), "--tracks", &s(&tracks)]);
        a.extend(args(&["--weights", &s(&w), "-o", &s(input)]));
        add("pose", a, input, option);
    }
    let a = args(&["convert", "darknet", "--weights", &s(&w), "-o", &s(&w)]);
    add("convert darknet", a, &w, "--weights");

    add(
        "detect",
        args(&["detect", "--video", &s(&video), "-o", &s(&video)]),
        &video,
        "--video",
    );
    let det_w = format!("yolov3:{}", s(&w));
    add(
        "detect, the detector's weights",
        args(&[
            "detect",
            "--video",
            &s(&video),
            "--detector",
            &det_w,
            "-o",
            &s(&w),
        ]),
        &w,
        "--detector",
    );
    let frames = dir.join("frames");
    let frame = file(&frames, "000001.png");
    add(
        "detect --render",
        args(&[
            "detect",
            "--video",
            &s(&frame),
            "-o",
            &fresh,
            "--render",
            &s(&frames),
        ]),
        &frame,
        "--video",
    );
    add(
        "track",
        args(&[
            "track",
            "--detections",
            &s(&dets),
            "--fps",
            "30",
            "-o",
            &s(&dets),
        ]),
        &dets,
        "--detections",
    );

    let forecast = |extra: &[&str]| {
        let mut a = args(&["forecast", "--video", &s(&video)]);
        a.extend(args(extra));
        a
    };
    add(
        "forecast -o the video",
        forecast(&["--tracks", &s(&tracks), "-o", &s(&video)]),
        &video,
        "--video",
    );
    add(
        "forecast -o the tracks",
        forecast(&["--tracks", &s(&tracks), "-o", &s(&tracks)]),
        &tracks,
        "--tracks",
    );
    let det_file = format!("file:{}", s(&dets));
    add(
        "forecast --tracks-out the detections",
        forecast(&[
            "--detector",
            &det_file,
            "--tracks-out",
            &s(&dets),
            "-o",
            &fresh,
        ]),
        &dets,
        "--detector",
    );
    add(
        "forecast --jsonl the DTP weights",
        forecast(&[
            "--detector",
            &det_file,
            "--dtp-weights",
            &s(&w),
            "--jsonl",
            &s(&w),
        ]),
        &w,
        "--dtp-weights",
    );
    let flow = format!("flownet2css:{}", s(&x));
    add(
        "forecast --jsonl the flow weights",
        forecast(&[
            "--detector",
            &det_file,
            "--dtp-weights",
            &s(&w),
            "--flow",
            &flow,
            "--jsonl",
            &s(&x),
        ]),
        &x,
        "--flow",
    );
    add(
        "forecast --render the video",
        forecast(&["--tracks", &s(&tracks), "--render", &s(&video)]),
        &video,
        "--video",
    );
    let steps = dir.join("steps");
    let step = file(&steps, "step_00001.png");
    add(
        "forecast --render a folder holding the video",
        args(&[
            "forecast",
            "--video",
            &s(&step),
            "--tracks",
            &s(&tracks),
            "--render",
            &s(&steps),
        ]),
        &step,
        "--video",
    );

    add(
        "annotate -o",
        args(&["annotate", "--video", &s(&video), "-o", &s(&video)]),
        &video,
        "--video",
    );
    add(
        "annotate --samples",
        args(&[
            "annotate",
            "--video",
            &s(&video),
            "--detector",
            &det_file,
            "-o",
            &fresh,
            "--samples",
            &s(&dets),
        ]),
        &dets,
        "--detector",
    );
    // A batch whose --out-dir is the folder of its `file:` detections.
    let shards = dir.join("shard");
    let listed = file(&shards, "clip.txt");
    let list = dir.join("list.txt");
    std::fs::write(&list, "clip.mp4\n").unwrap();
    let det_dir = format!("file:{}", s(&shards));
    add(
        "annotate --videos, --out-dir the detections' folder",
        args(&[
            "annotate",
            "--videos",
            &s(&list),
            "--detector",
            &det_dir,
            "--out-dir",
            &s(&shards),
        ]),
        &listed,
        "--detector",
    );

    add(
        "flow -o",
        args(&[
            "flow",
            "--method",
            "farneback",
            &s(&png),
            &s(&png),
            "-o",
            &s(&png),
        ]),
        &png,
        "FIRST",
    );
    add(
        "flow --viz",
        args(&[
            "flow",
            "--method",
            "farneback",
            &s(&png),
            &s(&png),
            "-o",
            &fresh,
            "--viz",
        ])
        .into_iter()
        .chain([s(&png)])
        .collect(),
        &png,
        "FIRST",
    );

    let step_args = |o: &Path| {
        args(&[
            "train",
            "step",
            "--weights",
            &s(&w),
            "--batch",
            &s(&batch),
            "-o",
            &s(o),
        ])
    };
    add(
        "train step -o the batch",
        step_args(&batch),
        &batch,
        "--batch",
    );
    add("train step -o the weights", step_args(&w), &w, "--weights");
    let cache = dir.join("cache");
    add(
        "train score",
        args(&[
            "train",
            "score",
            "--weights",
            &s(&w),
            "--samples",
            &s(&csv),
            "--videos",
            &s(dir),
            "--cache",
            &s(&cache),
            "-o",
            &s(&csv),
        ]),
        &csv,
        "--samples",
    );
    // A run folder whose best.safetensors is the --init checkpoint.
    let run = dir.join("run");
    let best = file(&run, "best.safetensors");
    add(
        "train, -o holding the --init weights",
        args(&[
            "train",
            "--samples",
            &s(&csv),
            "--videos",
            &s(dir),
            "--init",
            &s(&best),
            "-o",
            &s(&run),
        ]),
        &best,
        "--init",
    );
    let demo = dir.join("demo");
    let shown = file(&demo, "forecasts.csv");
    add(
        "demo, --dtp-weights a file it writes",
        args(&["demo", "--dtp-weights", &s(&shown), "-o", &s(&demo)]),
        &shown,
        "--dtp-weights",
    );
    let step = file(&demo, "frames/step_00001.png");
    add(
        "demo, --dtp-weights a frame it writes",
        args(&["demo", "--dtp-weights", &s(&step), "-o", &s(&demo)]),
        &step,
        "--dtp-weights",
    );
    out
}

#[test]
fn no_output_overwrites_an_input() {
    let dir = common::temp_dir("outputs-keep-inputs", "walk");
    let mut failures = Vec::new();
    let all = cases(&dir);
    for case in &all {
        let o = common::dtp_output(&case.args.iter().map(String::as_str).collect::<Vec<_>>());
        let err = String::from_utf8_lossy(&o.stderr);
        let kept = std::fs::read(&case.input).ok();
        let refused = !o.status.success()
            && err.contains("would write over the input")
            && err.contains(case.input_option);
        if !refused || kept.as_deref() != Some(KEEP) {
            failures.push(format!(
                "{}: exit {:?}, input {}, stderr: {}",
                case.what,
                o.status.code(),
                match kept.as_deref() {
                    Some(k) if k == KEEP => "kept".to_string(),
                    Some(k) => format!("REPLACED by {} bytes", k.len()),
                    None => "REMOVED".to_string(),
                },
                err.trim()
            ));
            // The next cases need the input as it was.
            std::fs::write(&case.input, KEEP).ok();
        }
    }
    eprintln!(
        "{} of {} runs refused with the input kept",
        all.len() - failures.len(),
        all.len()
    );
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    std::fs::remove_dir_all(&dir).ok();
}

/// The first case with real inputs: on a binary without the check,
/// the video is replaced by the forecasts CSV.
#[test]
fn forecast_into_its_own_video_keeps_the_video() {
    let dir = common::temp_dir("outputs-keep-inputs", "video");
    let clip = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo/vtest_clip.mp4");
    let video = dir.join("in.mp4");
    std::fs::copy(&clip, &video).unwrap();
    let before = std::fs::read(&video).unwrap();
    let tracks = dir.join("tracks.txt");
    let rows: String = (1..=20)
        .map(|f| format!("{f},1,{},100,40,90,1,-1,-1,-1\n", 100 + 3 * f))
        .collect();
    std::fs::write(&tracks, rows).unwrap();
    let (v, t) = (s(&video), s(&tracks));
    let o = common::dtp_output(&["forecast", "--video", &v, "--tracks", &t, "-o", &v]);
    let err = String::from_utf8_lossy(&o.stderr);
    let after = std::fs::read(&video).unwrap_or_default();
    assert!(
        after == before,
        "the video was replaced ({} bytes, was {}); exit {:?}: {err}",
        after.len(),
        before.len(),
        o.status.code()
    );
    assert!(!o.status.success() && err.contains("--video"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
