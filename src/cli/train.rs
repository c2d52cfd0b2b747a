//! `dtp train`: train the DTP ResNet-18 on samples CSVs and their videos, or
//! on a JAAD fold (docs/training.md); `dtp train score`, a weights file on
//! samples beside CV and CA; `dtp train summary`, the folds' test mean with
//! its 95% interval; and `dtp train step`, K steps on one batch for the
//! parity checks against PyTorch.

use std::path::{Path, PathBuf};

use super::baselines::{print_table, Row};
use super::options::BackendChoice;
use super::protocol::ProtocolArgs;
// `pub`: `dtp bench train` takes the same `--bn` through `train::BnArg`.
pub use super::train_step::BnArg;
use super::train_step::StepArgs;
use super::Global;
use crate::data::csv::write_samples_csv;
use crate::data::splits::Split;
use crate::error::{Error, Result};
use crate::flow::FlowBackend;
use crate::models::{DtpInput, DtpTarget, FplStreams, FplTarget};
use crate::train::checkpoint::Augment;
use crate::train::fpl_run::{score_fpl, train_fpl, FplOptions, FplScoreOptions};
use crate::train::init::InitSpec;
use crate::train::run::{train, TrainOptions};
use crate::train::score::{score_file, ScoreOptions, TestReport};
use crate::train::summary::{summarize, t_975, Interval};
use crate::train::FPL_ADAM;

#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct Args {
    #[command(subcommand)]
    pub command: Option<Sub>,
    #[command(flatten)]
    pub run: RunArgs,
}

#[derive(clap::Subcommand, Debug)]
pub enum Sub {
    /// K full-batch training steps on one batch (input, target) from a
    /// safetensors file; writes the weights, Adam's moments and the losses.
    Step(StepArgs),
    /// Score DTP weights on a samples CSV beside CV and CA on the same samples.
    Score(ScoreArgs),
    /// The test mean and 95% confidence interval over runs (the paper's
    /// 5 folds): reads each run directory's test.json.
    Summary(SummaryArgs),
}

#[derive(clap::Args, Debug)]
pub struct ScoreArgs {
    #[arg(long)]
    pub weights: PathBuf,
    #[arg(long)]
    pub samples: PathBuf,
    /// Directory of the videos, named as the samples' `video` column (FPL
    /// weights of the loc stream alone need none).
    #[arg(long)]
    pub videos: Option<PathBuf>,
    /// `farneback` (built in) or `flownet2css:W`: the flow the
    /// model was trained with.
    #[arg(long, default_value = "farneback")]
    pub flow: FlowBackend,
    /// Crop cache directory (share it with the training run's); FPL keeps
    /// its ego-motion files under it.
    #[arg(long)]
    pub cache: PathBuf,
    /// FPL weights with the pose stream: the folder of `dtp pose` files.
    #[arg(long)]
    pub poses: Option<PathBuf>,
    /// FPL with the pose stream on JAAD samples: the annotations, whose
    /// order numbers `dtp pose`'s tracks.
    #[arg(long)]
    pub jaad_annotations: Option<PathBuf>,
    /// Write the report (test.json's format) here too.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "gpu")]
    pub backend: BackendChoice,
}

