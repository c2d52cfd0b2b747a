//! `Cfg::parse`: a cfg's sections, as Darknet's `read_cfg` splits them, then
//! one layer per section, each kind read by its own function.

use std::path::Path;

use super::{Cfg, Layer, LayerKind, MAX_ANCHOR, MAX_CHANNELS, MAX_KERNEL, MAX_WEIGHTS};
use crate::error::{Error, Result};
use crate::ops::detect::yolo::{YoloHead, MAX_ANCHORS};
use crate::ops::Activation;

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

/// Every option a section may hold; anything else changes the computation
/// in a way this reader does not implement. `None`: an unsupported section.
fn allowed_options(section: &str) -> Option<&'static [&'static str]> {
    Some(match section {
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
        _ => return None,
    })
}

/// One section being read as layer `index`, after `layers`, with `cin`
/// input channels; its methods name the option's line in every error.
struct LayerReader<'a> {
    path: &'a Path,
    sec: &'a Section,
    index: usize,
    cin: usize,
    layers: &'a [Layer],
}

impl LayerReader<'_> {
    fn err(&self, line: usize, msg: String) -> Error {
        Error::line(self.path, line, msg)
    }

    /// The line of option `key`, else the section's.
    fn line_of(&self, key: &str) -> usize {
        self.sec.get(key).map_or(self.sec.line, |(_, l)| l)
    }

    fn int(&self, key: &str, default: Option<i64>) -> Result<i64> {
        match self.sec.get(key) {
            Some((v, l)) => parse_num(self.path, key, v, l),
            None => default.ok_or_else(|| {
                self.err(self.sec.line, format!("[{}] needs `{key}=`", self.sec.name))
            }),
        }
    }

    /// An option in 1..=max (0..=max for `padding`), named with its line.
    fn bounded(&self, key: &str, v: i64, max: usize) -> Result<usize> {
        let min = i64::from(key != "padding");
        in_range(self.path, key, v, min, max, self.line_of(key))
    }

    /// A layer reference: negative is relative to this layer.
    fn resolve(&self, v: i64, line: usize) -> Result<usize> {
        let index = self.index;
        let abs = if v < 0 { index as i64 + v } else { v };
        if abs < 0 || abs >= index as i64 {
            return Err(self.err(
                line,
                format!("layer {v} (absolute {abs}) is not an earlier layer of layer {index}"),
            ));
        }
        if matches!(self.layers[abs as usize].kind, LayerKind::Yolo(_)) {
            return Err(self.err(
                line,
                format!("layer {abs} is a [yolo] head, which cannot be an input"),
            ));
        }
        Ok(abs as usize)
    }

    /// `[convolutional]`; `weights` counts the network's floats so far.
    fn conv(&self, weights: &mut usize) -> Result<(LayerKind, usize)> {
        let cin = self.cin;
        let filters = self.bounded("filters", self.int("filters", Some(1))?, MAX_CHANNELS)?;
        let size = self.bounded("size", self.int("size", Some(1))?, MAX_KERNEL)?;
        let stride = self.bounded("stride", self.int("stride", Some(1))?, MAX_KERNEL)?;
        let pad = if self.int("pad", Some(0))? != 0 {
            size / 2
        } else {
            self.bounded("padding", self.int("padding", Some(0))?, MAX_KERNEL)?
        };
        let batch_normalize = self.int("batch_normalize", Some(0))? != 0;
        // filters * cin * size^2 weights plus 4 (batch norm) or 1 (bias) per
        // filter: at most 2^44 each, so no overflow here.
        let n = filters * cin * size * size + filters * if batch_normalize { 4 } else { 1 };
        *weights = weights
            .checked_add(n)
            .filter(|&t| t <= MAX_WEIGHTS)
            .ok_or_else(|| {
                self.err(
                    self.sec.line,
                    format!(
                        "this convolution ({filters} filters, {cin} channels, \
                         {size}x{size}) brings the network past {MAX_WEIGHTS} weights"
                    ),
                )
            })?;
        let activation = match self.sec.get("activation").map_or("logistic", |a| a.0) {
            "leaky" => Activation::LeakyRelu(0.1),
            "linear" => Activation::None,
            "relu" => Activation::Relu,
            other => {
                return Err(self.err(
                    self.line_of("activation"),
                    format!("activation `{other}` is not supported (leaky, linear, relu)"),
                ));
            }
        };
        let kind = LayerKind::Conv {
            filters,
            size,
            stride,
            pad,
            batch_normalize,
            activation,
        };
        Ok((kind, filters))
    }

    fn shortcut(&self) -> Result<(LayerKind, usize)> {
        let (sec, cin) = (self.sec, self.cin);
        let (v, l) = sec
            .get("from")
            .ok_or_else(|| self.err(sec.line, "[shortcut] needs `from=`".into()))?;
        let from = self.resolve(parse_num(self.path, "from", v, l)?, l)?;
        if let Some((a, l)) = sec.get("activation") {
            if a != "linear" {
                return Err(self.err(
                    l,
                    format!("shortcut activation `{a}` is not supported (linear)"),
                ));
            }
        }
        if self.index == 0 || self.layers[from].cout != cin {
            return Err(self.err(
                sec.line,
                format!(
                    "shortcut adds layer {from} ({} channels) to the previous layer \
                     ({cin} channels)",
                    self.layers[from].cout
                ),
            ));
        }
        Ok((LayerKind::Shortcut { from }, cin))
    }

    fn route(&self) -> Result<(LayerKind, usize)> {
        let (v, l) = self
            .sec
            .get("layers")
            .ok_or_else(|| self.err(self.sec.line, "[route] needs `layers=`".into()))?;
        let refs = v
            .split(',')
            .map(|s| self.resolve(parse_num(self.path, "layers", s, l)?, l))
            .collect::<Result<Vec<_>>>()?;
        let c: usize = refs.iter().map(|&r| self.layers[r].cout).sum();
        if c > MAX_CHANNELS {
            return Err(self.err(
                l,
                format!("the route joins {c} channels, more than {MAX_CHANNELS}"),
            ));
        }
        Ok((LayerKind::Route { layers: refs }, c))
    }

    fn upsample(&self) -> Result<(LayerKind, usize)> {
        let stride = self.bounded("stride", self.int("stride", Some(2))?, MAX_KERNEL)?;
        Ok((LayerKind::Upsample { stride }, self.cin))
    }

    /// A comma-separated list of numbers (empty when the option is absent).
    fn list<T: std::str::FromStr>(&self, key: &str) -> Result<Vec<T>> {
        match self.sec.get(key) {
            Some((v, l)) => v
                .split(',')
                .filter(|s| !s.is_empty())
                .map(|s| parse_num(self.path, key, s, l))
                .collect(),
            None => Ok(Vec::new()),
        }
    }

    fn yolo(&self) -> Result<(LayerKind, usize)> {
        let (sec, cin) = (self.sec, self.cin);
        let anchors: Vec<f64> = self.list("anchors")?;
        let aline = self.line_of("anchors");
        if anchors.is_empty() || !anchors.len().is_multiple_of(2) {
            return Err(self.err(aline, "`anchors=` needs width,height pairs".to_string()));
        }
        if let Some(a) = anchors.iter().find(|a| !(**a > 0.0 && **a <= MAX_ANCHOR)) {
            return Err(self.err(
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
            Some(_) => self.list("mask")?,
            None => (0..pairs.len()).collect(),
        };
        let mline = self.line_of("mask");
        if mask.is_empty() || mask.len() > MAX_ANCHORS {
            return Err(self.err(
                mline,
                format!("1 to {MAX_ANCHORS} anchors per head, found {}", mask.len()),
            ));
        }
        let mut chosen = Vec::new();
        for &m in &mask {
            chosen.push(*pairs.get(m).ok_or_else(|| {
                self.err(
                    mline,
                    format!("mask {m} is past the {} anchors", pairs.len()),
                )
            })?);
        }
        let head = YoloHead {
            anchors: chosen,
            classes: self.bounded("classes", self.int("classes", Some(20))?, MAX_CHANNELS)?,
        };
        if head.channels() != cin {
            return Err(self.err(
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
        Ok((LayerKind::Yolo(head), cin))
    }
}

impl Cfg {
    /// `path` is only used in messages.
    pub fn parse(path: &Path, text: &str) -> Result<Self> {
        let secs = sections(path, text)?;
        let first = secs
            .first()
            .ok_or_else(|| Error::file(path, "no sections: not a Darknet cfg"))?;
        if first.name != "net" && first.name != "network" {
            return Err(Error::line(
                path,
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
            let allowed = allowed_options(&sec.name).ok_or_else(|| {
                Error::line(
                    path,
                    sec.line,
                    format!(
                        "section [{}] is not supported (convolutional, shortcut, \
                         route, upsample and yolo are)",
                        sec.name
                    ),
                )
            })?;
            if let Some((k, _, l)) = sec
                .options
                .iter()
                .find(|(k, _, _)| !allowed.contains(&k.as_str()))
            {
                return Err(Error::line(
                    path,
                    *l,
                    format!("option `{k}` of [{}] is not supported", sec.name),
                ));
            }
            let reader = LayerReader {
                path,
                sec,
                index: layers.len(),
                cin: layers.last().map_or(channels, |l| l.cout),
                layers: &layers,
            };
            let (kind, cout) = match sec.name.as_str() {
                "convolutional" | "conv" => reader.conv(&mut weights)?,
                "shortcut" => reader.shortcut()?,
                "route" => reader.route()?,
                "upsample" => reader.upsample()?,
                _ => reader.yolo()?,
            };
            let cin = reader.cin;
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
}
