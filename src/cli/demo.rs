//! `dtp demo`: the main job on an embedded default that runs offline. The
//! clip is the first 4 s of OpenCV's `vtest.avi` (pedestrians in a hall,
//! 768x576, 10 fps); its tracks were made by the project's own annotator
//! (`dtp detect` with the built-in HOG detector, then `dtp track`); flow is
//! the built-in Farneback method. Without DTP weights it forecasts CV and CA.

use std::path::PathBuf;

use crate::cli::Global;
use crate::error::{Error, Result};
use crate::flow::FlowBackend;
use crate::models::weights::write_atomic;
use crate::pipeline::run::{forecasts_csv, run, RunOptions};
use crate::pipeline::source::OnCorrupt;

const CLIP: &[u8] = include_bytes!("../../assets/demo/vtest_clip.mp4");
const TRACKS: &[u8] = include_bytes!("../../assets/demo/tracks.txt");

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder: forecasts.csv, frames/step_NNNNN.png and strip.png.
    #[arg(short, long, default_value = "demo_out")]
    pub output: PathBuf,
    /// Source frames to process (the clip has 40).
    #[arg(long, default_value_t = 20)]
    pub frames: u64,
    /// DTP ResNet-18 weights, if you have them.
    #[arg(long)]
    pub dtp_weights: Option<PathBuf>,
}

pub fn run_cli(args: Args, global: &Global) -> Result<()> {
    let out = &args.output;
    let frames_dir = out.join("frames");
    std::fs::create_dir_all(&frames_dir).map_err(|e| Error::io(&frames_dir, e))?;
    let clip = out.join("vtest_clip.mp4");
    let tracks = out.join("tracks.txt");
    write_atomic(&clip, CLIP)?;
    write_atomic(&tracks, TRACKS)?;
    eprintln!(
        "demo: {} frames of vtest.avi, HOG + DeepSORT tracks, Farneback flow{}",
        args.frames,
        if args.dtp_weights.is_some() {
            ", DTP"
        } else {
            "; no DTP weights, so CV and CA only"
        }
    );
    let gpu = global.gpu()?;
    let summary = run(
        &gpu,
        &RunOptions {
            video: clip,
            tracks,
            flow: FlowBackend::Farneback,
            dtp_weights: args.dtp_weights.clone(),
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
    strip
        .save(path)
        .map_err(|e| Error::file(path, e.to_string()))
}
