//! `dtp train --model fpl`'s loop (docs/fpl.md, "Training"): the same
//! shape as DTP's (`train::run`): batches shuffled by (seed, epoch),
//! validation every epoch beside CV, the best epoch's weights, checkpoints
//! (also mid-epoch), resume, progress, log.jsonl and loss.png, test.json;
//! with FPL's recipe: Adam with coupled L2, lr halved after 5/17, 10/17 and
//! 15/17 of the run's batches (FPL's 5k, 10k and 15k of 17k iterations).
//!
//! The streams of every sample are computed once at the start (ego-motion
//! files into the cache), normalised with the training samples' per-channel
//! statistics, and kept in memory: a JAAD fold's 16k samples with all three
//! streams are some 50 MB.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::checkpoint::{EpochRecord, RunState, Validation};
use super::data::{find_videos, read_samples, split_by_track, TrainSample};
use super::egomotion::{sample_ego, EgoCache, EgoTable};
use super::fpl::{FplTrainer, FPL_ADAM};
use super::fpl_data::{channel_stats, sample_loc, target};
use super::fpl_pose::{read_pose_files, sample_pose, JaadIds};
use super::run::{epoch_order, write_log};
use crate::data::poses::Poses;

use super::score::TestReport;
use crate::data::lock::FolderLock;
use crate::data::progress::{clock, Progress};
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::flow::FlowBackend;
use crate::models::fpl::{
    forecast, Fpl, FplNorm, FplStream, FplStreams, FplTarget, Stats, FPL_OUT, TARGET_LEN,
};
use crate::models::DtpInput;
use crate::ops::train::adam::AdamConfig;
use crate::ops::Backend;
use crate::tensor::Tensor;
use crate::trajectory::{
    constant_acceleration, constant_velocity, CaParams, CvParams, MetricsAccumulator, FUTURE, PAST,
};

pub struct FplOptions {
    pub samples: PathBuf,
    pub val_samples: Option<PathBuf>,
    pub val_fraction: Option<f64>,
    pub test_samples: Option<PathBuf>,
    /// Needed for the ego stream (the grid flow of the samples' videos).
    pub videos: Option<PathBuf>,
    pub flow: FlowBackend,
    /// Needed for the pose stream (`dtp pose`'s CSV, one per video).
    pub poses: Option<PathBuf>,
    /// JAAD annotations, when the samples are JAAD's: their order numbers
    /// `dtp pose`'s tracks.
    pub jaad: Option<PathBuf>,
    pub streams: FplStreams,
    pub target: FplTarget,
    /// FPL weights to start from (fine-tuning keeps their normalisation);
    /// without, Chainer's initialisation with the seed.
    pub init: Option<PathBuf>,
    pub output: PathBuf,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub seed: u64,
    /// Default OUTDIR/cache.
    pub cache: Option<PathBuf>,
    pub resume: bool,
    pub checkpoint_every: Option<usize>,
    pub stop_after_batches: Option<usize>,
}

/// What a resumed run must share with the one it continues.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct FplSettings {
    init: String,
    seed: u64,
    streams: String,
    target: String,
    batch: usize,
    epochs: usize,
    base_lr: String,
    weight_decay: String,
    flow: String,
    samples: usize,
    val_samples: usize,
    val_fraction: Option<f64>,
}

/// Fractions of the run's batches after which lr halves (FPL: 5k, 10k and
/// 15k of 17k iterations).
const HALVINGS: [f64; 3] = [5.0 / 17.0, 10.0 / 17.0, 15.0 / 17.0];

/// lr at 0-based batch `done` of a run of `total` batches.
pub fn fpl_lr(base: f64, done: usize, total: usize) -> f64 {
    let n = HALVINGS
        .iter()
        .filter(|&&f| done as f64 >= f * total as f64)
        .count();
    base * 0.5f64.powi(n as i32)
}

/// One set of samples with its streams, `[stream][sample]` each
/// `dim * PAST` values, channel-major.
struct Prepared {
    samples: Vec<TrainSample>,
    streams: Vec<Vec<Vec<f32>>>,
}

