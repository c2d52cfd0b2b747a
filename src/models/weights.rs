//! Weights files: safetensors, and PyTorch checkpoints in either `torch.save`
//! format (`models::pth`), told apart by their first bytes.
//!
//! A `Weights` file is read once; tensors convert to f32 on request. Models
//! take tensors through a `Scope` (`root.pp("layer1").pp(0).tensor("conv1.weight", shape)`),
//! which checks every shape and records what was used, so `finish` can report
//! keys the model never asked for.

use std::cell::RefCell;
use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use safetensors::tensor::Dtype;
use safetensors::SafeTensors;

use crate::data::atomic::write_atomic;
use crate::error::{quote, Error, Result};
use crate::models::pth::PthFormat;
use crate::models::stored_tensor::StoredTensor;
use crate::tensor::Tensor;

/// Keys no model asks for that are never reported as unused.
const IGNORED_SUFFIXES: [&str; 1] = ["num_batches_tracked"];

/// What a weights file is; shown as `safetensors` or, for a checkpoint,
/// its format and where in it the state dict was ("PyTorch zip
/// checkpoint, state dict under `model`").
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Origin {
    Safetensors,
    Pth {
        format: PthFormat,
        /// Where the state dict was ("state dict at the top level").
        place: String,
    },
}

impl std::fmt::Display for Origin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Origin::Safetensors => write!(f, "safetensors"),
            Origin::Pth { format, place } => write!(f, "{format}, {place}"),
        }
    }
}

pub struct Weights {
    path: PathBuf,
    bytes: Vec<u8>,
    infos: HashMap<String, StoredTensor>,
    /// Safetensors `__metadata__` (empty for a PyTorch checkpoint).
    metadata: HashMap<String, String>,
    /// What the file is, for messages and converted files' metadata.
    origin: Origin,
    /// Prefix stripped from every stored key (e.g. `module.resnet18.`).
    prefix: String,
    used: RefCell<BTreeSet<String>>,
}

fn describe(e: safetensors::SafeTensorError, bytes: &[u8]) -> String {
    use safetensors::SafeTensorError as E;
    match e {
        // The crate names no tensor (or only its name): find which one and
        // say what is wrong with it.
        E::TensorInvalidInfo | E::ValidationOverflow | E::InvalidOffset(_) => {
            bad_tensor(bytes).unwrap_or_else(|| format!("invalid safetensors file: {e:?}"))
        }
        // A length that fits the file is a real header, too large for the
        // format; one past the file's end is not a safetensors file at all.
        E::HeaderTooLarge
            if header_length(bytes).is_some_and(|n| n.saturating_add(8) <= bytes.len() as u64) =>
        {
            format!(
                "header of {} bytes: the safetensors format allows headers up to 100 MB",
                header_length(bytes).unwrap_or(0)
            )
        }
        E::HeaderTooSmall | E::InvalidHeaderLength | E::HeaderTooLarge => {
            "not a safetensors file (too short, or the header length does not fit the file)".into()
        }
        E::InvalidHeaderDeserialization => bad_entry(bytes)
            .unwrap_or_else(|| "not a safetensors file (the header is not valid JSON)".into()),
        E::InvalidHeader | E::InvalidHeaderStart => {
            "not a safetensors file (the header is not valid JSON)".into()
        }
        E::MetadataIncompleteBuffer => {
            "truncated or padded safetensors file: the data does not match the header".into()
        }
        other => format!("invalid safetensors file: {other:?}"),
    }
}

/// The header length the first 8 bytes give.
fn header_length(bytes: &[u8]) -> Option<u64> {
    Some(u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?))
}

/// In a header that is JSON but not a safetensors header, the first entry
/// that is wrong: an unknown dtype, a shape or offsets that are not
/// non-negative whole numbers.
fn bad_entry(bytes: &[u8]) -> Option<String> {
    let n = usize::try_from(header_length(bytes)?).ok()?;
    let header = bytes.get(8..8usize.checked_add(n)?)?;
    let map: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(header).ok()?;
    const DTYPES: [&str; 15] = [
        "BOOL", "U8", "I8", "F8_E5M2", "F8_E4M3", "I16", "U16", "F16", "BF16", "I32", "U32", "F32",
        "I64", "U64", "F64",
    ];
    let whole =
        |v: &serde_json::Value| v.as_array().map(|a| a.iter().all(|d| d.as_u64().is_some()));
    for (name, v) in map.iter().filter(|(k, _)| *k != "__metadata__") {
        let name = quote(name);
        match v.get("dtype").and_then(|d| d.as_str()) {
            Some(d) if DTYPES.contains(&d) => {}
            Some(d) => return Some(format!("tensor `{name}`: unknown dtype `{}`", quote(d))),
            None => return Some(format!("tensor `{name}`: no dtype string")),
        }
        if whole(v.get("shape")?) != Some(true) {
            return Some(format!(
                "tensor `{name}`: shape {} is not a list of non-negative whole numbers",
                quote(&v["shape"].to_string())
            ));
        }
        let offsets = v.get("data_offsets")?;
        if whole(offsets) != Some(true) || offsets.as_array().map(Vec::len) != Some(2) {
            return Some(format!(
                "tensor `{name}`: data_offsets {} are not two non-negative whole numbers",
                quote(&offsets.to_string())
            ));
        }
    }
    None
}

