//! `--init`: the weights a training run starts from.
//!
//! - `imagenet:R`: TSN cross-modality init from torchvision's
//!   ImageNet ResNet-18 state dict. conv1's 2m input channels each get the
//!   mean over RGB of the ImageNet filters (an RGB input keeps them as they
//!   are); conv1.bias and fc (Linear(512,
//!   30)) get PyTorch's default init; everything else is copied and the
//!   ImageNet fc (`[1000, 512]`) is dropped.
//! - `random`: torchvision's init: conv weights
//!   `kaiming_normal_(mode="fan_out", nonlinearity="relu")`, BN weight 1,
//!   bias 0, running mean 0, variance 1; conv1.bias and fc as above.
//! - `W.safetensors`: a DTP checkpoint (`ResNet18::load`: the public
//!   code's `module.resnet18.` prefix is accepted).
//!
//! Every draw comes from a ChaCha8 generator seeded with the run's seed, so
//! an init is reproducible.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::models::weights::Weights;
use crate::models::{DtpInput, ResNet18};
use crate::tensor::Tensor;

#[derive(Clone, Debug, PartialEq)]
pub enum InitSpec {
    ImageNet(PathBuf),
    Random,
    Weights(PathBuf),
}

impl InitSpec {
    /// The weights file it reads, if any.
    pub fn path(&self) -> Option<&std::path::Path> {
        match self {
            InitSpec::ImageNet(p) | InitSpec::Weights(p) => Some(p),
            InitSpec::Random => None,
        }
    }
}

impl FromStr for InitSpec {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.split_once(':') {
            Some(("imagenet", p)) if !p.is_empty() => Ok(InitSpec::ImageNet(p.into())),
            Some(("imagenet", _)) => Err(Error::Invalid(
                "--init imagenet needs the torchvision file: imagenet:R".into(),
            )),
            _ if s == "random" => Ok(InitSpec::Random),
            _ if !s.is_empty() => Ok(InitSpec::Weights(s.into())),
            _ => Err(Error::Invalid(
                "--init: expected imagenet:R, random or W.safetensors".into(),
            )),
        }
    }
}

impl std::fmt::Display for InitSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            InitSpec::ImageNet(p) => write!(f, "imagenet:{}", p.display()),
            InitSpec::Random => write!(f, "random"),
            InitSpec::Weights(p) => write!(f, "{}", p.display()),
        }
    }
}

/// PyTorch's default init of a conv or linear layer's weight and bias:
/// `U(-1/sqrt(fan_in), 1/sqrt(fan_in))`.
fn default_uniform(shape: &[usize], fan_in: usize, rng: &mut ChaCha8Rng) -> Tensor {
    let bound = 1.0 / (fan_in as f64).sqrt();
    Tensor::from_fn(shape, |_| rng.gen_range(-bound..bound) as f32)
}

/// `N(0, std)` by Box-Muller (two uniforms per pair of normals).
fn normal(shape: &[usize], std: f64, rng: &mut ChaCha8Rng) -> Tensor {
    let mut spare: Option<f64> = None;
    Tensor::from_fn(shape, |_| {
        let z = spare.take().unwrap_or_else(|| {
            // 1 - u keeps the logarithm's argument in (0, 1].
            let (u, v): (f64, f64) = (1.0 - rng.gen::<f64>(), rng.gen());
            let r = (-2.0 * u.ln()).sqrt();
            let a = std::f64::consts::TAU * v;
            spare = Some(r * a.sin());
            r * a.cos()
        });
        (z * std) as f32
    })
}

/// A ResNet-18 from named tensors, checked as a loaded file would be.
fn from_named(source: &Path, named: &[(String, Tensor)]) -> Result<ResNet18> {
    let views: Vec<(String, safetensors::tensor::TensorView)> = named
        .iter()
        .map(|(name, t)| {
            let bytes: &[u8] = bytemuck::cast_slice(t.data());
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, t.shape().to_vec(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| Error::tensor(source, name, format!("{e:?}")))
        })
        .collect::<Result<_>>()?;
    let bytes =
        safetensors::serialize(views, &None).map_err(|e| Error::file(source, format!("{e:?}")))?;
    let w = Weights::from_bytes(source, bytes)?;
    let model = ResNet18::from_weights(&w)?;
    w.finish()?;
    Ok(model)
}

