//! One voice on stderr: no stray lines from Mesa or FFmpeg, one style for
//! warnings, and progress as plain lines (no `\r`) when stderr is not a
//! terminal. Each test runs the built binary with stderr piped.

mod common;

use std::path::Path;
use std::process::Output;

/// `dtp ARGS` with `env` set, and without the variables of the session
/// running the tests that would change what dtp prints.
fn dtp_with_env(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = common::dtp_command();
    c.args(args)
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("RUST_LOG");
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("run dtp")
}

fn demo(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("assets/demo")
        .join(name)
        .display()
        .to_string()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Mesa's Vulkan device-selection layer connects to Wayland, which printed
/// "error: XDG_RUNTIME_DIR is invalid or not set" twice per GPU command.
#[test]
fn gpu_command_prints_no_xdg_runtime_dir_error() {
    let dir = common::temp_dir("stderr", "xdg");
    for (name, shift) in [("a.png", 0u8), ("b.png", 3)] {
        let img = image::RgbImage::from_fn(32, 32, |x, y| {
            image::Rgb([(x as u8 * 7).wrapping_add(shift), (y as u8) * 5, 90])
        });
        img.save(dir.join(name)).unwrap();
    }
    let out = dtp_with_env(
        &[
            "flow",
            s(&dir.join("a.png")),
            s(&dir.join("b.png")),
            "-o",
            s(&dir.join("a.flo")),
        ],
        &[],
    );
    let err = common::stderr_ok(&out);
    assert!(!err.contains("XDG_RUNTIME_DIR"), "stray lines: {err}");
    assert!(!err.contains("error"), "stray lines: {err}");
}

/// Progress with stderr not a terminal: whole lines, no carriage returns,
/// 0-based steps and frames as in the CSV, one line per update with
/// DTP_PROGRESS_EVERY=0.
#[test]
fn progress_is_plain_lines_when_stderr_is_not_a_terminal() {
    let dir = common::temp_dir("stderr", "progress");
    // The demo clip's forecasts, with `env`; its stderr.
    let forecast = |csv: &str, env: &[(&str, &str)]| {
        let out = dtp_with_env(
            &[
                "forecast",
                "--video",
                &demo("vtest_clip.mp4"),
                "--tracks",
                &demo("tracks.txt"),
                "-o",
                s(&dir.join(csv)),
            ],
            env,
        );
        common::stderr_ok(&out)
    };
    let err = forecast("f.csv", &[("DTP_PROGRESS_EVERY", "0")]);
    assert!(!err.contains('\r'), "a \\r on stderr: {err:?}");
    assert!(
        !err.contains("\x1b["),
        "terminal escapes on stderr: {err:?}"
    );
    let steps: Vec<&str> = err.lines().filter(|l| l.starts_with("step ")).collect();
    assert!(steps.len() > 10, "one line per step expected: {err}");
    assert!(steps[0].starts_with("step 0 (frame 0)"), "{err}");
    // The default interval gives a first and a last line only on a short run.
    let err = forecast("g.csv", &[]);
    let steps = err.lines().filter(|l| l.starts_with("step ")).count();
    assert!((1..=3).contains(&steps), "periodic lines expected: {err}");
}

/// Warnings from the logger look like dtp's own: `warning: ...`, not
/// env_logger's `[... WARN dtp::...]`.
#[test]
fn logged_warnings_use_the_one_style() {
    let dir = common::temp_dir("stderr", "style");
    let dets = dir.join("det.txt");
    std::fs::write(
        &dets,
        "1,-1,10,10,20,40,0.9,-1,-1,-1\n2,-1,12,10,0,40,0.9,-1,-1,-1\n",
    )
    .unwrap();
    let out = dtp_with_env(
        &[
            "track",
            "--detections",
            s(&dets),
            "--fps",
            "30",
            "-o",
            s(&dir.join("t.txt")),
        ],
        &[],
    );
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        err.lines().any(|l| l.starts_with("warning: ")),
        "no warning line: {err}"
    );
    assert!(!err.contains(" WARN "), "env_logger style: {err}");
}

/// FFmpeg's raw lines (`[h264 @ 0x...]`) only with -v.
#[test]
fn ffmpeg_lines_only_with_verbose() {
    let dir = common::temp_dir("stderr", "ffmpeg");
    let mut bytes = std::fs::read(demo("vtest_clip.mp4")).unwrap();
    bytes[61409..64409].fill(0);
    let video = dir.join("c.mp4");
    std::fs::write(&video, bytes).unwrap();
    let (tracks, csv) = (demo("tracks.txt"), dir.join("f.csv"));
    let base = [
        "forecast",
        "--video",
        s(&video),
        "--tracks",
        &tracks,
        "-o",
        s(&csv),
    ];
    for verbose in [false, true] {
        let a: Vec<&str> = verbose.then_some("-v").into_iter().chain(base).collect();
        let out = dtp_with_env(&a, &[]);
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        let raw = err.lines().any(|l| l.contains(" @ 0x"));
        assert_eq!(raw, verbose, "-v {verbose}: {err}");
    }
}
