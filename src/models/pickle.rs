//! A pickle reader that interprets only what a PyTorch state dict needs.
//!
//! Python's unpickler calls whatever function a pickle names; this one knows
//! a short list of globals (`ALLOWED`) and refuses every other by name, at
//! the opcode that names it, before anything else is read. Nothing is ever
//! called: `_rebuild_tensor_v2` becomes a `TensorRef` (a view into a storage
//! the container holds), a storage class a dtype, `OrderedDict` a dict.
//!
//! Memory stays bounded by the input: every length is checked against the
//! bytes that remain before anything is allocated, the memo is a map (a
//! claimed index of 2^32 costs nothing), and containers are at most
//! `MAX_DEPTH` deep. A container is sealed once it is put into another one
//! or passed to a call, and a sealed one cannot change, so no pickle can
//! build a cycle or grow a structure deeper than its recorded depth.

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::rc::Rc;

use safetensors::Dtype;

/// Deeper nesting than any state dict has (a checkpoint is a dict of dicts
/// of tensors); it bounds recursion when values are walked and dropped.
pub const MAX_DEPTH: u32 = 64;

#[derive(Clone, Debug)]
pub enum Value {
    None,
    Bool(bool),
    Int(i128),
    Float(f64),
    Str(Rc<str>),
    Bytes(Rc<[u8]>),
    Tuple(Rc<Node<Vec<Value>>>),
    List(Rc<Node<Vec<Value>>>),
    /// Entries in the order the pickle set them; a repeated key is kept
    /// twice here, and the later one wins where the dict is read.
    Dict(Rc<Node<Vec<(Value, Value)>>>),
    Global(Global),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorRef>),
}

/// A container with its nesting depth and whether it may still change.
#[derive(Debug)]
pub struct Node<T> {
    pub items: RefCell<T>,
    sealed: Cell<bool>,
    depth: Cell<u32>,
}

impl<T> Node<T> {
    fn new(items: T, depth: u32, sealed: bool) -> Rc<Self> {
        Rc::new(Node {
            items: RefCell::new(items),
            sealed: Cell::new(sealed),
            depth: Cell::new(depth),
        })
    }
}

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

impl Value {
    fn depth(&self) -> u32 {
        match self {
            Value::Tuple(n) | Value::List(n) => n.depth.get(),
            Value::Dict(n) => n.depth.get(),
            _ => 0,
        }
    }

    /// Marks a container as part of another one: it may no longer change.
    fn seal(&self) {
        match self {
            Value::Tuple(n) | Value::List(n) => n.sealed.set(true),
            Value::Dict(n) => n.sealed.set(true),
            _ => {}
        }
    }

    /// A short description for messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "a bool",
            Value::Int(_) => "an int",
            Value::Float(_) => "a float",
            Value::Str(_) => "a string",
            Value::Bytes(_) => "bytes",
            Value::Tuple(_) => "a tuple",
            Value::List(_) => "a list",
            Value::Dict(_) => "a dict",
            Value::Global(_) => "a class or function",
            Value::Storage(_) => "a storage",
            Value::Tensor(_) => "a tensor",
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// The later value of each key of a dict, in first-set order.
    pub fn dict_entries(&self) -> Option<Vec<(Value, Value)>> {
        let Value::Dict(n) = self else { return None };
        let items = n.items.borrow();
        let mut out: Vec<(Value, Value)> = Vec::with_capacity(items.len());
        let mut index: HashMap<String, usize> = HashMap::new();
        for (k, v) in items.iter() {
            match k.as_str().and_then(|s| index.get(s)) {
                Some(&i) => out[i].1 = v.clone(),
                None => {
                    if let Some(s) = k.as_str() {
                        index.insert(s.to_string(), out.len());
                    }
                    out.push((k.clone(), v.clone()));
                }
            }
        }
        Some(out)
    }

    /// The value of string key `key` in a dict.
    pub fn get(&self, key: &str) -> Option<Value> {
        self.dict_entries()?
            .into_iter()
            .find(|(k, _)| k.as_str() == Some(key))
            .map(|(_, v)| v)
    }
}

