//! PyTorch checkpoints (`torch.save`) read without Python, in both of its
//! containers:
//!
//! - the zip format (PyTorch 1.6 on): `NAME/data.pkl`, one entry
//!   `NAME/data/KEY` per storage, `NAME/byteorder`;
//! - the legacy format (before 1.6, and `_use_new_zipfile_serialization=False`):
//!   four pickles one after another (magic number, protocol, system info, the
//!   object), a fifth with the storage keys, then each storage as an int64
//!   element count and its bytes.
//!
//! The object is read by `models::pickle`, which interprets only a state
//! dict's globals. Nothing here copies tensor data: each tensor is a dtype,
//! shape, strides and the byte in the file where its first element is,
//! checked against the storage that holds it.

use std::collections::HashMap;
use std::rc::Rc;

use safetensors::Dtype;

use crate::error::quote;
use crate::models::pickle::{self, dtype_name, StorageRef, TensorRef, Value, MAX_DEPTH};
use crate::models::stored_tensor::StoredTensor;

/// Which of `torch.save`'s two containers a checkpoint is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PthFormat {
    Zip,
    Legacy,
}

impl std::fmt::Display for PthFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            PthFormat::Zip => "PyTorch zip checkpoint",
            PthFormat::Legacy => "PyTorch legacy checkpoint",
        })
    }
}

/// The tensors of a state dict, in place in the file's bytes, and where
/// they came from.
pub struct StateDict {
    pub tensors: Vec<(String, StoredTensor)>,
    pub format: PthFormat,
    /// Where the state dict was: "state dict at the top level", "state dict
    /// under `model`".
    pub place: String,
}

/// The legacy format's first pickle: 0x1950a86a20f9469cfc6c as LONG1.
const LEGACY_MAGIC: [u8; 12] = [
    0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19,
];
const LEGACY_MAGIC_NUMBER: i128 = 0x1950a86a20f9469cfc6c;

/// Tensors may claim at most this many times the file's bytes (views of one
/// storage share it; a pickle of a million views of it would otherwise cost
/// a million copies once converted).
const AMPLIFICATION: u64 = 4;

pub fn is_zip(bytes: &[u8]) -> bool {
    bytes.starts_with(b"PK\x03\x04") || bytes.starts_with(b"PK\x05\x06")
}

pub fn is_legacy(bytes: &[u8]) -> bool {
    bytes.first() == Some(&0x80)
        && bytes[..bytes.len().min(32)]
            .windows(LEGACY_MAGIC.len())
            .any(|w| w == LEGACY_MAGIC)
}

/// Whether `bytes` look like a `torch.save` file of either format.
pub fn is_pth(bytes: &[u8]) -> bool {
    is_zip(bytes) || is_legacy(bytes)
}

/// The state dict of a checkpoint: under `key` when given, else the top
/// level if it holds tensors, else under `state_dict`, else under `model`.
pub fn read(bytes: &[u8], key: Option<&str>) -> Result<StateDict, String> {
    let (format, top, storages) = if is_zip(bytes) {
        let (top, storages) = read_zip(bytes)?;
        (PthFormat::Zip, top, storages)
    } else if is_legacy(bytes) {
        let (top, storages) = read_legacy(bytes)?;
        (PthFormat::Legacy, top, storages)
    } else {
        return Err(
            "not a PyTorch checkpoint (neither a zip archive nor the legacy format)".into(),
        );
    };
    let (place, dict) = select(&top, key)?;
    let mut tensors = Vec::new();
    let mut claimed = 0u64;
    for (k, v) in dict.dict_entries().expect("select returns a dict") {
        let Value::Tensor(t) = v else { continue };
        let name = k
            .as_str()
            .ok_or_else(|| format!("{place}: a tensor under a key that is {}", k.kind()))?
            .to_string();
        let stored =
            locate(&t, &storages).map_err(|e| format!("tensor `{}`: {e}", quote(&name)))?;
        claimed = claimed.saturating_add(t.numel().saturating_mul(size_of_dtype(stored.dtype)));
        tensors.push((name, stored));
    }
    if tensors.is_empty() {
        return Err(format!("{place} holds no tensors{}", top_keys(&top)));
    }
    let limit = AMPLIFICATION * bytes.len() as u64 + (1 << 20);
    if claimed > limit {
        return Err(format!(
            "its tensors claim {claimed} bytes from a file of {}: more than {AMPLIFICATION} \
             times the file, so they are not read (views sharing storages many times over)",
            bytes.len()
        ));
    }
    Ok(StateDict {
        tensors,
        format,
        place,
    })
}