impl Prepared {
    /// The streams of `picked` as `[n, D, PAST]` tensors, in the network's order.
    fn inputs(&self, streams: &FplStreams, picked: &[usize]) -> Result<Vec<Tensor>> {
        streams
            .iter()
            .zip(&self.streams)
            .map(|(s, rows)| {
                let mut data = Vec::with_capacity(picked.len() * s.dim() * PAST);
                for &i in picked {
                    data.extend_from_slice(&rows[i]);
                }
                Tensor::new(vec![picked.len(), s.dim(), PAST], data)
            })
            .collect()
    }
}

/// The raw streams of `samples` (from `file`), before normalisation.
/// What the pose stream reads: each video's poses and frame rate.
#[derive(Default)]
struct PoseInputs {
    poses: BTreeMap<String, (Poses, f64)>,
    ids: JaadIds,
}

fn raw_streams(
    samples: &[TrainSample],
    file: &Path,
    streams: &FplStreams,
    ego: &BTreeMap<String, EgoTable>,
    pose: &PoseInputs,
) -> Result<Vec<Vec<Vec<f32>>>> {
    streams
        .iter()
        .map(|s| {
            samples
                .iter()
                .map(|x| match s {
                    FplStream::Loc => Ok(sample_loc(x).concat()),
                    FplStream::Ego => {
                        let table = ego.get(&x.video).ok_or_else(|| {
                            Error::line(
                                file,
                                x.line,
                                format!("no ego-motion for video {}", x.video),
                            )
                        })?;
                        Ok(sample_ego(table, x, file)?.concat())
                    }
                    FplStream::Pose => {
                        let (poses, fps) = pose.poses.get(&x.video).ok_or_else(|| {
                            Error::line(file, x.line, format!("no poses for video {}", x.video))
                        })?;
                        Ok(sample_pose(poses, *fps, x, file, &pose.ids)?.concat())
                    }
                })
                .collect()
        })
        .collect()
}

/// FPL, CV and CA errors (1280x720 pixels) of the model on `set`.
fn evaluate(
    trainer: &mut FplTrainer,
    set: &Prepared,
    (streams, target): (&FplStreams, FplTarget),
    std: [f32; 2],
) -> Result<[MetricsAccumulator; 3]> {
    let mut acc = [(); 3].map(|()| MetricsAccumulator::new());
    let (cv_params, ca_params) = (CvParams::default(), CaParams::default());
    let all: Vec<usize> = (0..set.samples.len()).collect();
    for part in all.chunks(1024) {
        let out = trainer.predict(&set.inputs(streams, part)?)?;
        for (j, &i) in part.iter().enumerate() {
            let s = &set.samples[i];
            let y = &out.data()[j * TARGET_LEN..(j + 1) * TARGET_LEN];
            acc[0].add(&forecast(&s.past, target, std, y), &s.future);
            acc[1].add(&constant_velocity(&s.past, &cv_params), &s.future);
            acc[2].add(&constant_acceleration(&s.past, &ca_params), &s.future);
        }
    }
    Ok(acc)
}

fn validation(acc: &[MetricsAccumulator; 3]) -> Validation {
    Validation::new(&acc[0].finish(), &acc[1].finish())
}

const SETTINGS_KEY: &str = "fpl_run_settings";
const STATE_KEY: &str = "fpl_run_state";

/// A run-loop key of the checkpoint's metadata.
fn from_key<T: for<'de> Deserialize<'de>>(
    path: &Path,
    meta: &HashMap<String, String>,
    key: &str,
) -> Result<T> {
    let text = meta
        .get(key)
        .ok_or_else(|| Error::file(path, format!("checkpoint metadata `{key}` missing")))?;
    serde_json::from_str(text)
        .map_err(|e| Error::file(path, format!("checkpoint metadata `{key}`: {e}")))
}

