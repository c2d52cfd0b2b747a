//! `dtp demo`: the main job on an embedded default that runs offline. The
//! clip is 4 s of OpenCV's `vtest.avi` (pedestrians in a hall, 768x576,
//! 10 fps, frames 720-759: inside the last 30% of the video, which the
//! shipped model never saw). It runs the online path, as `dtp forecast
//! --detector builtin` does: the built-in HOG detector and DeepSORT make the
//! tracks frame by frame (computed, not replayed), the built-in Farneback
//! method the flow, and the DTP model shipped in
//! models/dtp_vtest.safetensors (trained by `dtp train` on the first 70% of
//! the video, models/README.md) the forecasts. No weights to fetch, no
//! network.

use std::path::{Path, PathBuf};

use crate::annotate::job::AnnotateParams;
use crate::cli::Global;
use crate::data::atomic::write_atomic;
use crate::data::forecasts::forecasts_csv;
use crate::data::mot::format_mot;
use crate::detect::DetectorSpec;
use crate::error::{Error, Result};
use crate::flow::FlowBackend;
use crate::models::DtpModel;
use crate::online::{run_video, OnlineConfig, VideoOptions};

const CLIP: &[u8] = include_bytes!("../../assets/demo/vtest_heldout.mp4");
const DTP: &[u8] = include_bytes!("../../models/dtp_vtest.safetensors");

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder: forecasts.csv, tracks.txt, frames/step_NNNNN.png and
    /// strip.png.
    #[arg(short, long, default_value = "demo_out")]
    pub output: PathBuf,
    /// Source frames to process (the clip has 40).
    #[arg(long, default_value_t = 20, value_parser = crate::cli::bounded::range(1_u64, 100000_u64))]
    pub frames: u64,
    /// DTP weights to use instead of the shipped vtest model.
    #[arg(long, conflicts_with = "no_dtp")]
    pub dtp_weights: Option<PathBuf>,
    /// CV and CA only, no DTP.
    #[arg(long)]
    pub no_dtp: bool,
}

pub fn run_cli(args: Args, global: &Global) -> Result<()> {
    let out = &args.output;
    let frames_dir = out.join("frames");
    // The one input it may be given is not a file it writes (the shipped
    // model is written only without --dtp-weights).
    let inputs: Vec<(&str, &Path)> = args
        .dtp_weights
        .iter()
        .map(|w| ("--dtp-weights", w.as_path()))
        .collect();
    let written = |name: &str| {
        [
            "vtest_heldout.mp4",
            "forecasts.csv",
            "tracks.txt",
            "strip.png",
        ]
        .contains(&name)
    };
    crate::data::atomic::check_output_folder("-o", out)?;
    crate::data::atomic::check_folder_keeps_inputs("-o", out, &written, &inputs)?;
    let ours = crate::pipeline::render::is_step_png;
    crate::data::atomic::check_folder_keeps_inputs("-o", &frames_dir, &ours, &inputs)?;
    // Weights that cannot be read stop it before anything is written.
    let given = match (&args.dtp_weights, args.no_dtp) {
        (Some(w), false) => Some((w.clone(), DtpModel::load(w)?)),
        _ => None,
    };
    std::fs::create_dir_all(&frames_dir).map_err(|e| Error::io(&frames_dir, e))?;
    let clip = out.join("vtest_heldout.mp4");
    write_atomic(&clip, CLIP)?;
    let dtp = match (given, args.no_dtp) {
        (_, true) => None,
        (Some(given), false) => Some(given),
        (None, false) => {
            let shipped = out.join("dtp_vtest.safetensors");
            write_atomic(&shipped, DTP)?;
            let model = DtpModel::load(&shipped)?;
            Some((shipped, model))
        }
    };
    eprintln!(
        "demo: {} frames of vtest.avi (held out from training), detected (built-in HOG) and \
         tracked (DeepSORT) as they come, Farneback flow, {}",
        args.frames,
        match &dtp {
            Some((w, _)) => format!("DTP {} (red), CV (green), CA (blue)", w.display()),
            None => "CV and CA only".to_string(),
        }
    );
    // DTP needs the device; HOG runs on it too when it is there, else on
    // the CPU (--no-dtp needs no adapter at all).
    let model = dtp.as_ref().map(|(_, m)| m);
    let gpu = model.map(|_| global.gpu()).transpose()?;
    let config = OnlineConfig {
        detector: DetectorSpec::Builtin,
        flow: FlowBackend::Farneback,
        // The length filter is for training samples; a forecast needs no
        // long track, so the CSV keeps every track the frames show.
        params: AnnotateParams {
            min_steps: 1,
            ..AnnotateParams::default()
        },
        ..OnlineConfig::new(10.0)
    };
    let opts = VideoOptions {
        max_frames: Some(args.frames),
        render: Some(frames_dir.clone()),
        ..VideoOptions::new(clip)
    };
    let summary = run_video(gpu.as_ref(), &opts, &config, model, None)?;
    let csv = out.join("forecasts.csv");
    write_atomic(&csv, forecasts_csv(&summary.forecasts).as_bytes())?;
    let tracks = out.join("tracks.txt");
    write_atomic(&tracks, format_mot(&summary.tracks).as_bytes())?;
    let strip = out.join("strip.png");
    write_strip(&frames_dir, &strip, summary.steps)?;
    eprint!("{}", summary.latency.table(true));
    println!(
        "{} steps, {} tracks, {} forecasts in {:.1} s\nwrote {}, {}, {} (4 frames side by side) \
         and {}/step_*.png",
        summary.steps,
        {
            let mut ids: Vec<i64> = summary.tracks.iter().map(|r| r.id).collect();
            ids.sort_unstable();
            ids.dedup();
            ids.len()
        },
        summary.forecasts.len(),
        summary.seconds,
        csv.display(),
        tracks.display(),
        strip.display(),
        frames_dir.display()
    );
    Ok(())
}

/// Four rendered steps from the second half of the run, side by side at half size.
fn write_strip(dir: &std::path::Path, path: &std::path::Path, steps: u64) -> Result<()> {
    let picks: Vec<u64> = (0..4)
        .map(|i| steps / 2 + i * (steps / 2).max(1) / 4)
        .collect();
    let mut tiles = Vec::new();
    for s in picks {
        let p = dir.join(format!("step_{s:05}.png"));
        let img = image::open(&p)
            .map_err(|e| Error::file(&p, e.to_string()))?
            .to_rgb8();
        tiles.push(image::imageops::resize(
            &img,
            img.width() / 2,
            img.height() / 2,
            image::imageops::FilterType::Triangle,
        ));
    }
    let (w, h) = (tiles[0].width(), tiles[0].height());
    let mut strip = image::RgbImage::new(w * tiles.len() as u32, h);
    for (i, t) in tiles.iter().enumerate() {
        image::imageops::replace(&mut strip, t, (i as u32 * w) as i64, 0);
    }
    crate::data::atomic::write_png(path, &strip)
}
