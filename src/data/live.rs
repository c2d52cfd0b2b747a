//! Opening what FFmpeg reads: a file, or a live source (a network stream
//! such as `udp://`, `rtsp://` or `http://`, a V4L2 camera `/dev/videoN`,
//! or `-` for a pipe on standard input).
//!
//! A live source can stall: a stream that never starts, a sender that stops,
//! a camera that hangs. FFmpeg's blocking reads check an interrupt callback
//! while they wait, and [`Watchdog`] is that callback: it is armed with a
//! deadline before each read and makes the read give up (`AVERROR_EXIT`)
//! once the deadline has passed, so every wait is bounded and the caller
//! knows it was the wait, not the data, that ended it.

use std::ffi::{c_int, c_void, CString};
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::FileTypeExt;
use std::path::Path;
use std::ptr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use ffmpeg::ffi;
use ffmpeg_next as ffmpeg;

use crate::error::{Error, Result};

/// How long a live source may send nothing before the wait ends, unless
/// the caller says otherwise.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(5);

/// What kind of input a `--video` argument names.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SourceKind {
    /// A file: read at the speed of the disk, its end is its end.
    File,
    /// `-`: a pipe (or file) on standard input.
    Stdin,
    /// A V4L2 capture device.
    Camera,
    /// A URL FFmpeg opens with one of its protocols.
    Network,
}

impl SourceKind {
    /// Frames arrive at the source's pace, and it may stall.
    pub fn is_live(self) -> bool {
        self != SourceKind::File
    }

    /// Frames not read in time are lost (a network stream, a camera); a
    /// pipe's writer waits instead.
    pub fn loses_unread_frames(self) -> bool {
        matches!(self, SourceKind::Network | SourceKind::Camera)
    }
}

/// `-` is standard input, `scheme://...` a URL, `/dev/video*` or any
/// character device a camera; everything else a file.
pub fn source_kind(path: &Path) -> SourceKind {
    let s = path.as_os_str().as_bytes();
    if s == b"-" {
        return SourceKind::Stdin;
    }
    if let Some(at) = s.windows(3).position(|w| w == b"://") {
        let scheme = &s[..at];
        if !scheme.is_empty()
            && scheme[0].is_ascii_alphabetic()
            && scheme
                .iter()
                .all(|c| c.is_ascii_alphanumeric() || b"+-.".contains(c))
            && scheme != b"file"
        {
            return SourceKind::Network;
        }
    }
    let is_char_device = std::fs::metadata(path).is_ok_and(|m| m.file_type().is_char_device());
    if s.starts_with(b"/dev/video") || is_char_device {
        return SourceKind::Camera;
    }
    SourceKind::File
}

/// Standard input switched to non-blocking reads while a video is read
/// from it. FFmpeg's pipe protocol blocks in read(2), where no interrupt
/// callback is asked, so a stalled pipe was waited on until its writer
/// closed it. Non-blocking, the read returns EAGAIN, and FFmpeg's retry loop
/// sleeps a millisecond and asks the [`Watchdog`] before each retry. Only a
/// pipe or a socket is switched (a terminal's flags are shared with the
/// shell, and a regular file never blocks); the old flags come back on drop.
pub struct NonBlockingStdin {
    flags: c_int,
}

impl NonBlockingStdin {
    /// Switches fd 0 where it is a pipe or a socket; `None` otherwise.
    pub fn set() -> Option<NonBlockingStdin> {
        // SAFETY: fstat and fcntl on fd 0 with a zeroed stat buffer of the
        // right type; nothing is dereferenced but that buffer.
        unsafe {
            let mut st: libc::stat = std::mem::zeroed();
            if libc::fstat(0, &mut st) != 0 {
                return None;
            }
            let kind = st.st_mode & libc::S_IFMT;
            if kind != libc::S_IFIFO && kind != libc::S_IFSOCK {
                return None;
            }
            let flags = libc::fcntl(0, libc::F_GETFL);
            if flags < 0 || libc::fcntl(0, libc::F_SETFL, flags | libc::O_NONBLOCK) < 0 {
                return None;
            }
            Some(NonBlockingStdin { flags })
        }
    }
}

