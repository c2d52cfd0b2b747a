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

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::ops::batch_norm::BatchNorm;
use crate::ops::yolo::{YoloHead, MAX_ANCHORS};
use crate::ops::Activation;
use crate::tensor::Tensor;

/// Darknet's batch-norm epsilon in its GPU build (and PyTorch's default).
pub const BN_EPS: f32 = 1e-5;

/// The YOLOv3 cfg (pjreddie/darknet `cfg/yolov3.cfg`, public domain; see
/// models/README.md).
pub const YOLOV3_CFG: &str = include_str!("../../models/yolov3.cfg");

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

struct Section {
    name: String,
    line: usize,
    options: Vec<(String, String, usize)>,
}

impl Section {
    fn get(&self, key: &str) -> Option<(&str, usize)> {
        self.options
            .iter()
            .rev()
            .find(|(k, _, _)| k == key)
            .map(|(_, v, l)| (v.as_str(), *l))
    }
}

/// Split a cfg into sections as Darknet's `read_cfg` does: all whitespace
/// removed, `#` and `;` lines skipped, `[name]` opens a section, the rest is
/// `key=value`.
fn sections(path: &Path, text: &str) -> Result<Vec<Section>> {
    let mut out: Vec<Section> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let s: String = raw.chars().filter(|c| !c.is_whitespace()).collect();
        if s.is_empty() || s.starts_with('#') || s.starts_with(';') {
            continue;
        }
        if let Some(rest) = s.strip_prefix('[') {
            let name = rest.strip_suffix(']').ok_or_else(|| {
                Error::line(
                    path,
                    line,
                    format!("`{raw}`: a section header needs a closing `]`"),
                )
            })?;
            out.push(Section {
                name: name.to_string(),
                line,
                options: Vec::new(),
            });
            continue;
        }
        let (k, v) = s.split_once('=').ok_or_else(|| {
            Error::line(
                path,
                line,
                format!("`{raw}` is neither `[section]` nor `key=value`"),
            )
        })?;
        let sec = out.last_mut().ok_or_else(|| {
            Error::line(
                path,
                line,
                format!("`{raw}` comes before the first section"),
            )
        })?;
        sec.options.push((k.to_string(), v.to_string(), line));
    }
    Ok(out)
}

fn parse_num<T: std::str::FromStr>(path: &Path, key: &str, v: &str, line: usize) -> Result<T> {
    v.parse()
        .map_err(|_| Error::line(path, line, format!("`{key}={v}`: not a valid number")))
}

