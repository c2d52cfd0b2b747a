//! `dtp train`: train the DTP ResNet-18 on samples CSVs and their videos
//! (docs/training.md), and `dtp train step`, K steps on one batch for the
//! parity checks against PyTorch.

use std::path::PathBuf;

use super::baselines::{print_table, Row};
use super::infer::Backend as BackendArg;
use super::train_step::StepArgs;
use super::Global;
use crate::error::Result;
use crate::flow::FlowBackend;
use crate::models::{DtpInput, DtpTarget};
use crate::train::init::InitSpec;
use crate::train::run::{train, Augment, TrainOptions};
use crate::train::BnMode;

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
}

/// Which batch norms train.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BnArg {
    /// TSN partial BN (the paper): bn1 trains, every other BN is frozen.
    Partial,
    /// Every BN trains (the public code's `model.train()`).
    Train,
    /// No BN trains.
    Frozen,
}

impl From<BnArg> for BnMode {
    fn from(b: BnArg) -> Self {
        match b {
            BnArg::Partial => BnMode::Partial,
            BnArg::Train => BnMode::Train,
            BnArg::Frozen => BnMode::Frozen,
        }
    }
}

#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Training samples: the CSV of `dtp annotate --samples` or `dtp dataset`.
    #[arg(long, required = true)]
    pub samples: Option<PathBuf>,
    /// Directory of the videos, named as the samples' `video` column
    /// (`NAME.mp4`, `.mkv`, `.avi` or `.mov`).
    #[arg(long, required = true)]
    pub videos: Option<PathBuf>,
    /// Validation samples (same format), scored every epoch beside CV.
    #[arg(long)]
    pub val_samples: Option<PathBuf>,
    /// Hold out whole tracks of --samples, about this fraction of the
    /// samples, for validation (the paper's 80/20 split of machine-annotated
    /// data: `--val-fraction 0.2`); instead of --val-samples.
    #[arg(long, conflicts_with = "val_samples")]
    pub val_fraction: Option<f64>,
    /// Test samples: best.safetensors is scored on them after the last
    /// epoch, beside CV and CA (OUTDIR/test.json).
    #[arg(long)]
    pub test_samples: Option<PathBuf>,
    /// `farneback` (built in) or `flownet2css:W.safetensors`.
    #[arg(long, default_value = "farneback")]
    pub flow: FlowBackend,
    /// `imagenet:R.safetensors` (TSN cross-modality), `random`
    /// (torchvision's init) or a DTP `W.safetensors` to continue from.
    #[arg(long, required = true)]
    pub init: Option<InitSpec>,
    /// Which batch norms train (partial: the paper's TSN partial BN).
    #[arg(long, value_enum, default_value = "partial")]
    pub bn: BnArg,
    /// Output directory: checkpoint.safetensors, best.safetensors, log.jsonl, loss.png.
    #[arg(short, long, required = true)]
    pub output: Option<PathBuf>,
    #[arg(long, default_value_t = 30)]
    pub epochs: usize,
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-5)]
    pub lr: f64,
    /// Divide lr by 10 from this (1-based) epoch on; without it lr drops once
    /// when validation MSE has not improved for --patience epochs.
    #[arg(long)]
    pub lr_drop_epoch: Option<usize>,
    /// Epochs without a better validation MSE before the plateau rule drops lr.
    #[arg(long, default_value_t = 3)]
    pub patience: usize,
    /// L2 penalty added to the gradient (PyTorch `Adam(weight_decay=...)`).
    #[arg(long, default_value_t = 1e-2)]
    pub weight_decay: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// `random-crop`: crops at --crop-size then a random --input-size window;
    /// `none`: the forecaster's crops at --input-size.
    #[arg(long, value_enum, default_value = "random-crop")]
    pub augment: Augment,
    #[arg(long, default_value_t = 256)]
    pub crop_size: usize,
    /// The network's input side (stored in the weights' metadata).
    #[arg(long, default_value_t = 224)]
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
    /// Also write the checkpoint every this many batches inside an epoch.
    #[arg(long)]
    pub checkpoint_every: Option<usize>,
    /// Where the network trains and the flow is computed.
    #[arg(long, value_enum, default_value = "gpu")]
    pub backend: BackendArg,
    /// Stop after this many batches, as if killed (for tests of --resume).
    #[arg(long, hide = true)]
    pub stop_after_batches: Option<usize>,
}

pub fn run(args: Args, global: &Global) -> Result<()> {
    if let Some(Sub::Step(step)) = &args.command {
        return super::train_step::run(step, global);
    }
    let a = args.run;
    // clap's `required` makes these present when there is no subcommand.
    let opts = TrainOptions {
        samples: a.samples.expect("required"),
        videos: a.videos.expect("required"),
        val_samples: a.val_samples,
        val_fraction: a.val_fraction,
        test_samples: a.test_samples,
        flow: a.flow,
        init: a.init.expect("required"),
        bn: a.bn.into(),
        output: a.output.expect("required"),
        epochs: a.epochs,
        batch: a.batch,
        lr: a.lr,
        lr_drop_epoch: a.lr_drop_epoch,
        patience: a.patience,
        weight_decay: a.weight_decay,
        seed: a.seed,
        augment: a.augment,
        crop_size: a.crop_size,
        input_size: a.input_size,
        cache: a.cache,
        resume: a.resume,
        input: a.input,
        target: a.target,
        checkpoint_every: a.checkpoint_every,
        stop_after_batches: a.stop_after_batches,
    };
    let gpu = match a.backend {
        BackendArg::Gpu => Some(global.gpu()?),
        BackendArg::Cpu => None,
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