fn size_of_dtype(d: Dtype) -> u64 {
    d.size() as u64
}

/// " (its top-level keys: a, b, c)" for messages about a dict.
fn top_keys(top: &Value) -> String {
    match top.dict_entries() {
        Some(entries) if !entries.is_empty() => {
            let keys: Vec<String> = entries
                .iter()
                .take(8)
                .map(|(k, v)| match k.as_str() {
                    Some(s) => format!("`{}` ({})", quote(s), v.kind()),
                    None => k.kind().to_string(),
                })
                .collect();
            format!("; its top-level keys: {}", keys.join(", "))
        }
        Some(_) => "; it is an empty dict".into(),
        None => format!("; it is {}", top.kind()),
    }
}

fn holds_tensor(v: &Value) -> bool {
    v.dict_entries()
        .is_some_and(|e| e.iter().any(|(_, v)| matches!(v, Value::Tensor(_))))
}

fn select(top: &Value, key: Option<&str>) -> Result<(String, Value), String> {
    if !matches!(top, Value::Dict(_)) {
        return Err(format!(
            "the checkpoint is {}, not a dict of tensors",
            top.kind()
        ));
    }
    if let Some(k) = key {
        let v = top
            .get(k)
            .ok_or_else(|| format!("no key `{}` at the top level{}", quote(k), top_keys(top)))?;
        if !matches!(v, Value::Dict(_)) {
            return Err(format!(
                "`{}` is {}, not a dict of tensors",
                quote(k),
                v.kind()
            ));
        }
        return Ok((format!("state dict under `{}`", quote(k)), v));
    }
    if holds_tensor(top) {
        return Ok(("state dict at the top level".into(), top.clone()));
    }
    for k in ["state_dict", "model"] {
        if let Some(v) = top.get(k).filter(holds_tensor) {
            return Ok((format!("state dict under `{k}`"), v));
        }
    }
    Err(format!(
        "no tensors at the top level or under `state_dict` or `model`{}; choose the \
         state dict's key with --key",
        top_keys(top)
    ))
}

/// Where a storage's bytes are: start and length in the file.
type Storages = HashMap<String, (usize, usize)>;

fn locate(t: &TensorRef, storages: &Storages) -> Result<StoredTensor, String> {
    let s: &StorageRef = &t.storage;
    let (root, view_offset) = match &s.view {
        Some((_, off, _)) => (&s.key, *off),
        None => (&s.key, 0),
    };
    let &(start, len) = storages
        .get(root)
        .ok_or_else(|| format!("its storage `{}` is not in the file", quote(root)))?;
    let size = size_of_dtype(s.dtype);
    let need = s.numel.checked_mul(size).ok_or_else(|| {
        format!(
            "its storage `{}` claims {} {} elements, more bytes than 64 bits count",
            quote(root),
            s.numel,
            dtype_name(s.dtype)
        )
    })?;
    if need > len as u64 {
        return Err(format!(
            "its storage `{}` claims {} {} elements ({need} bytes) and holds {len} bytes",
            quote(root),
            s.numel,
            dtype_name(s.dtype)
        ));
    }
    // pickle::tensor checked the view's last element against `s.numel`;
    // an empty tensor's offset was not checked, and is never read.
    let first = match t.numel() {
        0 => 0,
        _ => ((view_offset + t.offset) * size) as usize,
    };
    Ok(StoredTensor {
        dtype: s.dtype,
        shape: t.shape.clone(),
        strides: t.strides.clone(),
        start: start + first,
    })
}

