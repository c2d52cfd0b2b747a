//! Darknet's formats: the `.cfg` network description and the `.weights`
//! file, as pjreddie/darknet reads them (see docs/yolov3.md for the facts).
//! Only what YOLOv3 uses is accepted — `[convolutional]` (with or without
//! batch norm, leaky or linear), `[shortcut]`, `[route]`, `[upsample]` and
//! `[yolo]` — and anything else is an error naming the line, never a layer
//! silently computed wrong.
//!
//! Tensor names follow the usual PyTorch-from-cfg naming: the convolution of
//! layer `i` (0-based, `[net]` not counted) is `module_list.{i}.conv_{i}.weight`
//! (and `.bias` without batch norm), its batch norm
//! `module_list.{i}.batch_norm_{i}.{weight,bias,running_mean,running_var}`.

mod parse;

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::ops::detect::yolo::YoloHead;
use crate::ops::nn::batch_norm::BatchNorm;
use crate::ops::Activation;
use crate::tensor::Tensor;

/// Darknet's batch-norm epsilon in its GPU build (and PyTorch's default).
pub const BN_EPS: f32 = 1e-5;

/// The YOLOv3 cfg (pjreddie/darknet `cfg/yolov3.cfg`, public domain; see
/// models/README.md).
pub const YOLOV3_CFG: &str = include_str!("../../../models/yolov3.cfg");

/// Bounds on the numbers a cfg controls, far above any YOLO network (YOLOv3
/// has at most 1024 channels, 3x3 kernels, stride 2, 62M weights) and low
/// enough that no size computed from them overflows: channels, filters and
/// classes at most `MAX_CHANNELS`, kernel size, stride and padding at most
/// `MAX_KERNEL`, the whole network at most `MAX_WEIGHTS` floats (4 GiB).
pub const MAX_CHANNELS: usize = 1 << 16;
pub const MAX_KERNEL: usize = 64;
pub const MAX_WEIGHTS: usize = 1 << 30;
/// The largest feature map side `shapes` computes (input or upsampled).
pub const MAX_MAP_SIDE: usize = 1 << 16;
/// Anchors are sizes in network-input pixels.
pub const MAX_ANCHOR: f64 = MAX_MAP_SIDE as f64;

#[derive(Clone, Debug, PartialEq)]
pub enum LayerKind {
    Conv {
        filters: usize,
        size: usize,
        stride: usize,
        pad: usize,
        batch_normalize: bool,
        activation: Activation,
    },
    /// Output of the previous layer plus that of layer `from` (absolute).
    Shortcut { from: usize },
    /// Channel concatenation of the given layers (absolute indices).
    Route { layers: Vec<usize> },
    /// Nearest-neighbour upsampling by `stride`.
    Upsample { stride: usize },
    /// A detection head: the previous layer's output, decoded with these anchors.
    Yolo(YoloHead),
}

#[derive(Clone, Debug, PartialEq)]
pub struct Layer {
    pub kind: LayerKind,
    /// 1-based line of the section header in the cfg.
    pub line: usize,
    /// Input channels (of the previous layer, or of the network) and output channels.
    pub cin: usize,
    pub cout: usize,
}

impl Layer {
    /// The layers whose outputs this one reads (absolute indices; `None` is the network input).
    pub fn inputs(&self, index: usize) -> Vec<Option<usize>> {
        let prev = index.checked_sub(1);
        match &self.kind {
            LayerKind::Conv { .. } | LayerKind::Upsample { .. } | LayerKind::Yolo(_) => vec![prev],
            LayerKind::Shortcut { from } => vec![prev, Some(*from)],
            LayerKind::Route { layers } => layers.iter().map(|&l| Some(l)).collect(),
        }
    }
}

/// A parsed network description.
#[derive(Clone, Debug, PartialEq)]
pub struct Cfg {
    /// Where it came from, for messages.
    pub path: PathBuf,
    pub channels: usize,
    pub layers: Vec<Layer>,
}