/// The run loop's keys in the trainer's state file (`save_state`).
fn write_checkpoint(
    path: &Path,
    trainer: &FplTrainer,
    settings: &FplSettings,
    state: &RunState,
) -> Result<()> {
    // Two keys of JSON: flattened, their fields would meet the weights'
    // own metadata (`streams`, `target`).
    let state = RunState {
        adam_step: trainer.steps(),
        ..state.clone()
    };
    let extra = [
        (
            SETTINGS_KEY,
            serde_json::to_string(settings).expect("plain data"),
        ),
        (
            STATE_KEY,
            serde_json::to_string(&state).expect("plain data"),
        ),
    ];
    trainer.save_state(path, &extra)
}

/// The files an FPL run writes in its folder, beside `cache/`.
pub const FPL_RUN_FILES: [&str; 6] = [
    "best.safetensors",
    "checkpoint.safetensors",
    "log.jsonl",
    "loss.png",
    "test.json",
    "validation_tracks.csv",
];

pub struct FplSummary {
    pub history: Vec<EpochRecord>,
    pub best_epoch: usize,
    pub batches: usize,
    pub test: Option<TestReport>,
}

/// The samples of a run: training, validation (may be empty) and test (when given).
struct Sets {
    train: Prepared,
    val: Prepared,
    test: Option<(PathBuf, Prepared)>,
}

/// Reads the samples files and splits validation tracks off as `dtp
/// train` does; the streams are filled in later.
fn read_sets(o: &FplOptions) -> Result<[(PathBuf, Vec<TrainSample>); 3]> {
    // FPL takes no crops: only the box at t must lie in the image, which is
    // the `rgb` input's check.
    let read = |p: &Path| read_samples(p, DtpInput::Rgb);
    let mut train = read(&o.samples)?;
    let mut val = o
        .val_samples
        .as_deref()
        .map(read)
        .transpose()?
        .unwrap_or_default();
    if let Some(f) = o.val_fraction {
        if o.val_samples.is_some() {
            return Err(Error::Invalid(
                "train: --val-fraction takes validation tracks out of --samples; \
                 give it or --val-samples, not both"
                    .into(),
            ));
        }
        (train, val) = split_by_track(train, f, o.seed, &o.samples)?;
    }
    let test = o
        .test_samples
        .as_deref()
        .map(read)
        .transpose()?
        .unwrap_or_default();
    let val_path = o.val_samples.clone().unwrap_or_else(|| o.samples.clone());
    Ok([
        (o.samples.clone(), train),
        (val_path, val),
        (o.test_samples.clone().unwrap_or_default(), test),
    ])
}

fn check_options(o: &FplOptions) -> Result<()> {
    let bad = |m: String| Err(Error::Invalid(format!("train --model fpl: {m}")));
    if o.batch < 2 {
        // A batch norm over one sample's two positions says next to nothing.
        return bad(format!(
            "--batch {}: FPL's batch norms need at least 2 samples",
            o.batch
        ));
    }
    if o.epochs == 0 {
        return bad("--epochs 0: nothing to train".into());
    }
    if !(o.lr.is_finite() && o.lr > 0.0) {
        return bad(format!("--lr {} must be a positive number", o.lr));
    }
    if !(o.weight_decay.is_finite() && o.weight_decay >= 0.0) {
        return bad(format!(
            "--weight-decay {} must be a number >= 0",
            o.weight_decay
        ));
    }
    if !o.streams.contains(FplStream::Loc) {
        return bad(format!(
            "--streams {}: loc is needed, the target is scaled by its deviation",
            o.streams
        ));
    }
    if o.streams.contains(FplStream::Ego) && o.videos.is_none() {
        return bad("--streams with ego needs --videos: the ego-motion is the videos' flow".into());
    }
    if o.streams.contains(FplStream::Pose) && (o.poses.is_none() || o.videos.is_none()) {
        return bad(
            "--streams with pose needs --poses, a folder of `dtp pose` files, and --videos \
             (their frame rates map steps to frames)"
                .into(),
        );
    }
    if o.checkpoint_every == Some(0) {
        return bad("--checkpoint-every 0: give a number of batches".into());
    }
    Ok(())
}