fn new_container(items: Vec<Value>, tuple: bool) -> Result<Value, String> {
    let depth = 1 + items.iter().map(Value::depth).max().unwrap_or(0);
    if depth > MAX_DEPTH {
        return Err(format!("containers nested deeper than {MAX_DEPTH} levels"));
    }
    items.iter().for_each(Value::seal);
    let node = Node::new(items, depth, tuple);
    Ok(if tuple {
        Value::Tuple(node)
    } else {
        Value::List(node)
    })
}

fn new_dict(items: Vec<(Value, Value)>) -> Result<Value, String> {
    let depth = 1 + items
        .iter()
        .map(|(k, v)| k.depth().max(v.depth()))
        .max()
        .unwrap_or(0);
    if depth > MAX_DEPTH {
        return Err(format!("containers nested deeper than {MAX_DEPTH} levels"));
    }
    items.iter().for_each(|(k, v)| {
        k.seal();
        v.seal();
    });
    Ok(Value::Dict(Node::new(items, depth, false)))
}

/// Room in a container of depth `parent` for children of `child` depth.
fn deepen(node_depth: &Cell<u32>, sealed: &Cell<bool>, child: u32) -> Result<(), String> {
    if sealed.get() {
        return Err(
            "a container changes after it was used (a recursive structure, which no state \
             dict has)"
                .into(),
        );
    }
    let depth = node_depth.get().max(child + 1);
    if depth > MAX_DEPTH {
        return Err(format!("containers nested deeper than {MAX_DEPTH} levels"));
    }
    node_depth.set(depth);
    Ok(())
}

/// The pickle's one object, read from the start of `bytes`, and how many
/// bytes it took (the legacy format puts several pickles one after another).
pub fn load(bytes: &[u8]) -> Result<(Value, usize), String> {
    let mut m = Machine {
        bytes,
        pos: 0,
        op_at: 0,
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
    };
    let value = m
        .run()
        .map_err(|e| format!("pickle, byte {}: {e}", m.op_at))?;
    Ok((value, m.pos))
}

struct Machine<'a> {
    bytes: &'a [u8],
    pos: usize,
    /// Where the opcode being run starts, for messages.
    op_at: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: HashMap<u32, Value>,
}