#[derive(clap::Args, Debug)]
pub struct SummaryArgs {
    /// Run directories (each with test.json) or test.json files.
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// `dtp`, the paper's DTP ResNet-18, or `fpl`, the FPL baseline
    /// (docs/fpl.md): a 1-D conv encoder-decoder over --streams.
    #[arg(long, value_enum, default_value = "dtp")]
    pub model: ModelArg,
    /// FPL's input streams, any of loc, ego, pose (with --model fpl):
    /// location-scale from the boxes, ego-motion from the videos' flow,
    /// pose from --poses.
    #[arg(long, default_value = "loc")]
    pub streams: FplStreams,
    /// A folder of `dtp pose` files, `<video>.csv` (FPL's pose stream).
    #[arg(long)]
    pub poses: Option<PathBuf>,
    /// Training samples: the CSV of `dtp annotate --samples` or `dtp dataset`.
    #[arg(long, required_unless_present = "jaad_annotations")]
    pub samples: Option<PathBuf>,
    /// JAAD 2.0 annotations (directory): with --fold K the run trains on the
    /// fold's training videos, validates on its validation videos and is
    /// scored on the test videos 250-346 (SPEC.md), the samples written as
    /// OUTDIR/{train,val,test}.csv.
    #[arg(long, requires = "fold", conflicts_with_all = ["samples", "val_samples", "val_fraction", "test_samples"])]
    pub jaad_annotations: Option<PathBuf>,
    /// The JAAD fold, 1..=5 (with --jaad-annotations).
    #[arg(long, requires = "jaad_annotations")]
    pub fold: Option<u8>,
    /// JAAD track labels (with --jaad-annotations), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "pedestrian")]
    pub labels: Vec<String>,
    /// Directory of the videos, named as the samples' `video` column
    /// (`NAME.mp4`, `.mkv`, `.avi` or `.mov`); FPL needs them only for the
    /// ego stream.
    #[arg(long)]
    pub videos: Option<PathBuf>,
    /// Validation samples (same format), scored every epoch beside CV.
    #[arg(long)]
    pub val_samples: Option<PathBuf>,
    /// Hold out whole tracks of --samples, about this fraction of the
    /// samples, for validation (the paper's 80/20 split of machine-annotated
    /// data: `--val-fraction 0.2`); instead of --val-samples.
    #[arg(long, conflicts_with = "val_samples", value_parser = crate::cli::bounded::range(0.01_f64, 0.99_f64))]
    pub val_fraction: Option<f64>,
    /// Test samples: best.safetensors is scored on them after the last
    /// epoch, beside CV and CA (OUTDIR/test.json).
    #[arg(long)]
    pub test_samples: Option<PathBuf>,
    /// `farneback` (built in) or `flownet2css:W`.
    #[arg(long, default_value = "farneback")]
    pub flow: FlowBackend,
    /// `imagenet:R` (TSN cross-modality), `random`
    /// (torchvision's init) or a DTP `W.safetensors` to continue from; for
    /// FPL `random` (Chainer's init, the default) or FPL weights to
    /// fine-tune (their normalisation is kept).
    #[arg(long)]
    pub init: Option<InitSpec>,
    /// Which batch norms train (partial: the paper's TSN partial BN).
    #[arg(long, value_enum, default_value = "partial")]
    pub bn: BnArg,
    /// Output directory: checkpoint.safetensors, best.safetensors, log.jsonl, loss.png.
    #[arg(short, long, required = true)]
    pub output: Option<PathBuf>,
    #[arg(long, default_value_t = 30, value_parser = crate::cli::bounded::range(1_usize, 10000_usize))]
    pub epochs: usize,
    #[arg(long, default_value_t = 64, value_parser = crate::cli::bounded::range(1_usize, 4096_usize))]
    pub batch: usize,
    /// Default 1e-5 for DTP; 1e-3 for FPL (its Adam), halved after 5/17,
    /// 10/17 and 15/17 of the run's batches.
    #[arg(long, value_parser = crate::cli::bounded::above(0.0_f64, 1.0_f64))]
    pub lr: Option<f64>,
    /// Divide lr by 10 from this (1-based) epoch on; without it lr drops once
    /// when validation MSE has not improved for --patience epochs.
    #[arg(long, value_parser = crate::cli::bounded::range(1_usize, 10000_usize))]
    pub lr_drop_epoch: Option<usize>,
    /// Epochs without a better validation MSE before the plateau rule drops lr.
    #[arg(long, default_value_t = 3, value_parser = crate::cli::bounded::range(0_usize, 1000_usize))]
    pub patience: usize,
    /// L2 penalty added to the gradient (PyTorch `Adam(weight_decay=...)`):
    /// default 1e-2 for DTP, 1e-4 for FPL.
    #[arg(long, value_parser = crate::cli::bounded::range(0.0_f64, 1.0_f64))]
    pub weight_decay: Option<f64>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// `random-crop`: crops at --crop-size then a random --input-size window;
    /// `none`: the forecaster's crops at --input-size.
    #[arg(long, value_enum, default_value = "random-crop")]
    pub augment: Augment,
    #[arg(long, default_value_t = 256, value_parser = crate::cli::bounded::range(16_usize, 4096_usize))]
    pub crop_size: usize,
    /// The network's input side (stored in the weights' metadata).
    #[arg(long, default_value_t = 224, value_parser = crate::cli::bounded::range(16_usize, 1024_usize))]
    pub input_size: usize,
    /// Flow-crop cache directory (default OUTDIR/cache); share it between runs.
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Continue the run in OUTDIR from its checkpoint.safetensors.
    #[arg(long)]
    pub resume: bool,
    /// What the network sees: `flowM`, a stack of the M flows of steps
    /// t-M+1..=t (flow9, flow5, flow1: the paper's), or `rgb`, the RGB crop
    /// at t (ImageNet-normalised). Stored in the weights' metadata.
    #[arg(long, default_value = "flow9")]
    pub input: DtpInput,
    /// What the 30 outputs are: `correction`, the CV correction C (the
    /// paper's DTP), or `displacement`, ΔL = L[t+k] - L[t]. Stored in the
    /// weights' metadata.
    #[arg(long, value_enum, default_value = "correction")]
    pub target: DtpTarget,
    /// Start fc at zero instead of PyTorch's default init, so the untrained
    /// model forecasts exactly CV (with --target correction): a safe start
    /// for small data or a randomly initialised backbone.
    #[arg(long)]
    pub zero_fc: bool,
    /// Also write the checkpoint every this many batches inside an epoch.
    #[arg(long, value_parser = crate::cli::bounded::range(1_usize, 100000000_usize))]
    pub checkpoint_every: Option<usize>,
    /// Where the network trains and the flow is computed.
    #[arg(long, value_enum, default_value = "gpu")]
    pub backend: BackendChoice,
    /// Stop after this many batches, as if killed (for tests of --resume).
    #[arg(long, hide = true, value_parser = crate::cli::bounded::range(1_usize, 100000000_usize))]
    pub stop_after_batches: Option<usize>,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelArg {
    Dtp,
    Fpl,
}

/// The samples of a JAAD fold as OUTDIR/{train,val,test}.csv (what `dtp
/// dataset` writes), for `dtp train --jaad-annotations DIR --fold K`.
fn write_fold(jaad: &Path, fold: u8, labels: &[String], out: &Path) -> Result<[PathBuf; 3]> {
    let protocol = ProtocolArgs {
        jaad: jaad.to_path_buf(),
        fold: Some(fold),
        labels: labels.to_vec(),
        cv_steps: crate::trajectory::CvParams::DEFAULT_STEPS,
        fps: 30.0,
        min_height: 50.0,
        keep_occluded: false,
    };
    // Every split is made before any is written: a fold that fails (a
    // split with no samples) leaves no file, and no folder made for it.
    let mut made = Vec::new();
    for (split, name) in [
        (Split::Train, "train"),
        (Split::Val, "val"),
        (Split::Test, "test"),
    ] {
        let loaded = if split == Split::Test {
            ProtocolArgs {
                fold: None,
                ..protocol.clone()
            }
            .load(split)?
        } else {
            protocol.load(split)?
        };
        let path = out.join(format!("{name}.csv"));
        if loaded.samples.is_empty() {
            return Err(Error::file(
                jaad,
                format!(
                    "fold {fold}: the {name} videos ({}) have no samples",
                    loaded.subset.describe()
                ),
            ));
        }
        let mut bytes = Vec::new();
        write_samples_csv(
            &mut bytes,
            &loaded.samples,
            loaded.videos.as_slice(),
            &loaded.cv,
        )
        .map_err(|e| Error::io(&path, e))?;
        let said = format!(
            "{}: {} samples from {} videos",
            path.display(),
            loaded.samples.len(),
            loaded.videos.len()
        );
        made.push((path, bytes, said));
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut files = crate::data::atomic::Outputs::new();
    for (path, bytes, _) in &made {
        files.add(path, bytes)?;
    }
    files.commit()?;
    for (_, _, said) in &made {
        eprintln!("{said}");
    }
    Ok(made
        .into_iter()
        .map(|(p, _, _)| p)
        .collect::<Vec<_>>()
        .try_into()
        .expect("three splits"))
}

fn score(a: &ScoreArgs, global: &Global) -> Result<()> {
    if let Some(out) = &a.output {
        let mut inputs = vec![
            ("--weights", a.weights.as_path()),
            ("--samples", &a.samples),
        ];
        inputs.extend(a.flow.weights().map(|w| ("--flow", w)));
        crate::data::atomic::check_outputs(&[("-o", out)], &inputs)?;
    }
    let gpu = match a.backend {
        BackendChoice::Gpu => Some(global.gpu()?),
        BackendChoice::Cpu => None,
    };
    // The weights say which model they are (their metadata `model`).
    let model = crate::models::weights::Weights::open(&a.weights)?
        .metadata()
        .get("model")
        .cloned();
    let report = if model.as_deref() == Some("fpl") {
        score_fpl(
            &FplScoreOptions {
                weights: &a.weights,
                samples: &a.samples,
                videos: a.videos.as_deref(),
                flow: &a.flow,
                cache: &a.cache,
                poses: a.poses.as_deref(),
                jaad: a.jaad_annotations.as_deref(),
            },
            gpu.as_ref(),
        )?
    } else {
        let videos = a.videos.as_ref().ok_or_else(|| {
            Error::Invalid("train score: DTP weights need --videos (their flow crops)".into())
        })?;
        score_file(
            &ScoreOptions {
                weights: &a.weights,
                samples: &a.samples,
                videos,
                flow: &a.flow,
                cache: &a.cache,
            },
            gpu.as_ref(),
        )?
    };
    if let Some(out) = &a.output {
        report.write(out)?;
    }
    println!("{} on {}", report.weights, report.samples_file);
    print_table(&report.rows.iter().map(Row::from).collect::<Vec<_>>());
    Ok(())
}

fn summary(a: &SummaryArgs) -> Result<()> {
    let mut reports = Vec::new();
    let mut names = Vec::new();
    let mut seen: Vec<((u64, u64), PathBuf)> = Vec::new();
    for r in &a.runs {
        let path = if r.is_dir() {
            r.join("test.json")
        } else {
            r.clone()
        };
        reports.push(TestReport::read(&path)?);
        // One run counted twice would narrow the interval it reports.
        if let Some(id) = crate::data::atomic::file_identity(&path) {
            if let Some((_, first)) = seen.iter().find(|(i, _)| *i == id) {
                return Err(Error::file(
                    &path,
                    format!(
                        "is the report of {} already: each run counts once",
                        first.display()
                    ),
                ));
            }
            seen.push((id, path.clone()));
        }
        names.push(path.display().to_string());
    }
    let rows = summarize(&reports, &names)?;
    if a.json {
        let text = serde_json::to_string_pretty(&rows).expect("plain data");
        println!("{text}");
        return Ok(());
    }
    let n = reports.len();
    println!(
        "{n} runs: test mean ± 95% confidence interval (Student's t, {} dof: t = {:.3})",
        n - 1,
        t_975(n - 1)
    );
    println!(
        "{:<8}{:>18}{:>16}{:>16}{:>16}",
        "method", "MSE", "DE@5", "DE@10", "DE@15"
    );
    for r in &rows {
        let f = |i: &Interval, p: usize| format!("{:.p$} ± {:.p$}", i.mean, i.ci95);
        println!(
            "{:<8}{:>18}{:>16}{:>16}{:>16}",
            r.method,
            f(&r.mse, 1),
            f(&r.de5, 2),
            f(&r.de10, 2),
            f(&r.de15, 2)
        );
    }
    Ok(())
}

pub fn run(args: Args, global: &Global) -> Result<()> {
    match &args.command {
        Some(Sub::Step(step)) => return super::train_step::run(step, global),
        Some(Sub::Score(a)) => return score(a, global),
        Some(Sub::Summary(a)) => return summary(a),
        None => {}
    }
    let a = args.run;
    let output = a.output.clone().expect("required");
    // No file the run writes may be one it reads.
    let mut inputs: Vec<(&str, &Path)> = Vec::new();
    inputs.extend(a.samples.as_deref().map(|s| ("--samples", s)));
    inputs.extend(a.val_samples.as_deref().map(|s| ("--val-samples", s)));
    inputs.extend(a.test_samples.as_deref().map(|s| ("--test-samples", s)));
    inputs.extend(
        a.init
            .as_ref()
            .and_then(|i| i.path())
            .map(|p| ("--init", p)),
    );
    inputs.extend(a.flow.weights().map(|w| ("--flow", w)));
    let written = |name: &str| {
        crate::train::run::RUN_FILES.contains(&name)
            || (a.jaad_annotations.is_some()
                && ["train.csv", "val.csv", "test.csv"].contains(&name))
    };
    crate::data::atomic::check_output_folder("-o", &output)?;
    crate::data::atomic::check_folder_keeps_inputs("-o", &output, &written, &inputs)?;
    let (samples, val_samples, test_samples) = match (&a.jaad_annotations, a.fold) {
        (Some(jaad), Some(k)) => {
            let [train, val, test] = write_fold(jaad, k, &a.labels, &output)?;
            (train, Some(val), Some(test))
        }
        // clap: --samples is required without --jaad-annotations.
        _ => (
            a.samples.clone().expect("required"),
            a.val_samples.clone(),
            a.test_samples.clone(),
        ),
    };
    let gpu = match a.backend {
        BackendChoice::Gpu => Some(global.gpu()?),
        BackendChoice::Cpu => None,
    };
    if a.model == ModelArg::Fpl {
        return run_fpl(a, samples, val_samples, test_samples, output, gpu.as_ref());
    }
    let fpl_only = [
        ("--streams", a.streams.to_string() != "loc"),
        ("--poses", a.poses.is_some()),
    ];
    if let Some(name) = fpl_only.iter().find_map(|&(n, g)| g.then_some(n)) {
        return Err(Error::Invalid(format!(
            "train: {name} is an FPL option (--model fpl); DTP sees flow crops (--input)"
        )));
    }
    let missing = |what: &str| Error::Invalid(format!("train --model dtp: {what} is required"));
    let opts = TrainOptions {
        samples,
        videos: a.videos.ok_or_else(|| missing("--videos"))?,
        val_samples,
        val_fraction: a.val_fraction,
        test_samples,
        flow: a.flow,
        init: a.init.ok_or_else(|| missing("--init"))?,
        bn: a.bn.into(),
        output,
        epochs: a.epochs,
        batch: a.batch,
        lr: a.lr.unwrap_or(1e-5),
        lr_drop_epoch: a.lr_drop_epoch,
        patience: a.patience,
        weight_decay: a.weight_decay.unwrap_or(1e-2),
        seed: a.seed,
        augment: a.augment,
        crop_size: a.crop_size,
        input_size: a.input_size,
        cache: a.cache,
        resume: a.resume,
        input: a.input,
        target: a.target,
        zero_fc: a.zero_fc,
        checkpoint_every: a.checkpoint_every,
        stop_after_batches: a.stop_after_batches,
    };
    let summary = train(&opts, gpu.as_ref())?;
    eprintln!(
        "{} batches trained; best epoch {} -> {}",
        summary.batches,
        summary.best_epoch,
        opts.output.join("best.safetensors").display()
    );
    if let Some(test) = &summary.test {
        println!(
            "test samples {}: {}",
            test.samples_file,
            opts.output.join("test.json").display()
        );
        let rows: Vec<Row> = test.rows.iter().map(Row::from).collect();
        print_table(&rows);
    }
    Ok(())
}

/// `dtp train --model fpl`: DTP's own options (the crops, the ResNet's
/// batch norms, the plateau rule) are refused rather than ignored.
fn run_fpl(
    a: RunArgs,
    samples: PathBuf,
    val_samples: Option<PathBuf>,
    test_samples: Option<PathBuf>,
    output: PathBuf,
    gpu: Option<&crate::engine::Gpu>,
) -> Result<()> {
    let dtp_only = [
        ("--input", a.input != DtpInput::Flow(9)),
        ("--bn", a.bn != BnArg::Partial),
        ("--zero-fc", a.zero_fc),
        ("--lr-drop-epoch", a.lr_drop_epoch.is_some()),
        ("--patience", a.patience != 3),
        ("--augment", a.augment != Augment::RandomCrop),
        ("--crop-size", a.crop_size != 256),
        ("--input-size", a.input_size != 224),
    ];
    if let Some(name) = dtp_only.iter().find_map(|&(n, g)| g.then_some(n)) {
        return Err(Error::Invalid(format!(
            "train --model fpl: {name} is a DTP option; FPL's are --streams, --poses, --target"
        )));
    }
    let init = match &a.init {
        None | Some(InitSpec::Random) => None,
        Some(InitSpec::Weights(p)) => Some(p.clone()),
        Some(other) => {
            return Err(Error::Invalid(format!(
            "train --model fpl: --init {other} is for DTP; FPL starts from `random` or FPL weights"
        )))
        }
    };
    let target = match a.target {
        DtpTarget::Correction => FplTarget::Correction,
        DtpTarget::Displacement => FplTarget::Displacement,
    };
    let o = FplOptions {
        samples,
        val_samples,
        val_fraction: a.val_fraction,
        test_samples,
        videos: a.videos,
        flow: a.flow,
        poses: a.poses,
        jaad: a.jaad_annotations.clone(),
        streams: a.streams,
        target,
        init,
        output,
        epochs: a.epochs,
        batch: a.batch,
        lr: a.lr.unwrap_or(FPL_ADAM.lr),
        weight_decay: a.weight_decay.unwrap_or(FPL_ADAM.weight_decay),
        seed: a.seed,
        cache: a.cache,
        resume: a.resume,
        checkpoint_every: a.checkpoint_every,
        stop_after_batches: a.stop_after_batches,
    };
    let summary = train_fpl(&o, gpu)?;
    eprintln!(
        "{} batches trained; best epoch {} -> {}",
        summary.batches,
        summary.best_epoch,
        o.output.join("best.safetensors").display()
    );
    if let Some(test) = &summary.test {
        println!(
            "test samples {}: {}",
            test.samples_file,
            o.output.join("test.json").display()
        );
        let rows: Vec<Row> = test.rows.iter().map(Row::from).collect();
        print_table(&rows);
    }
    Ok(())
}
