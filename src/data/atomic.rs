//! The one writer of output files, and the registry of the temporaries it
//! (and the video writer, and the PNG render) keeps while writing.
//!
//! A regular output is written to a temporary beside it, fsynced and renamed
//! over it, so readers see the old content or the new, never half. A symlink
//! is written through: the temporary goes beside its final target, which the
//! rename replaces, and the link stays. A FIFO or a device is written in
//! place (renaming over it would replace the node with a regular file).
//! Several outputs of one command go through [`Outputs`]: all are written
//! before any is renamed, so a failed run replaces none of them.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};

use crate::error::{Error, Result};

/// Write one output atomically (see the module docs). A failure leaves
/// `path` as it was, removes the temporary and names `path`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut out = Outputs::new();
    out.add(path, bytes)?;
    out.commit()
}

/// Write an image as PNG through [`write_atomic`].
pub fn write_png(path: &Path, img: &image::RgbImage) -> Result<()> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| Error::file(path, format!("encoding PNG: {e}")))?;
    write_atomic(path, &bytes)
}

/// What writing a path lands on.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Target {
    /// A regular file, there or not yet: replaced by a rename.
    Regular(PathBuf),
    /// A FIFO, a character or block device, a socket: written in place.
    Special(PathBuf),
}

impl Target {
    pub fn path(&self) -> &Path {
        match self {
            Target::Regular(p) | Target::Special(p) => p,
        }
    }
}

/// Follows `path`'s symlinks to the file they end at (a dangling link: the
/// file it would create) and says how to write it. A folder is an error.
pub fn resolve(path: &Path) -> Result<Target> {
    let mut p = path.to_path_buf();
    // As the kernel does: give up after 40 links (a loop).
    for _ in 0..40 {
        let meta = match std::fs::symlink_metadata(&p) {
            Ok(m) => m,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Target::Regular(p)),
            Err(e) => return Err(Error::io(path, e)),
        };
        let kind = meta.file_type();
        if kind.is_symlink() {
            let link = std::fs::read_link(&p).map_err(|e| Error::io(path, e))?;
            p = parent_of(&p).join(link);
        } else if kind.is_dir() {
            return Err(Error::file(path, "is a folder; expected a file name"));
        } else if kind.is_file() {
            return Ok(Target::Regular(p));
        } else {
            return Ok(Target::Special(p));
        }
    }
    Err(Error::file(path, "too many levels of symbolic links"))
}

/// The folder a file is in (`.` for a bare name).
fn parent_of(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

/// Checks, before any work, that each output `(option, path)` can be
/// written: its folder exists, it is not a folder, no file is named by two
/// options, and none is one of the command's `inputs` (`(option, path)`, files
/// or folders; `-` and missing paths are skipped), however it is spelled: a
/// symlink or a hard link to an input is the input. Every subcommand calls it
/// with all its file outputs and all the files it reads.
pub fn check_outputs(outputs: &[(&str, &Path)], inputs: &[(&str, &Path)]) -> Result<()> {
    let mut seen: Vec<(&str, PathBuf)> = Vec::new();
    for &(option, path) in outputs {
        let target = resolve(path)?;
        let dir = parent_of(target.path());
        if !dir.is_dir() {
            return Err(Error::file(
                path,
                format!(
                    "cannot write {option}: the folder {} does not exist",
                    dir.display()
                ),
            ));
        }
        // The same file however it is spelled: canonical folder + name.
        let key = match dir.canonicalize() {
            Ok(d) => d.join(target.path().file_name().unwrap_or_default()),
            Err(_) => target.path().to_path_buf(),
        };
        if let Some((first, _)) = seen.iter().find(|(_, k)| *k == key) {
            return Err(Error::file(
                path,
                format!("{first} and {option} name the same file; give each its own"),
            ));
        }
        seen.push((option, key));
        check_not_an_input(option, path, inputs)?;
        // A FIFO or device is written in place: its folder need not be writable.
        if let Target::Regular(_) = target {
            probe_writable(option, path, dir)?;
        }
    }
    Ok(())
}

/// Creates and removes a file in `dir`, so that a folder it cannot write is
/// found before the work, not after a whole video or epoch.
fn probe_writable(option: &str, path: &Path, dir: &Path) -> Result<()> {
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let probe = dir.join(format!(".dtp-probe-{}-{n}", std::process::id()));
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
    {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
        Err(e) => Err(Error::file(
            path,
            format!(
                "cannot write {option}: the folder {} does not take new files ({e})",
                dir.display()
            ),
        )),
    }
}

/// Checks, before any work, a folder output `(option, dir)`: not a file,
/// and writable (where it is not there yet, its first existing parent).
pub fn check_output_folder(option: &str, dir: &Path) -> Result<()> {
    if dir.exists() && !dir.is_dir() {
        return Err(Error::file(
            dir,
            format!("is a file; {option} names a folder (the outputs go inside it)"),
        ));
    }
    let mut there = dir;
    while !there.exists() {
        match there.parent() {
            Some(p) if !p.as_os_str().is_empty() => there = p,
            _ => {
                there = Path::new(".");
                break;
            }
        }
    }
    if !there.is_dir() {
        return Err(Error::file(
            dir,
            format!("cannot make {option}: {} is a file", there.display()),
        ));
    }
    probe_writable(option, dir, there)
}

/// A file's identity, following symlinks: its device and inode (a hard
/// link shares them). `None` where it does not exist.
pub fn file_identity(path: &Path) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata(path).ok().map(|m| (m.dev(), m.ino()))
}