impl Drop for NonBlockingStdin {
    fn drop(&mut self) {
        // SAFETY: restores the flags read from fd 0 in `set`.
        unsafe {
            libc::fcntl(0, libc::F_SETFL, self.flags);
        }
    }
}

/// Milliseconds since the first call, on a monotonic clock.
fn now_ms() -> u64 {
    static START: OnceLock<Instant> = OnceLock::new();
    START.get_or_init(Instant::now).elapsed().as_millis() as u64
}

/// The interrupt callback's state: a deadline, or none. Boxed by its owner
/// so that the address FFmpeg holds stays valid while the input is open.
pub struct Watchdog {
    timeout: Duration,
    /// `now_ms()` after which reads give up; `u64::MAX`: never.
    deadline_ms: AtomicU64,
}

impl Watchdog {
    pub fn new(timeout: Duration) -> Box<Watchdog> {
        Box::new(Watchdog {
            timeout,
            deadline_ms: AtomicU64::new(u64::MAX),
        })
    }

    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// The next read may wait `timeout` from now.
    pub fn arm(&self) {
        let at = now_ms().saturating_add(self.timeout.as_millis() as u64);
        self.deadline_ms.store(at, Ordering::Relaxed);
    }

    fn expired(&self) -> bool {
        now_ms() > self.deadline_ms.load(Ordering::Relaxed)
    }
}

unsafe extern "C" fn interrupted(opaque: *mut c_void) -> c_int {
    // SAFETY: `opaque` is the `Watchdog` the input was opened with, which
    // its owner keeps alive (boxed) until after the input is closed.
    let watchdog = unsafe { &*(opaque as *const Watchdog) };
    c_int::from(watchdog.expired())
}

fn cstring(path: &Path, bytes: &[u8]) -> Result<CString> {
    CString::new(bytes).map_err(|_| Error::file(path, "the name has a NUL byte"))
}

/// Open `path` as FFmpeg input, its streams probed. A live source's waits,
/// the probing included, end after `watchdog`'s timeout. Errors name `path`
/// and say what to check.
pub fn open_input(
    path: &Path,
    kind: SourceKind,
    watchdog: &Watchdog,
) -> Result<ffmpeg::format::context::Input> {
    super::ffmpeg_log::init();
    let url = match kind {
        // FFmpeg's pipe protocol; "-" would be a file of that name.
        SourceKind::Stdin => cstring(path, b"pipe:0")?,
        _ => cstring(path, path.as_os_str().as_bytes())?,
    };
    match kind {
        // FFmpeg's own message for a missing file is a bare errno.
        SourceKind::File => {
            std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
        }
        SourceKind::Camera => {
            if std::fs::metadata(path).is_err() {
                return Err(Error::video(
                    path,
                    None,
                    "no such camera: there is no device of that name \
                     (`ls /dev/video*` lists the V4L2 devices)",
                ));
            }
        }
        SourceKind::Stdin | SourceKind::Network => {}
    }
    let mut options: Vec<(&str, &str)> = Vec::new();
    if kind == SourceKind::Network && path.as_os_str().as_bytes().starts_with(b"udp:") {
        // A full receive buffer drops packets (the decoder reports the
        // frames lost) instead of ending the stream.
        options.push(("overrun_nonfatal", "1"));
    }
    // SAFETY: plain FFmpeg C calls on pointers this function owns; the
    // context is freed by avformat_open_input on failure, by
    // avformat_close_input after a failed probe, else by the returned Input.
    unsafe {
        let format = if kind == SourceKind::Camera {
            ffmpeg::device::register_all();
            let f = ffi::av_find_input_format(c"v4l2".as_ptr());
            if f.is_null() {
                return Err(Error::video(
                    path,
                    None,
                    "this FFmpeg has no V4L2 input (libavdevice without v4l2)",
                ));
            }
            f
        } else {
            ptr::null()
        };
        let mut dict: *mut ffi::AVDictionary = ptr::null_mut();
        for (k, v) in &options {
            let (k, v) = (CString::new(*k).unwrap(), CString::new(*v).unwrap());
            ffi::av_dict_set(&mut dict, k.as_ptr(), v.as_ptr(), 0);
        }
        let mut ctx = ffi::avformat_alloc_context();
        if ctx.is_null() {
            ffi::av_dict_free(&mut dict);
            return Err(Error::video(path, None, "out of memory opening the input"));
        }
        if kind.is_live() {
            (*ctx).interrupt_callback = ffi::AVIOInterruptCB {
                callback: Some(interrupted),
                opaque: watchdog as *const Watchdog as *mut c_void,
            };
            watchdog.arm();
        }
        let opened = ffi::avformat_open_input(&mut ctx, url.as_ptr(), format as _, &mut dict);
        ffi::av_dict_free(&mut dict);
        if opened < 0 {
            return Err(open_error(
                path,
                kind,
                watchdog,
                ffmpeg::Error::from(opened),
            ));
        }
        if kind.is_live() {
            watchdog.arm();
        }
        let probed = ffi::avformat_find_stream_info(ctx, ptr::null_mut());
        if probed < 0 {
            ffi::avformat_close_input(&mut ctx);
            return Err(open_error(
                path,
                kind,
                watchdog,
                ffmpeg::Error::from(probed),
            ));
        }
        Ok(ffmpeg::format::context::Input::wrap(ctx))
    }
}