impl<'a> Machine<'a> {
    fn take(&mut self, n: u64) -> Result<&'a [u8], String> {
        let left = (self.bytes.len() - self.pos) as u64;
        if n > left {
            return Err(format!(
                "needs {n} more bytes, {left} remain (a truncated pickle?)"
            ));
        }
        let s = &self.bytes[self.pos..self.pos + n as usize];
        self.pos += n as usize;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }

    fn le(&mut self, n: u64) -> Result<u64, String> {
        let b = self.take(n)?;
        Ok(b.iter().rev().fold(0u64, |acc, &x| (acc << 8) | x as u64))
    }

    fn line(&mut self) -> Result<&'a str, String> {
        let rest = &self.bytes[self.pos..];
        let end = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or("a global's name has no end of line")?;
        self.pos += end + 1;
        std::str::from_utf8(&rest[..end]).map_err(|_| "a global's name is not UTF-8".into())
    }

    fn pop(&mut self) -> Result<Value, String> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err("pops an empty stack".into());
        }
        Ok(self.stack.pop().expect("checked above"))
    }

    fn top(&self) -> Result<&Value, String> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err("reads an empty stack".into());
        }
        Ok(self.stack.last().expect("checked above"))
    }

    fn pop_mark(&mut self) -> Result<Vec<Value>, String> {
        let mark = self.marks.pop().ok_or("no MARK before it")?;
        Ok(self.stack.split_off(mark))
    }

    fn memo_get(&self, i: u64) -> Result<Value, String> {
        u32::try_from(i)
            .ok()
            .and_then(|i| self.memo.get(&i))
            .cloned()
            .ok_or_else(|| format!("memo entry {i} was never stored"))
    }

    fn memo_put(&mut self, i: u64) -> Result<(), String> {
        let i = u32::try_from(i).map_err(|_| format!("memo index {i} too large"))?;
        let v = self.top()?.clone();
        self.memo.insert(i, v);
        Ok(())
    }

    fn string(&mut self, n: u64) -> Result<Value, String> {
        let b = self.take(n)?;
        let s = std::str::from_utf8(b).map_err(|_| "a string that is not UTF-8".to_string())?;
        Ok(Value::Str(s.into()))
    }

    /// Python 2 `str`: UTF-8 where it is, Latin-1 otherwise.
    fn py2_string(&mut self, n: u64) -> Result<Value, String> {
        let b = self.take(n)?;
        Ok(Value::Str(match std::str::from_utf8(b) {
            Ok(s) => s.into(),
            Err(_) => b.iter().map(|&c| c as char).collect::<String>().into(),
        }))
    }

    fn long(&mut self, n: u64) -> Result<Value, String> {
        if n > 16 {
            return Err(format!("an integer of {n} bytes (at most 16 are read)"));
        }
        let b = self.take(n)?;
        if b.is_empty() {
            return Ok(Value::Int(0));
        }
        let mut v: i128 = if b[b.len() - 1] & 0x80 != 0 { -1 } else { 0 };
        for &x in b.iter().rev() {
            v = (v << 8) | x as i128;
        }
        Ok(Value::Int(v))
    }

    fn append(&mut self, items: Vec<Value>) -> Result<(), String> {
        let Value::List(node) = self.top()?.clone() else {
            return Err(format!("APPEND to {}, not a list", self.top()?.kind()));
        };
        for item in &items {
            item.seal();
            deepen(&node.depth, &node.sealed, item.depth())?;
        }
        node.items.borrow_mut().extend(items);
        Ok(())
    }

    fn set_items(&mut self, items: Vec<Value>) -> Result<(), String> {
        if !items.len().is_multiple_of(2) {
            return Err("SETITEMS with a key and no value".into());
        }
        let Value::Dict(node) = self.top()?.clone() else {
            return Err(format!("SETITEM on {}, not a dict", self.top()?.kind()));
        };
        for item in &items {
            item.seal();
            deepen(&node.depth, &node.sealed, item.depth())?;
        }
        let mut it = items.into_iter();
        let mut dict = node.items.borrow_mut();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            dict.push((k, v));
        }
        Ok(())
    }

    fn global(&self, module: &str, name: &str) -> Result<Value, String> {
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

    fn run(&mut self) -> Result<Value, String> {
        loop {
            self.op_at = self.pos;
            let op = self.u8()?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if proto > 5 {
                        return Err(format!("pickle protocol {proto} (0 to 5 are known)"));
                    }
                }
                0x95 => {
                    self.take(8)?; // FRAME: a length hint only
                }
                b'.' => {
                    let v = self.pop()?;
                    return Ok(v);
                }
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let v = self.top()?.clone();
                    self.stack.push(v);
                }
                b'N' => self.stack.push(Value::None),
                0x88 => self.stack.push(Value::Bool(true)),
                0x89 => self.stack.push(Value::Bool(false)),
                b'J' => {
                    let v = self.le(4)? as u32 as i32;
                    self.stack.push(Value::Int(v as i128));
                }
                b'K' => {
                    let v = self.le(1)?;
                    self.stack.push(Value::Int(v as i128));
                }
                b'M' => {
                    let v = self.le(2)?;
                    self.stack.push(Value::Int(v as i128));
                }
                0x8a => {
                    let n = self.le(1)?;
                    let v = self.long(n)?;
                    self.stack.push(v);
                }
                0x8b => {
                    let n = self.le(4)?;
                    let v = self.long(n)?;
                    self.stack.push(v);
                }
                b'G' => {
                    let b = self.take(8)?;
                    let v = f64::from_be_bytes(b.try_into().expect("8 bytes"));
                    self.stack.push(Value::Float(v));
                }
                b'X' => {
                    let n = self.le(4)?;
                    let v = self.string(n)?;
                    self.stack.push(v);
                }
                0x8c => {
                    let n = self.le(1)?;
                    let v = self.string(n)?;
                    self.stack.push(v);
                }
                0x8d => {
                    let n = self.le(8)?;
                    let v = self.string(n)?;
                    self.stack.push(v);
                }
                b'U' => {
                    let n = self.le(1)?;
                    let v = self.py2_string(n)?;
                    self.stack.push(v);
                }
                b'T' => {
                    let n = self.le(4)?;
                    let v = self.py2_string(n)?;
                    self.stack.push(v);
                }
                b'C' | b'B' | 0x8e | 0x96 => {
                    let width = match op {
                        b'C' => 1,
                        b'B' => 4,
                        _ => 8,
                    };
                    let n = self.le(width)?;
                    let b = self.take(n)?;
                    self.stack.push(Value::Bytes(b.into()));
                }
                b')' => {
                    let v = new_container(Vec::new(), true)?;
                    self.stack.push(v);
                }
                b't' => {
                    let items = self.pop_mark()?;
                    let v = new_container(items, true)?;
                    self.stack.push(v);
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    let v = new_container(items, true)?;
                    self.stack.push(v);
                }
                b']' => {
                    let v = new_container(Vec::new(), false)?;
                    self.stack.push(v);
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    let v = new_container(items, false)?;
                    self.stack.push(v);
                }
                b'a' => {
                    let item = self.pop()?;
                    self.append(vec![item])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    self.append(items)?;
                }
                b'}' => {
                    let v = new_dict(Vec::new())?;
                    self.stack.push(v);
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    if !items.len().is_multiple_of(2) {
                        return Err("DICT with a key and no value".into());
                    }
                    let mut pairs = Vec::with_capacity(items.len() / 2);
                    let mut it = items.into_iter();
                    while let (Some(k), Some(v)) = (it.next(), it.next()) {
                        pairs.push((k, v));
                    }
                    let v = new_dict(pairs)?;
                    self.stack.push(v);
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.set_items(vec![k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    self.set_items(items)?;
                }
                b'q' => {
                    let i = self.le(1)?;
                    self.memo_put(i)?;
                }
                b'r' => {
                    let i = self.le(4)?;
                    self.memo_put(i)?;
                }
                0x94 => {
                    let i = self.memo.len() as u64;
                    self.memo_put(i)?;
                }
                b'h' => {
                    let i = self.le(1)?;
                    let v = self.memo_get(i)?;
                    self.stack.push(v);
                }
                b'j' => {
                    let i = self.le(4)?;
                    let v = self.memo_get(i)?;
                    self.stack.push(v);
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    let v = self.global(module, name)?;
                    self.stack.push(v);
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Some(m), Some(n)) = (module.as_str(), name.as_str()) else {
                        return Err("STACK_GLOBAL of names that are not strings".into());
                    };
                    let v = self.global(m, n)?;
                    self.stack.push(v);
                }
                b'R' => {
                    let args = self.pop()?;
                    let func = self.pop()?;
                    let v = reduce(func, args)?;
                    self.stack.push(v);
                }
                b'b' => {
                    // BUILD sets an object's attributes (a state dict's
                    // `_metadata`); dtp has no use for them.
                    let state = self.pop()?;
                    state.seal();
                    match self.top()? {
                        Value::Dict(_) | Value::Tensor(_) => {}
                        other => {
                            return Err(format!("BUILD on {}, not a dict or tensor", other.kind()))
                        }
                    }
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let v = persistent_storage(&pid)?;
                    self.stack.push(v);
                }
                other => return Err(opcode_refused(other)),
            }
        }
    }
}