/// Refuses an output `(option, path)` that is one of `inputs`.
pub fn check_not_an_input(option: &str, path: &Path, inputs: &[(&str, &Path)]) -> Result<()> {
    let Some(id) = file_identity(path) else {
        // Not there yet: it cannot be an input that exists.
        return Ok(());
    };
    for &(input_option, input) in inputs {
        if input.as_os_str() == "-" || file_identity(input) != Some(id) {
            continue;
        }
        let same = if input == path {
            String::new()
        } else {
            format!(" ({} is the same file)", input.display())
        };
        return Err(Error::file(
            path,
            format!(
                "{option} would write over the input {input_option}{same}, destroying what \
                 this command reads; give {option} another path"
            ),
        ));
    }
    Ok(())
}

/// Refuses a folder output `(option, dir)` where a file it writes (a name
/// `ours` accepts) is already one of `inputs`, through a symlink or a hard
/// link too. Files it would create cannot be inputs, so only the files there
/// are looked at.
pub fn check_folder_keeps_inputs(
    option: &str,
    dir: &Path,
    ours: &dyn Fn(&str) -> bool,
    inputs: &[(&str, &Path)],
) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        // Not there yet (or unreadable, which writing it will report).
        return Ok(());
    };
    for entry in entries.flatten() {
        let name = entry.file_name();
        if name.to_str().is_some_and(ours) {
            check_not_an_input(option, &entry.path(), inputs)?;
        }
    }
    Ok(())
}

/// Removes from `dir` the temporaries ([`Temporary::name_beside`]) of the
/// files `names` that a killed process left: those whose pid no longer
/// runs (Linux's /proc tells; elsewhere nothing is removed). Each removal
/// is said. The caller holds the folder's lock, so no live run of ours is
/// writing them.
pub fn remove_stale_temporaries(dir: &Path, names: &[&str]) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let file = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = names
            .iter()
            .find_map(|n| file.strip_prefix(&format!(".{n}.")))
        else {
            continue;
        };
        // TAG<pid>-<n>: the digits before the last `-`.
        let Some((head, n)) = rest.rsplit_once('-') else {
            continue;
        };
        let digits = head.len() - head.trim_end_matches(|c: char| c.is_ascii_digit()).len();
        let pid = &head[head.len() - digits..];
        if digits == 0 || n.is_empty() || !n.bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        if Path::new("/proc").join(pid).exists() {
            continue;
        }
        if std::fs::remove_file(entry.path()).is_ok() {
            eprintln!(
                "removed {}, left by a run that ended without cleaning up (pid {pid})",
                entry.path().display()
            );
        }
    }
}

