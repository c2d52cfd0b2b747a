//! `dtp train`'s loop: batches shuffled with the seed, one `Trainer::step`
//! per batch, validation every epoch (DTP beside CV), the lr schedule, the
//! best epoch, checkpoints (also mid-epoch), resume, progress, the JSON log
//! and the loss curve. docs/training.md describes the files.
//!
//! Every random choice is a pure function of (seed, epoch, index): the
//! order of an epoch's samples of (seed, epoch), a sample's crop window of
//! (seed, epoch, sample index). A checkpoint therefore only needs the epoch
//! and the position inside it to continue exactly where it stopped, and a
//! resumed run ends bit-identical to an uninterrupted one.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::cache::{assemble, fill_cache, CropCache, FillReport};
use super::checkpoint::{
    read_checkpoint, write_checkpoint, Augment, EpochRecord, RunState, Settings, Validation,
};
use super::data::{find_videos, read_samples, split_by_track, TrainSample};
use super::init::{init_model, InitSpec};
use super::plot::write_loss_curve;
use super::score::{score, TestReport};
use super::{BnMode, StepConfig, Trainer};
use crate::data::atomic::write_atomic;
use crate::data::lock::FolderLock;
use crate::data::progress::{clock, Progress};
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::flow::FlowBackend;
use crate::models::weights::SaveDtype;
use crate::models::{DtpInput, DtpModel, DtpTarget, ResNet18};
use crate::ops::train::adam::AdamConfig;
use crate::ops::Backend;
use crate::tensor::Tensor;
use crate::trajectory::{unflatten, MetricsAccumulator, CORRECTION_DIM};

pub struct TrainOptions {
    pub samples: PathBuf,
    pub videos: PathBuf,
    pub val_samples: Option<PathBuf>,
    /// Hold out whole tracks of `samples` holding this fraction of them for
    /// validation (instead of `val_samples`).
    pub val_fraction: Option<f64>,
    /// Scored with best.safetensors after the last epoch (OUTDIR/test.json).
    pub test_samples: Option<PathBuf>,
    pub flow: FlowBackend,
    pub init: InitSpec,
    pub bn: BnMode,
    pub output: PathBuf,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    /// 1-based epoch from which lr is divided by 10; `None`: the plateau rule.
    pub lr_drop_epoch: Option<usize>,
    /// Epochs without a better validation MSE before the plateau rule drops lr.
    pub patience: usize,
    pub weight_decay: f64,
    pub seed: u64,
    pub augment: Augment,
    pub crop_size: usize,
    pub input_size: usize,
    /// Default OUTDIR/cache.
    pub cache: Option<PathBuf>,
    pub resume: bool,
    /// What the network sees (`flow9`, `flow5`, `flow1`, `rgb`) and what it outputs.
    pub input: DtpInput,
    pub target: DtpTarget,
    /// fc starts at zero: the untrained model outputs 0, i.e. forecasts CV
    /// (correction target) or L[t] (displacement).
    pub zero_fc: bool,
    /// Also write the checkpoint every this many batches inside an epoch.
    pub checkpoint_every: Option<usize>,
    /// Stop after this many batches of this process, as if killed (tests).
    pub stop_after_batches: Option<usize>,
}

/// SplitMix64's finaliser: well-spread seeds from (seed, epoch, index).
fn mix(seed: u64, epoch: u64, index: u64) -> u64 {
    let mut z = seed
        ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ index.wrapping_mul(0xC2B2_AE3D_27D4_EB4F).rotate_left(31);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The order of epoch `epoch`'s samples.
pub fn epoch_order(seed: u64, epoch: usize, n: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(mix(
        seed,
        epoch as u64,
        u64::MAX,
    )));
    order
}

/// Top-left corner of sample `index`'s window in epoch `epoch`.
pub fn crop_window(seed: u64, epoch: usize, index: usize, slack: usize) -> (usize, usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, epoch as u64, index as u64));
    (rng.gen_range(0..=slack), rng.gen_range(0..=slack))
}

