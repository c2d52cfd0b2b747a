//! What PyTorch's names mean to the pickle reader: the globals a state dict
//! uses (`ALLOWED`; any other is refused by name), the storages persistent
//! ids name, and the tensors `_rebuild_tensor_v2` makes of them, each view
//! checked against its storage before anything is read.

use std::rc::Rc;

use safetensors::Dtype;

use super::{new_dict, Value};

/// The globals a state dict needs; the only ones this reader accepts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Global {
    OrderedDict,
    /// `torch._utils._rebuild_tensor_v2` (PyTorch 0.4 on).
    RebuildTensorV2,
    /// `torch._utils._rebuild_tensor`, as PyTorch before 0.4 wrote it.
    RebuildTensor,
    /// `torch._utils._rebuild_parameter`: an `nn.Parameter` (a state dict
    /// saved with `keep_vars=True`); read as the tensor it wraps.
    RebuildParameter,
    /// `torch.FloatStorage` and its siblings, by element type.
    Storage(Dtype),
}

const ALLOWED: [(&str, &str, Global); 16] = [
    ("collections", "OrderedDict", Global::OrderedDict),
    (
        "torch._utils",
        "_rebuild_tensor_v2",
        Global::RebuildTensorV2,
    ),
    ("torch._utils", "_rebuild_tensor", Global::RebuildTensor),
    (
        "torch._utils",
        "_rebuild_parameter",
        Global::RebuildParameter,
    ),
    ("torch", "DoubleStorage", Global::Storage(Dtype::F64)),
    ("torch", "FloatStorage", Global::Storage(Dtype::F32)),
    ("torch", "HalfStorage", Global::Storage(Dtype::F16)),
    ("torch", "BFloat16Storage", Global::Storage(Dtype::BF16)),
    ("torch", "LongStorage", Global::Storage(Dtype::I64)),
    ("torch", "IntStorage", Global::Storage(Dtype::I32)),
    ("torch", "ShortStorage", Global::Storage(Dtype::I16)),
    ("torch", "CharStorage", Global::Storage(Dtype::I8)),
    ("torch", "ByteStorage", Global::Storage(Dtype::U8)),
    ("torch", "BoolStorage", Global::Storage(Dtype::BOOL)),
    ("torch", "UntypedStorage", Global::Storage(Dtype::U8)),
    (
        "torch.storage",
        "UntypedStorage",
        Global::Storage(Dtype::U8),
    ),
];

/// A storage a persistent id names: the container holds its bytes under
/// `key`. `view` is a legacy storage view: (root key, offset, elements).
#[derive(Debug, PartialEq, Eq)]
pub struct StorageRef {
    pub key: String,
    pub dtype: Dtype,
    pub numel: u64,
    pub view: Option<(String, u64, u64)>,
}

/// A tensor: `shape` and `strides` (in elements) from `offset` into a storage.
#[derive(Debug)]
pub struct TensorRef {
    pub storage: Rc<StorageRef>,
    pub offset: u64,
    pub shape: Vec<usize>,
    pub strides: Vec<usize>,
}

impl TensorRef {
    pub fn numel(&self) -> u64 {
        self.shape.iter().map(|&d| d as u64).product()
    }
}

/// The allowed global `module.name`, or the error that refuses it by name.
pub(super) fn global(module: &str, name: &str) -> Result<Value, String> {
    ALLOWED
        .iter()
        .find(|(m, n, _)| *m == module && *n == name)
        .map(|(_, _, g)| Value::Global(*g))
        .ok_or_else(|| {
            format!(
                "refused global `{}.{}`: only a tensor state dict's globals are read \
                 (torch._utils._rebuild_tensor_v2, torch's storage classes, \
                 collections.OrderedDict), and nothing is run",
                crate::error::quote(module),
                crate::error::quote(name)
            )
        })
}

fn items_of(v: &Value) -> Option<Vec<Value>> {
    match v {
        Value::Tuple(n) | Value::List(n) => Some(n.items.borrow().clone()),
        _ => None,
    }
}

fn nonneg(v: &Value, what: &str) -> Result<u64, String> {
    match v {
        Value::Int(i) if *i >= 0 && *i <= u64::MAX as i128 => Ok(*i as u64),
        Value::Int(i) => Err(format!("{what} {i} is negative or too large")),
        other => Err(format!("{what} is {}, not an int", other.kind())),
    }
}

fn dims(v: &Value, what: &str) -> Result<Vec<u64>, String> {
    let items = items_of(v).ok_or_else(|| format!("{what} is {}, not a tuple", v.kind()))?;
    items.iter().map(|d| nonneg(d, what)).collect()
}

/// A call of one of the allowed globals, interpreted rather than run.
pub(super) fn reduce(func: Value, args: Value) -> Result<Value, String> {
    let Value::Global(g) = func else {
        return Err(format!(
            "REDUCE calls {}, not an allowed global",
            func.kind()
        ));
    };
    args.seal();
    let args = items_of(&args).ok_or("REDUCE's arguments are not a tuple")?;
    match g {
        Global::OrderedDict => match args.as_slice() {
            [] => new_dict(Vec::new()),
            [Value::List(pairs)] => {
                let mut out = Vec::new();
                for p in pairs.items.borrow().iter() {
                    match items_of(p).as_deref() {
                        Some([k, v]) => out.push((k.clone(), v.clone())),
                        _ => return Err("OrderedDict of something other than pairs".into()),
                    }
                }
                new_dict(out)
            }
            _ => Err("OrderedDict called with arguments it never gets from a state dict".into()),
        },
        Global::RebuildTensorV2 | Global::RebuildTensor => {
            if args.len() < 4 {
                return Err(format!(
                    "_rebuild_tensor with {} arguments, not 4 or more",
                    args.len()
                ));
            }
            let Value::Storage(storage) = &args[0] else {
                return Err(format!(
                    "_rebuild_tensor of {}, not a storage",
                    args[0].kind()
                ));
            };
            let offset = nonneg(&args[1], "storage offset")?;
            let shape = dims(&args[2], "size")?;
            let strides = dims(&args[3], "stride")?;
            tensor(storage.clone(), offset, shape, strides).map(|t| Value::Tensor(Rc::new(t)))
        }
        Global::RebuildParameter => match args.first() {
            Some(t @ Value::Tensor(_)) => Ok(t.clone()),
            _ => Err("_rebuild_parameter of something other than a tensor".into()),
        },
        Global::Storage(_) => {
            Err("a storage class called directly (not through a persistent id)".into())
        }
    }
}