/// The live temporaries: removed by [`remove_temporaries_on_signal`]'s
/// handler when the process is interrupted.
static LIVE: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn live() -> MutexGuard<'static, Vec<PathBuf>> {
    LIVE.lock().unwrap_or_else(|e| e.into_inner())
}

/// A temporary file or folder that is removed when dropped, unless
/// [`persist`](Temporary::persist)ed, and on SIGINT, SIGTERM or SIGHUP.
#[derive(Debug)]
pub struct Temporary {
    path: PathBuf,
    folder: bool,
}

impl Temporary {
    /// Registers `path` and runs `create`, which makes it, under the
    /// registry's lock: a signal never finds a temporary unregistered.
    pub fn create<T>(
        path: PathBuf,
        folder: bool,
        create: impl FnOnce(&Path) -> std::io::Result<T>,
    ) -> std::io::Result<(Temporary, T)> {
        let mut live = live();
        let made = create(&path)?;
        live.push(path.clone());
        Ok((Temporary { path, folder }, made))
    }

    /// `dir/.name.TAGpid-n`: beside `target`, unique per process and call.
    pub fn name_beside(target: &Path, tag: &str) -> PathBuf {
        static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let name = target
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        parent_of(target).join(format!(".{name}.{tag}{}-{n}", std::process::id()))
    }

    /// Registers `path` for a writer that makes it later (FFmpeg, say).
    pub fn reserve(path: PathBuf) -> Temporary {
        let mut live = live();
        live.push(path.clone());
        Temporary {
            path,
            folder: false,
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Renames it to `to` and forgets it.
    pub fn persist(self, to: &Path) -> std::io::Result<()> {
        std::fs::rename(&self.path, to)?;
        self.forget();
        Ok(())
    }

    fn forget(self) {
        live().retain(|p| *p != self.path);
        std::mem::forget(self);
    }
}

impl Drop for Temporary {
    fn drop(&mut self) {
        let mut live = live();
        let _ = if self.folder {
            std::fs::remove_dir_all(&self.path)
        } else {
            std::fs::remove_file(&self.path)
        };
        live.retain(|p| *p != self.path);
    }
}

/// Installs (once) a handler of SIGINT, SIGTERM and SIGHUP that removes the
/// live temporaries and exits with 128 + the signal, as a shell reports it.
pub fn remove_temporaries_on_signal() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
        let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP]) else {
            return;
        };
        let _ = std::thread::Builder::new()
            .name("dtp-signals".into())
            .spawn(move || {
                if let Some(sig) = signals.forever().next() {
                    // Held until exit: no new temporary is made meanwhile.
                    let live = live();
                    for p in live.iter() {
                        let _ = std::fs::remove_file(p).or_else(|_| std::fs::remove_dir_all(p));
                    }
                    eprintln!("\ninterrupted; removed the unfinished output files");
                    std::process::exit(128 + sig);
                }
            });
    });
}

/// One output of an [`Outputs`] set.
enum Staged {
    /// Written to `tmp`, to be renamed to `to` (`user`'s final target).
    Rename {
        tmp: Temporary,
        to: PathBuf,
        user: PathBuf,
    },
    /// A FIFO or device: written at commit.
    InPlace {
        path: PathBuf,
        user: PathBuf,
        bytes: Vec<u8>,
    },
}

/// The outputs of one command, written all or none: `add` writes each to
/// its temporary, `commit` renames them all; dropped uncommitted, the
/// temporaries are removed and no output changes.
#[derive(Default)]
pub struct Outputs {
    staged: Vec<Staged>,
}

impl Outputs {
    pub fn new() -> Self {
        Self::default()
    }

