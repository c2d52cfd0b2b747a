//! Absurd values, misleading messages and late failures that an
//! adversarial pass found (issue 28's weak spots), each refused or said
//! before any work: boxes of 1e30, a `video` cell leading out of --videos,
//! repeated samples, a BOM, an output folder that is a file, safetensors
//! headers with an unknown dtype, a negative shape or 150 MB, a MOT id of
//! 2^64 - 1, a huge cell quoted in an error, a DTP input_size of 1, a test
//! report counted twice, Faster R-CNN's --min-size, a FIFO with no reader,
//! --realtime on a file, and a demo whose weights cannot be read.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

fn run(args: &[&str]) -> (bool, String) {
    let o = common::dtp_output(args);
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn demo(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("assets/demo")
        .join(name)
}

/// The demo clip's samples (from its detections file), written once.
fn samples() -> &'static (PathBuf, String) {
    static S: OnceLock<(PathBuf, String)> = OnceLock::new();
    S.get_or_init(|| {
        let dir = common::temp_dir("input-checks", "samples");
        let csv = dir.join("samples.csv");
        let dets = format!("file:{}", demo("detections.txt").display());
        let (ok, err) = run(&[
            "annotate",
            "--video",
            demo("vtest_clip.mp4").to_str().unwrap(),
            "--detector",
            &dets,
            "-o",
            dir.join("tracks.txt").to_str().unwrap(),
            "--samples",
            csv.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        let text = std::fs::read_to_string(&csv).unwrap();
        (dir, text)
    })
}

/// `dtp train` on `text` as its samples, with videos in a folder that does
/// not exist: whatever is wrong with the samples is said before that.
fn train_on(name: &str, text: &str) -> String {
    let (dir, _) = samples();
    let csv = dir.join(name);
    std::fs::write(&csv, text).unwrap();
    let out = dir.join(format!("{name}.run"));
    let (ok, err) = run(&[
        "train",
        "--samples",
        csv.to_str().unwrap(),
        "--videos",
        "/nonexistent-videos",
        "--init",
        "random",
        "-o",
        out.to_str().unwrap(),
    ]);
    assert!(!ok, "{err}");
    err
}

/// `text` with the first sample's cell of `column` set to `value`.
fn with_cell(text: &str, column: &str, value: &str) -> String {
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let i = lines[0].split(',').position(|c| c == column).unwrap();
    let mut cells: Vec<String> = lines[1].split(',').map(String::from).collect();
    cells[i] = value.to_string();
    lines[1] = cells.join(",");
    lines.join("\n") + "\n"
}

#[test]
fn samples_with_absurd_values_are_refused_naming_line_and_column() {
    let (_, text) = samples();
    let err = train_on("huge.csv", &with_cell(text, "box_9_x2", "1e30"));
    assert!(
        err.contains("huge.csv:2:") && err.contains("box_9_x2") && err.contains("1e30"),
        "{err}"
    );
    let err = train_on(
        "outside.csv",
        &with_cell(text, "video", "../vids/vtest_clip"),
    );
    assert!(
        err.contains("outside.csv:2:") && err.contains("not a video name"),
        "{err}"
    );
    // A 1 MB cell: the message quotes its start and its length only.
    let err = train_on(
        "long.csv",
        &with_cell(text, "past_x_3", &"7".repeat(1 << 20)),
    );
    assert!(
        err.contains("(1048576 bytes)") && err.len() < 2000,
        "{} bytes",
        err.len()
    );
}

#[test]
fn repeated_samples_are_said_and_a_bom_is_not_a_column() {
    let (_, text) = samples();
    let second = text.lines().nth(1).unwrap();
    let err = train_on("dup.csv", &format!("{text}{second}\n"));
    assert!(
        err.contains("warning") && err.contains("1 samples repeat"),
        "{err}"
    );
    let err = train_on("bom.csv", &format!("\u{feff}{text}"));
    assert!(!err.contains("missing column"), "{err}");
    assert!(err.contains("/nonexistent-videos"), "{err}");
}

#[test]
fn an_output_folder_that_is_a_file_is_named() {
    let (dir, text) = samples();
    let csv = dir.join("ok.csv");
    std::fs::write(&csv, text).unwrap();
    let file = dir.join("a-file");
    std::fs::write(&file, "x").unwrap();
    for args in [
        vec![
            "train",
            "--samples",
            csv.to_str().unwrap(),
            "--videos",
            "/nonexistent-videos",
        ],
        vec!["demo", "--no-dtp"],
    ] {
        let mut args = args;
        if args[0] == "train" {
            args.extend(["--init", "random"]);
        }
        args.extend(["-o", file.to_str().unwrap()]);
        let (ok, err) = run(&args);
        assert!(
            !ok && err.contains("is a file; -o names a folder"),
            "{args:?}: {err}"
        );
    }
    assert_eq!(std::fs::read(&file).unwrap(), b"x");
}

/// A safetensors file of `header` (JSON) and `data` bytes.
fn safetensors(path: &Path, header: &str, data: usize) {
    let mut b = (header.len() as u64).to_le_bytes().to_vec();
    b.extend_from_slice(header.as_bytes());
    b.extend(std::iter::repeat_n(0u8, data));
    std::fs::write(path, b).unwrap();
}

#[test]
fn safetensors_headers_are_explained() {
    let dir = common::temp_dir("input-checks", "safetensors");
    let w = dir.join("w.safetensors");
    let input = dir.join("in.safetensors");
    safetensors(
        &input,
        r#"{"input":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#,
        4,
    );
    let infer = |w: &Path| {
        run(&[
            "infer",
            "resnet18",
            "--weights",
            w.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            dir.join("out.safetensors").to_str().unwrap(),
        ])
    };
    safetensors(
        &w,
        r#"{"conv1.weight":{"dtype":"F33","shape":[1],"data_offsets":[0,4]}}"#,
        4,
    );
    let (_, err) = infer(&w);
    assert!(
        err.contains("conv1.weight") && err.contains("unknown dtype `F33`"),
        "{err}"
    );
    safetensors(
        &w,
        r#"{"conv1.weight":{"dtype":"F32","shape":[-1],"data_offsets":[0,4]}}"#,
        4,
    );
    let (_, err) = infer(&w);
    assert!(
        err.contains("conv1.weight") && err.contains("shape [-1]"),
        "{err}"
    );
    // A real 150 MB header (spaces after `{}`).
    let mut big = 150_000_000u64.to_le_bytes().to_vec();
    big.extend_from_slice(b"{}");
    big.resize(8 + 150_000_000, b' ');
    std::fs::write(&w, big).unwrap();
    let (_, err) = infer(&w);
    assert!(
        err.contains("header of 150000000 bytes") && err.contains("100 MB"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn mot_lines_with_absurd_values_are_refused() {
    let dir = common::temp_dir("input-checks", "mot");
    let out = dir.join("tracks.txt");
    for (line, wanted) in [
        (
            "1,1,1e30,10,20,40,1,-1,-1,-1",
            "field 3 (x) is out of range",
        ),
        (
            "1,18446744073709551615,10,10,20,40,1,-1,-1,-1",
            "out of range: ids up to 2^53",
        ),
    ] {
        let det = dir.join("det.txt");
        std::fs::write(&det, format!("{line}\n")).unwrap();
        let (ok, err) = run(&[
            "track",
            "--detections",
            det.to_str().unwrap(),
            "--fps",
            "30",
            "-o",
            out.to_str().unwrap(),
        ]);
        assert!(
            !ok && err.contains("det.txt:1") && err.contains(wanted),
            "{err}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_dtp_input_size_outside_training_s_range_is_refused() {
    let dir = common::temp_dir("input-checks", "input-size");
    for size in [1usize, 1_000_000_000_000] {
        let model = dtp::models::DtpModel {
            net: dtp::models::ResNet18::random(4, 1),
            input: dtp::models::DtpInput::Flow(2),
            target: dtp::models::DtpTarget::Correction,
            input_size: size,
        };
        let w = dir.join(format!("{size}.safetensors"));
        model
            .save(&w, dtp::models::weights::SaveDtype::F32, &[])
            .unwrap();
        let err = dtp::models::DtpModel::load(&w).unwrap_err().to_string();
        assert!(
            err.contains(w.to_str().unwrap()) && err.contains("metadata `input_size`"),
            "{err}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_test_report_counts_once_in_a_summary() {
    let dir = common::temp_dir("input-checks", "summary");
    let report = dir.join("test.json");
    let row = |m: &str| {
        format!(r#"{{"method":"{m}","samples":10,"mse":100.0,"de5":1.0,"de10":2.0,"de15":3.0}}"#)
    };
    std::fs::write(
        &report,
        format!(
            r#"{{"weights":"w","samples_file":"s","rows":[{},{},{}]}}"#,
            row("DTP"),
            row("CV"),
            row("CA")
        ),
    )
    .unwrap();
    let link = dir.join("again.json");
    std::os::unix::fs::symlink(&report, &link).unwrap();
    let (ok, err) = run(&[
        "train",
        "summary",
        dir.to_str().unwrap(),
        link.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("each run counts once"), "{err}");
    // A score of 1e308 is not one.
    std::fs::write(
        &report,
        std::fs::read_to_string(&report)
            .unwrap()
            .replace("100.0", "1e308"),
    )
    .unwrap();
    let (ok, err) = run(&["train", "summary", report.to_str().unwrap()]);
    assert!(!ok && err.contains("mse 1e308 is not a score"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn infer_takes_detect_s_min_size_range() {
    let (ok, err) = run(&[
        "infer",
        "fasterrcnn",
        "--min-size",
        "1",
        "--weights",
        "w",
        "--input",
        "i",
        "--output",
        "o",
    ]);
    assert!(
        !ok && err.contains("--min-size") && err.contains("32..=4096"),
        "{err}"
    );
}

#[test]
fn a_fifo_with_no_reader_is_said_and_realtime_on_a_file_is_warned() {
    let dir = common::temp_dir("input-checks", "fifo");
    let fifo = dir.join("lines.fifo");
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap();
    assert!(made.success());
    let dets = format!("file:{}", demo("detections.txt").display());
    let mut child = common::dtp_command()
        .args([
            "forecast",
            "--video",
            demo("vtest_clip.mp4").to_str().unwrap(),
        ])
        .args(["--detector", &dets, "--jsonl", fifo.to_str().unwrap()])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_secs(3));
    let _ = child.kill();
    let err = String::from_utf8_lossy(&child.wait_with_output().unwrap().stderr).into_owned();
    assert!(
        err.contains("a FIFO nothing reads yet; waiting for a reader"),
        "{err}"
    );

    let (ok, err) = run(&[
        "forecast",
        "--video",
        demo("vtest_clip.mp4").to_str().unwrap(),
        "--detector",
        &dets,
        "--realtime",
        "-o",
        dir.join("f.csv").to_str().unwrap(),
    ]);
    assert!(ok && err.contains("--realtime on a file"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_demo_with_unreadable_weights_writes_nothing() {
    let dir = common::temp_dir("input-checks", "demo");
    let w = dir.join("junk.safetensors");
    std::fs::write(&w, b"junk").unwrap();
    let out = dir.join("out");
    let (ok, err) = run(&[
        "demo",
        "--dtp-weights",
        w.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("junk.safetensors"), "{err}");
    assert!(
        !out.exists(),
        "left {:?}",
        std::fs::read_dir(&out).map(|d| d.count())
    );
    std::fs::remove_dir_all(&dir).ok();
}
