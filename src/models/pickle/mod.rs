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

mod torch;

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::rc::Rc;

pub use torch::{dtype_name, Global, StorageRef, TensorRef};
use torch::{global, persistent_storage, reduce};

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
                b'K' | b'M' => {
                    let v = self.le(width(op))?;
                    self.stack.push(Value::Int(v as i128));
                }
                0x8a | 0x8b => {
                    let n = self.le(width(op))?;
                    let v = self.long(n)?;
                    self.stack.push(v);
                }
                b'G' => {
                    let b = self.take(8)?;
                    let v = f64::from_be_bytes(b.try_into().expect("8 bytes"));
                    self.stack.push(Value::Float(v));
                }
                b'X' | 0x8c | 0x8d => {
                    let n = self.le(width(op))?;
                    let v = self.string(n)?;
                    self.stack.push(v);
                }
                b'U' | b'T' => {
                    let n = self.le(width(op))?;
                    let v = self.py2_string(n)?;
                    self.stack.push(v);
                }
                b'C' | b'B' | 0x8e | 0x96 => {
                    let n = self.le(width(op))?;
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
                b'q' | b'r' => {
                    let i = self.le(width(op))?;
                    self.memo_put(i)?;
                }
                0x94 => {
                    let i = self.memo.len() as u64;
                    self.memo_put(i)?;
                }
                b'h' | b'j' => {
                    let i = self.le(width(op))?;
                    let v = self.memo_get(i)?;
                    self.stack.push(v);
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    let v = global(module, name)?;
                    self.stack.push(v);
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Some(m), Some(n)) = (module.as_str(), name.as_str()) else {
                        return Err("STACK_GLOBAL of names that are not strings".into());
                    };
                    let v = global(m, n)?;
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

/// Bytes of the little-endian length, integer or memo index that follows
/// opcode `op`: the short forms 1, the long ones 4, the 64-bit ones 8.
fn width(op: u8) -> u64 {
    match op {
        b'K' | 0x8a | 0x8c | b'U' | b'C' | b'q' | b'h' => 1,
        b'M' => 2,
        0x8b | b'X' | b'T' | b'B' | b'r' | b'j' => 4,
        0x8d | 0x8e | 0x96 => 8,
        other => unreachable!("opcode 0x{other:02x} is followed by no length"),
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
}