/// The normalisation from the training samples' raw streams: loc by its
/// mean and deviation, ego and pose raw (identity), as FPL feeds them (a
/// per-channel scale would blow up a grid cell that barely moves in the
/// training video, e.g. a static camera's empty corner, into values far out
/// of range wherever a pedestrian later walks through it). The target's
/// scale is the loc stream's x and y deviation.
fn fit_norm(streams: &FplStreams, train: &Prepared) -> Result<FplNorm> {
    let mut norm = FplNorm::identity(streams);
    for (k, s) in streams.iter().enumerate() {
        if s == FplStream::Loc {
            norm.streams[k].1 = channel_stats(&train.streams[k], s.dim(), s.name())?;
        }
    }
    let loc = norm
        .stream(FplStream::Loc)
        .expect("checked: loc is a stream");
    norm.target = Stats {
        mean: vec![0.0; FPL_OUT],
        std: loc.std[..FPL_OUT].to_vec(),
    };
    Ok(norm)
}

fn normalise(streams: &FplStreams, norm: &FplNorm, set: &mut Prepared) {
    for (k, s) in streams.iter().enumerate() {
        let stats = norm.stream(s).expect("every stream has its norm");
        for row in &mut set.streams[k] {
            stats.normalise(row);
        }
    }
}

/// Where the ego and pose streams come from.
struct StreamSources<'a> {
    videos: Option<&'a Path>,
    flow: &'a FlowBackend,
    /// The ego-motion files go under `cache/ego/`.
    cache: &'a Path,
    poses: Option<&'a Path>,
    jaad: Option<&'a Path>,
}

impl StreamSources<'_> {
    /// The ego-motion tables (computed into the cache where missing) and
    /// the poses the samples of `sets` need.
    fn read(
        &self,
        streams: &FplStreams,
        sets: &[(&Path, &[TrainSample])],
        gpu: Option<&Gpu>,
    ) -> Result<(BTreeMap<String, EgoTable>, PoseInputs)> {
        let needs = |s: FplStream, what: &str| -> Result<&Path> {
            self.videos.ok_or_else(|| {
                Error::Invalid(format!("the {} stream needs --videos ({what})", s.name()))
            })
        };
        let mut videos: BTreeMap<String, (PathBuf, u64)> = BTreeMap::new();
        if streams.contains(FplStream::Ego) || streams.contains(FplStream::Pose) {
            let dir = needs(
                if streams.contains(FplStream::Ego) {
                    FplStream::Ego
                } else {
                    FplStream::Pose
                },
                "their flow, or their frame rate",
            )?;
            for &(path, set) in sets {
                let found = find_videos(set, path, dir)?;
                for s in set {
                    let e = videos
                        .entry(s.video.clone())
                        .or_insert_with(|| (found[&s.video].clone(), 0));
                    e.1 = e.1.max(s.step);
                }
            }
        }
        let ego = if streams.contains(FplStream::Ego) {
            EgoCache::open(self.cache, self.flow).tables(&videos, self.flow, gpu)?
        } else {
            BTreeMap::new()
        };
        let pose = if streams.contains(FplStream::Pose) {
            let dir = self.poses.ok_or_else(|| {
                Error::Invalid("the pose stream needs --poses, a folder of `dtp pose` files".into())
            })?;
            let names: Vec<String> = videos.keys().cloned().collect();
            let mut poses = BTreeMap::new();
            for (name, p) in read_pose_files(dir, &names)? {
                let video = &videos[&name].0;
                let fps = crate::data::video::VideoReader::open(video)?
                    .info()
                    .frame_rate
                    .ok_or_else(|| {
                        Error::file(video, "no frame rate: the pose stream needs one")
                    })?;
                poses.insert(name, (p, fps));
            }
            let ids = self
                .jaad
                .map(JaadIds::read)
                .transpose()?
                .unwrap_or_default();
            PoseInputs { poses, ids }
        } else {
            PoseInputs::default()
        };
        Ok((ego, pose))
    }
}

