//! The DTP model as a weights file describes it: the ResNet-18, what it
//! sees (a stack of m flows, or one RGB crop: the paper's input variants),
//! what it outputs (the CV correction C, or the raw displacement
//! ΔL = L[t+k] - L[t]) and the crop side it was trained at. `dtp train`
//! writes these as safetensors metadata; `dtp forecast` and `dtp eval`
//! follow them.

use std::collections::HashMap;
use std::fmt;
use std::path::Path;
use std::str::FromStr;

use crate::error::{quote, Error, Result};
use crate::models::resnet18::PREFIXES;
use crate::models::weights::{save_with_metadata, SaveDtype, Weights};
use crate::models::ResNet18;
use crate::ops::image::crop::CROP;

use crate::models::resnet18::dtp_input_channels;
pub use crate::models::resnet18::MAX_FLOWS;

/// torchvision's ImageNet normalisation of an RGB crop in 0..1.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// What the network sees of a pedestrian at step t.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(into = "String", try_from = "String")]
pub enum DtpInput {
    /// The flows of steps t-m+1..=t: 2m channels (SPEC.md "Flow input").
    Flow(usize),
    /// The RGB crop at t, 0..1 then ImageNet-normalised: 3 channels.
    Rgb,
}

impl DtpInput {
    pub fn channels(self) -> usize {
        match self {
            DtpInput::Flow(m) => 2 * m,
            DtpInput::Rgb => 3,
        }
    }

    /// Consecutive steps ending at t whose crops the input needs.
    pub fn steps(self) -> usize {
        match self {
            DtpInput::Flow(m) => m,
            DtpInput::Rgb => 1,
        }
    }

    /// What a weights file without `input` metadata holds, from conv1's
    /// input channels: 3 is RGB, an even count is a stack of flows.
    pub fn from_channels(c: usize) -> Option<DtpInput> {
        match c {
            3 => Some(DtpInput::Rgb),
            c if dtp_input_channels(c) => Some(DtpInput::Flow(c / 2)),
            _ => None,
        }
    }
}

impl fmt::Display for DtpInput {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        match self {
            DtpInput::Flow(m) => write!(f, "flow{m}"),
            DtpInput::Rgb => f.write_str("rgb"),
        }
    }
}

impl FromStr for DtpInput {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad =
            || format!("`{s}`: expected flow1 .. flow{MAX_FLOWS} (a stack of m flows) or rgb");
        if s == "rgb" {
            return Ok(DtpInput::Rgb);
        }
        let m: usize = s
            .strip_prefix("flow")
            .ok_or_else(bad)?
            .parse()
            .map_err(|_| bad())?;
        if !(1..=MAX_FLOWS).contains(&m) {
            return Err(bad());
        }
        Ok(DtpInput::Flow(m))
    }
}

impl From<DtpInput> for String {
    fn from(i: DtpInput) -> String {
        i.to_string()
    }
}

impl TryFrom<String> for DtpInput {
    type Error = String;
    fn try_from(s: String) -> std::result::Result<Self, String> {
        s.parse()
    }
}

/// What the 30 outputs mean, ordered `[x_1..x_15, y_1..y_15]`.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum DtpTarget {
    /// The correction C: `Lhat[t+k] = Lcv[t+k] + C_k` (the paper's).
    Correction,
    /// The displacement ΔL: `Lhat[t+k] = L[t] + ΔL_k`.
    Displacement,
}

impl DtpTarget {
    pub fn name(self) -> &'static str {
        match self {
            DtpTarget::Correction => "correction",
            DtpTarget::Displacement => "displacement",
        }
    }
}

impl FromStr for DtpTarget {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "correction" => Ok(DtpTarget::Correction),
            "displacement" => Ok(DtpTarget::Displacement),
            _ => Err(format!("`{s}`: expected correction or displacement")),
        }
    }
}

