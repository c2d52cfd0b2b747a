//! The decode thread: reads the video (or folder of images), converts it to
//! the 15 fps time base and resizes the kept frames to 1280x720 (SPEC.md
//! "Time base and image space"), and hands them to the main thread through
//! a bounded channel, so decoding the next frames overlaps the flow and the
//! forecast of the current one, and at most `capacity` frames wait in memory.
//!
//! Corrupt frames: with `OnCorrupt::Stop` the first one is an error naming
//! it. With `OnCorrupt::Skip` it is a warning and its steps come through as
//! `Picture::Lost`: the step still happens (its boxes come from the tracks,
//! so CV and CA go on), but there is no flow into it nor out of it, so every
//! pedestrian's flow history restarts and DTP comes back 9 good flows later.
//! No pixels are invented for the lost frame.
//!
//! Real time (`SourceOptions::realtime`, for live sources): the thread reads
//! as fast as frames arrive and hands over one event per frame (no
//! `Picture::Repeat`s: the receiver makes a frame's later steps itself);
//! a frame still waiting when a newer one arrives is dropped
//! (`Decoder::dropped`), so the receiver sees a gap in the frame indices,
//! which it handles as lost frames.

use std::path::{Path, PathBuf};
use std::sync::mpsc::sync_channel;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use image::RgbImage;

use super::handoff::{handoff, Receiver, Sender, WhenFull};
use crate::data::image_folder::ImageFolder;
use crate::data::live::{SourceKind, DEFAULT_TIMEOUT};
use crate::data::timebase::{TimeBase, WORK_H, WORK_W};
use crate::data::video::{Decoded, VideoInfo, VideoReader};
use crate::error::{Error, Result};

/// What to do with a frame that cannot be decoded.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum OnCorrupt {
    /// Stop with an error naming the frame.
    #[default]
    Stop,
    /// Warn, naming the frame, and go on without it.
    Skip,
}

#[derive(Clone, Debug)]
pub struct SourceOptions {
    /// A video file, or a folder of numbered images.
    pub path: PathBuf,
    /// Frame rate: needed for a folder of images; for a video it overrides
    /// the container's.
    pub fps: Option<f64>,
    pub on_corrupt: OnCorrupt,
    /// Stop after this many source frames.
    pub max_frames: Option<u64>,
    /// Send each kept frame resized to 1280x720 (what the flow needs).
    pub work_frames: bool,
    /// Send each kept frame at its own size too (what rendering draws on).
    pub source_frames: bool,
    /// Steps buffered between the threads.
    pub capacity: usize,
    /// Drop frames that arrive while one waits (see the module); one
    /// event per frame.
    pub realtime: bool,
    /// How long a live source may send nothing before the wait ends.
    pub live_timeout: Duration,
}

impl SourceOptions {
    pub fn new(path: impl Into<PathBuf>) -> Self {
        SourceOptions {
            path: path.into(),
            fps: None,
            on_corrupt: OnCorrupt::Stop,
            max_frames: None,
            work_frames: true,
            source_frames: false,
            capacity: 4,
            realtime: false,
            live_timeout: DEFAULT_TIMEOUT,
        }
    }
}

/// The picture of one step.
#[derive(Debug)]
pub enum Picture {
    /// A newly decoded source frame (each image only when asked for).
    New {
        work: Option<RgbImage>,
        source: Option<RgbImage>,
    },
    /// The same source frame as the step before (a source slower than 15 fps).
    Repeat,
    /// The frame was corrupt and skipped.
    Lost,
}

#[derive(Debug)]
pub struct StepFrame {
    pub step: u64,
    /// 0-based source frame of the step.
    pub frame: u64,
    pub picture: Picture,
    /// When the decode thread had the frame (what latency counts from).
    pub arrived: Instant,
    /// Time the decode thread took to get it: reading (for a live source,
    /// waiting for it), decoding and converting.
    pub decode_seconds: f64,
}

#[derive(Debug)]
pub enum Event {
    Step(StepFrame),
    /// Something skipped; the message names it.
    Warning(String),
    /// The last event: how many source frames were read (corrupt ones
    /// included; `max_frames` when it stopped there).
    End {
        frames: u64,
    },
}

#[derive(Clone, Debug)]
pub struct SourceInfo {
    pub video: VideoInfo,
    pub time_base: TimeBase,
}

enum Input {
    // Boxed: the reader is much larger than the folder.
    Video(Box<VideoReader>),
    Folder(ImageFolder),
}

impl Input {
    fn open(path: &Path, fps: Option<f64>, live_timeout: Duration) -> Result<Self> {
        if path.is_dir() {
            let fps = fps.ok_or_else(|| {
                Error::file(path, "a folder of images needs its frame rate (--fps)")
            })?;
            return Ok(Input::Folder(ImageFolder::open(path, fps)?));
        }
        Ok(Input::Video(Box::new(VideoReader::open_with_timeout(
            path,
            live_timeout,
        )?)))
    }

