//! `dtp eval`: the whole pipeline (decode, flow, crops, ResNet-18, head) over
//! JAAD videos, scored against the annotated future boxes. The samples are
//! exactly those of `dtp baselines` (SPEC.md "JAAD protocol": labelled
//! tracks, occluded and small boxes dropped, 25 consecutive steps); each is
//! matched to the pipeline's forecast for the same pedestrian at the same
//! step. CV and CA come out of the pipeline too, so on the samples that all
//! get a forecast their rows equal `dtp baselines`'s. With `--fpl-weights`
//! FPL forecasts in the same pass (`pipeline::fpl`); each method's row is
//! over the samples it forecast.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::baselines::{print_table, Row};
use super::protocol::ProtocolArgs;
use crate::cli::Global;
use crate::data::poses::read_poses;
use crate::data::splits::Split;
use crate::data::tracks::jaad_boxes;
use crate::error::{Error, Result};
use crate::flow::FlowBackend;
use crate::models::fpl::{Fpl, FplStream};
use crate::models::DtpModel;
use crate::pipeline::fpl::FplSetup;
use crate::pipeline::render::VIDEO_EXTENSIONS;
use crate::pipeline::run::{run_with_tracks, RunOptions};
use crate::pipeline::source::OnCorrupt;
use crate::trajectory::{CvParams, MetricsAccumulator};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Directory of JAAD 2.0 annotation files (`video_0001.xml`, ...).
    #[arg(long, value_name = "DIR")]
    pub jaad_annotations: PathBuf,
    /// Directory of the videos, named as the annotations (`video_0001.mp4`).
    #[arg(long, value_name = "DIR")]
    pub videos: PathBuf,
    /// `farneback` (built in, the default) or `flownet2css:W`;
    /// flow feeds only DTP, so it needs --dtp-weights of a flow model.
    #[arg(long)]
    pub flow: Option<FlowBackend>,
    /// DTP ResNet-18 weights; without them only CV and CA are evaluated.
    #[arg(long)]
    pub dtp_weights: Option<PathBuf>,
    /// FPL weights (`dtp train --model fpl`): an FPL row beside the others.
    /// Its ego stream reads --flow's flow, its pose stream --poses.
    #[arg(long)]
    pub fpl_weights: Option<PathBuf>,
    /// Folder of `dtp pose` files, one per video (`video_0001.csv`, made
    /// with `--tracks` the video's JAAD XML), for an FPL model with the
    /// pose stream.
    #[arg(long, value_name = "DIR", requires = "fpl_weights")]
    pub poses: Option<PathBuf>,
    /// Videos to evaluate on: test 250-346 (the paper's), train, val (needs --fold), all.
    #[arg(long, value_enum, default_value = "test")]
    pub split: Split,
    /// Fold 1..=5 for `--split train|val`.
    #[arg(long, value_name = "K", value_parser = crate::cli::bounded::range(1_u8, 5_u8))]
    pub fold: Option<u8>,
    /// Track labels to use, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "pedestrian")]
    pub labels: Vec<String>,
    /// A frame that cannot be decoded: `stop` or `skip` (see `dtp forecast`).
    #[arg(long, value_enum, default_value = "stop")]
    pub on_corrupt: OnCorrupt,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Report {
    split: &'static str,
    /// Videos of the split with annotations, and those found and run.
    videos: usize,
    videos_run: usize,
    /// Protocol samples of the videos run, and those the pipeline forecast.
    samples: usize,
    forecast: usize,
    rows: Vec<Row>,
}

/// `DIR/NAME.mp4`, or another video extension.
fn find_video(dir: &Path, name: &str) -> Option<PathBuf> {
    VIDEO_EXTENSIONS
        .iter()
        .map(|e| dir.join(format!("{name}.{e}")))
        .find(|p| p.is_file())
}

