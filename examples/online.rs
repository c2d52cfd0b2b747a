//! `OnlinePipeline` fed frames decoded elsewhere: an `ffmpeg` child process
//! writes raw RGB frames to a pipe, a reader thread cuts them into frames
//! and hands them over a bounded channel, and the main thread pushes each
//! with its timestamp and prints the forecasts CSV (what `dtp forecast`
//! writes) on stdout.
//!
//! ```text
//! cargo run --release --example online -- VIDEO [DETECTOR] > forecasts.csv
//! cargo run --release --example online -- assets/demo/vtest_clip.mp4 \
//!     file:assets/demo/detections.txt
//! ```
//!
//! DETECTOR is `builtin` (HOG on the CPU here, the default), `file:det.txt`
//! or `yolov3:W.safetensors` (needs a GPU). No DTP weights: CV and CA only;
//! every track is printed, with no length filter (see `dtp::online`).
//! `ffmpeg` and `ffprobe` must be on PATH.

use std::io::Read;
use std::process::{Command, Stdio};
use std::sync::mpsc::sync_channel;

use dtp::data::forecasts::forecasts_csv;
use dtp::{OnlineConfig, OnlinePipeline};

/// Width, height and frame rate of the first video stream, from ffprobe.
fn probe(video: &str) -> (u32, u32, f64) {
    let out = Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v:0", "-of", "csv=p=0"])
        .args(["-show_entries", "stream=width,height,r_frame_rate", video])
        .output()
        .expect("run ffprobe");
    let text = String::from_utf8_lossy(&out.stdout);
    let f: Vec<&str> = text.trim().split(',').collect();
    let (num, den) = f[2].split_once('/').unwrap_or((f[2], "1"));
    let fps = num.parse::<f64>().unwrap() / den.parse::<f64>().unwrap();
    (f[0].parse().unwrap(), f[1].parse().unwrap(), fps)
}

fn main() {
    if let Err(e) = run() {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}

fn run() -> dtp::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let video = args
        .first()
        .expect("usage: online VIDEO [DETECTOR]")
        .clone();
    let (w, h, fps) = probe(&video);

    // The library use: a config, a pipeline, one push per frame.
    let mut config = OnlineConfig::new(fps);
    if let Some(d) = args.get(1) {
        config.detector = d.parse().map_err(dtp::Error::Invalid)?;
    }
    let mut online = OnlinePipeline::new(None, &config, None)?;

    // Decoding elsewhere: ffmpeg's raw frames, read on their own thread;
    // at most 4 frames wait, so a slow pipeline holds the decoder back.
    let mut child = Command::new("ffmpeg")
        .args([
            "-v", "error", "-i", &video, "-f", "rawvideo", "-pix_fmt", "rgb24", "-",
        ])
        .stdout(Stdio::piped())
        .spawn()
        .expect("run ffmpeg");
    let mut pipe = child.stdout.take().unwrap();
    let (tx, rx) = sync_channel::<Vec<u8>>(4);
    let reader = std::thread::spawn(move || {
        let mut frame = vec![0u8; (w * h * 3) as usize];
        while pipe.read_exact(&mut frame).is_ok() {
            if tx.send(frame.clone()).is_err() {
                break;
            }
        }
    });

    let mut forecasts = Vec::new();
    let mut failed = None;
    for (i, rgb) in rx.iter().enumerate() {
        // A constant-rate file: frame i is at i / fps (a camera would give
        // its capture times).
        match online.push_frame(&rgb, w, h, i as f64 / fps) {
            Ok(steps) => {
                for step in steps {
                    eprintln!("step {}: {} forecasts", step.step, step.forecasts.len());
                    forecasts.extend(step.forecasts);
                }
            }
            Err(e) => {
                failed = Some(e);
                break;
            }
        }
    }
    // Stop the reader and ffmpeg however the loop ended.
    drop(rx);
    if failed.is_some() {
        let _ = child.kill();
    }
    let _ = child.wait();
    reader.join().unwrap();
    if let Some(e) = failed {
        return Err(e);
    }
    print!("{}", forecasts_csv(&forecasts));
    Ok(())
}