/// What a run did.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    pub cache: FillReport,
    pub history: Vec<EpochRecord>,
    /// 1-based epoch of best.safetensors (0: none).
    pub best_epoch: usize,
    /// Batches this process trained.
    pub batches: usize,
    /// best.safetensors on `--test-samples`.
    pub test: Option<TestReport>,
}

fn targets(samples: &[&TrainSample], target: DtpTarget) -> Result<Tensor> {
    let data = samples.iter().flat_map(|s| s.target_of(target)).collect();
    Tensor::new(vec![samples.len(), CORRECTION_DIM], data)
}

/// MSE and DE@5/10/15 of DTP and CV on the validation set, in error
/// space: DTP's forecast error is the output minus the target (`C - E`, or
/// `ΔL^ - ΔL`), CV's is `E = L - Lcv`.
fn validate(
    trainer: &mut Trainer,
    cache: &CropCache,
    samples: &[TrainSample],
    o: &TrainOptions,
    batch: usize,
) -> Result<Validation> {
    let size = o.input_size;
    let mut dtp = MetricsAccumulator::new();
    let mut cv = MetricsAccumulator::new();
    let zero = unflatten(&[0.0; CORRECTION_DIM]);
    for chunk in samples.chunks(batch) {
        let refs: Vec<&TrainSample> = chunk.iter().collect();
        let input = assemble(cache, &refs, &vec![(0, 0); refs.len()], o.input, size, size)?;
        let out = trainer.predict(&input)?;
        for (i, s) in chunk.iter().enumerate() {
            let c: [f32; CORRECTION_DIM] = out.data()[i * CORRECTION_DIM..(i + 1) * CORRECTION_DIM]
                .try_into()
                .expect("[N, 30]");
            dtp.add(&unflatten(&c), &unflatten(&s.target_of(o.target)));
            cv.add(&zero, &unflatten(&s.target));
        }
    }
    Ok(Validation::new(&dtp.finish(), &cv.finish()))
}