    /// Writes `bytes` for `path` to a temporary beside its target (a FIFO
    /// or device: kept for `commit`). Errors name `path`.
    pub fn add(&mut self, path: &Path, bytes: &[u8]) -> Result<()> {
        let to = match resolve(path)? {
            Target::Special(p) => {
                self.staged.push(Staged::InPlace {
                    path: p,
                    user: path.to_path_buf(),
                    bytes: bytes.to_vec(),
                });
                return Ok(());
            }
            Target::Regular(p) => p,
        };
        let dir = parent_of(&to);
        if !dir.is_dir() {
            return Err(Error::file(
                path,
                format!("cannot write: the folder {} does not exist", dir.display()),
            ));
        }
        let unchanged = |e: std::io::Error| {
            Error::file(
                path,
                format!("cannot write ({e}); the file is left as it was"),
            )
        };
        let (tmp, mut f) = Temporary::create(Temporary::name_beside(&to, "tmp"), false, |p| {
            std::fs::File::create(p)
        })
        .map_err(unchanged)?;
        // A replaced file keeps its permissions.
        if let Ok(meta) = std::fs::metadata(&to) {
            let _ = f.set_permissions(meta.permissions());
        }
        f.write_all(bytes)
            .and_then(|()| f.sync_all())
            .map_err(unchanged)?;
        self.staged.push(Staged::Rename {
            tmp,
            to,
            user: path.to_path_buf(),
        });
        Ok(())
    }

    /// Stages a file already written under `tmp` (a rendered video) to be
    /// renamed to `path` with the others.
    pub fn add_written(&mut self, path: &Path, tmp: Temporary) -> Result<()> {
        match resolve(path)? {
            Target::Regular(to) => {
                self.staged.push(Staged::Rename {
                    tmp,
                    to,
                    user: path.to_path_buf(),
                });
                Ok(())
            }
            Target::Special(_) => Err(Error::file(path, "expected a regular file")),
        }
    }

    /// Writes the in-place outputs, then renames the others over their
    /// targets. A failed in-place write (a full device) renames nothing.
    pub fn commit(self) -> Result<()> {
        let mut renames = Vec::new();
        for s in self.staged {
            match s {
                Staged::InPlace { path, user, bytes } => {
                    std::fs::OpenOptions::new()
                        .write(true)
                        .open(&path)
                        .and_then(|mut f| f.write_all(&bytes).and_then(|()| f.flush()))
                        .map_err(|e| Error::file(&user, format!("cannot write ({e})")))?;
                }
                Staged::Rename { tmp, to, user } => renames.push((tmp, to, user)),
            }
        }
        for (tmp, to, user) in renames {
            tmp.persist(&to).map_err(|e| Error::io(user, e))?;
        }
        Ok(())
    }
}

/// A folder of images written as one output: the images go to a hidden
/// folder inside it and, at `commit`, replace an earlier run's (the names
/// `ours` accepts), so a shorter run leaves no stale images and a failed
/// one leaves the earlier run's as they were.
pub struct PngFolder {
    dir: PathBuf,
    tmp: Temporary,
    ours: fn(&str) -> bool,
}

impl PngFolder {
    pub fn create(dir: &Path, ours: fn(&str) -> bool) -> Result<PngFolder> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let name = dir.join(format!(".partial-{}", std::process::id()));
        let (tmp, ()) = Temporary::create(name, true, |p| std::fs::create_dir(p))
            .map_err(|e| Error::io(dir, e))?;
        Ok(PngFolder {
            dir: dir.to_path_buf(),
            tmp,
            ours,
        })
    }

    pub fn save(&self, name: &str, img: &image::RgbImage) -> Result<()> {
        img.save(self.tmp.path().join(name))
            .map_err(|e| Error::file(self.dir.join(name), format!("cannot write: {e}")))
    }

    /// Removes the earlier run's images that this run did not write, then
    /// moves this run's in.
    pub fn commit(self) -> Result<()> {
        let names = |d: &Path| -> Result<Vec<std::ffi::OsString>> {
            let mut v = Vec::new();
            for e in std::fs::read_dir(d).map_err(|e| Error::io(d, e))? {
                let name = e.map_err(|e| Error::io(d, e))?.file_name();
                if name.to_str().is_some_and(self.ours) {
                    v.push(name);
                }
            }
            Ok(v)
        };
        let new = names(self.tmp.path())?;
        for old in names(&self.dir)? {
            if !new.contains(&old) {
                let p = self.dir.join(&old);
                std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
            }
        }
        for name in new {
            let to = self.dir.join(&name);
            std::fs::rename(self.tmp.path().join(&name), &to).map_err(|e| Error::io(&to, e))?;
        }
        Ok(())
    }
}
