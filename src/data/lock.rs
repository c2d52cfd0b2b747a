//! One run per folder: an advisory lock (`flock`) on `DIR/.dtp.lock`, held
//! while a run writes there. The file says who holds it (pid, start time,
//! command), so a second run is refused naming the holder. The kernel drops
//! a lock when its process dies, so the file a killed run leaves behind
//! locks nothing: the next run takes it over, and says so.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

const NAME: &str = ".dtp.lock";

/// A held lock on a folder; released (and its file removed) when dropped.
#[derive(Debug)]
pub struct FolderLock {
    file: File,
    path: PathBuf,
}

impl FolderLock {
    /// Locks `dir` (which must exist) for `what` (e.g. "dtp train -o"), or
    /// refuses, naming the holder, where another live process has it.
    pub fn acquire(dir: &Path, what: &str) -> Result<FolderLock> {
        let path = dir.join(NAME);
        // Another run may remove the file between our open and our lock:
        // the lock then holds an unlinked file, so check and try again.
        for _ in 0..10 {
            let mut file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .map_err(|e| Error::io(&path, e))?;
            match file.try_lock() {
                Ok(()) => {}
                Err(TryLockError::WouldBlock) => {
                    return Err(Error::file(
                        dir,
                        format!(
                            "another run is writing here ({}); wait for it to finish, or \
                             give another folder",
                            holder(&mut file)
                        ),
                    ))
                }
                Err(TryLockError::Error(e)) => return Err(Error::io(&path, e)),
            }
            if !same_file(&file, &path) {
                continue;
            }
            let stale = holder(&mut file);
            if stale != "holder unknown" {
                eprintln!(
                    "{}: taking over the lock of a run that ended without releasing it ({stale})",
                    dir.display()
                );
            }
            let started = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs());
            let me = format!(
                "pid {}, started {} (Unix time), {what}",
                std::process::id(),
                started
            );
            file.set_len(0)
                .and_then(|_| file.rewind())
                .and_then(|_| file.write_all(me.as_bytes()))
                .map_err(|e| Error::io(&path, e))?;
            return Ok(FolderLock { file, path });
        }
        Err(Error::file(
            &path,
            "the lock file keeps being replaced; is another run starting here?",
        ))
    }
}

/// Whether `path` still names the file `file` has open.
fn same_file(file: &File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    let open = file.metadata().ok().map(|m| (m.dev(), m.ino()));
    open.is_some() && open == crate::data::atomic::file_identity(path)
}

/// What the lock file says about its holder (its first line, capped).
fn holder(file: &mut File) -> String {
    let mut text = String::new();
    let _ = file.rewind();
    let _ = file.take(300).read_to_string(&mut text);
    match text.lines().next().map(str::trim) {
        Some(l) if !l.is_empty() => l.to_string(),
        _ => "holder unknown".to_string(),
    }
}

impl Drop for FolderLock {
    fn drop(&mut self) {
        // Remove the file while still holding the lock: a run that opened it
        // meanwhile finds it unlinked (`same_file`) and opens a new one.
        let _ = std::fs::remove_file(&self.path);
        let _ = self.file.unlock();
    }
}