/// FPL weights scored on a samples file beside CV and CA (`dtp train
/// score` with FPL weights).
pub struct FplScoreOptions<'a> {
    pub weights: &'a Path,
    pub samples: &'a Path,
    pub videos: Option<&'a Path>,
    pub flow: &'a FlowBackend,
    pub cache: &'a Path,
    pub poses: Option<&'a Path>,
    pub jaad: Option<&'a Path>,
}

pub fn score_fpl(o: &FplScoreOptions, gpu: Option<&Gpu>) -> Result<TestReport> {
    let model = Fpl::load(o.weights)?;
    let samples = read_samples(o.samples, DtpInput::Rgb)?;
    let sources = StreamSources {
        videos: o.videos,
        flow: o.flow,
        cache: o.cache,
        poses: o.poses,
        jaad: o.jaad,
    };
    let streams = model.streams().clone();
    let (ego, pose) = sources.read(&streams, &[(o.samples, &samples)], gpu)?;
    let raw = raw_streams(&samples, o.samples, &streams, &ego, &pose)?;
    let mut set = Prepared {
        samples,
        streams: raw,
    };
    normalise(&streams, &model.norm, &mut set);
    let std = [model.norm.target.std[0], model.norm.target.std[1]];
    let backend = gpu.map_or(Backend::Cpu, Backend::Gpu);
    let mut t = FplTrainer::new(backend, &model, FPL_ADAM)?;
    let acc = evaluate(&mut t, &set, (&streams, model.target), std)?;
    Ok(report(o.weights, o.samples, &acc))
}