/// The tensors of `--init random` for `channels` input channels, in
/// state-dict order.
fn random_tensors(channels: usize, rng: &mut ChaCha8Rng) -> Vec<(String, Tensor)> {
    // Names and shapes from a template model; the values are replaced.
    let template = ResNet18::random(channels, 0);
    template
        .named_tensors()
        .into_iter()
        .map(|(name, t)| {
            let shape = t.shape().to_vec();
            let value = match (name.as_str(), shape.as_slice()) {
                ("conv1.bias", _) => default_uniform(&shape, channels * 49, rng),
                ("fc.weight" | "fc.bias", _) => default_uniform(&shape, 512, rng),
                // kaiming_normal_(mode="fan_out"): std = sqrt(2 / (cout * kh * kw)).
                (_, [cout, _, kh, kw]) => {
                    normal(&shape, (2.0 / (cout * kh * kw) as f64).sqrt(), rng)
                }
                (n, _) if n.ends_with("running_var") || n.ends_with(".weight") => {
                    Tensor::from_fn(&shape, |_| 1.0)
                }
                _ => Tensor::zeros(&shape),
            };
            (name, value)
        })
        .collect()
}

/// The model `spec` gives for `input`: `--init W` (pre-training, then
/// fine-tuning) must be a model of the same input.
pub fn init_model(spec: &InitSpec, input: DtpInput, seed: u64) -> Result<ResNet18> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let channels = input.channels();
    match spec {
        InitSpec::Random => from_named(
            Path::new("--init random"),
            &random_tensors(channels, &mut rng),
        ),
        InitSpec::Weights(path) => {
            // conv1 first: the clearest message for a model of another input.
            let found = Weights::open(path)?.shape("conv1.weight")?;
            if found.get(1) != Some(&channels) {
                return Err(Error::tensor(
                    path,
                    "conv1.weight",
                    format!(
                        "shape {found:?}: a model of another input; the run's --input \
                         {input} has {channels} channels"
                    ),
                ));
            }
            ResNet18::load(path)
        }
        InitSpec::ImageNet(path) => imagenet(path, channels, &mut rng),
    }
}

/// TSN's cross-modality init for flows; an RGB input keeps the filters.
fn imagenet(path: &Path, channels: usize, rng: &mut ChaCha8Rng) -> Result<ResNet18> {
    let w = Weights::open(path)?;
    let rgb = w.shape("conv1.weight")?;
    if rgb != [64, 3, 7, 7] {
        return Err(Error::tensor(
            path,
            "conv1.weight",
            format!(
                "expected torchvision's ImageNet RGB conv1 [64, 3, 7, 7], found {rgb:?} \
                 (a DTP checkpoint goes to --init W.safetensors)"
            ),
        ));
    }
    let rgb = w.tensor_any("conv1.weight")?;
    // The mean over the three colour filters, the same for every flow channel.
    let mut conv1 = Tensor::zeros(&[64, channels, 7, 7]);
    for o in 0..64 {
        for k in 0..49 {
            let mean = (0..3)
                .map(|c| rgb.data()[(o * 3 + c) * 49 + k] as f64)
                .sum::<f64>()
                / 3.0;
            for c in 0..channels {
                conv1.data_mut()[(o * channels + c) * 49 + k] = mean as f32;
            }
        }
    }
    if channels == 3 {
        conv1 = rgb.clone();
    }
    // ImageNet's classifier does not fit the 30 outputs: read (so the
    // unused-key check passes) and dropped.
    for name in ["fc.weight", "fc.bias"] {
        if w.contains(name) {
            w.tensor_any(name)?;
        }
    }
    let mut named = Vec::new();
    for (name, shape) in ResNet18::random(channels, 0)
        .named_tensors()
        .into_iter()
        .map(|(n, t)| (n, t.shape().to_vec()))
    {
        let value = match name.as_str() {
            "conv1.weight" => conv1.clone(),
            "conv1.bias" => default_uniform(&shape, channels * 49, rng),
            "fc.weight" | "fc.bias" => default_uniform(&shape, 512, rng),
            _ => w.tensor(&name, &shape)?,
        };
        named.push((name, value));
    }
    w.finish()?;
    from_named(path, &named)
}
