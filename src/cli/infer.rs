//! `dtp infer MODEL --weights W --input IN --output OUT`: run one model on a
//! safetensors tensor `input` and write `output`, so users can compare their
//! converted checkpoints against PyTorch.

use std::path::PathBuf;

use crate::cli::options::BackendChoice;
use crate::cli::Global;
use crate::error::{Error, Result};
use crate::models::flownet2css::check_input;
use crate::models::weights::{save, SaveDtype, Weights};
use crate::models::{FlowNet2Css, GpuFlowNet2Css, GpuResNet18, GpuYoloV3, ResNet18, YoloV3};

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Model {
    Resnet18,
    /// FlowNet2-CSS: `[N, 3, 2, H, W]` RGB 0..255 -> `[N, 2, H, W]` flow.
    #[value(name = "flownet2css")]
    Flownet2css,
    /// YOLOv3: `[N, 3, H, W]` RGB 0..1 (H, W multiples of 32) -> raw heads
    /// `head0` (stride 32), `head1` (16), `head2` (8).
    #[value(name = "yolov3")]
    Yolov3,
    /// Faster R-CNN (torchvision's fasterrcnn_resnet50_fpn): `image` `[3, H,
    /// W]` RGB 0..1 -> FPN features, RPN head outputs, proposals and the
    /// final `boxes`, `scores`, `labels`.
    #[value(name = "fasterrcnn")]
    Fasterrcnn,
    /// Keypoint R-CNN (torchvision's keypointrcnn_resnet50_fpn): `image`
    /// `[3, H, W]` RGB 0..1 -> `boxes`, `scores`, `labels`, `keypoints`
    /// `[D, 17, 3]`, `keypoints_scores`, `heatmaps`; with a tensor `boxes`
    /// `[K, 4]` (image pixels) in the input, the keypoint head on those boxes
    /// alone (what `dtp pose` runs).
    #[value(name = "keypointrcnn")]
    Keypointrcnn,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Which network.
    pub model: Model,
    /// Weights: safetensors or a PyTorch checkpoint (`torch.save`, zip or
    /// legacy format), in PyTorch state-dict names.
    #[arg(long)]
    pub weights: PathBuf,
    /// Safetensors file holding the tensor `input`.
    #[arg(long)]
    pub input: PathBuf,
    /// Safetensors file to write with the tensor `output` (f32; YOLOv3:
    /// `head0`, `head1`, `head2`).
    #[arg(long)]
    pub output: PathBuf,
    /// Darknet cfg of a YOLO network; the embedded yolov3.cfg without it.
    #[arg(long)]
    pub cfg: Option<PathBuf>,
    /// `gpu` runs the WGSL kernels; `cpu` the plain-Rust reference.
    #[arg(long, value_enum, default_value = "gpu")]
    pub backend: BackendChoice,
    /// Faster and Keypoint R-CNN: the resized image's short side.
    #[arg(long, default_value_t = 800, value_parser = clap::value_parser!(u32).range(32..=4096))]
    pub min_size: u32,
    /// Faster and Keypoint R-CNN: the resized image's long side at most.
    #[arg(long, default_value_t = 1333, value_parser = clap::value_parser!(u32).range(32..=8192))]
    pub max_size: u32,
}

/// The tensor named `input` of an exchange file.
pub fn read_input(path: &std::path::Path) -> Result<crate::Tensor> {
    read_named(path, "input")
}

