//! `dtp demo`: the main job on an embedded default that runs offline. The
//! clip is 4 s of OpenCV's `vtest.avi` (pedestrians in a hall, 768x576,
//! 10 fps, frames 720-759: inside the last 30% of the video, which the
//! shipped model never saw); its tracks were made by the project's own
//! annotator (`dtp detect` with the built-in HOG detector, then `dtp
//! track`); flow is the built-in Farneback method. The DTP model is the one
//! shipped in models/dtp_vtest.safetensors, trained by `dtp train` on the
//! first 70% of the video (models/README.md).

use std::path::PathBuf;

use crate::cli::Global;
use crate::data::atomic::write_atomic;
use crate::data::forecasts::forecasts_csv;
use crate::error::{Error, Result};
use crate::flow::FlowBackend;
use crate::pipeline::run::{run, RunOptions};
use crate::pipeline::source::OnCorrupt;

const CLIP: &[u8] = include_bytes!("../../assets/demo/vtest_heldout.mp4");
const TRACKS: &[u8] = include_bytes!("../../assets/demo/heldout_tracks.txt");
const DTP: &[u8] = include_bytes!("../../models/dtp_vtest.safetensors");

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder: forecasts.csv, frames/step_NNNNN.png and strip.png.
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
    std::fs::create_dir_all(&frames_dir).map_err(|e| Error::io(&frames_dir, e))?;
    let clip = out.join("vtest_heldout.mp4");
    let tracks = out.join("tracks.txt");
    write_atomic(&clip, CLIP)?;
    write_atomic(&tracks, TRACKS)?;
    let dtp_weights = match (&args.dtp_weights, args.no_dtp) {
        (_, true) => None,
        (Some(w), false) => Some(w.clone()),
        (None, false) => {
            let shipped = out.join("dtp_vtest.safetensors");
            write_atomic(&shipped, DTP)?;
            Some(shipped)
        }
    };
    eprintln!(
        "demo: {} frames of vtest.avi (held out from training), HOG + DeepSORT tracks, \
         Farneback flow, {}",
        args.frames,
        match &dtp_weights {
            Some(w) => format!("DTP {} (red), CV (green), CA (blue)", w.display()),
            None => "CV and CA only".to_string(),
        }
    );
    // Only DTP needs the device.
    let gpu = dtp_weights.as_ref().map(|_| global.gpu()).transpose()?;
    let summary = run(
        gpu.as_ref(),
        &RunOptions {
            video: clip,
            tracks,
            flow: FlowBackend::Farneback,
            dtp_weights,
            max_frames: Some(args.frames),
            render: Some(frames_dir.clone()),
            fps: None,
            on_corrupt: OnCorrupt::Stop,
        },
    )?;
    let csv = out.join("forecasts.csv");
    write_atomic(&csv, forecasts_csv(&summary.forecasts).as_bytes())?;
    let strip = out.join("strip.png");
    write_strip(&frames_dir, &strip, summary.steps)?;
    println!(
        "{} steps, {} forecasts in {:.1} s\nwrote {}, {} (4 frames side by side) and {}/step_*.png",
        summary.steps,
        summary.forecasts.len(),
        summary.seconds,
        csv.display(),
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
