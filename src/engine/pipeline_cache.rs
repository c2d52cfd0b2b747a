//! The driver's pipeline cache kept on disk between runs, where the backend
//! has one (wgpu's `PIPELINE_CACHE`: Vulkan), so a second run skips the
//! compiles the first one paid. One file per adapter (wgpu's
//! `pipeline_cache_key`) under `$XDG_CACHE_HOME/dtp/pipelines` (else
//! `~/.cache/dtp/pipelines`); `DTP_PIPELINE_CACHE=off` turns it off and any
//! other value names the folder instead.
//!
//! The file is wgpu's cache data behind an 8-byte FNV-1a checksum of it:
//! wgpu checks the header, not the contents, and the driver trusts what it
//! is given, so a file damaged on disk is dropped here (with a warning)
//! rather than handed to the driver. Writes go to a temporary file that is
//! then renamed, so a crash leaves the old file or the new one.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

pub(crate) struct DiskCache {
    path: PathBuf,
    cache: wgpu::PipelineCache,
    /// Pipelines created when the file was last written (see `save`).
    saved: AtomicUsize,
}

/// Where the cache files go, or None where the cache is off or no cache
/// folder is known.
fn folder() -> Option<PathBuf> {
    match std::env::var_os("DTP_PIPELINE_CACHE") {
        Some(v) if v == "off" => None,
        Some(v) if !v.is_empty() => Some(PathBuf::from(v)),
        _ => std::env::var_os("XDG_CACHE_HOME")
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
            .or_else(|| std::env::var_os("HOME").map(|h| Path::new(&h).join(".cache")))
            .map(|c| c.join("dtp").join("pipelines")),
    }
}

/// The file for this adapter, where its backend has a pipeline cache and
/// the cache is on.
pub(crate) fn path_for(adapter: &wgpu::Adapter) -> Option<PathBuf> {
    if !adapter.features().contains(wgpu::Features::PIPELINE_CACHE) {
        return None;
    }
    let key = wgpu::util::pipeline_cache_key(&adapter.get_info())?;
    Some(folder()?.join(format!("{key}.bin")))
}

fn checksum(data: &[u8]) -> u64 {
    data.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// What the file holds, checked; None (warned) where it is damaged.
fn read(path: &Path) -> Option<Vec<u8>> {
    let bytes = std::fs::read(path).ok()?;
    let ok = bytes.len() >= 8 && {
        let (sum, data) = bytes.split_at(8);
        u64::from_le_bytes(sum.try_into().unwrap()) == checksum(data)
    };
    if !ok {
        log::warn!(
            "pipeline cache {}: damaged (its checksum does not match); starting an empty one",
            path.display()
        );
        return None;
    }
    Some(bytes[8..].to_vec())
}

impl DiskCache {
    /// The cache of `device` (created with `PIPELINE_CACHE`), seeded from
    /// `path` where that holds a valid one.
    pub(crate) fn open(device: &wgpu::Device, path: PathBuf) -> DiskCache {
        let data = read(&path);
        // SAFETY: the data is what `get_data` returned for an adapter with
        // the same `pipeline_cache_key` (the file is named by it), checked
        // against its checksum; wgpu validates the header (wgpu version,
        // adapter, driver) and with `fallback` starts empty where it does
        // not match.
        let cache = unsafe {
            device.create_pipeline_cache(&wgpu::PipelineCacheDescriptor {
                label: Some("dtp"),
                data: data.as_deref(),
                fallback: true,
            })
        };
        log::debug!(
            "pipeline cache {}: {}",
            path.display(),
            data.map_or("none yet".to_string(), |d| format!(
                "{} bytes read",
                d.len()
            ))
        );
        DiskCache {
            path,
            cache,
            saved: AtomicUsize::new(0),
        }
    }

    pub(crate) fn cache(&self) -> &wgpu::PipelineCache {
        &self.cache
    }

    /// Write the cache where pipelines were created since the last write
    /// (`created` counts them). A cache that cannot be written only warns:
    /// the run does not depend on it.
    pub(crate) fn save(&self, created: usize) {
        if self.saved.swap(created, Ordering::Relaxed) == created {
            return;
        }
        let Some(data) = self.cache.get_data() else {
            return;
        };
        if let Err(e) = self.write(&data) {
            log::warn!("pipeline cache {}: not written: {e}", self.path.display());
        }
    }

    fn write(&self, data: &[u8]) -> std::io::Result<()> {
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let tmp = self
            .path
            .with_extension(format!("tmp{}", std::process::id()));
        let mut bytes = checksum(data).to_le_bytes().to_vec();
        bytes.extend_from_slice(data);
        std::fs::write(&tmp, &bytes)?;
        std::fs::rename(&tmp, &self.path)
    }
}
