//! FFmpeg's log, routed through dtp: raw lines (`[h264 @ 0x...] ...`) reach
//! stderr only with `-v`; otherwise FFmpeg's errors are kept and folded into
//! the dtp error about the frame they belong to ([`with_recent`]).

use std::collections::VecDeque;
use std::ffi::{c_char, c_int, c_void, CStr};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, Once};

use ffmpeg_next::ffi;

static VERBOSE: AtomicBool = AtomicBool::new(false);
/// The latest FFmpeg error lines not yet folded into a dtp error. FFmpeg
/// logs from its decoding threads too, so this is global, not per thread.
static RECENT: Mutex<VecDeque<String>> = Mutex::new(VecDeque::new());
const KEEP: usize = 4;

/// Raw FFmpeg lines on stderr (warnings and errors) instead of folding.
pub fn set_verbose(on: bool) {
    VERBOSE.store(on, Ordering::Relaxed);
}

/// Installs the callback; `init` calls it once.
pub(crate) fn install() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| unsafe {
        ffi::av_log_set_level(ffi::AV_LOG_WARNING);
        ffi::av_log_set_callback(Some(callback));
    });
}

unsafe extern "C" fn callback(
    avcl: *mut c_void,
    level: c_int,
    fmt: *const c_char,
    vl: *mut ffi::__va_list_tag,
) {
    if VERBOSE.load(Ordering::Relaxed) {
        // SAFETY: the arguments are FFmpeg's own, passed on unchanged.
        unsafe { ffi::av_log_default_callback(avcl, level, fmt, vl) };
        return;
    }
    if level > ffi::AV_LOG_ERROR {
        return;
    }
    let mut line = [0 as c_char; 512];
    let mut prefix: c_int = 0;
    // SAFETY: the buffer's size is passed; FFmpeg NUL-terminates it.
    let n = unsafe {
        ffi::av_log_format_line2(
            avcl,
            level,
            fmt,
            vl,
            line.as_mut_ptr(),
            line.len() as c_int,
            &mut prefix,
        )
    };
    if n < 0 {
        return;
    }
    // SAFETY: NUL-terminated by av_log_format_line2.
    let text = unsafe { CStr::from_ptr(line.as_ptr()) }.to_string_lossy();
    let text = text.trim();
    if text.is_empty() {
        return;
    }
    if let Ok(mut recent) = RECENT.lock() {
        if recent.len() == KEEP {
            recent.pop_front();
        }
        recent.push_back(text.to_string());
    }
}

/// `msg` with the FFmpeg errors logged since the last call appended
/// ("...; FFmpeg: error while decoding MB 12 3"), which it then forgets.
pub fn with_recent(msg: String) -> String {
    let lines: Vec<String> = match RECENT.lock() {
        Ok(mut r) => r.drain(..).collect(),
        Err(_) => Vec::new(),
    };
    if lines.is_empty() {
        msg
    } else {
        format!("{msg}; FFmpeg: {}", lines.join("; "))
    }
}

/// FFmpeg's set-up, once per process, before anything opens a file or a
/// stream: its libraries, its network layer, and this log callback.
pub(crate) fn init() {
    static INIT: std::sync::Once = std::sync::Once::new();
    INIT.call_once(|| {
        // Only fails when FFmpeg's network layer cannot start, which reading
        // local files does not need.
        let _ = ffmpeg_next::init();
        // FFmpeg's own lines only with -v; else folded into dtp's errors.
        install();
    });
}
