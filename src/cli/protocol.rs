//! Options shared by the commands that read JAAD through the protocol
//! (`baselines`, `dataset`).

use std::path::PathBuf;

use crate::data::jaad::{jaad_samples, read_jaad_dir, JaadParams, JaadVideo};
use crate::data::samples::SampleParams;
use crate::data::splits::{Split, Subset};
use crate::error::{Error, Result};
use crate::trajectory::{CvParams, Sample};

#[derive(clap::Args, Debug, Clone)]
pub struct ProtocolArgs {
    /// Directory of JAAD 2.0 annotation files (`video_0001.xml`, ...), or one file.
    #[arg(long, value_name = "DIR")]
    pub jaad: PathBuf,

    /// Fold 1..=5 of the training videos: `--split train` then leaves out its
    /// validation videos, `--split val` takes only them.
    #[arg(long, value_name = "K")]
    pub fold: Option<u8>,

    /// Track labels to use, comma-separated (JAAD has pedestrian, ped, people).
    #[arg(long, value_delimiter = ',', default_value = "pedestrian")]
    pub labels: Vec<String>,

    /// K, the number of last differences the CV velocity averages (1..=9).
    #[arg(long, value_name = "K", default_value_t = CvParams::DEFAULT_STEPS, value_parser = crate::cli::bounded::range(1_usize, 9_usize))]
    pub cv_steps: usize,

    /// Frame rate of the annotated videos (JAAD: 30).
    #[arg(long, default_value_t = 30.0, value_parser = crate::cli::bounded::range(0.1_f64, 1000.0_f64))]
    pub fps: f64,

    /// Boxes whose height after scaling to 1280x720 is at most this many
    /// pixels are dropped.
    #[arg(long, value_name = "PX", default_value_t = 50.0, value_parser = crate::cli::bounded::range(0.0_f32, 720.0_f32))]
    pub min_height: f32,

    /// Keep boxes marked occluded (the protocol drops them).
    #[arg(long)]
    pub keep_occluded: bool,
}

/// The videos of the chosen subset and their samples.
pub struct Loaded {
    pub subset: Subset,
    pub videos: Vec<JaadVideo>,
    pub samples: Vec<Sample>,
    pub cv: CvParams,
    /// Tracks with one of the labels.
    pub tracks: usize,
}

impl ProtocolArgs {
    pub fn params(&self) -> JaadParams {
        JaadParams {
            labels: self.labels.clone(),
            fps: self.fps,
            samples: SampleParams {
                min_height: self.min_height,
                drop_occluded: !self.keep_occluded,
                ..SampleParams::default()
            },
        }
    }

    pub fn load(&self, split: Split) -> Result<Loaded> {
        let subset = Subset::new(split, self.fold)?;
        let cv = CvParams::new(self.cv_steps)?;
        let labels: Vec<String> = self
            .labels
            .iter()
            .map(|l| l.trim().to_string())
            .filter(|l| !l.is_empty())
            .collect();
        if labels.is_empty() {
            return Err(Error::Invalid("--labels: no label given".into()));
        }
        let params = JaadParams {
            labels,
            ..self.params()
        };
        let dir = read_jaad_dir(&self.jaad)?;
        let found = dir.videos.len();
        // A label no annotation file has is a typo, not a split without it.
        let known: std::collections::BTreeSet<&str> = dir
            .videos
            .iter()
            .flat_map(|v| v.tracks.iter().map(|t| t.track.label.as_str()))
            .collect();
        let unknown = params.labels.iter().find(|l| !known.contains(l.as_str()));
        if let (Some(l), false) = (unknown, known.is_empty()) {
            return Err(Error::Invalid(format!(
                "--labels: unknown label `{l}`: the tracks of {} are labelled {}",
                self.jaad.display(),
                known.iter().copied().collect::<Vec<_>>().join(", ")
            )));
        }
        let videos: Vec<JaadVideo> = dir
            .videos
            .into_iter()
            .filter(|v| subset.contains(v.number))
            .collect();
        if videos.is_empty() {
            return Err(Error::Invalid(format!(
                "{}: none of its {found} videos is in split `{}` ({})",
                self.jaad.display(),
                split.name(),
                subset.describe()
            )));
        }
        for l in &params.labels {
            if !videos
                .iter()
                .any(|v| v.tracks.iter().any(|t| t.track.label == *l))
            {
                log::warn!("label `{l}`: no track has it in split `{}`", split.name());
            }
        }
        let tracks = videos
            .iter()
            .map(|v| v.tracks_labelled(&params.labels).count())
            .sum();
        let samples = jaad_samples(&videos, &params)?;
        Ok(Loaded {
            subset,
            videos,
            samples,
            cv,
            tracks,
        })
    }
}