fn check_options(o: &TrainOptions) -> Result<()> {
    let bad = |m: String| Err(Error::Invalid(format!("train: {m}")));
    if o.batch == 0 {
        return bad("--batch 0: a batch needs at least one sample".into());
    }
    if o.epochs == 0 {
        return bad("--epochs 0: nothing to train".into());
    }
    if o.input_size == 0 {
        return bad("--input-size 0".into());
    }
    if o.augment == Augment::RandomCrop && o.crop_size < o.input_size {
        return bad(format!(
            "--crop-size {} is smaller than --input-size {}: the random window must fit in the crop",
            o.crop_size, o.input_size
        ));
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
    if o.lr_drop_epoch == Some(0) {
        return bad("--lr-drop-epoch counts from 1".into());
    }
    if o.checkpoint_every == Some(0) {
        return bad("--checkpoint-every 0: give a number of batches".into());
    }
    Ok(())
}

/// The progress message of one batch (the bar or line is `data::progress`).
fn progress_message(epoch: usize, epochs: usize, done: usize, total: usize, rate: f64) -> String {
    let eta = clock((rate > 0.0).then(|| (total - done) as f64 / rate));
    format!("epoch {epoch}/{epochs}: {done}/{total} samples, {rate:.2} samples/s, ETA {eta}")
}

/// OUTDIR/log.jsonl and OUTDIR/loss.png from the epochs so far, rewritten
/// whole, so they always match the checkpoint written after them.
pub(super) fn write_log(output: &Path, history: &[EpochRecord]) -> Result<()> {
    let mut text = String::new();
    for r in history {
        text.push_str(&serde_json::to_string(r).expect("plain data"));
        text.push('\n');
    }
    write_atomic(&output.join("log.jsonl"), text.as_bytes())?;
    let train: Vec<f64> = history.iter().map(|r| r.train_mse).collect();
    let val: Vec<f64> = history
        .iter()
        .map(|r| r.val.as_ref().map_or(f64::NAN, |v| v.mse))
        .collect();
    let cv = history
        .iter()
        .rev()
        .find_map(|r| r.val.as_ref().map(|v| v.cv_mse));
    write_loss_curve(&output.join("loss.png"), &train, &val, cv)
}

/// The trainer and state of the run in OUTDIR: from its checkpoint with
/// `--resume` (same settings only), else fresh from `--init`.
fn open_run<'g>(
    o: &TrainOptions,
    settings: &Settings,
    checkpoint: &Path,
    backend: Backend<'g>,
    config: StepConfig,
) -> Result<(Trainer<'g>, RunState)> {
    if o.resume {
        if !checkpoint.is_file() {
            return Err(Error::file(
                checkpoint,
                "--resume: no checkpoint to continue from",
            ));
        }
        let (model, adam, saved, state) = read_checkpoint(checkpoint)?;
        if saved != *settings {
            let (was, now) = (
                serde_json::to_value(&saved).expect("plain data"),
                serde_json::to_value(settings).expect("plain data"),
            );
            let differ: Vec<String> = was
                .as_object()
                .expect("a struct")
                .iter()
                .filter(|(k, v)| now[k.as_str()] != **v)
                .map(|(k, v)| format!("{k} {v} in the checkpoint, {} now", now[k.as_str()]))
                .collect();
            return Err(Error::file(
                checkpoint,
                format!(
                    "--resume: the checkpoint's run had other settings, so it cannot continue \
                     bit for bit: {}",
                    differ.join("; ")
                ),
            ));
        }
        return Ok((Trainer::with_state(backend, &model, adam, config)?, state));
    }
    if checkpoint.exists() {
        return Err(Error::file(
            checkpoint,
            "a run is here already: --resume to continue it, or another -o",
        ));
    }
    let mut model = init_model(&o.init, o.input, o.seed)?;
    if o.zero_fc {
        model.fc.weight = Tensor::zeros(model.fc.weight.shape());
        model.fc.bias = Tensor::zeros(model.fc.bias.shape());
    }
    let state = RunState::fresh(o.lr);
    Ok((Trainer::new(backend, &model, config)?, state))
}

/// The files a run writes in its output folder, beside `cache/` (with
/// `--jaad-annotations`, `dtp train` adds train.csv, val.csv and test.csv).
pub const RUN_FILES: [&str; 6] = [
    "best.safetensors",
    "checkpoint.safetensors",
    "log.jsonl",
    "loss.png",
    "test.json",
    "validation_tracks.csv",
];

