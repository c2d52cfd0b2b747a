//! The run's persistent state and its file: the settings a resumed run
//! must share, where the run is (epoch, position, lr, plateau, history),
//! and checkpoint.safetensors (the model, Adam's moments and both as
//! metadata). Also the plain weights files (best.safetensors) with the
//! metadata `dtp forecast` reads.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{AdamState, Trainer};
use crate::error::{Error, Result};
use crate::models::weights::{save_with_metadata, SaveDtype, Weights};
use crate::models::{DtpInput, DtpTarget, ResNet18};
use crate::tensor::Tensor;
use crate::trajectory::Metrics;

/// The training crops: the paper's random window, or the forecaster's crops.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Augment {
    /// Crops at --crop-size, then a random --input-size window (the same for
    /// all flows of a stack).
    RandomCrop,
    /// Crops at --input-size, exactly what `dtp forecast` feeds.
    None,
}

/// Validation metrics of one epoch, DTP and CV on the same samples, in
/// 1280x720 pixels (MSE: mean squared Euclidean error over k = 1..=15).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Validation {
    pub samples: u64,
    pub mse: f64,
    pub de5: f64,
    pub de10: f64,
    pub de15: f64,
    pub cv_mse: f64,
    pub cv_de5: f64,
    pub cv_de10: f64,
    pub cv_de15: f64,
}

impl Validation {
    /// A model's metrics beside CV's on the same samples.
    pub fn new(model: &Metrics, cv: &Metrics) -> Validation {
        Validation {
            samples: model.samples,
            mse: model.mse,
            de5: model.de5(),
            de10: model.de10(),
            de15: model.de15(),
            cv_mse: cv.mse,
            cv_de5: cv.de5(),
            cv_de10: cv.de10(),
            cv_de15: cv.de15(),
        }
    }

    /// The end of an epoch's progress line.
    pub fn summary(&self) -> String {
        format!(
            "validation MSE {:.3} DE@5/10/15 {:.2}/{:.2}/{:.2} (CV {:.3}, {:.2}/{:.2}/{:.2})",
            self.mse,
            self.de5,
            self.de10,
            self.de15,
            self.cv_mse,
            self.cv_de5,
            self.cv_de10,
            self.cv_de15
        )
    }
}

/// One line of log.jsonl.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// 1-based.
    pub epoch: usize,
    /// Mean of the batches' losses (MSE over the 30 outputs).
    pub train_loss: f64,
    /// The same in the validation's unit (squared Euclidean: 2 x loss).
    pub train_mse: f64,
    pub val: Option<Validation>,
    pub lr: f64,
    pub seconds: f64,
}

/// f64 fields of the run state go into the checkpoint as Rust's shortest
/// round-trip text, so a resumed run gets the very same numbers back.
mod exact_f64 {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&v.to_string())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// The settings a resumed run must share with the run it continues.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct Settings {
    pub(super) seed: u64,
    pub(super) bn: String,
    pub(super) input: DtpInput,
    pub(super) target: DtpTarget,
    #[serde(default)]
    pub(super) zero_fc: bool,
    pub(super) input_size: usize,
    pub(super) crop_size: usize,
    pub(super) augment: Augment,
    pub(super) batch: usize,
    #[serde(with = "exact_f64")]
    pub(super) base_lr: f64,
    pub(super) lr_drop_epoch: Option<usize>,
    pub(super) patience: usize,
    #[serde(with = "exact_f64")]
    pub(super) weight_decay: f64,
    pub(super) flow: String,
    pub(super) samples: usize,
    pub(super) val_samples: usize,
    /// `--val-fraction` (validation tracks taken out of the samples).
    pub(super) val_fraction: Option<f64>,
}

/// Where the run is, written into every checkpoint's metadata.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(super) struct RunState {
    /// 0-based epoch the position refers to (all epochs before it are done).
    pub(super) epoch: usize,
    /// Batches of `epoch` done.
    pub(super) position: usize,
    /// Adam's step count (taken from the trainer when written).
    pub(super) adam_step: u64,
    #[serde(with = "exact_f64")]
    pub(super) lr: f64,
    /// Sum of the losses of `epoch`'s batches so far.
    #[serde(with = "exact_f64")]
    pub(super) loss_sum: f64,
    /// Seconds spent in `epoch` so far.
    #[serde(with = "exact_f64")]
    pub(super) seconds: f64,
    /// 1-based epoch of best.safetensors (0: none yet).
    pub(super) best_epoch: usize,
    pub(super) plateau: Plateau,
    pub(super) history: Vec<EpochRecord>,
}

impl RunState {
    /// A run that has not trained yet, at `lr`.
    pub(super) fn fresh(lr: f64) -> RunState {
        RunState {
            epoch: 0,
            position: 0,
            adam_step: 0,
            lr,
            loss_sum: 0.0,
            seconds: 0.0,
            best_epoch: 0,
            plateau: Plateau::default(),
            history: Vec::new(),
        }
    }

    /// Records a finished epoch and moves to the start of the next.
    pub(super) fn end_epoch(&mut self, record: EpochRecord) {
        self.history.push(record);
        self.epoch += 1;
        self.position = 0;
        self.loss_sum = 0.0;
        self.seconds = 0.0;
    }
}

