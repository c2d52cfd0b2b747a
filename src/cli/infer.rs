//! `dtp infer MODEL --weights W --input IN --output OUT`: run one model on a
//! safetensors tensor `input` and write `output`, so users can compare their
//! converted checkpoints against PyTorch.

use std::path::PathBuf;

use crate::cli::Global;
use crate::error::{Error, Result};
use crate::models::flownet2css::check_input;
use crate::models::weights::{save, SaveDtype, Weights};
use crate::models::{FlowNet2Css, GpuFlowNet2Css, GpuResNet18, ResNet18};

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Model {
    Resnet18,
    /// FlowNet2-CSS: `[N, 3, 2, H, W]` RGB 0..255 -> `[N, 2, H, W]` flow.
    #[value(name = "flownet2css")]
    Flownet2css,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    Gpu,
    Cpu,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Which network.
    pub model: Model,
    /// Weights as safetensors (PyTorch state-dict names).
    #[arg(long)]
    pub weights: PathBuf,
    /// Safetensors file holding the tensor `input`.
    #[arg(long)]
    pub input: PathBuf,
    /// Safetensors file to write with the tensor `output` (f32).
    #[arg(long)]
    pub output: PathBuf,
    /// `gpu` runs the WGSL kernels; `cpu` the plain-Rust reference.
    #[arg(long, value_enum, default_value = "gpu")]
    pub backend: Backend,
}

/// The tensor named `input` of an exchange file.
pub fn read_input(path: &std::path::Path) -> Result<crate::Tensor> {
    let w = Weights::open(path)?;
    if !w.contains("input") {
        let keys: Vec<&str> = w.keys().take(5).collect();
        return Err(Error::tensor(
            path,
            "input",
            format!(
                "missing (the file holds: {})",
                if keys.is_empty() {
                    "nothing".into()
                } else {
                    keys.join(", ")
                }
            ),
        ));
    }
    w.tensor_any("input")
}

pub fn run(args: Args, global: &Global) -> Result<()> {
    let x = read_input(&args.input)?;
    let y = match args.model {
        Model::Resnet18 => {
            let model = ResNet18::load(&args.weights)?;
            model
                .check_input(x.shape(), Some(&x))
                .map_err(|e| Error::tensor(&args.input, "input", e.to_string()))?;
            match args.backend {
                Backend::Cpu => model.forward_cpu(&x)?,
                Backend::Gpu => {
                    let gpu = global.gpu()?;
                    GpuResNet18::new(&gpu, &model)?.forward(&gpu, &x)?
                }
            }
        }
        Model::Flownet2css => {
            // Check the input before reading ~470 MB of weights.
            check_input(x.shape(), Some(&x))
                .map_err(|e| Error::tensor(&args.input, "input", e.to_string()))?;
            match args.backend {
                Backend::Cpu => FlowNet2Css::load(&args.weights)?.forward_cpu(&x)?,
                Backend::Gpu => {
                    let gpu = global.gpu()?;
                    let model = GpuFlowNet2Css::load(&gpu, &args.weights)?;
                    let (y, mem) = model.forward_with_memory(&gpu, &x)?;
                    eprintln!(
                        "peak device memory {:.1} MiB ({:.1} MiB of weights)",
                        mem.peak_bytes as f64 / (1 << 20) as f64,
                        model.weight_bytes() as f64 / (1 << 20) as f64
                    );
                    y
                }
            }
        }
    };
    save(&args.output, &[("output".to_string(), &y)], SaveDtype::F32)?;
    eprintln!("wrote output {:?} to {}", y.shape(), args.output.display());
    Ok(())
}