/// The first tensor whose header entry does not fit: dtype and shape against
/// its `data_offsets`, and the offsets against the previous tensor's end.
fn bad_tensor(bytes: &[u8]) -> Option<String> {
    let n = u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?);
    let header = bytes.get(8..8usize.checked_add(usize::try_from(n).ok()?)?)?;
    let map: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(header).ok()?;
    let mut entries: Vec<(&String, &str, Vec<u64>, u64, u64)> = Vec::new();
    for (name, v) in map.iter().filter(|(k, _)| *k != "__metadata__") {
        let dtype = v.get("dtype")?.as_str()?;
        let shape = v.get("shape")?.as_array()?;
        let shape: Vec<u64> = shape.iter().map(|d| d.as_u64()).collect::<Option<_>>()?;
        let off = v.get("data_offsets")?.as_array()?;
        let (s, e) = (off.first()?.as_u64()?, off.get(1)?.as_u64()?);
        entries.push((name, dtype, shape, s, e));
    }
    entries.sort_by_key(|t| (t.3, t.4));
    let mut end = 0u64;
    for (name, dtype, shape, s, e) in entries {
        if s != end || e < s {
            return Some(format!(
                "tensor `{name}`: data_offsets [{s}, {e}] must start where the previous \
                 tensor ends, at byte {end} of the data, and not end before they start"
            ));
        }
        end = e;
        let size: u64 = match dtype {
            "BOOL" | "U8" | "I8" | "F8_E5M2" | "F8_E4M3" => 1,
            "I16" | "U16" | "F16" | "BF16" => 2,
            "I32" | "U32" | "F32" => 4,
            "I64" | "U64" | "F64" => 8,
            _ => return Some(format!("tensor `{name}`: unknown dtype `{dtype}`")),
        };
        let need = shape
            .iter()
            .try_fold(size, |acc, &d| acc.checked_mul(d))
            .filter(|&b| b <= usize::MAX as u64);
        match need {
            None => {
                return Some(format!(
                    "tensor `{name}`: shape {shape:?} of {dtype} is too large to address"
                ))
            }
            Some(b) if b != e - s => {
                return Some(format!(
                    "tensor `{name}`: shape {shape:?} of {dtype} needs {b} bytes, its \
                     data_offsets [{s}, {e}] hold {}",
                    e - s
                ))
            }
            Some(_) => {}
        }
    }
    None
}