    fn info(&self) -> &VideoInfo {
        match self {
            Input::Video(r) => r.info(),
            Input::Folder(f) => f.info(),
        }
    }

    /// A variable frame rate, in words, when the video has one: the indices
    /// its frames were held for, and frames dropped on a shared index.
    fn irregular(&self) -> Option<String> {
        let Input::Video(r) = self else { return None };
        let (held, extra) = (r.held_frames(), r.extra_frames());
        if held.is_empty() && extra == 0 {
            return None;
        }
        let first: Vec<String> = held.iter().take(5).map(|i| i.to_string()).collect();
        Some(format!(
            "{}: variable frame rate: no frame at {} of its {:.3} fps indices (first: {}), \
             the frame before each is held; {extra} frames closer than one index dropped",
            r.path().display(),
            held.len(),
            r.info().frame_rate.unwrap_or(0.0),
            if first.is_empty() {
                "none".into()
            } else {
                first.join(", ")
            },
        ))
    }

    /// Why a live source ended early, in words naming it.
    fn stopped(&self) -> Option<String> {
        let Input::Video(r) = self else { return None };
        r.stopped()
            .map(|s| format!("{}: {s}; ending", r.path().display()))
    }

    fn next_decoded(&mut self) -> Result<Option<Decoded>> {
        match self {
            Input::Video(r) => r.next_decoded(),
            Input::Folder(f) => f.next_decoded(),
        }
    }
}

/// The main thread's end of the decode thread.
pub struct Decoder {
    path: PathBuf,
    info: SourceInfo,
    rx: Receiver<Result<Event>>,
    handle: Option<JoinHandle<()>>,
    kind: SourceKind,
}

impl Decoder {
    /// Start the thread; returns once the input is open (or failed to open).
    pub fn spawn(opts: SourceOptions) -> Result<Decoder> {
        let (info_tx, info_rx) = sync_channel(1);
        let (tx, rx) = match opts.realtime {
            true => handoff(1, WhenFull::ReplaceOldest),
            false => handoff(opts.capacity, WhenFull::Wait),
        };
        let path = opts.path.clone();
        let handle = std::thread::Builder::new()
            .name("dtp-decode".into())
            .spawn(move || decode(opts, info_tx, tx))
            .map_err(|e| {
                Error::video(&path, None, format!("cannot start the decode thread: {e}"))
            })?;
        let (info, kind) = match info_rx.recv() {
            Ok(Ok(info)) => info,
            Ok(Err(e)) => return Err(e),
            // It hung up without a word: it panicked.
            Err(_) => {
                let _ = handle.join();
                return Err(Error::video(&path, None, "the decode thread panicked"));
            }
        };
        Ok(Decoder {
            path,
            info,
            rx,
            handle: Some(handle),
            kind,
        })
    }

    pub fn info(&self) -> &SourceInfo {
        &self.info
    }

    /// What the input is (a file, or a live source: see `data::live`).
    pub fn source_kind(&self) -> SourceKind {
        self.kind
    }

    /// Frames dropped in real time because a newer one arrived while they
    /// waited (none otherwise).
    pub fn dropped(&self) -> u64 {
        self.rx.replaced()
    }

    /// The next step or warning; `None` after the last step.
    pub fn next_event(&mut self) -> Result<Option<Event>> {
        match self.rx.recv() {
            Some(Ok(e)) => Ok(Some(e)),
            Some(Err(e)) => Err(e),
            None => self.ended().map(|()| None),
        }
    }

    /// The thread has hung up: fine unless it panicked.
    fn ended(&mut self) -> Result<()> {
        match self.handle.take().map(|h| h.join()) {
            Some(Err(_)) => Err(Error::video(&self.path, None, "the decode thread panicked")),
            _ => Ok(()),
        }
    }
}