/// The tensor `name` of an exchange file, its absence an error naming it.
fn read_named(path: &std::path::Path, name: &str) -> Result<crate::Tensor> {
    let w = Weights::open(path)?;
    if !w.contains(name) {
        let keys: Vec<&str> = w.keys().take(5).collect();
        return Err(Error::tensor(
            path,
            name,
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
    w.tensor_any(name)
}

pub fn run(args: Args, global: &Global) -> Result<()> {
    let mut inputs = vec![
        ("--weights", args.weights.as_path()),
        ("--input", &args.input),
    ];
    inputs.extend(args.cfg.as_deref().map(|c| ("--cfg", c)));
    crate::data::atomic::check_outputs(&[("-o", &args.output)], &inputs)?;
    if args.model == Model::Fasterrcnn {
        return fasterrcnn(&args, global);
    }
    if args.model == Model::Keypointrcnn {
        return keypointrcnn(&args, global);
    }
    let x = read_input(&args.input)?;
    if args.model == Model::Yolov3 {
        return yolov3(&args, x, global);
    }
    let y = match args.model {
        Model::Resnet18 => {
            let model = ResNet18::load(&args.weights)?;
            model
                .check_input(x.shape(), Some(&x))
                .map_err(|e| Error::tensor(&args.input, "input", e.to_string()))?;
            match args.backend {
                BackendChoice::Cpu => model.forward_cpu(&x)?,
                BackendChoice::Gpu => {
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
                BackendChoice::Cpu => FlowNet2Css::load(&args.weights)?.forward_cpu(&x)?,
                BackendChoice::Gpu => {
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
        Model::Yolov3 | Model::Fasterrcnn | Model::Keypointrcnn => unreachable!("handled above"),
    };
    save(&args.output, &[("output".to_string(), &y)], SaveDtype::F32)?;
    eprintln!("wrote output {:?} to {}", y.shape(), args.output.display());
    Ok(())
}

fn yolov3(args: &Args, x: crate::Tensor, global: &Global) -> Result<()> {
    let cfg = crate::cli::convert::load_cfg(args.cfg.as_ref())?;
    crate::models::yolov3::check_input(&cfg, x.shape(), Some(&x))
        .map_err(|e| Error::tensor(&args.input, "input", e.to_string()))?;
    let model = YoloV3::load(cfg, &args.weights)?;
    let heads = match args.backend {
        BackendChoice::Cpu => model.forward_cpu(&x)?,
        BackendChoice::Gpu => {
            let gpu = global.gpu()?;
            GpuYoloV3::new(&gpu, &model)?.forward(&gpu, &x)?
        }
    };
    let named: Vec<(String, &crate::Tensor)> = heads
        .iter()
        .enumerate()
        .map(|(i, t)| (format!("head{i}"), t))
        .collect();
    save(&args.output, &named, SaveDtype::F32)?;
    let shapes: Vec<String> = named
        .iter()
        .map(|(n, t)| format!("{n} {:?}", t.shape()))
        .collect();
    eprintln!("wrote {} to {}", shapes.join(", "), args.output.display());
    Ok(())
}

fn fasterrcnn(args: &Args, global: &Global) -> Result<()> {
    use crate::models::fasterrcnn::{self, transform::Transform, FasterRcnn, GpuFasterRcnn};
    let image = read_named(&args.input, "image")?;
    fasterrcnn::check_image(image.shape(), Some(&image))
        .map_err(|e| Error::tensor(&args.input, "image", e.to_string()))?;
    let t = Transform {
        min_size: args.min_size as usize,
        max_size: args.max_size as usize,
    };
    let model = FasterRcnn::load(&args.weights)?;
    let start = std::time::Instant::now();
    let out = match args.backend {
        BackendChoice::Cpu => model.forward_cpu(&image, &t)?,
        BackendChoice::Gpu => {
            let gpu = global.gpu()?;
            let dev = GpuFasterRcnn::new(&gpu, &model)?;
            let weights = gpu.memory().live_bytes;
            let start = std::time::Instant::now();
            let out = dev.forward(&gpu, &image, &t)?;
            let s = dev.last_times();
            eprintln!(
                "device forward {:.2} s (transform {:.3}, backbone+FPN+RPN head {:.3}, \
                 proposals {:.3}, box head {:.3}, detections {:.3}); peak device memory \
                 {:.1} MiB ({:.1} MiB of weights)",
                start.elapsed().as_secs_f64(),
                s.transform,
                s.features,
                s.proposals,
                s.box_head,
                s.detections,
                gpu.memory().peak_bytes as f64 / (1 << 20) as f64,
                weights as f64 / (1 << 20) as f64
            );
            out
        }
    };
    let [h, w] = [image.shape()[1], image.shape()[2]];
    eprintln!(
        "{:.2} s in all; {:.1} GMAC at {h}x{w} with {} proposals",
        start.elapsed().as_secs_f64(),
        model.macs(h, w, &t, out.proposals.shape()[0]) as f64 * 1e-9,
        out.proposals.shape()[0]
    );
    fasterrcnn::save_outputs(&args.output, &out)?;
    eprintln!(
        "wrote {} proposals and {} detections to {}",
        out.proposals.shape()[0],
        out.detections.scores.len(),
        args.output.display()
    );
    Ok(())
}

fn keypointrcnn(args: &Args, global: &Global) -> Result<()> {
    use crate::models::fasterrcnn::{check_image, transform::Transform};
    use crate::models::keypointrcnn::{self, GpuKeypointRcnn, KeypointRcnn};
    let image = read_named(&args.input, "image")?;
    check_image(image.shape(), Some(&image))
        .map_err(|e| Error::tensor(&args.input, "image", e.to_string()))?;
    let boxes = if Weights::open(&args.input)?.contains("boxes") {
        let b = read_named(&args.input, "boxes")?;
        keypointrcnn::check_boxes(&b)
            .map_err(|e| Error::tensor(&args.input, "boxes", e.to_string()))?;
        Some(b)
    } else {
        None
    };
    let t = Transform {
        min_size: args.min_size as usize,
        max_size: args.max_size as usize,
    };
    let model = KeypointRcnn::load(&args.weights)?;
    let start = std::time::Instant::now();
    let out = match (args.backend, &boxes) {
        (BackendChoice::Cpu, Some(b)) => model.on_boxes_cpu(&image, b, &t)?,
        (BackendChoice::Cpu, None) => model.forward_cpu(&image, &t)?,
        (BackendChoice::Gpu, _) => {
            let gpu = global.gpu()?;
            let dev = GpuKeypointRcnn::new(&gpu, &model)?;
            let weights = gpu.memory().live_bytes;
            let start = std::time::Instant::now();
            let out = match &boxes {
                Some(b) => dev.on_boxes(&gpu, &image, b, &t)?,
                None => dev.forward(&gpu, &image, &t)?,
            };
            eprintln!(
                "device forward {:.2} s; peak device memory {:.1} MiB ({:.1} MiB of weights)",
                start.elapsed().as_secs_f64(),
                gpu.memory().peak_bytes as f64 / (1 << 20) as f64,
                weights as f64 / (1 << 20) as f64
            );
            out
        }
    };
    let d = out.boxes.shape()[0];
    eprintln!(
        "{:.2} s in all; keypoint head {:.1} GMAC on {d} boxes",
        start.elapsed().as_secs_f64(),
        model.head.macs(d) as f64 * 1e-9
    );
    keypointrcnn::save_outputs(&args.output, &out, boxes.is_none())?;
    eprintln!(
        "wrote {d} {} with keypoints to {}",
        if boxes.is_some() {
            "given boxes"
        } else {
            "detections"
        },
        args.output.display()
    );
    Ok(())
}