impl Cfg {
    /// The embedded YOLOv3 description.
    pub fn yolov3() -> Self {
        Self::parse(Path::new("models/yolov3.cfg"), YOLOV3_CFG)
            .expect("the embedded yolov3.cfg parses")
    }

    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::parse(path, &text)
    }

    /// `[C, H, W]` of every layer's output for an `h x w` input, or an error
    /// naming the layer whose inputs do not fit together.
    pub fn shapes(&self, h: usize, w: usize) -> Result<Vec<[usize; 3]>> {
        if h == 0 || w == 0 || h > MAX_MAP_SIDE || w > MAX_MAP_SIDE {
            return Err(Error::Invalid(format!(
                "{}: input {h}x{w}: each side must be 1 to {MAX_MAP_SIDE}",
                self.path.display()
            )));
        }
        let mut out: Vec<[usize; 3]> = Vec::with_capacity(self.layers.len());
        for (i, l) in self.layers.iter().enumerate() {
            let prev = out.last().copied().unwrap_or([self.channels, h, w]);
            let bad = |msg: String| {
                Error::Invalid(format!(
                    "{}:{}: layer {i} at input {h}x{w}: {msg}",
                    self.path.display(),
                    l.line
                ))
            };
            let s = match &l.kind {
                LayerKind::Conv {
                    filters,
                    size,
                    stride,
                    pad,
                    ..
                } => {
                    let o = |x: usize| (x + 2 * pad).checked_sub(*size).map(|v| v / stride + 1);
                    match (o(prev[1]), o(prev[2])) {
                        (Some(ho), Some(wo)) => [*filters, ho, wo],
                        _ => return Err(bad(format!("{size}x{size} kernel larger than the map"))),
                    }
                }
                LayerKind::Shortcut { from } => {
                    if out[*from] != prev {
                        return Err(bad(format!(
                            "shortcut adds {:?} (layer {from}) to {prev:?}",
                            out[*from]
                        )));
                    }
                    prev
                }
                LayerKind::Route { layers } => {
                    let [_, rh, rw] = out[layers[0]];
                    if layers.iter().any(|&r| out[r][1..] != [rh, rw]) {
                        let sizes: Vec<_> = layers.iter().map(|&r| out[r]).collect();
                        return Err(bad(format!("route of differently sized maps {sizes:?}")));
                    }
                    [l.cout, rh, rw]
                }
                LayerKind::Upsample { stride } => {
                    let (uh, uw) = (prev[1] * stride, prev[2] * stride);
                    if uh > MAX_MAP_SIDE || uw > MAX_MAP_SIDE {
                        return Err(bad(format!(
                            "upsampling {}x{} by {stride} passes the largest map side, \
                             {MAX_MAP_SIDE}",
                            prev[1], prev[2]
                        )));
                    }
                    [prev[0], uh, uw]
                }
                LayerKind::Yolo(_) => prev,
            };
            out.push(s);
        }
        Ok(out)
    }

    /// The `[yolo]` layers, in order, with their heads.
    pub fn heads(&self) -> Vec<(usize, &YoloHead)> {
        self.layers
            .iter()
            .enumerate()
            .filter_map(|(i, l)| match &l.kind {
                LayerKind::Yolo(h) => Some((i, h)),
                _ => None,
            })
            .collect()
    }

    /// The convolutions, in order: (layer index, weight shape, batch norm).
    pub fn convs(&self) -> Vec<(usize, [usize; 4], bool)> {
        self.layers
            .iter()
            .enumerate()
            .filter_map(|(i, l)| match l.kind {
                LayerKind::Conv {
                    filters,
                    size,
                    batch_normalize,
                    ..
                } => Some((i, [filters, l.cin, size, size], batch_normalize)),
                _ => None,
            })
            .collect()
    }

    /// Floats of the `.weights` file after the header.
    pub fn weight_floats(&self) -> usize {
        self.convs()
            .iter()
            .map(|(_, s, bn)| s.iter().product::<usize>() + s[0] * if *bn { 4 } else { 1 })
            .sum()
    }

    /// Multiply-adds of the convolutions at an `h x w` input (Darknet's
    /// BFLOPs are twice this).
    pub fn macs(&self, h: usize, w: usize) -> Result<u64> {
        let shapes = self.shapes(h, w)?;
        // Checked: maps up to 2^32 pixels times up to 2^30 weights.
        self.convs()
            .iter()
            .try_fold(0u64, |total, &(i, s, _)| {
                let [_, ho, wo] = shapes[i];
                ((ho * wo) as u64)
                    .checked_mul((s[0] * s[1] * s[2] * s[3]) as u64)
                    .and_then(|m| total.checked_add(m))
            })
            .ok_or_else(|| {
                Error::Invalid(format!(
                    "{}: more than 2^64 multiply-adds at input {h}x{w}",
                    self.path.display()
                ))
            })
    }
}