/// Runs `dtp train`; `gpu` `None` trains (and computes flow) on the CPU references.
pub fn train(o: &TrainOptions, gpu: Option<&Gpu>) -> Result<TrainSummary> {
    check_options(o)?;
    // Everything that can be wrong with the input is found before any file
    // is written or any flow computed.
    let mut samples = read_samples(&o.samples, o.input)?;
    let mut val = o
        .val_samples
        .as_ref()
        .map(|p| read_samples(p, o.input))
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
        (samples, val) = split_by_track(samples, f, o.seed, &o.samples)?;
    }
    let test = o
        .test_samples
        .as_ref()
        .map(|p| read_samples(p, o.input))
        .transpose()?
        .unwrap_or_default();
    let mut videos = find_videos(&samples, &o.samples, &o.videos)?;
    let val_path = o.val_samples.as_deref().unwrap_or(&o.samples);
    videos.extend(find_videos(&val, val_path, &o.videos)?);
    if let Some(p) = &o.test_samples {
        videos.extend(find_videos(&test, p, &o.videos)?);
    }
    let settings = Settings {
        seed: o.seed,
        bn: o.bn.name().into(),
        input: o.input,
        target: o.target,
        zero_fc: o.zero_fc,
        input_size: o.input_size,
        crop_size: o.crop_size,
        augment: o.augment,
        batch: o.batch,
        base_lr: o.lr,
        lr_drop_epoch: o.lr_drop_epoch,
        patience: o.patience,
        weight_decay: o.weight_decay,
        flow: o.flow.to_string(),
        samples: samples.len(),
        val_samples: val.len(),
        val_fraction: o.val_fraction,
    };
    let checkpoint = o.output.join("checkpoint.safetensors");
    let config = StepConfig {
        bn: o.bn,
        adam: AdamConfig {
            lr: o.lr,
            weight_decay: o.weight_decay,
            ..AdamConfig::default()
        },
        momentum: 0.1,
    };
    let backend = gpu.map_or(Backend::Cpu, Backend::Gpu);
    // One run per folder, held until this returns: a second `-o` here is
    // refused, naming this one.
    let created = !o.output.exists();
    std::fs::create_dir_all(&o.output).map_err(|e| Error::io(&o.output, e))?;
    let lock = FolderLock::acquire(&o.output, "dtp train -o");
    if lock.is_ok() {
        crate::data::atomic::remove_stale_temporaries(&o.output, &RUN_FILES);
    }
    let opened = lock.and_then(|l| Ok((l, open_run(o, &settings, &checkpoint, backend, config)?)));
    let (_lock, (mut trainer, mut state)) = match opened {
        Ok(o) => o,
        Err(e) => {
            // A folder made for a run that could not start goes again
            // (remove_dir only removes it empty).
            if created {
                let _ = std::fs::remove_dir(&o.output);
            }
            return Err(e);
        }
    };

    let cache_dir = o.cache.clone().unwrap_or_else(|| o.output.join("cache"));
    let cache = CropCache::open(&cache_dir, o.input, &o.flow)?;
    let stored = match o.augment {
        Augment::RandomCrop => o.crop_size,
        Augment::None => o.input_size,
    };
    let mut sets: Vec<(&Path, &[TrainSample], usize)> = vec![(&o.samples, &samples, stored)];
    if !val.is_empty() {
        sets.push((val_path, &val, o.input_size));
    }
    if let Some(p) = &o.test_samples {
        sets.push((p, &test, o.input_size));
    }
    if o.val_fraction.is_some() {
        write_validation_tracks(&o.output.join("validation_tracks.csv"), &val)?;
    }
    let report = fill_cache(&cache, &sets, o.input, &videos, &o.flow, gpu)?;
    eprintln!(
        "cache {}: {} crops needed, {} computed from {} flows",
        cache_dir.display(),
        report.needed,
        report.computed,
        report.flows
    );

    let batches_per_epoch = samples.len().div_ceil(o.batch);
    let mut batches = 0;
    while state.epoch < o.epochs {
        let epoch = state.epoch;
        let lr = match o.lr_drop_epoch {
            Some(n) if epoch + 1 >= n => o.lr / 10.0,
            Some(_) => o.lr,
            None => state.lr,
        };
        state.lr = lr;
        trainer.set_lr(lr);
        let order = epoch_order(o.seed, epoch, samples.len());
        let start = Instant::now();
        let seconds_before = state.seconds;
        // Samples trained in this epoch by this process, for the rate.
        let mut trained_now = 0;
        let mut bar = Progress::new(Some(samples.len() as u64));
        for b in state.position..batches_per_epoch {
            let picked: Vec<usize> =
                order[b * o.batch..((b + 1) * o.batch).min(samples.len())].to_vec();
            let refs: Vec<&TrainSample> = picked.iter().map(|&i| &samples[i]).collect();
            let windows: Vec<(usize, usize)> = picked
                .iter()
                .map(|&i| crop_window(o.seed, epoch, i, stored - o.input_size))
                .collect();
            let input = assemble(&cache, &refs, &windows, o.input, stored, o.input_size)?;
            let loss = trainer.step(&input, &targets(&refs, o.target)?)?;
            if !loss.is_finite() {
                return Err(Error::Invalid(format!(
                    "train: epoch {}, batch {}: the loss is {loss}; try a lower --lr",
                    epoch + 1,
                    b + 1
                )));
            }
            state.loss_sum += loss;
            state.position = b + 1;
            batches += 1;
            trained_now += refs.len();
            let done = (state.position * o.batch).min(samples.len());
            let elapsed = start.elapsed().as_secs_f64();
            let rate = trained_now as f64 / elapsed.max(1e-9);
            bar.update(done as u64, || {
                progress_message(epoch + 1, o.epochs, done, samples.len(), rate)
            });
            let mid_epoch = state.position < batches_per_epoch;
            if mid_epoch && o.checkpoint_every.is_some_and(|k| state.position % k == 0) {
                state.seconds = seconds_before + elapsed;
                write_checkpoint(&checkpoint, &trainer, &settings, &state)?;
            }
            if o.stop_after_batches == Some(batches) {
                bar.finish();
                eprintln!("stopped after {batches} batches (--stop-after-batches)");
                return Ok(TrainSummary {
                    cache: report,
                    history: state.history,
                    best_epoch: state.best_epoch,
                    batches,
                    test: None,
                });
            }
        }
        bar.finish();

        let validation = (!val.is_empty())
            .then(|| validate(&mut trainer, &cache, &val, o, o.batch))
            .transpose()?;
        let train_loss = state.loss_sum / batches_per_epoch as f64;
        // The best epoch by validation MSE, or by train loss without validation.
        let score = validation.as_ref().map_or(train_loss, |v| v.mse);
        if state.plateau.observe(score) {
            state.best_epoch = epoch + 1;
            // Plain weights with what `dtp forecast` needs to feed them.
            DtpModel {
                net: trainer.model()?,
                input: o.input,
                target: o.target,
                input_size: o.input_size,
            }
            .save(
                &o.output.join("best.safetensors"),
                SaveDtype::F32,
                &[
                    ("epoch", (epoch + 1).to_string()),
                    ("bn", settings.bn.clone()),
                ],
            )?;
        }
        // The plateau rule: validation MSE saturated for `patience` epochs.
        if o.lr_drop_epoch.is_none() && validation.is_some() && state.plateau.drop_now(o.patience) {
            state.lr = o.lr / 10.0;
            eprintln!(
                "validation MSE has not improved for {} epochs: lr {} -> {}",
                state.plateau.stale, lr, state.lr
            );
        }
        let record = EpochRecord {
            epoch: epoch + 1,
            train_loss,
            train_mse: 2.0 * train_loss,
            val: validation,
            lr,
            seconds: seconds_before + start.elapsed().as_secs_f64(),
        };
        eprintln!(
            "epoch {}: train MSE {:.3}{}",
            epoch + 1,
            record.train_mse,
            record
                .val
                .as_ref()
                .map_or(String::new(), |v| format!(", {}", v.summary()))
        );
        state.end_epoch(record);
        write_log(&o.output, &state.history)?;
        write_checkpoint(&checkpoint, &trainer, &settings, &state)?;
    }
    let test_report = match &o.test_samples {
        Some(p) => {
            let best = o.output.join("best.safetensors");
            let model = DtpModel {
                net: ResNet18::load(&best)?,
                input: o.input,
                target: o.target,
                input_size: o.input_size,
            };
            let metrics = score(&model, gpu, &cache, &test)?;
            let report = TestReport::new(&best, p, &metrics);
            report.write(&o.output.join("test.json"))?;
            Some(report)
        }
        None => None,
    };
    Ok(TrainSummary {
        cache: report,
        history: state.history,
        best_epoch: state.best_epoch,
        batches,
        test: test_report,
    })
}

/// OUTDIR/validation_tracks.csv: the tracks `--val-fraction` held out.
pub(super) fn write_validation_tracks(path: &Path, val: &[TrainSample]) -> Result<()> {
    let mut text = String::from("video,track_id,samples\n");
    let mut counts: std::collections::BTreeMap<(&str, &str), usize> = Default::default();
    for s in val {
        *counts.entry((&s.video, &s.track)).or_default() += 1;
    }
    for ((video, track), n) in counts {
        text.push_str(&format!("{video},{track},{n}\n"));
    }
    write_atomic(path, text.as_bytes())
}
