//! `dtp train step`: K full-batch training steps on one batch, the same step
//! `dtp train` runs, writing everything the parity checks against PyTorch
//! compare: the model's tensors, Adam's moments and each step's loss.

use std::path::PathBuf;

use super::options::BackendChoice;
use super::Global;
use crate::error::{Error, Result};
use crate::models::resnet18::PREFIXES;
use crate::models::weights::{save, SaveDtype, Weights};
use crate::models::ResNet18;
use crate::ops::train::adam::AdamConfig;
use crate::tensor::Tensor;
use crate::train::{BnMode, StepConfig, Trainer};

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
pub struct StepArgs {
    /// Initial weights: a DTP ResNet-18 (torchvision names, the public
    /// code's `module.resnet18.` prefix accepted).
    #[arg(long)]
    pub weights: PathBuf,
    /// The batch: `input` [N, 2m, H, W] and `target` [N, 30].
    #[arg(long)]
    pub batch: PathBuf,
    /// Full-batch steps to take.
    #[arg(long, default_value_t = 1, value_parser = crate::cli::bounded::range(1_usize, 100000_usize))]
    pub steps: usize,
    #[arg(long, default_value_t = 1e-5, value_parser = crate::cli::bounded::above(0.0_f64, 1.0_f64))]
    pub lr: f64,
    /// L2 penalty added to the gradient (PyTorch Adam's weight_decay).
    #[arg(long, default_value_t = 0.0, value_parser = crate::cli::bounded::range(0.0_f64, 1.0_f64))]
    pub weight_decay: f64,
    /// Which batch norms train.
    #[arg(long, value_enum, default_value = "partial")]
    pub bn: BnArg,
    /// `gpu` runs the WGSL kernels; `cpu` the plain-Rust references.
    #[arg(long, value_enum, default_value = "gpu")]
    pub backend: BackendChoice,
    /// The state after the last step: the model's tensors under the input's
    /// names, `adam.m.<name>`, `adam.v.<name>` and `loss` [K].
    #[arg(short = 'o', long)]
    pub output: PathBuf,
}

fn batch_tensor(w: &Weights, name: &str) -> Result<Tensor> {
    if !w.contains(name) {
        return Err(Error::tensor(
            w.path(),
            name,
            "missing: a batch file holds `input` [N, 2m, H, W] and `target` [N, 30]",
        ));
    }
    w.tensor_any(name)
}

pub fn run(args: &StepArgs, global: &Global) -> Result<()> {
    let inputs = [
        ("--weights", args.weights.as_path()),
        ("--batch", &args.batch),
    ];
    crate::data::atomic::check_outputs(&[("-o", &args.output)], &inputs)?;
    if args.steps == 0 {
        return Err(Error::Invalid("--steps must be at least 1".into()));
    }
    let bn = BnMode::from(args.bn);
    let mut weights = Weights::open(&args.weights)?;
    weights.strip_common_prefix(&PREFIXES);
    let model = ResNet18::from_weights(&weights)?;
    weights.finish()?;
    let prefix = weights.prefix().to_string();
    let batch = Weights::open(&args.batch)?;
    let input = batch_tensor(&batch, "input")?;
    let target = batch_tensor(&batch, "target")?;
    let config = StepConfig {
        bn,
        adam: AdamConfig {
            lr: args.lr,
            weight_decay: args.weight_decay,
            ..AdamConfig::default()
        },
        momentum: 0.1,
    };
    let gpu = match args.backend {
        BackendChoice::Gpu => Some(global.gpu()?),
        BackendChoice::Cpu => None,
    };
    let backend = match &gpu {
        Some(g) => crate::ops::Backend::Gpu(g),
        None => crate::ops::Backend::Cpu,
    };
    let mut trainer = Trainer::new(backend, &model, config)?;
    let mut losses = Vec::with_capacity(args.steps);
    for k in 0..args.steps {
        let loss = trainer.step(&input, &target)?;
        eprintln!("step {}: loss {loss:.6e}", k + 1);
        losses.push(loss as f32);
    }
    let trained = trainer.model()?;
    let adam = trainer.adam_state()?;
    let loss = Tensor::new(vec![losses.len()], losses)?;
    let mut named: Vec<(String, &Tensor)> = trained
        .named_tensors()
        .into_iter()
        .map(|(n, t)| (format!("{prefix}{n}"), t))
        .collect();
    for (which, moments) in [("m", &adam.m), ("v", &adam.v)] {
        named.extend(
            moments
                .iter()
                .map(|(n, t)| (format!("adam.{which}.{prefix}{n}"), t)),
        );
    }
    named.push(("loss".into(), &loss));
    save(&args.output, &named, SaveDtype::F32)
}