fn opcode_refused(op: u8) -> String {
    let what = match op {
        b'i' | b'o' | 0x81 | 0x92 => "makes an object of a class",
        0x82..=0x84 => "names a global through the extension registry",
        b'P' => "is a text-protocol persistent id",
        b'I' | b'L' | b'F' | b'S' | b'V' | b'p' | b'g' => "is protocol 0 text",
        _ => "is not an opcode a state dict uses",
    };
    let shown = if op.is_ascii_graphic() {
        format!("`{}`", op as char)
    } else {
        format!("0x{op:02x}")
    };
    format!("opcode {shown} {what}; refused")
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
fn reduce(func: Value, args: Value) -> Result<Value, String> {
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
fn persistent_storage(pid: &Value) -> Result<Value, String> {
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

    fn err(bytes: &[u8]) -> String {
        load(bytes).expect_err("must be refused")
    }

    #[test]
    fn plain_values_and_the_memo() {
        // {'a': [1, -2, 3.5], 'b': <the same list>} at protocol 2.
        let mut p =
            b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01]q\x02(K\x01J\xfe\xff\xff\xffG".to_vec();
        p.extend(3.5f64.to_be_bytes());
        p.extend(b"eX\x01\x00\x00\x00bh\x02u.");
        let (v, used) = load(&p).unwrap();
        assert_eq!(used, p.len());
        let Some(Value::List(a)) = v.get("a") else {
            panic!("{v:?}")
        };
        let items = a.items.borrow();
        assert!(matches!(items[..], [Value::Int(1), Value::Int(-2), Value::Float(f)] if f == 3.5));
        assert!(matches!(v.get("b"), Some(Value::List(b)) if Rc::ptr_eq(&b, &a)));
    }

    #[test]
    fn a_global_outside_the_list_is_refused_by_name() {
        let e = err(b"\x80\x02cos\nsystem\nX\x02\x00\x00\x00lsq\x00\x85R.");
        assert!(
            e.contains("refused global `os.system`") && e.contains("byte 2"),
            "{e}"
        );
        // STACK_GLOBAL (protocol 4) the same way.
        let e = err(b"\x80\x04\x8c\x08builtins\x8c\x04eval\x93.");
        assert!(e.contains("`builtins.eval`"), "{e}");
        let e = err(b"\x80\x02ctorch\nload\n.");
        assert!(e.contains("`torch.load`"), "{e}");
    }

    #[test]
    fn opcodes_that_make_objects_are_refused() {
        for (p, what) in [
            (&b"\x80\x02(i__main__\nX\n."[..], "makes an object"),
            (b"\x80\x02\x82\x01.", "extension registry"),
            (b"\x80\x02I12\n.", "protocol 0 text"),
            (b"\x80\x02\xff.", "0xff"),
        ] {
            let e = err(p);
            assert!(e.contains(what), "{e}");
        }
    }

    #[test]
    fn nesting_is_bounded_and_cycles_cannot_be_built() {
        // A million nested 1-tuples: refused at the limit, no stack overflow.
        let mut p = b"\x80\x02)".to_vec();
        p.extend(std::iter::repeat_n(0x85u8, 1_000_000));
        p.push(b'.');
        assert!(err(&p).contains("nested deeper than 64"));
        // A list appended to itself.
        let e = err(b"\x80\x02]q\x00h\x00a.");
        assert!(e.contains("recursive"), "{e}");
        // A list changed after it went into a tuple.
        let e = err(b"\x80\x02]q\x00\x85h\x00K\x01a.");
        assert!(e.contains("recursive"), "{e}");
    }

    #[test]
    fn lengths_are_checked_before_allocating() {
        for p in [
            &b"\x80\x02X\xff\xff\xff\xff."[..],
            b"\x80\x02\x8d\xff\xff\xff\xff\xff\xff\xff\x7f.",
            b"\x80\x02\x8b\xff\xff\xff\x00.",
            b"\x80\x02r\xff\xff\xff\xff.",
            b"\x80\x02j\xff\xff\xff\xff.",
            b"\x80\x02",
        ] {
            let e = err(p);
            assert!(
                e.contains("remain")
                    || e.contains("never stored")
                    || e.contains("at most 16")
                    || e.contains("empty"),
                "{e}"
            );
        }
    }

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