/// A file another model of dtp wrote (its metadata `model`, FPL's `fpl`) is
/// not a DTP checkpoint: say which model it is before any tensor is missed.
pub fn refuse_other_model(w: &Weights) -> Result<()> {
    match w.metadata().get("model").map(String::as_str) {
        None | Some("dtp") => Ok(()),
        Some("fpl") => Err(Error::file(
            w.path(),
            "this is an FPL weights file (`dtp train --model fpl`), not a DTP one: load it \
             as FPL (models::Fpl::load)",
        )),
        Some(other) => Err(Error::file(
            w.path(),
            format!(
                "metadata `model` is `{}`: not a DTP weights file",
                quote(other)
            ),
        )),
    }
}

/// A DTP weights file: the network and how to feed and read it.
#[derive(Clone, Debug)]
pub struct DtpModel {
    pub net: ResNet18,
    pub input: DtpInput,
    pub target: DtpTarget,
    /// The crop side the network was trained at.
    pub input_size: usize,
}

impl DtpModel {
    /// The paper's model around `net`: a stack of flows (m from conv1), the
    /// correction target, 224x224 crops.
    pub fn paper(net: ResNet18) -> Result<DtpModel> {
        match DtpInput::from_channels(net.in_channels) {
            Some(input @ DtpInput::Flow(_)) => Ok(DtpModel {
                net,
                input,
                target: DtpTarget::Correction,
                input_size: CROP,
            }),
            _ => Err(Error::Invalid(format!(
                "a ResNet-18 of {} input channels is not a stack of 1..={MAX_FLOWS} flows",
                net.in_channels
            ))),
        }
    }

    /// The metadata keys `dtp train` writes: `input` (`flow9`, `rgb`, ...),
    /// `target` (`correction`, `displacement`) and `input_size`. A file
    /// without them (a checkpoint of the public code) is read as the paper's
    /// model: flows (m from conv1), correction, 224.
    pub fn load(path: &Path) -> Result<DtpModel> {
        let (net, w) = Weights::load(path, &PREFIXES, |w| {
            refuse_other_model(w)?;
            ResNet18::from_weights(w)
        })?;
        let meta = w.metadata();
        let key = |k: &str| meta.get(k).map(String::as_str);
        let bad = |k: &str, msg: String| Error::file(path, format!("metadata `{k}`: {msg}"));
        let input = match key("input") {
            Some(s) => s.parse().map_err(|e| bad("input", e))?,
            None => DtpInput::from_channels(net.in_channels).ok_or_else(|| {
                Error::tensor(
                    path,
                    "conv1.weight",
                    format!(
                        "{} input channels: neither 3 (RGB) nor 2m flows with m in 1..={MAX_FLOWS}",
                        net.in_channels
                    ),
                )
            })?,
        };
        if input.channels() != net.in_channels {
            return Err(Error::tensor(
                path,
                "conv1.weight",
                format!(
                    "{} input channels, but the metadata says input `{input}` ({} channels)",
                    net.in_channels,
                    input.channels()
                ),
            ));
        }
        let target = match key("target") {
            Some(s) => s.parse().map_err(|e| bad("target", e))?,
            None => DtpTarget::Correction,
        };
        let input_size = match key("input_size") {
            None => CROP,
            // `dtp train --input-size`'s range: a 1x1 crop or a huge one is
            // not a model dtp made.
            Some(s) => s
                .parse()
                .ok()
                .filter(|n: &usize| (16..=1024).contains(n))
                .ok_or_else(|| {
                    bad(
                        "input_size",
                        format!("`{}` is not a crop side from 16 to 1024", quote(s)),
                    )
                })?,
        };
        Ok(DtpModel {
            net,
            input,
            target,
            input_size,
        })
    }

    /// The network's tensors with this model's metadata (and `extra`).
    pub fn save(&self, path: &Path, dtype: SaveDtype, extra: &[(&str, String)]) -> Result<()> {
        let mut meta = self.metadata();
        for (k, v) in extra {
            meta.insert(k.to_string(), v.clone());
        }
        let tensors = self.net.named_tensors();
        crate::models::weights::check_finite(path, &tensors)?;
        save_with_metadata(path, &tensors, dtype, Some(meta))
    }

    /// The metadata that describes this model (see `load`).
    pub fn metadata(&self) -> HashMap<String, String> {
        HashMap::from([
            ("input".to_string(), self.input.to_string()),
            ("target".to_string(), self.target.name().to_string()),
            ("input_size".to_string(), self.input_size.to_string()),
        ])
    }
}