fn decode(
    opts: SourceOptions,
    info_tx: std::sync::mpsc::SyncSender<Result<(SourceInfo, SourceKind)>>,
    tx: Sender<Result<Event>>,
) {
    let opened = Input::open(&opts.path, opts.fps, opts.live_timeout).and_then(|input| {
        let fps = opts
            .fps
            .or(input.info().frame_rate)
            .ok_or_else(|| Error::file(&opts.path, "the video has no frame rate (give --fps)"))?;
        let time_base = TimeBase::new(fps)
            .ok_or_else(|| Error::file(&opts.path, format!("unusable frame rate {fps}")))?;
        let info = SourceInfo {
            video: input.info().clone(),
            time_base,
        };
        Ok((input, info))
    });
    let (mut input, info) = match opened {
        Ok(x) => x,
        Err(e) => {
            let _ = info_tx.send(Err(e));
            return;
        }
    };
    let tb = info.time_base;
    let header_frames = info.video.frames;
    let kind = match &input {
        Input::Video(r) => r.kind(),
        Input::Folder(_) => SourceKind::File,
    };
    if info_tx.send(Ok((info, kind))).is_err() {
        return;
    }
    // A send fails only when the main thread has stopped listening.
    let send = |e: Result<Event>| tx.send(e, false).is_ok();
    let mut seen = 0u64;
    let mut stopped_early = false;
    loop {
        let started = Instant::now();
        let decoded = match input.next_decoded() {
            Ok(Some(d)) => d,
            Ok(None) => break,
            Err(e) => {
                send(Err(e));
                return;
            }
        };
        let index = match &decoded {
            Decoded::Frame(f) => f.index,
            Decoded::Corrupt { index, .. } => *index,
        } as u64;
        if opts.max_frames.is_some_and(|m| index >= m) {
            stopped_early = true;
            seen = opts.max_frames.expect("checked");
            break;
        }
        seen = index + 1;
        let steps = tb.steps_of_frame(index);
        let image = match decoded {
            Decoded::Frame(f) => Some(f.image),
            Decoded::Corrupt { error, .. } => {
                if opts.on_corrupt == OnCorrupt::Stop {
                    send(Err(error));
                    return;
                }
                let what = if steps.is_empty() {
                    "the 15 fps time base does not use it".to_string()
                } else {
                    format!(
                        "step {} has no flow into or out of it, so flow histories restart",
                        steps[0]
                    )
                };
                if !send(Ok(Event::Warning(format!("{error}; skipped: {what}")))) {
                    return;
                }
                None
            }
        };
        let (arrived, decode_seconds) = (Instant::now(), started.elapsed().as_secs_f64());
        for (i, &step) in steps.iter().enumerate() {
            if opts.realtime && i > 0 {
                break;
            }
            let picture = match &image {
                None => Picture::Lost,
                Some(_) if i > 0 => Picture::Repeat,
                Some(img) => Picture::New {
                    work: opts
                        .work_frames
                        .then(|| resize_bilinear(img, WORK_W, WORK_H)),
                    source: opts.source_frames.then(|| img.clone()),
                },
            };
            let frame = StepFrame {
                step,
                frame: index,
                picture,
                arrived,
                decode_seconds,
            };
            // Frames may give way to newer ones (in real time).
            if tx.send(Ok(Event::Step(frame)), true).is_err() {
                return;
            }
        }
    }
    if let Some(w) = input.irregular() {
        send(Ok(Event::Warning(w)));
    }
    if let Some(w) = input.stopped() {
        send(Ok(Event::Warning(w)));
    }
    if let Some(n) = header_frames.filter(|&n| !stopped_early && seen < n) {
        send(Ok(Event::Warning(format!(
            "{}: the video ends after {seen} frames, its header says {n} (truncated?)",
            opts.path.display()
        ))));
    }
    send(Ok(Event::End { frames: seen }));
}

/// Bilinear resize with half-pixel centres (no antialiasing), as SPEC.md
/// resizes frames to 1280x720.
pub fn resize_bilinear(img: &RgbImage, w: u32, h: u32) -> RgbImage {
    if img.dimensions() == (w, h) {
        return img.clone();
    }
    let (sw, sh) = (img.width() as f32, img.height() as f32);
    let (fx, fy) = (sw / w as f32, sh / h as f32);
    let mut out = RgbImage::new(w, h);
    for y in 0..h {
        let sy = ((y as f32 + 0.5) * fy - 0.5).max(0.0);
        let y0 = (sy.floor() as u32).min(img.height() - 1);
        let y1 = (y0 + 1).min(img.height() - 1);
        let ly = sy - y0 as f32;
        for x in 0..w {
            let sx = ((x as f32 + 0.5) * fx - 0.5).max(0.0);
            let x0 = (sx.floor() as u32).min(img.width() - 1);
            let x1 = (x0 + 1).min(img.width() - 1);
            let lx = sx - x0 as f32;
            let mut px = [0u8; 3];
            for (c, v) in px.iter_mut().enumerate() {
                let p = |x: u32, y: u32| img.get_pixel(x, y)[c] as f32;
                let top = p(x0, y0) * (1.0 - lx) + p(x1, y0) * lx;
                let bottom = p(x0, y1) * (1.0 - lx) + p(x1, y1) * lx;
                *v = (top * (1.0 - ly) + bottom * ly).round().clamp(0.0, 255.0) as u8;
            }
            out.put_pixel(x, y, image::Rgb(px));
        }
    }
    out
}
