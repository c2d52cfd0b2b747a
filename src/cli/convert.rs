//! `dtp convert darknet --cfg C --weights W -o OUT.safetensors`: a Darknet
//! `.weights` file as safetensors under the names of `models::darknet`
//! (docs/yolov3.md), which `dtp infer yolov3` and the detector load.
//!
//! `dtp convert pth W.pth -o OUT.safetensors [--key K]`: a PyTorch
//! checkpoint's state dict as safetensors, every tensor under its own name
//! and dtype (every command also reads the `.pth` itself; docs/weights.md).

use std::collections::HashMap;
use std::path::PathBuf;

use safetensors::tensor::TensorView;

use crate::cli::Global;
use crate::data::atomic::write_atomic;
use crate::error::{Error, Result};
use crate::models::darknet::{read_weights, Cfg};
use crate::models::weights::{Origin, Weights};
use crate::models::YoloV3;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    pub format: Format,
}

#[derive(clap::Subcommand, Debug)]
pub enum Format {
    /// Darknet cfg + .weights (e.g. yolov3.cfg + yolov3.weights).
    Darknet(DarknetArgs),
    /// A PyTorch checkpoint (`torch.save`, zip or legacy format).
    Pth(PthArgs),
}

#[derive(clap::Args, Debug)]
pub struct PthArgs {
    /// The checkpoint (.pth, .pt, .pth.tar).
    pub checkpoint: PathBuf,
    /// Safetensors file to write.
    #[arg(short, long)]
    pub output: PathBuf,
    /// The key of the state dict in the checkpoint's top-level dict;
    /// without it, the top level if it holds tensors, else `state_dict`,
    /// else `model`.
    #[arg(long)]
    pub key: Option<String>,
}

#[derive(clap::Args, Debug)]
pub struct DarknetArgs {
    /// The network description; the embedded yolov3.cfg without it.
    #[arg(long)]
    pub cfg: Option<PathBuf>,
    /// The Darknet weights file.
    #[arg(long)]
    pub weights: PathBuf,
    /// Safetensors file to write (F32).
    #[arg(short, long)]
    pub output: PathBuf,
}

pub fn load_cfg(path: Option<&PathBuf>) -> Result<Cfg> {
    match path {
        Some(p) => Cfg::load(p),
        None => Ok(Cfg::yolov3()),
    }
}

pub fn run(args: Args, _global: &Global) -> Result<()> {
    match args.format {
        Format::Darknet(a) => {
            let mut inputs = vec![("--weights", a.weights.as_path())];
            inputs.extend(a.cfg.as_deref().map(|c| ("--cfg", c)));
            crate::data::atomic::check_outputs(&[("-o", &a.output)], &inputs)?;
            let cfg = load_cfg(a.cfg.as_ref())?;
            let convs = read_weights(&a.weights, &cfg)?;
            let model = YoloV3::from_darknet(cfg, convs);
            model.save(&a.output)?;
            eprintln!(
                "wrote {} tensors ({} parameters) to {}",
                model.named_tensors().len(),
                model.parameters(),
                a.output.display()
            );
            Ok(())
        }
        Format::Pth(a) => {
            crate::data::atomic::check_outputs(
                &[("-o", &a.output)],
                &[("CHECKPOINT", &a.checkpoint)],
            )?;
            let w = Weights::open_key(&a.checkpoint, a.key.as_deref())?;
            if *w.origin() == Origin::Safetensors {
                return Err(Error::file(
                    &a.checkpoint,
                    "already safetensors: every command reads it as it is",
                ));
            }
            let mut names: Vec<&str> = w.keys().collect();
            names.sort_unstable();
            let mut tensors = Vec::with_capacity(names.len());
            for name in &names {
                tensors.push((name.to_string(), w.raw(name)?));
            }
            let views: Vec<(String, TensorView)> = tensors
                .iter()
                .map(|(name, (dtype, shape, bytes))| {
                    TensorView::new(*dtype, shape.clone(), bytes)
                        .map(|v| (name.clone(), v))
                        .map_err(|e| Error::tensor(&a.checkpoint, name, format!("{e:?}")))
                })
                .collect::<Result<_>>()?;
            let source = a
                .checkpoint
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let metadata = HashMap::from([
                ("source".to_string(), source),
                ("source_format".to_string(), w.origin().to_string()),
                ("converted_by".to_string(), "dtp convert pth".to_string()),
            ]);
            let bytes = safetensors::serialize(views, &Some(metadata))
                .map_err(|e| Error::file(&a.output, format!("{e:?}")))?;
            write_atomic(&a.output, &bytes)?;
            eprintln!(
                "wrote {} tensors from {} ({}) to {}",
                names.len(),
                a.checkpoint.display(),
                w.origin(),
                a.output.display()
            );
            Ok(())
        }
    }
}