/// The method's name (this build decodes none, so `Debug` shows numbers).
fn method_name(m: zip::CompressionMethod) -> &'static str {
    use zip::CompressionMethod as M;
    [
        (M::DEFLATE, "deflate"),
        (M::DEFLATE64, "deflate64"),
        (M::BZIP2, "bzip2"),
        (M::LZMA, "LZMA"),
        (M::ZSTD, "zstd"),
        (M::XZ, "xz"),
    ]
    .iter()
    .find(|(c, _)| *c == m)
    .map_or("a method dtp does not know", |(_, name)| *name)
}

fn zip_error(e: zip::result::ZipError) -> String {
    format!("not a readable zip archive ({e}); is the file truncated?")
}

fn read_zip(bytes: &[u8]) -> Result<(Value, Storages), String> {
    // torch.save writes the archive from byte 0. (Left to detect the offset,
    // the zip crate rejects some small, valid torch archives.)
    let config = zip::read::Config {
        archive_offset: zip::read::ArchiveOffset::Known(0),
    };
    let mut archive =
        zip::ZipArchive::with_config(config, std::io::Cursor::new(bytes)).map_err(zip_error)?;
    // Every entry's place and length; a compressed one is refused when read.
    let mut entries: HashMap<String, (usize, usize, u32, zip::CompressionMethod)> = HashMap::new();
    for i in 0..archive.len() {
        let f = archive.by_index_raw(i).map_err(zip_error)?;
        let name = String::from_utf8_lossy(f.name_raw()).into_owned();
        let start = f
            .data_start()
            .ok_or_else(|| format!("entry `{}` has no data", quote(&name)))?;
        let len = f.compressed_size();
        if start
            .checked_add(len)
            .is_none_or(|end| end > bytes.len() as u64)
        {
            return Err(format!(
                "entry `{}` of {len} bytes at byte {start} runs past the end of the file \
                 ({} bytes): a truncated archive",
                quote(&name),
                bytes.len()
            ));
        }
        let method = f.compression();
        if method == zip::CompressionMethod::Stored && f.size() != len {
            return Err(format!(
                "entry `{}` is stored with {len} bytes but says it unpacks to {}",
                quote(&name),
                f.size()
            ));
        }
        entries.insert(name, (start as usize, len as usize, f.crc32(), method));
    }
    let pickles: Vec<&String> = entries
        .keys()
        .filter(|n| n.ends_with("/data.pkl") && n.matches('/').count() == 1)
        .collect();
    let folder = match pickles.as_slice() {
        [one] => one.trim_end_matches("data.pkl").to_string(),
        [] => {
            return Err("a zip archive without NAME/data.pkl: not a torch.save checkpoint".into())
        }
        _ => return Err("a zip archive with several NAME/data.pkl".into()),
    };
    let entry = |name: &str| -> Result<&[u8], String> {
        let &(start, len, crc, method) = entries
            .get(name)
            .ok_or_else(|| format!("entry `{}` is missing", quote(name)))?;
        if method != zip::CompressionMethod::Stored {
            return Err(format!(
                "entry `{}` is compressed ({}); torch.save stores entries as they \
                 are, and dtp unpacks none (so no archive can expand in memory)",
                quote(name),
                method_name(method)
            ));
        }
        let data = &bytes[start..start + len];
        if crc32fast::hash(data) != crc {
            return Err(format!(
                "entry `{}` fails its CRC-32 check: the file is damaged",
                quote(name)
            ));
        }
        Ok(data)
    };
    if entries.contains_key(&format!("{folder}byteorder")) {
        let order = entry(&format!("{folder}byteorder"))?;
        if order != b"little" {
            return Err(format!(
                "byte order `{}`: only little-endian checkpoints are read",
                quote(&String::from_utf8_lossy(order))
            ));
        }
    }
    let (top, _) = pickle::load(entry(&format!("{folder}data.pkl"))?)?;
    let mut storages = Storages::new();
    for s in storage_refs(&top)? {
        if storages.contains_key(&s.key) {
            continue;
        }
        let name = format!("{folder}data/{}", s.key);
        let data = entry(&name)?;
        let start = data.as_ptr() as usize - bytes.as_ptr() as usize;
        storages.insert(s.key.clone(), (start, data.len()));
    }
    Ok((top, storages))
}