/// Why an input did not open, in words that say what to check.
fn open_error(path: &Path, kind: SourceKind, watchdog: &Watchdog, e: ffmpeg::Error) -> Error {
    let secs = watchdog.timeout().as_secs_f64();
    let msg = match (kind, e) {
        (SourceKind::Network, ffmpeg::Error::Exit) => format!(
            "nothing arrived in {secs:.1} s: the stream did not start (is anything \
             sending to this address? --live-timeout waits longer)"
        ),
        (SourceKind::Stdin, ffmpeg::Error::Exit) => {
            format!("nothing arrived on standard input in {secs:.1} s")
        }
        (SourceKind::Camera, ffmpeg::Error::Exit) => {
            format!("the camera gave no frame in {secs:.1} s")
        }
        (SourceKind::Camera, e) => format!("cannot open as a V4L2 camera: {e}"),
        (SourceKind::Stdin, e) => format!(
            "cannot read a video from standard input: {e} (was the pipe closed before \
             a whole header came through?)"
        ),
        (_, e) => format!("cannot open as a video container: {e}"),
    };
    Error::video(path, None, super::ffmpeg_log::with_recent(msg))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_of_sources() {
        for (s, k) in [
            ("-", SourceKind::Stdin),
            ("udp://127.0.0.1:5000", SourceKind::Network),
            ("rtsp://cam.local/stream", SourceKind::Network),
            ("http://example.com/a.ts", SourceKind::Network),
            ("/dev/video7", SourceKind::Camera),
            ("/dev/null", SourceKind::Camera),
            ("clip.mp4", SourceKind::File),
            ("file://clip.mp4", SourceKind::File),
            ("dir/with://colon", SourceKind::File),
            ("./-", SourceKind::File),
        ] {
            assert_eq!(source_kind(Path::new(s)), k, "{s}");
        }
        assert!(!SourceKind::File.is_live());
        assert!(SourceKind::Stdin.is_live());
    }

    #[test]
    fn the_watchdog_expires_after_its_timeout_only_once_armed() {
        let w = Watchdog::new(Duration::from_millis(30));
        assert!(!w.expired(), "not armed");
        w.arm();
        assert!(!w.expired());
        std::thread::sleep(Duration::from_millis(60));
        assert!(w.expired());
        w.arm();
        assert!(!w.expired());
    }
}
