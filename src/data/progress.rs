//! Progress on stderr, the one way every long loop reports it: an indicatif
//! bar on a terminal; otherwise a plain line every few seconds and one at
//! the end, never a `\r`, so a log file gets one line per report.
//!
//! `DTP_PROGRESS_EVERY` sets the seconds between plain lines (default 10;
//! 0 prints every update). Steps and frames in messages are 0-based, as in
//! the CSV outputs.

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

enum Out {
    Bar(ProgressBar),
    Lines(Box<dyn Write + Send>),
}

pub struct Progress {
    out: Out,
    every: Duration,
    last_line: Option<Instant>,
    /// The latest message, and whether it was printed as a plain line.
    message: String,
    printed: bool,
}

const DEFAULT_EVERY: Duration = Duration::from_secs(10);

/// The bar on the terminal now, so that other lines (the logger's) go above
/// it instead of through it.
static ACTIVE: std::sync::Mutex<Option<ProgressBar>> = std::sync::Mutex::new(None);

/// Prints a whole line on stderr, above the progress bar when one is shown.
pub fn eprint_line(line: &str) {
    let bar = ACTIVE.lock().ok().and_then(|a| a.clone());
    match bar {
        Some(b) if !b.is_finished() => b.println(line),
        _ => eprintln!("{line}"),
    }
}

/// Forgets the finished bar (a newer, unfinished one stays).
fn clear_active() {
    if let Ok(mut a) = ACTIVE.lock() {
        if a.as_ref().is_some_and(ProgressBar::is_finished) {
            *a = None;
        }
    }
}

fn every_from_env() -> Duration {
    std::env::var("DTP_PROGRESS_EVERY")
        .ok()
        .and_then(|s| s.trim().parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0 && *s <= 86_400.0)
        .map_or(DEFAULT_EVERY, Duration::from_secs_f64)
}

impl Progress {
    /// Progress on stderr towards `total` (a bar's length; `None`: a spinner).
    pub fn new(total: Option<u64>) -> Progress {
        if std::io::stderr().is_terminal() {
            let bar = ProgressBar::with_draw_target(total, ProgressDrawTarget::stderr());
            let style = match total {
                Some(_) => ProgressStyle::with_template("{bar:30} {msg}"),
                None => ProgressStyle::with_template("{spinner} {msg}"),
            }
            .unwrap_or_else(|_| ProgressStyle::default_bar());
            bar.set_style(style);
            if let Ok(mut a) = ACTIVE.lock() {
                *a = Some(bar.clone());
            }
            Progress::with_out(Out::Bar(bar), every_from_env())
        } else {
            Progress::lines(every_from_env(), Box::new(std::io::stderr()))
        }
    }

    /// Plain lines into `sink`, at most one per `every` (tests use this).
    pub fn lines(every: Duration, sink: Box<dyn Write + Send>) -> Progress {
        Progress::with_out(Out::Lines(sink), every)
    }

    fn with_out(out: Out, every: Duration) -> Progress {
        Progress {
            out,
            every,
            last_line: None,
            message: String::new(),
            printed: true,
        }
    }

    /// A new length for the bar (plain lines carry it in the message).
    pub fn set_total(&mut self, total: u64) {
        if let Out::Bar(b) = &self.out {
            b.set_length(total);
        }
    }

    /// Position `pos` with `message`; the message is built only when it is
    /// shown (the bar redraws itself at most ~20 times a second).
    pub fn update(&mut self, pos: u64, message: impl FnOnce() -> String) {
        match &mut self.out {
            Out::Bar(b) => {
                b.set_position(pos);
                b.set_message(message());
            }
            Out::Lines(sink) => {
                self.message = message();
                self.printed = false;
                if self.last_line.is_none_or(|t| t.elapsed() >= self.every) {
                    let _ = writeln!(sink, "{}", self.message);
                    self.last_line = Some(Instant::now());
                    self.printed = true;
                }
            }
        }
    }

    /// A line of its own (a finished item, a warning), above the bar.
    pub fn println(&mut self, line: &str) {
        match &mut self.out {
            // indicatif drops lines once the bar is finished or hidden.
            Out::Bar(b) if !b.is_finished() && !b.is_hidden() => b.println(line),
            Out::Bar(_) => eprintln!("{line}"),
            Out::Lines(sink) => {
                let _ = writeln!(sink, "{line}");
            }
        }
    }

    /// Removes the bar; plain lines end with the latest message if it was
    /// not printed yet.
    pub fn finish(&mut self) {
        match &mut self.out {
            Out::Bar(b) => {
                b.finish_and_clear();
                clear_active();
            }
            Out::Lines(sink) => {
                if !self.printed {
                    let _ = writeln!(sink, "{}", self.message);
                    self.printed = true;
                }
                let _ = sink.flush();
            }
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        // An error path: leave the terminal clean, print nothing more.
        if let Out::Bar(b) = &self.out {
            b.finish_and_clear();
            clear_active();
        }
    }
}

/// Seconds left when `fraction` (0..=1) of the work took `elapsed` seconds;
/// `None` before any work is done.
pub fn eta_seconds(elapsed: f64, fraction: f64) -> Option<f64> {
    (fraction > 0.0 && fraction.is_finite())
        .then(|| (elapsed / fraction.min(1.0) - elapsed).max(0.0))
}

/// Seconds as h:mm:ss; `?` for `None`.
pub fn clock(secs: Option<f64>) -> String {
    match secs {
        Some(s) if s.is_finite() => {
            let s = s.max(0.0).round() as u64;
            format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
        }
        _ => "?".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    #[derive(Clone, Default)]
    struct Sink(Arc<Mutex<Vec<u8>>>);

    impl Write for Sink {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl Sink {
        fn text(&self) -> String {
            String::from_utf8(self.0.lock().unwrap().clone()).unwrap()
        }
    }

    #[test]
    fn plain_lines_are_periodic_and_end_with_the_last() {
        let sink = Sink::default();
        let mut p = Progress::lines(Duration::from_secs(3600), Box::new(sink.clone()));
        for i in 0..5 {
            p.update(i, || format!("step {i}"));
        }
        p.println("done one");
        p.finish();
        // The first update, the line, then the last update at the end.
        assert_eq!(sink.text(), "step 0\ndone one\nstep 4\n");
        let sink = Sink::default();
        let mut p = Progress::lines(Duration::ZERO, Box::new(sink.clone()));
        for i in 0..3 {
            p.update(i, || format!("step {i}"));
        }
        p.finish();
        assert_eq!(sink.text(), "step 0\nstep 1\nstep 2\n");
        assert!(!sink.text().contains('\r'));
    }

    #[test]
    fn eta_and_clock() {
        assert_eq!(eta_seconds(10.0, 0.0), None);
        assert_eq!(eta_seconds(10.0, 0.5), Some(10.0));
        assert_eq!(eta_seconds(10.0, 1.0), Some(0.0));
        assert_eq!(clock(Some(3725.4)), "1:02:05");
        assert_eq!(clock(None), "?");
    }
}