/// Checks a view against its storage's claimed length, without allocating.
fn tensor(
    storage: Rc<StorageRef>,
    offset: u64,
    shape: Vec<u64>,
    strides: Vec<u64>,
) -> Result<TensorRef, String> {
    if shape.len() != strides.len() {
        return Err(format!(
            "a tensor of {} sizes and {} strides",
            shape.len(),
            strides.len()
        ));
    }
    let numel = shape
        .iter()
        .try_fold(1u64, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| format!("size {shape:?} overflows 64 bits"))?;
    let available = storage.view.as_ref().map_or(storage.numel, |v| v.2);
    if numel > 0 {
        // The last element the view reads, in elements from the storage start.
        let last = shape
            .iter()
            .zip(&strides)
            .try_fold(offset, |acc, (&d, &s)| {
                (d - 1).checked_mul(s).and_then(|x| acc.checked_add(x))
            })
            .ok_or_else(|| format!("size {shape:?} with stride {strides:?} overflows 64 bits"))?;
        if last >= available {
            return Err(format!(
                "a tensor of size {shape:?}, stride {strides:?} and offset {offset} reads \
                 element {last} of a storage of {available} ({} `{}`)",
                dtype_name(storage.dtype),
                storage.key
            ));
        }
    }
    let to_usize = |v: Vec<u64>| -> Result<Vec<usize>, String> {
        v.into_iter()
            .map(|d| usize::try_from(d).map_err(|_| format!("size {d} does not fit this machine")))
            .collect()
    };
    Ok(TensorRef {
        storage,
        offset,
        shape: to_usize(shape)?,
        strides: to_usize(strides)?,
    })
}

pub fn dtype_name(d: Dtype) -> &'static str {
    match d {
        Dtype::F64 => "float64",
        Dtype::F32 => "float32",
        Dtype::F16 => "float16",
        Dtype::BF16 => "bfloat16",
        Dtype::I64 => "int64",
        Dtype::I32 => "int32",
        Dtype::I16 => "int16",
        Dtype::I8 => "int8",
        Dtype::U8 => "uint8",
        Dtype::BOOL => "bool",
        _ => "another dtype",
    }
}

/// `('storage', StorageClass, key, location, numel[, view])`: PyTorch's
/// persistent id for a storage whose bytes the container holds.
pub(super) fn persistent_storage(pid: &Value) -> Result<Value, String> {
    let items = items_of(pid).ok_or_else(|| format!("a persistent id that is {}", pid.kind()))?;
    if items.first().and_then(Value::as_str) != Some("storage") || !(5..=6).contains(&items.len()) {
        return Err("a persistent id that is not ('storage', class, key, location, size)".into());
    }
    let Value::Global(Global::Storage(dtype)) = items[1] else {
        return Err(format!(
            "a persistent id whose storage class is {}",
            items[1].kind()
        ));
    };
    let key = match &items[2] {
        Value::Str(s) => s.to_string(),
        Value::Int(i) => i.to_string(),
        other => return Err(format!("a storage key that is {}", other.kind())),
    };
    let numel = nonneg(&items[4], "storage size")?;
    let view = match items.get(5) {
        None | Some(Value::None) => None,
        Some(v) => match items_of(v).as_deref() {
            Some([Value::Str(view_key), off, size]) => Some((
                view_key.to_string(),
                nonneg(off, "storage view offset")?,
                nonneg(size, "storage view size")?,
            )),
            _ => return Err("a storage view that is not (key, offset, size)".into()),
        },
    };
    if let Some((_, off, size)) = &view {
        if off.checked_add(*size).is_none_or(|end| end > numel) {
            return Err(format!(
                "a storage view of {size} elements at {off} in a storage of {numel}"
            ));
        }
    }
    Ok(Value::Storage(Rc::new(StorageRef {
        key,
        dtype,
        numel,
        view,
    })))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tensor_view_must_fit_its_storage() {
        let storage = Rc::new(StorageRef {
            key: "0".into(),
            dtype: Dtype::F32,
            numel: 12,
            view: None,
        });
        assert!(tensor(storage.clone(), 0, vec![3, 4], vec![4, 1]).is_ok());
        assert!(tensor(storage.clone(), 0, vec![4, 3], vec![1, 4]).is_ok());
        assert!(tensor(storage.clone(), 0, vec![0, 99], vec![99, 1]).is_ok());
        let e = tensor(storage.clone(), 1, vec![3, 4], vec![4, 1]).unwrap_err();
        assert!(e.contains("reads element 12 of a storage of 12"), "{e}");
        let e = tensor(storage.clone(), 0, vec![1 << 20, 1 << 20], vec![1, 1]).unwrap_err();
        assert!(e.contains("reads element"), "{e}");
        let e = tensor(storage, 0, vec![1 << 62, 1 << 62], vec![1, 1]).unwrap_err();
        assert!(e.contains("overflows"), "{e}");
    }
}