/// `v` as a usize in `min..=max`, else an error naming the option and the range.
fn in_range(path: &Path, key: &str, v: i64, min: i64, max: usize, line: usize) -> Result<usize> {
    if v < min || v as u64 > max as u64 {
        return Err(Error::line(
            path,
            line,
            format!("`{key}={v}` is out of range: {min} to {max}"),
        ));
    }
    Ok(v as usize)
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

    /// `path` is only used in messages.
    pub fn parse(path: &Path, text: &str) -> Result<Self> {
        let secs = sections(path, text)?;
        let err = |line: usize, msg: String| Error::line(path, line, msg);
        let first = secs
            .first()
            .ok_or_else(|| Error::file(path, "no sections: not a Darknet cfg"))?;
        if first.name != "net" && first.name != "network" {
            return Err(err(
                first.line,
                format!("the first section must be [net], found [{}]", first.name),
            ));
        }
        let channels = match first.get("channels") {
            Some((v, l)) => in_range(
                path,
                "channels",
                parse_num(path, "channels", v, l)?,
                1,
                MAX_CHANNELS,
                l,
            )?,
            None => 3,
        };
        // Floats of the .weights file so far, kept below MAX_WEIGHTS.
        let mut weights = 0usize;
        let mut layers: Vec<Layer> = Vec::new();
        for sec in &secs[1..] {
            let index = layers.len();
            let cin = layers.last().map_or(channels, |l: &Layer| l.cout);
            // Every option a section may hold; anything else changes the
            // computation in a way this reader does not implement.
            let allowed: &[&str] = match sec.name.as_str() {
                "convolutional" | "conv" => &[
                    "batch_normalize",
                    "filters",
                    "size",
                    "stride",
                    "pad",
                    "padding",
                    "activation",
                ],
                "shortcut" => &["from", "activation"],
                "route" => &["layers"],
                "upsample" => &["stride"],
                "yolo" => &[
                    "mask",
                    "anchors",
                    "classes",
                    "num",
                    "jitter",
                    "ignore_thresh",
                    "truth_thresh",
                    "random",
                ],
                other => {
                    return Err(err(
                        sec.line,
                        format!(
                            "section [{other}] is not supported (convolutional, shortcut, \
                             route, upsample and yolo are)"
                        ),
                    ))
                }
            };
            if let Some((k, _, l)) = sec
                .options
                .iter()
                .find(|(k, _, _)| !allowed.contains(&k.as_str()))
            {
                return Err(err(
                    *l,
                    format!("option `{k}` of [{}] is not supported", sec.name),
                ));
            }
            let int = |key: &str, default: Option<i64>| -> Result<i64> {
                match sec.get(key) {
                    Some((v, l)) => parse_num(path, key, v, l),
                    None => default
                        .ok_or_else(|| err(sec.line, format!("[{}] needs `{key}=`", sec.name))),
                }
            };
            // A layer reference: negative is relative to this layer.
            let resolve = |v: i64, line: usize| -> Result<usize> {
                let abs = if v < 0 { index as i64 + v } else { v };
                if abs < 0 || abs >= index as i64 {
                    return Err(err(
                        line,
                        format!(
                            "layer {v} (absolute {abs}) is not an earlier layer of layer {index}"
                        ),
                    ));
                }
                let target = &layers[abs as usize];
                if matches!(target.kind, LayerKind::Yolo(_)) {
                    return Err(err(
                        line,
                        format!("layer {abs} is a [yolo] head, which cannot be an input"),
                    ));
                }
                Ok(abs as usize)
            };
            // An option in 1..=max (0..=max for `padding`), named with its line.
            let bounded = |key: &str, v: i64, max: usize| -> Result<usize> {
                let l = sec.get(key).map_or(sec.line, |(_, l)| l);
                let min = i64::from(key != "padding");
                in_range(path, key, v, min, max, l)
            };
            let (kind, cout) = match sec.name.as_str() {
                "convolutional" | "conv" => {
                    let filters = bounded("filters", int("filters", Some(1))?, MAX_CHANNELS)?;
                    let size = bounded("size", int("size", Some(1))?, MAX_KERNEL)?;
                    let stride = bounded("stride", int("stride", Some(1))?, MAX_KERNEL)?;
                    let pad = if int("pad", Some(0))? != 0 {
                        size / 2
                    } else {
                        bounded("padding", int("padding", Some(0))?, MAX_KERNEL)?
                    };
                    let batch_normalize = int("batch_normalize", Some(0))? != 0;
                    // filters * cin * size^2 weights plus 4 (batch norm) or 1
                    // (bias) per filter: at most 2^44 each, so no overflow here.
                    let n =
                        filters * cin * size * size + filters * if batch_normalize { 4 } else { 1 };
                    weights = weights
                        .checked_add(n)
                        .filter(|&t| t <= MAX_WEIGHTS)
                        .ok_or_else(|| {
                            err(
                                sec.line,
                                format!(
                                    "this convolution ({filters} filters, {cin} channels, \
                                 {size}x{size}) brings the network past {MAX_WEIGHTS} weights"
                                ),
                            )
                        })?;
                    let activation = match sec.get("activation").map_or("logistic", |a| a.0) {
                        "leaky" => Activation::LeakyRelu(0.1),
                        "linear" => Activation::None,
                        "relu" => Activation::Relu,
                        other => {
                            let l = sec.get("activation").map_or(sec.line, |(_, l)| l);
                            return Err(err(
                                l,
                                format!(
                                    "activation `{other}` is not supported (leaky, linear, relu)"
                                ),
                            ));
                        }
                    };
                    (
                        LayerKind::Conv {
                            filters,
                            size,
                            stride,
                            pad,
                            batch_normalize,
                            activation,
                        },
                        filters,
                    )
                }
                "shortcut" => {
                    let (v, l) = sec
                        .get("from")
                        .ok_or_else(|| err(sec.line, "[shortcut] needs `from=`".into()))?;
                    let from = resolve(parse_num(path, "from", v, l)?, l)?;
                    if let Some((a, l)) = sec.get("activation") {
                        if a != "linear" {
                            return Err(err(
                                l,
                                format!("shortcut activation `{a}` is not supported (linear)"),
                            ));
                        }
                    }
                    if index == 0 || layers[from].cout != cin {
                        return Err(err(
                            sec.line,
                            format!(
                                "shortcut adds layer {from} ({} channels) to the previous layer \
                                 ({cin} channels)",
                                layers[from].cout
                            ),
                        ));
                    }
                    (LayerKind::Shortcut { from }, cin)
                }
                "route" => {
                    let (v, l) = sec
                        .get("layers")
                        .ok_or_else(|| err(sec.line, "[route] needs `layers=`".into()))?;
                    let refs = v
                        .split(',')
                        .map(|s| resolve(parse_num(path, "layers", s, l)?, l))
                        .collect::<Result<Vec<_>>>()?;
                    let c: usize = refs.iter().map(|&r| layers[r].cout).sum();
                    if c > MAX_CHANNELS {
                        return Err(err(
                            l,
                            format!("the route joins {c} channels, more than {MAX_CHANNELS}"),
                        ));
                    }
                    (LayerKind::Route { layers: refs }, c)
                }
                "upsample" => {
                    let stride = bounded("stride", int("stride", Some(2))?, MAX_KERNEL)?;
                    (LayerKind::Upsample { stride }, cin)
                }
                "yolo" => {
                    let list = |key: &str| -> Result<Vec<f64>> {
                        match sec.get(key) {
                            Some((v, l)) => v
                                .split(',')
                                .filter(|s| !s.is_empty())
                                .map(|s| parse_num(path, key, s, l))
                                .collect(),
                            None => Ok(Vec::new()),
                        }
                    };
                    let anchors = list("anchors")?;
                    let aline = sec.get("anchors").map_or(sec.line, |a| a.1);
                    if anchors.is_empty() || !anchors.len().is_multiple_of(2) {
                        return Err(err(
                            aline,
                            "`anchors=` needs width,height pairs".to_string(),
                        ));
                    }
                    if let Some(a) = anchors.iter().find(|a| !(**a > 0.0 && **a <= MAX_ANCHOR)) {
                        return Err(err(
                            aline,
                            format!(
                                "anchor {a} is out of range: anchors are sizes in pixels, \
                                 greater than 0 and at most {MAX_ANCHOR}"
                            ),
                        ));
                    }
                    let pairs: Vec<(f32, f32)> = anchors
                        .chunks(2)
                        .map(|p| (p[0] as f32, p[1] as f32))
                        .collect();
                    let mask: Vec<usize> = match sec.get("mask") {
                        Some((v, l)) => v
                            .split(',')
                            .filter(|s| !s.is_empty())
                            .map(|s| parse_num(path, "mask", s, l))
                            .collect::<Result<_>>()?,
                        None => (0..pairs.len()).collect(),
                    };
                    let mline = sec.get("mask").map_or(sec.line, |m| m.1);
                    if mask.is_empty() || mask.len() > MAX_ANCHORS {
                        return Err(err(
                            mline,
                            format!("1 to {MAX_ANCHORS} anchors per head, found {}", mask.len()),
                        ));
                    }
                    let mut chosen = Vec::new();
                    for &m in &mask {
                        chosen.push(*pairs.get(m).ok_or_else(|| {
                            err(
                                mline,
                                format!("mask {m} is past the {} anchors", pairs.len()),
                            )
                        })?);
                    }
                    let head = YoloHead {
                        anchors: chosen,
                        classes: bounded("classes", int("classes", Some(20))?, MAX_CHANNELS)?,
                    };
                    if head.channels() != cin {
                        return Err(err(
                            sec.line,
                            format!(
                                "[yolo] with {} anchors and {} classes needs {} input channels, \
                                 the previous layer has {cin}",
                                head.anchors.len(),
                                head.classes,
                                head.channels()
                            ),
                        ));
                    }
                    (LayerKind::Yolo(head), cin)
                }
                _ => unreachable!("checked above"),
            };
            layers.push(Layer {
                kind,
                line: sec.line,
                cin,
                cout,
            });
        }
        if !layers.iter().any(|l| matches!(l.kind, LayerKind::Yolo(_))) {
            return Err(Error::file(path, "no [yolo] section: not a YOLO network"));
        }
        Ok(Cfg {
            path: path.to_path_buf(),
            channels,
            layers,
        })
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