/// The best score so far and the plateau rule: lr drops once, after
/// `patience` epochs in a row without a better score.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plateau {
    #[serde(with = "exact_f64")]
    pub best: f64,
    /// Epochs since the best.
    pub stale: usize,
    pub dropped: bool,
}

impl Default for Plateau {
    fn default() -> Self {
        Plateau {
            best: f64::INFINITY,
            stale: 0,
            dropped: false,
        }
    }
}

impl Plateau {
    /// Records an epoch's score; true when it is the best so far.
    pub fn observe(&mut self, score: f64) -> bool {
        if score < self.best {
            self.best = score;
            self.stale = 0;
            true
        } else {
            self.stale += 1;
            false
        }
    }

    /// Whether lr drops now (true once at most).
    pub fn drop_now(&mut self, patience: usize) -> bool {
        let drop = !self.dropped && self.stale >= patience;
        self.dropped |= drop;
        drop
    }
}

const FORMAT: &str = "dtp-train-checkpoint-1";
/// What the RNG state is: nothing to store beyond seed, epoch and position.
const RNG: &str = "chacha8 seeded by (seed, epoch) for the order, (seed, epoch, sample) for crops";

/// Safetensors with `metadata`, written atomically (fsync + rename).
pub(super) fn save_tensors(
    path: &Path,
    tensors: &[(String, &Tensor)],
    metadata: HashMap<String, String>,
) -> Result<()> {
    crate::models::weights::check_finite(path, tensors)?;
    save_with_metadata(path, tensors, SaveDtype::F32, Some(metadata))
}

/// Structs as metadata: one key per field, its value as JSON text.
fn to_metadata(value: &impl Serialize, out: &mut HashMap<String, String>) {
    if let serde_json::Value::Object(map) = serde_json::to_value(value).expect("plain data") {
        for (k, v) in map {
            out.insert(k, v.to_string());
        }
    }
}

fn from_metadata<T: for<'de> Deserialize<'de>>(
    path: &Path,
    meta: &HashMap<String, String>,
) -> Result<T> {
    let mut map = serde_json::Map::new();
    for (k, v) in meta {
        if let Ok(v) = serde_json::from_str(v) {
            map.insert(k.clone(), v);
        }
    }
    serde_json::from_value(serde_json::Value::Object(map))
        .map_err(|e| Error::file(path, format!("checkpoint metadata: {e}")))
}

pub(super) fn write_checkpoint(
    path: &Path,
    trainer: &Trainer,
    settings: &Settings,
    state: &RunState,
) -> Result<()> {
    let model = trainer.model()?;
    let adam = trainer.adam_state()?;
    let mut tensors: Vec<(String, &Tensor)> = model.named_tensors();
    let moments: Vec<(String, &Tensor)> = adam
        .m
        .iter()
        .map(|(n, t)| (format!("adam.m.{n}"), t))
        .chain(adam.v.iter().map(|(n, t)| (format!("adam.v.{n}"), t)))
        .collect();
    tensors.extend(moments);
    let mut meta = HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        ("rng".to_string(), RNG.to_string()),
    ]);
    to_metadata(settings, &mut meta);
    let state = RunState {
        adam_step: adam.step,
        ..state.clone()
    };
    to_metadata(&state, &mut meta);
    save_tensors(path, &tensors, meta)
}

/// A checkpoint: the model, Adam's state, the settings and where it was.
/// Reads a checkpoint as `--resume` does and keeps nothing: its errors
/// (for the readers' fuzz loop in tests/train_cli.rs).
pub fn check_checkpoint(path: &Path) -> Result<()> {
    read_checkpoint(path).map(drop)
}

pub(super) fn read_checkpoint(path: &Path) -> Result<(ResNet18, AdamState, Settings, RunState)> {
    let w = Weights::open(path)?;
    let meta = w.metadata();
    if meta.get("format").map(String::as_str) != Some(FORMAT) {
        return Err(Error::file(
            path,
            format!("not a `dtp train` checkpoint (metadata format {FORMAT} missing)"),
        ));
    }
    let settings: Settings = from_metadata(path, meta)?;
    let state: RunState = from_metadata(path, meta)?;
    let model = ResNet18::from_weights(&w)?;
    let mut m = Vec::new();
    let mut v = Vec::new();
    let mut names: Vec<&str> = w.keys().collect();
    names.sort_unstable();
    for name in names {
        if let Some(n) = name.strip_prefix("adam.m.") {
            m.push((n.to_string(), w.tensor_any(name)?));
        } else if let Some(n) = name.strip_prefix("adam.v.") {
            v.push((n.to_string(), w.tensor_any(name)?));
        }
    }
    w.finish()?;
    // The trainer wants them in its own order; it checks names and shapes.
    let order: HashMap<String, usize> = model
        .named_tensors()
        .into_iter()
        .enumerate()
        .map(|(i, (n, _))| (n, i))
        .collect();
    let rank = |n: &String| order.get(n).copied().unwrap_or(usize::MAX);
    m.sort_by_key(|(n, _)| rank(n));
    v.sort_by_key(|(n, _)| rank(n));
    let adam = AdamState {
        step: state.adam_step,
        m,
        v,
    };
    Ok((model, adam, settings, state))
}