/// Every storage the object refers to, each once, in order of appearance.
fn storage_refs(top: &Value) -> Result<Vec<Rc<StorageRef>>, String> {
    fn walk(v: &Value, depth: u32, out: &mut Vec<Rc<StorageRef>>) {
        // pickle bounds nesting; the check keeps this walk safe on its own.
        if depth > MAX_DEPTH + 1 {
            return;
        }
        match v {
            Value::Tensor(t) => out.push(t.storage.clone()),
            Value::Storage(s) => out.push(s.clone()),
            Value::Tuple(n) | Value::List(n) => n
                .items
                .borrow()
                .iter()
                .for_each(|x| walk(x, depth + 1, out)),
            Value::Dict(n) => n.items.borrow().iter().for_each(|(k, x)| {
                walk(k, depth + 1, out);
                walk(x, depth + 1, out)
            }),
            _ => {}
        }
    }
    let mut all = Vec::new();
    walk(top, 0, &mut all);
    let mut seen: HashMap<String, Rc<StorageRef>> = HashMap::new();
    let mut out = Vec::new();
    for s in all {
        match seen.get(&s.key) {
            Some(prev) if prev.dtype != s.dtype || prev.numel != s.numel => {
                return Err(format!(
                    "storage `{}` is named twice with different types or sizes",
                    quote(&s.key)
                ))
            }
            Some(_) => {}
            None => {
                seen.insert(s.key.clone(), s.clone());
                out.push(s);
            }
        }
    }
    Ok(out)
}

fn read_legacy(bytes: &[u8]) -> Result<(Value, Storages), String> {
    let mut pos = 0usize;
    let mut next = |what: &str| -> Result<Value, String> {
        let (v, used) = pickle::load(&bytes[pos..]).map_err(|e| format!("legacy {what}: {e}"))?;
        pos += used;
        Ok(v)
    };
    match next("magic number")? {
        Value::Int(LEGACY_MAGIC_NUMBER) => {}
        _ => return Err("not a PyTorch legacy checkpoint (wrong magic number)".into()),
    }
    match next("protocol version")? {
        Value::Int(1001) => {}
        Value::Int(v) => return Err(format!("legacy protocol version {v} (1001 is read)")),
        other => return Err(format!("legacy protocol version is {}", other.kind())),
    }
    let sys = next("system info")?;
    if matches!(sys.get("little_endian"), Some(Value::Bool(false))) {
        return Err("a big-endian checkpoint: only little-endian checkpoints are read".into());
    }
    let top = next("object")?;
    let keys = next("storage keys")?;
    let Value::List(keys) = keys else {
        return Err(format!(
            "legacy storage keys are {}, not a list",
            keys.kind()
        ));
    };
    let refs: HashMap<String, Rc<StorageRef>> = storage_refs(&top)?
        .into_iter()
        .map(|s| (s.key.clone(), s))
        .collect();
    let mut storages = Storages::new();
    for k in keys.items.borrow().iter() {
        let key = match k {
            Value::Str(s) => s.to_string(),
            Value::Int(i) => i.to_string(),
            other => return Err(format!("a legacy storage key that is {}", other.kind())),
        };
        let s = refs
            .get(&key)
            .ok_or_else(|| format!("legacy storage `{}` is listed but never used", quote(&key)))?;
        let header = bytes
            .get(pos..pos + 8)
            .ok_or_else(|| format!("the file ends before storage `{}`: truncated", quote(&key)))?;
        let count = u64::from_le_bytes(header.try_into().expect("8 bytes"));
        pos += 8;
        if count != s.numel {
            return Err(format!(
                "storage `{}` holds {count} elements, its tensors were told {}",
                quote(&key),
                s.numel
            ));
        }
        let len = count
            .checked_mul(size_of_dtype(s.dtype))
            .filter(|&n| n <= (bytes.len() - pos) as u64)
            .ok_or_else(|| {
                format!(
                    "storage `{}` of {count} {} elements runs past the end of the file \
                     ({} bytes remain): truncated",
                    quote(&key),
                    dtype_name(s.dtype),
                    bytes.len() - pos
                )
            })? as usize;
        storages.insert(key, (pos, len));
        pos += len;
    }
    Ok((top, storages))
}