/// One convolution's parameters: batch norm or bias, as the cfg says.
#[derive(Clone, Debug)]
pub struct ConvWeights {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub bn: Option<BatchNorm>,
}

pub fn conv_name(i: usize) -> String {
    format!("module_list.{i}.conv_{i}")
}

pub fn bn_name(i: usize) -> String {
    format!("module_list.{i}.batch_norm_{i}")
}

/// Bytes of the `.weights` header: three int32 then `seen` (int64 from
/// version 0.2 on, else int32).
fn header_len(bytes: &[u8]) -> Option<usize> {
    let int = |i: usize| {
        bytes
            .get(4 * i..4 * i + 4)
            .map(|b| i64::from(i32::from_le_bytes(b.try_into().unwrap())))
    };
    let (major, minor) = (int(0)?, int(1)?);
    // As Darknet's load_weights: i64, so that no version overflows.
    let len = if major * 10 + minor >= 2 && major < 1000 && minor < 1000 {
        20
    } else {
        16
    };
    (bytes.len() >= len).then_some(len)
}

/// Read a Darknet `.weights` file for `cfg`: per convolution in cfg order,
/// with batch norm beta, gamma, mean, variance, else the bias; then the
/// weights `[filters, channels, size, size]`.
pub fn read_weights(path: &Path, cfg: &Cfg) -> Result<Vec<(usize, ConvWeights)>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_weights(path, &bytes, cfg)
}

/// `read_weights` on the bytes of a file; `path` is only used in messages.
pub fn parse_weights(path: &Path, bytes: &[u8], cfg: &Cfg) -> Result<Vec<(usize, ConvWeights)>> {
    let header = header_len(bytes).ok_or_else(|| {
        Error::file(
            path,
            format!(
                "{} bytes: too short for a Darknet weights header",
                bytes.len()
            ),
        )
    })?;
    let expected = cfg.weight_floats();
    let body = bytes.len() - header;
    if Some(body) != expected.checked_mul(4) {
        return Err(Error::file(
            path,
            format!(
                "expected {expected} floats after the {header}-byte header for {} \
                 ({} convolutions), found {}{}",
                cfg.path.display(),
                cfg.convs().len(),
                body / 4,
                if !body.is_multiple_of(4) {
                    format!(" and {} stray bytes", body % 4)
                } else {
                    String::new()
                }
            ),
        ));
    }
    let mut at = header;
    let mut take = |shape: &[usize], what: &str, layer: usize| -> Result<Tensor> {
        let n: usize = shape.iter().product();
        // The length was checked against the cfg's sizes; `get` keeps a
        // mismatch an error all the same.
        let chunk = n
            .checked_mul(4)
            .and_then(|len| bytes.get(at..at.checked_add(len)?))
            .ok_or_else(|| {
                Error::file(
                    path,
                    format!("layer {layer} {what}: {n} floats from byte {at} pass the end"),
                )
            })?;
        let data: Vec<f32> = chunk
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let t = Tensor::new(shape.to_vec(), data)?;
        if let Some(i) = t.first_non_finite() {
            return Err(Error::file(
                path,
                format!(
                    "layer {layer} {what}: non-finite value {} at index {:?} (byte {})",
                    t.data()[i],
                    t.unravel(i),
                    at + 4 * i
                ),
            ));
        }
        at += 4 * n;
        Ok(t)
    };
    let mut out = Vec::new();
    for (i, shape, has_bn) in cfg.convs() {
        let f = shape[0];
        let (bias, bn) = if has_bn {
            let beta = take(&[f], "batch-norm beta", i)?;
            let gamma = take(&[f], "batch-norm gamma", i)?;
            let mean = take(&[f], "running mean", i)?;
            let var = take(&[f], "running variance", i)?;
            (
                None,
                Some(BatchNorm {
                    mean,
                    var,
                    gamma,
                    beta,
                    eps: BN_EPS,
                }),
            )
        } else {
            (Some(take(&[f], "bias", i)?), None)
        };
        let weight = take(&shape, "weights", i)?;
        out.push((i, ConvWeights { weight, bias, bn }));
    }
    Ok(out)
}