impl Weights {
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        Self::open_key(path, None)
    }

    /// `open`, with a PyTorch checkpoint's state dict taken from under `key`
    /// (`dtp convert pth --key`); a safetensors file has no keys to choose.
    pub fn open_key(path: impl AsRef<Path>, key: Option<&str>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes_key(path, bytes, key)
    }

    /// `path` is only used in messages.
    pub fn from_bytes(path: impl Into<PathBuf>, bytes: Vec<u8>) -> Result<Self> {
        Self::from_bytes_key(path, bytes, None)
    }

    fn from_bytes_key(path: impl Into<PathBuf>, bytes: Vec<u8>, key: Option<&str>) -> Result<Self> {
        let path = path.into();
        let (infos, metadata, origin) = if crate::models::pth::is_pth(&bytes) {
            let c = crate::models::pth::read(&bytes, key).map_err(|e| Error::file(&path, e))?;
            let origin = Origin::Pth {
                format: c.format,
                place: c.place,
            };
            (c.tensors.into_iter().collect(), HashMap::new(), origin)
        } else {
            if let Some(k) = key {
                return Err(Error::file(
                    &path,
                    format!(
                        "--key {}: a safetensors file has no state dict to choose",
                        quote(k)
                    ),
                ));
            }
            let (header, st) = SafeTensors::read_metadata(&bytes)
                .map_err(|e| Error::file(&path, describe(e, &bytes)))?;
            let infos = st
                .tensors()
                .into_iter()
                .map(|(k, v)| {
                    let start = 8 + header + v.data_offsets.0;
                    (k, StoredTensor::contiguous(v.dtype, v.shape.clone(), start))
                })
                .collect();
            let metadata = st.metadata().clone().unwrap_or_default();
            (infos, metadata, Origin::Safetensors)
        };
        Ok(Weights {
            path,
            bytes,
            infos,
            metadata,
            origin,
            prefix: String::new(),
            used: RefCell::new(BTreeSet::new()),
        })
    }

    /// Safetensors `__metadata__`; empty for a PyTorch checkpoint.
    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.metadata
    }

    /// What the file is: safetensors, or which PyTorch format and where in
    /// it the state dict was.
    pub fn origin(&self) -> &Origin {
        &self.origin
    }

    /// A tensor's dtype and its bytes in row-major order, as stored (for
    /// `dtp convert pth`, which keeps every dtype).
    pub fn raw(&self, name: &str) -> Result<(Dtype, Vec<usize>, std::borrow::Cow<'_, [u8]>)> {
        let info = self.info(name)?;
        self.used.borrow_mut().insert(self.stored_name(name));
        Ok((info.dtype, info.shape.clone(), info.raw(&self.bytes)))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Stored key names, as in the file.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.infos.keys().map(|s| s.as_str())
    }

    /// If every key starts with one of `prefixes` (tried in order), strip it.
    pub fn strip_common_prefix(&mut self, prefixes: &[&str]) {
        for p in prefixes {
            if !self.infos.is_empty() && self.infos.keys().all(|k| k.starts_with(p)) {
                self.prefix = p.to_string();
                return;
            }
        }
    }

    /// The prefix `strip_common_prefix` removed ("" if none).
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    pub fn root(&self) -> Scope<'_> {
        Scope {
            weights: self,
            prefix: String::new(),
        }
    }

    fn stored_name(&self, name: &str) -> String {
        format!("{}{name}", self.prefix)
    }

    fn info(&self, name: &str) -> Result<&StoredTensor> {
        self.infos.get(&self.stored_name(name)).ok_or_else(|| {
            let near: Vec<&str> = self
                .infos
                .keys()
                .filter(|k| {
                    let tail = name.rsplit('.').next().unwrap_or(name);
                    k.ends_with(tail)
                })
                .take(3)
                .map(|s| s.as_str())
                .collect();
            let hint = if near.is_empty() {
                String::new()
            } else {
                format!(" (similar keys: {})", near.join(", "))
            };
            Error::tensor(&self.path, self.stored_name(name), format!("missing{hint}"))
        })
    }

    /// Shape of a tensor, without converting it.
    pub fn shape(&self, name: &str) -> Result<Vec<usize>> {
        Ok(self.info(name)?.shape.clone())
    }

    pub fn contains(&self, name: &str) -> bool {
        self.infos.contains_key(&self.stored_name(name))
    }

    /// A tensor as f32, whatever its shape. Floats (F32/F16/BF16/F64) and U8 convert;
    /// other dtypes are an error naming the tensor.
    pub fn tensor_any(&self, name: &str) -> Result<Tensor> {
        let info = self.info(name)?;
        let stored = self.stored_name(name);
        let raw = info.raw(&self.bytes);
        let data: Vec<f32> = match info.dtype {
            Dtype::F32 => raw
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            Dtype::F16 => raw
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::BF16 => raw
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::F64 => raw
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32)
                .collect(),
            Dtype::U8 => raw.iter().map(|&v| v as f32).collect(),
            other => {
                return Err(Error::tensor(
                    &self.path,
                    stored,
                    format!("unsupported dtype {other:?} (F32, F16, BF16, F64 or U8 expected)"),
                ))
            }
        };
        self.used.borrow_mut().insert(stored.clone());
        let t = Tensor::new(info.shape.clone(), data)
            .map_err(|e| Error::tensor(&self.path, &stored, e.to_string()))?;
        if let Some(i) = t.first_non_finite() {
            return Err(Error::tensor(
                &self.path,
                stored,
                format!(
                    "non-finite value {} at index {:?}",
                    t.data()[i],
                    t.unravel(i)
                ),
            ));
        }
        Ok(t)
    }

    /// A tensor that must have exactly `shape`.
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let found = self.shape(name)?;
        if found != shape {
            return Err(Error::tensor(
                &self.path,
                self.stored_name(name),
                format!("expected shape {shape:?}, found {found:?}"),
            ));
        }
        self.tensor_any(name)
    }

    /// Open `path`, strip the first of `prefixes` every name has, build a
    /// model with `build`, and refuse tensors it left unused: how every
    /// model loads. The weights come back for their metadata.
    pub fn load<M>(
        path: impl AsRef<Path>,
        prefixes: &[&str],
        build: impl FnOnce(&Weights) -> Result<M>,
    ) -> Result<(M, Weights)> {
        let mut w = Weights::open(path)?;
        w.strip_common_prefix(prefixes);
        let model = build(&w)?;
        w.finish()?;
        Ok((model, w))
    }

    /// Error if the file holds tensors nobody asked for (`num_batches_tracked` aside):
    /// a checkpoint for another architecture must not load silently.
    pub fn finish(&self) -> Result<()> {
        let used = self.used.borrow();
        let unused: Vec<&str> = self
            .infos
            .keys()
            .filter(|k| !used.contains(*k) && !IGNORED_SUFFIXES.iter().any(|s| k.ends_with(s)))
            .map(|s| s.as_str())
            .collect();
        if unused.is_empty() {
            return Ok(());
        }
        let mut unused = unused;
        unused.sort();
        let shown: Vec<&str> = unused.iter().take(8).copied().collect();
        Err(Error::file(
            &self.path,
            format!(
                "{} tensor(s) not used by the model, so it is probably the wrong checkpoint: {}{}",
                unused.len(),
                shown.join(", "),
                if unused.len() > 8 { ", ..." } else { "" }
            ),
        ))
    }
}