/// Runs `dtp train --model fpl`; `gpu` `None` trains on the CPU references.
pub fn train_fpl(o: &FplOptions, gpu: Option<&Gpu>) -> Result<FplSummary> {
    check_options(o)?;
    let [(train_path, train), (val_path, val), (test_path, test)] = read_sets(o)?;
    let settings = FplSettings {
        init: o
            .init
            .as_ref()
            .map_or("random".into(), |p| p.display().to_string()),
        seed: o.seed,
        streams: o.streams.to_string(),
        target: o.target.name().into(),
        batch: o.batch,
        epochs: o.epochs,
        base_lr: o.lr.to_string(),
        weight_decay: o.weight_decay.to_string(),
        flow: if o.streams.contains(FplStream::Ego) {
            o.flow.to_string()
        } else {
            "none".into()
        },
        samples: train.len(),
        val_samples: val.len(),
        val_fraction: o.val_fraction,
    };
    // One run per folder, held until this returns.
    let created = !o.output.exists();
    std::fs::create_dir_all(&o.output).map_err(|e| Error::io(&o.output, e))?;
    let _lock = match FolderLock::acquire(&o.output, "dtp train -o") {
        Ok(l) => l,
        Err(e) => {
            if created {
                let _ = std::fs::remove_dir(&o.output);
            }
            return Err(e);
        }
    };
    crate::data::atomic::remove_stale_temporaries(&o.output, &FPL_RUN_FILES);
    if o.val_fraction.is_some() {
        super::run::write_validation_tracks(&o.output.join("validation_tracks.csv"), &val)?;
    }

    let sources = StreamSources {
        videos: o.videos.as_deref(),
        flow: &o.flow,
        cache: &o.cache.clone().unwrap_or_else(|| o.output.join("cache")),
        poses: o.poses.as_deref(),
        jaad: o.jaad.as_deref(),
    };
    let sets_in: [(&Path, &[TrainSample]); 3] = [
        (&train_path, &train),
        (&val_path, &val),
        (&test_path, &test),
    ];
    let (ego, pose) = sources.read(&o.streams, &sets_in, gpu)?;
    let prepare = |path: &Path, samples: Vec<TrainSample>| -> Result<Prepared> {
        let streams = raw_streams(&samples, path, &o.streams, &ego, &pose)?;
        Ok(Prepared { samples, streams })
    };
    let mut sets = Sets {
        train: prepare(&train_path, train)?,
        val: prepare(&val_path, val)?,
        test: match &o.test_samples {
            Some(p) => Some((p.clone(), prepare(p, test)?)),
            None => None,
        },
    };

    let checkpoint = o.output.join("checkpoint.safetensors");
    let adam = AdamConfig {
        lr: o.lr,
        weight_decay: o.weight_decay,
        ..FPL_ADAM
    };
    let backend = gpu.map_or(Backend::Cpu, Backend::Gpu);
    let (mut trainer, mut state) = if o.resume {
        if !checkpoint.is_file() {
            return Err(Error::file(
                &checkpoint,
                "--resume: no checkpoint to continue from",
            ));
        }
        let (trainer, meta) = FplTrainer::restore(backend, &checkpoint)?;
        let saved: FplSettings = from_key(&checkpoint, &meta, SETTINGS_KEY)?;
        if saved != settings {
            return Err(Error::file(
                &checkpoint,
                format!(
                    "--resume: the checkpoint's run had other settings, so it cannot continue \
                     bit for bit: {} in the checkpoint, {} now",
                    serde_json::to_string(&saved).expect("plain data"),
                    serde_json::to_string(&settings).expect("plain data")
                ),
            ));
        }
        let state: RunState = from_key(&checkpoint, &meta, STATE_KEY)?;
        (trainer, state)
    } else {
        if checkpoint.exists() {
            return Err(Error::file(
                &checkpoint,
                "a run is here already: --resume to continue it, or another -o",
            ));
        }
        let model = match &o.init {
            Some(p) => {
                let m = Fpl::load(p)?;
                if m.streams() != &o.streams || m.target != o.target {
                    return Err(Error::file(
                        p,
                        format!(
                            "--init: these FPL weights have streams {} and target {}; the run \
                             asks for {} and {}",
                            m.streams(),
                            m.target,
                            o.streams,
                            o.target
                        ),
                    ));
                }
                m
            }
            None => {
                let mut m = Fpl::random(&o.streams, o.target, o.seed);
                m.norm = fit_norm(&o.streams, &sets.train)?;
                m
            }
        };
        let state = RunState::fresh(o.lr);
        (FplTrainer::new(backend, &model, adam)?, state)
    };
    let norm = trainer.to_model()?.norm;
    let std = [norm.target.std[0], norm.target.std[1]];
    normalise(&o.streams, &norm, &mut sets.train);
    normalise(&o.streams, &norm, &mut sets.val);
    if let Some((_, t)) = &mut sets.test {
        normalise(&o.streams, &norm, t);
    }
    eprintln!(
        "FPL {} ({}): {} training, {} validation samples; loc mean {:?} std {:?}",
        o.streams,
        o.target,
        sets.train.samples.len(),
        sets.val.samples.len(),
        norm.streams[0].1.mean,
        norm.streams[0].1.std
    );

    let train = &sets.train;
    let n = train.samples.len();
    let targets: Vec<[f32; TARGET_LEN]> = train
        .samples
        .iter()
        .map(|s| target(s, o.target, std))
        .collect();
    // The loss in squared pixels: the normalised MSE over x and y scaled
    // back by their variances (exact when both axes err alike).
    let to_px = (std[0] * std[0] + std[1] * std[1]) as f64;
    let batches_per_epoch = n.div_ceil(o.batch);
    let total = batches_per_epoch * o.epochs;
    let mut batches = 0;
    while state.epoch < o.epochs {
        let epoch = state.epoch;
        let order = epoch_order(o.seed, epoch, n);
        let start = Instant::now();
        let seconds_before = state.seconds;
        let mut trained_now = 0;
        let mut bar = Progress::new(Some(n as u64));
        for b in state.position..batches_per_epoch {
            let picked = &order[b * o.batch..((b + 1) * o.batch).min(n)];
            state.position = b + 1;
            // A last batch of one sample cannot train batch norm; it sits
            // this epoch out (the next epoch's order differs).
            if picked.len() < 2 {
                continue;
            }
            let lr = fpl_lr(o.lr, epoch * batches_per_epoch + b, total);
            state.lr = lr;
            trainer.set_lr(lr);
            let inputs = train.inputs(&o.streams, picked)?;
            let data: Vec<f32> = picked.iter().flat_map(|&i| targets[i]).collect();
            let y = Tensor::new(vec![picked.len(), FPL_OUT, FUTURE], data)?;
            let loss = trainer.step(&inputs, &y)?;
            state.loss_sum += loss;
            batches += 1;
            trained_now += picked.len();
            let done = (state.position * o.batch).min(n);
            let elapsed = start.elapsed().as_secs_f64();
            let rate = trained_now as f64 / elapsed.max(1e-9);
            bar.update(done as u64, || {
                let eta = clock((rate > 0.0).then(|| (n - done) as f64 / rate));
                format!(
                    "epoch {}/{}: {done}/{n} samples, {rate:.0} samples/s, ETA {eta}",
                    epoch + 1,
                    o.epochs
                )
            });
            let mid_epoch = state.position < batches_per_epoch;
            if mid_epoch && o.checkpoint_every.is_some_and(|k| state.position % k == 0) {
                state.seconds = seconds_before + elapsed;
                write_checkpoint(&checkpoint, &trainer, &settings, &state)?;
            }
            if o.stop_after_batches == Some(batches) {
                bar.finish();
                eprintln!("stopped after {batches} batches (--stop-after-batches)");
                return Ok(FplSummary {
                    history: state.history,
                    best_epoch: state.best_epoch,
                    batches,
                    test: None,
                });
            }
        }
        bar.finish();
        let val = if sets.val.samples.is_empty() {
            None
        } else {
            Some(validation(&evaluate(
                &mut trainer,
                &sets.val,
                (&o.streams, o.target),
                std,
            )?))
        };
        let train_loss = state.loss_sum / batches_per_epoch as f64;
        // The best epoch by validation MSE, or by train loss without validation.
        let score = val.as_ref().map_or(train_loss, |v| v.mse);
        if state.plateau.observe(score) {
            state.best_epoch = epoch + 1;
            trainer.to_model()?.save_with(
                &o.output.join("best.safetensors"),
                &[("epoch", (epoch + 1).to_string())],
            )?;
        }
        let record = EpochRecord {
            epoch: epoch + 1,
            train_loss,
            train_mse: train_loss * to_px,
            val,
            lr: state.lr,
            seconds: seconds_before + start.elapsed().as_secs_f64(),
        };
        eprintln!(
            "epoch {}: train loss {:.5}{}",
            epoch + 1,
            record.train_loss,
            record
                .val
                .as_ref()
                .map_or(String::new(), |v| format!(", {}", v.summary()))
        );
        state.end_epoch(record);
        write_log(&o.output, &state.history)?;
        write_checkpoint(&checkpoint, &trainer, &settings, &state)?;
    }
    let test = match &sets.test {
        Some((path, set)) => {
            let best = o.output.join("best.safetensors");
            let model = Fpl::load(&best)?;
            let mut t = FplTrainer::new(backend, &model, adam)?;
            let report = report(
                &best,
                path,
                &evaluate(&mut t, set, (&o.streams, o.target), std)?,
            );
            report.write(&o.output.join("test.json"))?;
            Some(report)
        }
        None => None,
    };
    Ok(FplSummary {
        history: state.history,
        best_epoch: state.best_epoch,
        batches,
        test,
    })
}

/// test.json's rows: FPL, CV, CA.
fn report(weights: &Path, samples: &Path, acc: &[MetricsAccumulator; 3]) -> TestReport {
    TestReport::with_methods(
        weights,
        samples,
        ["FPL", "CV", "CA"],
        &acc.each_ref().map(|a| a.finish()),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lr_halves_at_fpls_iterations() {
        let total = 17_000;
        assert_eq!(fpl_lr(1e-3, 0, total), 1e-3);
        assert_eq!(fpl_lr(1e-3, 4_999, total), 1e-3);
        assert_eq!(fpl_lr(1e-3, 5_000, total), 5e-4);
        assert_eq!(fpl_lr(1e-3, 10_000, total), 2.5e-4);
        assert_eq!(fpl_lr(1e-3, 16_999, total), 1.25e-4);
    }
}