pub fn run(args: Args, global: &Global) -> Result<()> {
    if !args.videos.is_dir() {
        return Err(Error::file(&args.videos, "not a directory of videos"));
    }
    let protocol = ProtocolArgs {
        jaad: args.jaad_annotations.clone(),
        fold: args.fold,
        labels: args.labels.clone(),
        cv_steps: CvParams::DEFAULT_STEPS,
        fps: 30.0,
        min_height: 50.0,
        keep_occluded: false,
    };
    let loaded = protocol.load(args.split)?;
    let model = args
        .dtp_weights
        .as_deref()
        .map(DtpModel::load)
        .transpose()?;
    let fpl = args.fpl_weights.as_deref().map(Fpl::load).transpose()?;
    if let (Some(f), Some(w)) = (&fpl, &args.fpl_weights) {
        // Refused before any video is decoded.
        FplSetup::check_poses(f, args.poses.is_some(), w)?;
    }
    let fpl_flow = fpl
        .as_ref()
        .is_some_and(|f| f.streams().contains(FplStream::Ego));
    match (&model, &args.flow) {
        (None, Some(flow)) if !fpl_flow => {
            return Err(Error::Invalid(format!(
                "--flow {flow} has no effect without --dtp-weights or an FPL model with the \
                 ego stream: flow feeds only those (CV and CA come from the annotations); drop \
                 --flow or give --dtp-weights"
            )))
        }
        (Some(m), Some(flow)) if m.input == crate::models::dtp::DtpInput::Rgb && !fpl_flow => {
            return Err(Error::Invalid(format!(
                "--flow {flow} has no effect with an RGB-input model (it reads RGB crops, \
                 not flow); drop --flow"
            )))
        }
        _ => {}
    }
    if model.is_none() && fpl.is_none() {
        eprintln!("no --dtp-weights or --fpl-weights: evaluating CV and CA only");
    }
    let flow = args.flow.clone().unwrap_or(FlowBackend::Farneback);
    // Only DTP and FPL need the device.
    let gpu = (model.is_some() || fpl.is_some())
        .then(|| global.gpu())
        .transpose()?;
    let mut acc = [(); 4].map(|()| MetricsAccumulator::new());
    let (mut videos_run, mut samples, mut forecast) = (0, 0, 0);
    let mut missing = Vec::new();
    for (vi, video) in loaded.videos.iter().enumerate() {
        let Some(path) = find_video(&args.videos, &video.name) else {
            missing.push(video.name.clone());
            continue;
        };
        eprintln!("{}: {}", video.name, path.display());
        let fpl = match (&fpl, &args.fpl_weights) {
            (Some(f), Some(w)) => {
                let poses = args
                    .poses
                    .as_ref()
                    .map(|dir| read_poses(dir.join(format!("{}.csv", video.name))))
                    .transpose()?;
                Some(FplSetup::new(f.clone(), poses, w)?)
            }
            _ => None,
        };
        let opts = RunOptions {
            flow: flow.clone(),
            on_corrupt: args.on_corrupt,
            fpl,
            ..RunOptions::new(&path, &video.path)
        };
        let boxes = jaad_boxes(video, Some(&protocol.labels));
        let summary = run_with_tracks(
            gpu.as_ref(),
            &opts,
            model.as_ref(),
            &boxes,
            Some((video.width, video.height)),
        )?;
        videos_run += 1;
        let by_key: HashMap<(i64, u64), _> = summary
            .forecasts
            .iter()
            .map(|f| ((f.id, f.step), f))
            .collect();
        for s in loaded.samples.iter().filter(|s| s.video == vi as u32) {
            samples += 1;
            let Some(f) = by_key.get(&(s.track as i64 + 1, s.step as u64)) else {
                continue;
            };
            forecast += 1;
            acc[0].add(&f.cv, &s.future);
            acc[1].add(&f.ca, &s.future);
            if let Some(d) = &f.dtp {
                acc[2].add(d, &s.future);
            }
            if let Some(p) = &f.fpl {
                acc[3].add(p, &s.future);
            }
        }
    }
    if !missing.is_empty() {
        eprintln!(
            "warning: no video in {} for {} of the {} annotated videos: {}",
            args.videos.display(),
            missing.len(),
            loaded.videos.len(),
            missing.join(", ")
        );
    }
    if videos_run == 0 {
        return Err(Error::file(
            &args.videos,
            format!(
                "none of the {} videos of split `{}` is here (looked for {}.mp4, ...)",
                loaded.videos.len(),
                args.split.name(),
                loaded.videos[0].name
            ),
        ));
    }
    let names = ["CV", "CA", "DTP", "FPL"];
    let rows: Vec<Row> = names
        .iter()
        .zip(&acc)
        .filter(|(name, _)| match **name {
            "DTP" => model.is_some(),
            "FPL" => fpl.is_some(),
            _ => true,
        })
        .map(|(&method, a)| Row::new(method, &a.finish(), false))
        .collect();
    let report = Report {
        split: args.split.name(),
        videos: loaded.videos.len(),
        videos_run,
        samples,
        forecast,
        rows,
    };
    if args.json {
        let text = serde_json::to_string_pretty(&report)
            .map_err(|e| Error::Invalid(format!("json: {e}")))?;
        println!("{text}");
        return Ok(());
    }
    println!(
        "JAAD {} ({}): {} of {} videos run, {} samples, {} forecast; flow {}, {}{}",
        report.split,
        loaded.subset.describe(),
        report.videos_run,
        report.videos,
        report.samples,
        report.forecast,
        flow,
        if model.is_some() {
            "DTP"
        } else {
            "no DTP weights"
        },
        match &fpl {
            Some(f) => format!(", FPL ({}, {})", f.streams(), f.target.name()),
            None => String::new(),
        }
    );
    print_table(&report.rows);
    Ok(())
}