/// A position in the module tree, like PyTorch's dotted module paths.
#[derive(Clone)]
pub struct Scope<'a> {
    weights: &'a Weights,
    prefix: String,
}

impl<'a> Scope<'a> {
    pub fn pp(&self, part: impl std::fmt::Display) -> Scope<'a> {
        Scope {
            weights: self.weights,
            prefix: format!("{}{part}.", self.prefix),
        }
    }

    pub fn name(&self, leaf: &str) -> String {
        format!("{}{leaf}", self.prefix)
    }

    pub fn tensor(&self, leaf: &str, shape: &[usize]) -> Result<Tensor> {
        self.weights.tensor(&self.name(leaf), shape)
    }

    pub fn shape(&self, leaf: &str) -> Result<Vec<usize>> {
        self.weights.shape(&self.name(leaf))
    }

    pub fn contains(&self, leaf: &str) -> bool {
        self.weights.contains(&self.name(leaf))
    }

    pub fn weights(&self) -> &'a Weights {
        self.weights
    }
}

/// Storage type for written tensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SaveDtype {
    F32,
    F16,
    BF16,
}

/// Write named tensors as safetensors, atomically (temporary file + rename).
pub fn save(path: impl AsRef<Path>, tensors: &[(String, &Tensor)], dtype: SaveDtype) -> Result<()> {
    save_with_metadata(path, tensors, dtype, None)
}

/// Refuses weights with a value that is not finite (a diverged training),
/// naming `path` (the file not written), the tensor and the element.
pub fn check_finite(path: &Path, tensors: &[(String, &Tensor)]) -> Result<()> {
    for (name, t) in tensors {
        if let Some(i) = t.data().iter().position(|v| !v.is_finite()) {
            return Err(Error::tensor(
                path,
                name,
                format!(
                    "element {i} is {}: the weights are not finite (did the training \
                     diverge?), so they are not written",
                    t.data()[i]
                ),
            ));
        }
    }
    Ok(())
}

/// `save` with every name prefixed by `prefix` (e.g. "module.").
pub fn save_prefixed(
    path: impl AsRef<Path>,
    prefix: &str,
    tensors: Vec<(String, &Tensor)>,
    dtype: SaveDtype,
) -> Result<()> {
    let named: Vec<(String, &Tensor)> = tensors
        .into_iter()
        .map(|(n, t)| (format!("{prefix}{n}"), t))
        .collect();
    save(path, &named, dtype)
}

/// `save` with safetensors `__metadata__` (string keys and values).
pub fn save_with_metadata(
    path: impl AsRef<Path>,
    tensors: &[(String, &Tensor)],
    dtype: SaveDtype,
    metadata: Option<std::collections::HashMap<String, String>>,
) -> Result<()> {
    let path = path.as_ref();
    let encoded: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(name, t)| {
            let bytes = match dtype {
                SaveDtype::F32 => t.data().iter().flat_map(|v| v.to_le_bytes()).collect(),
                SaveDtype::F16 => t
                    .data()
                    .iter()
                    .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                    .collect(),
                SaveDtype::BF16 => t
                    .data()
                    .iter()
                    .flat_map(|v| half::bf16::from_f32(*v).to_le_bytes())
                    .collect(),
            };
            (name.clone(), bytes, t.shape().to_vec())
        })
        .collect();
    let st_dtype = match dtype {
        SaveDtype::F32 => Dtype::F32,
        SaveDtype::F16 => Dtype::F16,
        SaveDtype::BF16 => Dtype::BF16,
    };
    let views: Vec<(String, safetensors::tensor::TensorView)> = encoded
        .iter()
        .map(|(name, bytes, shape)| {
            safetensors::tensor::TensorView::new(st_dtype, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| Error::tensor(path, name, format!("{e:?}")))
        })
        .collect::<Result<_>>()?;
    let bytes = safetensors::serialize(views, &metadata)
        .map_err(|e| Error::file(path, format!("{e:?}")))?;
    write_atomic(path, &bytes)
}
