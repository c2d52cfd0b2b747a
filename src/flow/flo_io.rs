//! Minimal Middlebury `.flo` reading and writing (magic 202021.25, width,
//! height, then interleaved u, v as little-endian f32), for `dtp flow
//! --method farneback` and its tests.

use std::io::Write;
use std::path::Path;

use super::FlowField;
use crate::error::{Error, Result};

const MAGIC: f32 = 202021.25;

pub fn write_flo(path: &Path, flow: &FlowField) -> Result<()> {
    let mut bytes = Vec::with_capacity(12 + flow.data.len() * 4);
    bytes.extend_from_slice(&MAGIC.to_le_bytes());
    bytes.extend_from_slice(&(flow.width as i32).to_le_bytes());
    bytes.extend_from_slice(&(flow.height as i32).to_le_bytes());
    for v in &flow.data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let mut f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    f.write_all(&bytes).map_err(|e| Error::io(path, e))
}

pub fn read_flo(path: &Path) -> Result<FlowField> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if bytes.len() < 12 {
        return Err(Error::file(
            path,
            format!("{} bytes is too short for a .flo header", bytes.len()),
        ));
    }
    let word = |i: usize| [bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]];
    let magic = f32::from_le_bytes(word(0));
    if magic != MAGIC {
        return Err(Error::file(
            path,
            format!("bad .flo magic {magic} (expected {MAGIC})"),
        ));
    }
    let (w, h) = (i32::from_le_bytes(word(4)), i32::from_le_bytes(word(8)));
    if w <= 0 || h <= 0 || (w as u64) * (h as u64) > 1 << 28 {
        return Err(Error::file(path, format!("bad .flo size {w}x{h}")));
    }
    let n = w as usize * h as usize * 2;
    if bytes.len() != 12 + n * 4 {
        return Err(Error::file(
            path,
            format!(
                "a {w}x{h} .flo needs {} bytes, the file has {}",
                12 + n * 4,
                bytes.len()
            ),
        ));
    }
    let data = (0..n)
        .map(|i| f32::from_le_bytes(word(12 + i * 4)))
        .collect();
    FlowField::new(w as usize, h as usize, data)
}
