//! `dtp convert darknet --cfg C --weights W -o OUT.safetensors`: a Darknet
//! `.weights` file as safetensors under the names of `models::darknet`
//! (docs/yolov3.md), which `dtp infer yolov3` and the detector load.

use std::path::PathBuf;

use crate::cli::Global;
use crate::error::Result;
use crate::models::darknet::{read_weights, Cfg};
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
    }
}
