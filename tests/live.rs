//! Live sources through `dtp forecast`: a clip streamed at its real rate
//! over loopback UDP with `--realtime --jsonl -` (lines arrive while the
//! stream runs, drops are reported when the detector is slower than the
//! stream, the run ends cleanly when the stream stops), and the bad live
//! inputs: a stream that never starts, a camera that does not exist, a
//! pipe closed early, a pipe cut mid-stream.
//!
//! The detector runs on the CPU (`--backend cpu`): the built-in HOG takes
//! well over 100 ms a frame there, and the stream sends 40 frames a second,
//! so the detector is slower than the stream on any machine that runs this.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn clip() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/demo/vtest_clip.mp4")
}

/// A UDP port nothing listens on now.
fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The demo clip (40 frames), played `times` times over, as MPEG-TS
/// (MPEG-2 video, a key frame every 4 frames, so a receiver that joins late
/// is in step at once) at `fps` frames a second.
fn mpegts_args(fps: u32, times: u32) -> Vec<String> {
    [
        "-hide_banner",
        "-loglevel",
        "error",
        "-stream_loop",
        &(times - 1).to_string(),
        "-i",
        clip().to_str().unwrap(),
        "-vf",
        &format!("setpts=N/({fps}*TB)"),
        "-r",
        &fps.to_string(),
        "-c:v",
        "mpeg2video",
        "-q:v",
        "5",
        "-g",
        "4",
        "-f",
        "mpegts",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

#[test]
fn a_udp_stream_is_forecast_live_with_drops_and_a_clean_end() {
    let port = free_udp_port();
    let url = format!("udp://127.0.0.1:{port}");
    let mut child = common::dtp_command()
        .args([
            "forecast",
            "--video",
            &url,
            "--realtime",
            "--jsonl",
            "-",
            "--backend",
            "cpu",
            "--live-timeout",
            "3",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Lines as they arrive, each with its time.
    let stdout = child.stdout.take().unwrap();
    let lines = std::thread::spawn(move || {
        BufReader::new(stdout)
            .lines()
            .map(|l| (Instant::now(), l.unwrap()))
            .collect::<Vec<_>>()
    });
    let mut stderr = child.stderr.take().unwrap();
    let errors = std::thread::spawn(move || {
        let mut s = String::new();
        stderr.read_to_string(&mut s).unwrap();
        s
    });
    // dtp binds the port while it opens the input; give it a moment.
    std::thread::sleep(Duration::from_millis(700));
    let sent = Command::new("ffmpeg")
        .arg("-re")
        // 3 s of stream.
        .args(mpegts_args(40, 3))
        .arg(&url)
        .status()
        .expect("ffmpeg runs (scripts/setup-system.sh installs it)");
    assert!(sent.success(), "the sender failed");
    let stream_ended = Instant::now();
    let deadline = stream_ended + Duration::from_secs(60);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "dtp did not end after the stream"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let lines = lines.join().unwrap();
    let stderr = errors.join().unwrap();
    assert!(status.success(), "dtp failed: {stderr}");
    assert!(!lines.is_empty(), "no JSON lines: {stderr}");
    // Lines came while the stream ran, not all at the end.
    assert!(
        lines[0].0 < stream_ended,
        "the first line came {:?} after the stream ended: {stderr}",
        lines[0].0 - stream_ended
    );
    // One line per step, in order, each whole JSON.
    let parsed: Vec<serde_json::Value> = lines
        .iter()
        .map(|(_, l)| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    for (i, v) in parsed.iter().enumerate() {
        assert_eq!(v["step"].as_u64(), Some(i as u64), "{v}");
        assert!(v["pedestrians"].is_array(), "{v}");
        assert_eq!(
            v["latency_ms"].is_null(),
            v["lost"].as_bool().unwrap(),
            "a lost step has no latency, others have one: {v}"
        );
    }
    // The detector is slower than the stream: frames were dropped, counted,
    // and their steps came out as lost.
    let report = stderr
        .lines()
        .find(|l| l.starts_with("real time: "))
        .unwrap_or_else(|| panic!("no real-time report: {stderr}"));
    let dropped: u64 = report["real time: ".len()..]
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(dropped > 0, "{report}");
    assert!(
        parsed.iter().any(|v| v["lost"] == true),
        "dropped frames are lost steps"
    );
    // The end: the wait, with a message, then the summary.
    assert!(stderr.contains("the stream stopped"), "{stderr}");
    assert!(
        stderr.contains("latency of ") && stderr.contains("total"),
        "{stderr}"
    );
}

#[test]
fn a_stream_that_never_starts_is_an_error_after_the_timeout() {
    let url = format!("udp://127.0.0.1:{}", free_udp_port());
    let started = Instant::now();
    let out = common::dtp_command()
        .args(["forecast", "--video", &url, "--jsonl", "-"])
        .args(["--backend", "cpu", "--live-timeout", "0.5"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains(&url) && stderr.contains("the stream did not start"),
        "{stderr}"
    );
    assert!(
        started.elapsed() < Duration::from_secs(20),
        "waited {:?}",
        started.elapsed()
    );
    assert!(out.stdout.is_empty());
}

#[test]
fn a_camera_that_does_not_exist_is_named() {
    let out = common::dtp_command()
        .args(["forecast", "--video", "/dev/video63", "--jsonl", "-"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("/dev/video63: no such camera"), "{stderr}");
}

/// `dtp forecast --video - --backend cpu EXTRA` started, with the writing
/// end of its standard input.
fn spawn_forecast_stdin(extra: &[&str]) -> (std::process::Child, std::process::ChildStdin) {
    let mut child = common::dtp_command()
        .args(["forecast", "--video", "-", "--backend", "cpu"])
        .args(extra)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stdin = child.stdin.take().unwrap();
    (child, stdin)
}

/// The demo clip once at 10 fps as MPEG-TS bytes (`mpegts_args`).
fn mpegts_clip() -> Vec<u8> {
    let ts = Command::new("ffmpeg")
        .args(mpegts_args(10, 1))
        .arg("-")
        .output()
        .expect("ffmpeg runs");
    assert!(ts.status.success());
    ts.stdout
}

/// `dtp forecast --video -` with `input` on standard input.
fn forecast_stdin(input: Vec<u8>, extra: &[&str]) -> std::process::Output {
    let (child, mut stdin) = spawn_forecast_stdin(extra);
    // dtp may stop reading early (an error); a broken pipe is fine here.
    let writer = std::thread::spawn(move || {
        let _ = stdin.write_all(&input);
    });
    let out = child.wait_with_output().unwrap();
    writer.join().unwrap();
    out
}

#[test]
fn a_pipe_closed_before_a_header_came_is_an_error() {
    let mp4 = std::fs::read(clip()).unwrap();
    let out = forecast_stdin(mp4[..100].to_vec(), &["--jsonl", "-"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("-: cannot read a video from standard input"),
        "{stderr}"
    );
}

#[test]
fn a_pipe_cut_mid_stream_ends_with_the_frames_that_came() {
    let ts = mpegts_clip();
    // About a third of the clip, cut in the middle of a packet.
    let cut = ts.len() / 3 + 17;
    let dir = common::temp_dir("live", "cut");
    let csv = dir.join("f.csv");
    let out = forecast_stdin(
        ts[..cut].to_vec(),
        &["--jsonl", "-", "-o", csv.to_str().unwrap()],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // 40 frames at 10 fps are 60 steps; a third of them came.
    assert!(
        (5..50).contains(&lines.len()),
        "{} lines: {stderr}",
        lines.len()
    );
    assert!(csv.exists(), "the CSV is written at the end");
    std::fs::remove_dir_all(&dir).ok();
}

/// `dtp forecast --video -` fed `input`, after which the pipe stays open
/// (a writer that stalls) for up to `hold`: its output, and whether it
/// ended on its own while the pipe was still open.
fn forecast_stalled_stdin(
    input: Vec<u8>,
    hold: Duration,
    extra: &[&str],
) -> (std::process::Output, bool) {
    let (mut child, mut stdin) = spawn_forecast_stdin(extra);
    let _ = stdin.write_all(&input);
    let start = Instant::now();
    let mut ended = false;
    while start.elapsed() < hold {
        if child.try_wait().unwrap().is_some() {
            ended = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    if !ended {
        let _ = child.kill();
    }
    drop(stdin);
    (child.wait_with_output().unwrap(), ended)
}

#[test]
fn a_pipe_that_sends_nothing_ends_after_the_live_timeout() {
    let (out, ended) = forecast_stalled_stdin(
        Vec::new(),
        Duration::from_secs(30),
        &["--jsonl", "-", "--live-timeout", "1"],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        ended,
        "still waiting on the silent pipe after 30 s: {stderr}"
    );
    assert!(!out.status.success());
    assert!(
        stderr.contains("-: nothing arrived on standard input in 1.0 s"),
        "{stderr}"
    );
}

#[test]
fn a_pipe_that_stalls_mid_stream_ends_after_the_live_timeout() {
    let ts = mpegts_clip();
    let dets = format!(
        "file:{}",
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("assets/demo/detections.txt")
            .display()
    );
    let (out, ended) = forecast_stalled_stdin(
        ts[..ts.len() / 3].to_vec(),
        Duration::from_secs(60),
        &["--detector", &dets, "--jsonl", "-", "--live-timeout", "1"],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        ended,
        "still waiting on the stalled pipe after 60 s: {stderr}"
    );
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("the stream stopped"), "{stderr}");
    assert!(
        !out.stdout.is_empty(),
        "no forecasts of the frames that came"
    );
}
