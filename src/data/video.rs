//! Video decoding through FFmpeg (libavformat/libavcodec/libswscale via
//! ffmpeg-next): frames come out as RGB images with their 0-based index and
//! presentation time.
//!
//! The colour conversion uses swscale with bicubic flags, the flags the
//! `ffmpeg` command line uses by default, so `ffmpeg -i V frame%06d.png` and
//! this reader give the same pixels (tests/video.rs checks that when the
//! reference frames exist). Frame rate conversion and resizing are the
//! caller's (`pipeline::source`, the decode thread).

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::time::Duration;

use ffmpeg::format::Pixel;
use ffmpeg::media::Type;
use ffmpeg::software::scaling;
use ffmpeg_next as ffmpeg;
use image::RgbImage;

use super::live::{
    open_input, source_kind, NonBlockingStdin, SourceKind, Watchdog, DEFAULT_TIMEOUT,
};
use crate::error::{Error, Result};

/// One decoded frame.
#[derive(Clone, Debug)]
pub struct VideoFrame {
    /// 0-based position in the stream, from its timestamp: frames lost
    /// before it count, so the index is the same with or without them.
    pub index: usize,
    /// Presentation time in seconds (best-effort timestamp times the stream
    /// time base), when the container gives one.
    pub timestamp: Option<f64>,
    pub image: RgbImage,
}

/// What the container says about the video stream.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoInfo {
    pub width: u32,
    pub height: u32,
    /// Frame rate, when known: the stream's base rate (FFmpeg's
    /// r_frame_rate, the rate whose ticks all timestamps fall on), else its
    /// average. Frame indices count frames at this rate.
    pub frame_rate: Option<f64>,
    /// Frame count from the container header, when it has one (0 means unknown
    /// in FFmpeg and is reported as `None`).
    pub frames: Option<u64>,
    pub codec: String,
}

/// What `VideoReader::next_decoded` gives.
#[derive(Debug)]
pub enum Decoded {
    Frame(VideoFrame),
    /// A frame that could not be decoded; the reader can go on.
    Corrupt {
        index: usize,
        error: Error,
    },
}

/// A frame in the reader's queue: converted to RGB only when asked for.
enum Slot {
    Frame {
        index: usize,
        timestamp: Option<f64>,
        frame: ffmpeg::frame::Video,
    },
    Lost {
        index: usize,
        error: Error,
    },
}

impl Slot {
    fn index(&self) -> usize {
        match self {
            Slot::Frame { index, .. } | Slot::Lost { index, .. } => *index,
        }
    }
}

/// A pull decoder: `next_frame` reads packets until the decoder gives a frame.
pub struct VideoReader {
    path: PathBuf,
    input: ffmpeg::format::context::Input,
    decoder: ffmpeg::decoder::Video,
    scaler: Option<(scaling::Context, Pixel, u32, u32)>,
    stream_index: usize,
    time_base: f64,
    info: VideoInfo,
    next_index: usize,
    eof_sent: bool,
    finished: bool,
    /// What went wrong since the last frame came out.
    pending_error: Option<String>,
    /// Timestamp of the last frame out, for counting frames lost after an error.
    last_timestamp: Option<f64>,
    /// Decoded (not yet converted) or lost frames not yet handed out.
    queue: VecDeque<Slot>,
    /// Frame identity from timestamps: the first timestamp (stream time base
    /// units) and the frame rate; `None` without them (frames are counted).
    start_pts: Option<i64>,
    grid_fps: Option<f64>,
    /// Packets read whose frames have not come out yet, by frame index,
    /// with where they are (for the error when the decoder drops one).
    unanswered: BTreeMap<usize, String>,
    /// The last decoded frame, held for timestamps the container skips.
    last_frame: Option<ffmpeg::frame::Video>,
    /// Indices with no packet in the container (a variable frame rate): the
    /// frame before them is held.
    held: Vec<usize>,
    /// Frames dropped because an earlier one had their index already.
    extra: usize,
    kind: SourceKind,
    /// Why a live source ended: it sent nothing for the timeout, or its
    /// connection failed after frames had come.
    stopped: Option<String>,
    /// The input's interrupt callback state; dropped after `input`.
    watchdog: Box<Watchdog>,
    /// Standard input made non-blocking while it is read (`-`), so that the
    /// watchdog bounds its waits too; dropped after `input`.
    _stdin: Option<NonBlockingStdin>,
}

fn rational(r: ffmpeg::Rational) -> Option<f64> {
    (r.numerator() != 0 && r.denominator() != 0)
        .then(|| r.numerator() as f64 / r.denominator() as f64)
}

impl VideoReader {
    /// Open `path` (a file, or a live source: see `data::live`) and its
    /// best video stream.
    pub fn open(path: impl AsRef<Path>) -> Result<VideoReader> {
        Self::open_with_timeout(path, DEFAULT_TIMEOUT)
    }

    /// `open`, where a live source may send nothing for `timeout` before
    /// the wait ends (opening: an error; later: the end of the stream).
    pub fn open_with_timeout(path: impl AsRef<Path>, timeout: Duration) -> Result<VideoReader> {
        let path = path.as_ref().to_path_buf();
        let kind = source_kind(&path);
        let watchdog = Watchdog::new(timeout);
        let stdin = (kind == SourceKind::Stdin)
            .then(NonBlockingStdin::set)
            .flatten();
        let input = open_input(&path, kind, &watchdog)?;
        // FFmpeg opens a single image as a one-frame video: refuse it, since
        // images come as a folder.
        let format = input.format().name().to_string();
        if format == "image2" || format.ends_with("_pipe") {
            return Err(Error::video(
                &path,
                None,
                format!(
                    "this is an image ({format}), not a video; give a folder of numbered images (with --fps) instead"
                ),
            ));
        }
        let stream = input
            .streams()
            .best(Type::Video)
            .ok_or_else(|| Error::video(&path, None, "the file has no video stream"))?;
        let stream_index = stream.index();
        let time_base = rational(stream.time_base()).unwrap_or(0.0);
        let avg = rational(stream.avg_frame_rate());
        // The base rate, when it is one a camera gives (a variable-rate file
        // averages less: its frames sit on the base rate's ticks with gaps).
        let base = rational(stream.rate())
            .filter(|&r| avg.is_none_or(|a| r >= a * 0.999 && r <= a * 4.0) && r <= 1000.0);
        let frame_rate = base.or(avg);
        // AV_NOPTS_VALUE (i64::MIN) when the container does not say.
        let start_pts = Some(stream.start_time()).filter(|&t| t != i64::MIN);
        let frames = (stream.frames() > 0).then_some(stream.frames() as u64);
        let context = ffmpeg::codec::context::Context::from_parameters(stream.parameters())
            .map_err(|e| Error::video(&path, None, format!("reading codec parameters: {e}")))?;
        let codec_id = context.id();
        let decoder = context.decoder().video().map_err(|e| {
            Error::video(
                &path,
                None,
                format!("no decoder for the video codec {codec_id:?}: {e}"),
            )
        })?;
        if decoder.width() == 0 || decoder.height() == 0 {
            return Err(Error::video(
                &path,
                None,
                "the video stream has no frame size",
            ));
        }
        let info = VideoInfo {
            width: decoder.width(),
            height: decoder.height(),
            frame_rate,
            frames,
            codec: format!("{codec_id:?}").to_lowercase(),
        };
        Ok(VideoReader {
            path,
            input,
            decoder,
            scaler: None,
            stream_index,
            time_base,
            info,
            next_index: 0,
            eof_sent: false,
            finished: false,
            pending_error: None,
            last_timestamp: None,
            queue: VecDeque::new(),
            start_pts,
            grid_fps: frame_rate.filter(|_| time_base > 0.0),
            unanswered: BTreeMap::new(),
            last_frame: None,
            held: Vec::new(),
            extra: 0,
            kind,
            stopped: None,
            watchdog,
            _stdin: stdin,
        })
    }

    /// Frames arrive at the source's pace (a stream, a camera, a pipe).
    pub fn is_live(&self) -> bool {
        self.kind.is_live()
    }

    pub fn kind(&self) -> SourceKind {
        self.kind
    }

    /// Why a live source ended before its end of stream, when it did.
    pub fn stopped(&self) -> Option<&str> {
        self.stopped.as_deref()
    }

    pub fn info(&self) -> &VideoInfo {
        &self.info
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Indices the container has no frame for (a variable frame rate),
    /// which came out as the frame before them, so far.
    pub fn held_frames(&self) -> &[usize] {
        &self.held
    }

    /// Frames dropped so far because they fell on an index an earlier frame
    /// had (timestamps closer than one frame at `info().frame_rate`).
    pub fn extra_frames(&self) -> usize {
        self.extra
    }

    /// The frame index of a timestamp, when frames have timestamps;
    /// negative before the stream's start.
    fn index_of(&self, pts: i64) -> Option<i64> {
        let (start, fps) = (self.start_pts?, self.grid_fps?);
        Some(((pts - start) as f64 * self.time_base * fps).round() as i64)
    }

    /// The next frame, or `None` after the last one. A corrupt packet is an
    /// error naming its frame.
    pub fn next_frame(&mut self) -> Result<Option<VideoFrame>> {
        match self.next_decoded()? {
            Some(Decoded::Frame(f)) => Ok(Some(f)),
            Some(Decoded::Corrupt { error, .. }) => Err(error),
            None => Ok(None),
        }
    }

    /// The next frame, or the index and error of a corrupt one (reading can
    /// go on after it), or `None` after the last one. Other errors end the
    /// video.
    ///
    /// Frame identity comes from timestamps, never from a count of decoded
    /// frames: a frame's index is its timestamp from the stream's start
    /// times the frame rate. An index between two decoded frames whose packet
    /// was read (the decoder dropped it, with or without an error), or any
    /// after an error, comes out as `Decoded::Corrupt` with its index, as do
    /// packets left unanswered at the end. An index the container has no
    /// packet for (a variable frame rate) comes out as the frame before it,
    /// held (`held_frames`). Without timestamps frames are counted, and a
    /// rejected packet counts as one lost frame. An error that loses no frame
    /// (the decoder concealed it) is not reported.
    pub fn next_decoded(&mut self) -> Result<Option<Decoded>> {
        Ok(match self.next_slot()? {
            Some(Slot::Frame {
                index,
                timestamp,
                frame,
            }) => Some(Decoded::Frame(VideoFrame {
                index,
                timestamp,
                image: self.convert(&frame, index)?,
            })),
            Some(Slot::Lost { index, error }) => Some(Decoded::Corrupt { index, error }),
            None => None,
        })
    }

    /// Pass over the next frame without converting it to RGB (for frames
    /// the caller drops; a lost frame passes too); false after the last one.
    pub fn skip_frame(&mut self) -> Result<bool> {
        Ok(self.next_slot()?.is_some())
    }

    /// 0-based index of the frame the next call returns or skips.
    pub fn position(&self) -> usize {
        self.queue.front().map_or(self.next_index, Slot::index)
    }

    fn next_slot(&mut self) -> Result<Option<Slot>> {
        loop {
            if let Some(slot) = self.queue.pop_front() {
                return Ok(Some(slot));
            }
            if self.finished {
                return Ok(None);
            }
            self.pump()?;
        }
    }

    /// Decode until a frame comes out or the stream ends.
    fn pump(&mut self) -> Result<()> {
        let mut decoded = ffmpeg::frame::Video::empty();
        loop {
            match self.decoder.receive_frame(&mut decoded) {
                Ok(()) => {
                    self.place(decoded);
                    return Ok(());
                }
                Err(ffmpeg::Error::Eof) => {
                    self.end();
                    return Ok(());
                }
                Err(ffmpeg::Error::Other { errno }) if errno == ffmpeg::util::error::EAGAIN => {}
                Err(e) => {
                    self.pending_error.get_or_insert(format!("decoding: {e}"));
                }
            }
            if self.eof_sent {
                // The decoder asked for more input after being drained.
                self.end();
                return Ok(());
            }
            if let Some(msg) = self.feed()? {
                self.pending_error.get_or_insert(msg);
            }
        }
    }

    /// The stream is over: packets the decoder never answered are lost
    /// frames; without timestamps, an error after the last frame lost one.
    fn end(&mut self) {
        self.finished = true;
        let error = self.pending_error.take();
        if let Some(&last) = self.unanswered.keys().next_back() {
            self.fill_gap(last + 1, error);
        } else if let Some(msg) =
            error.filter(|_| self.start_pts.is_none() || self.grid_fps.is_none())
        {
            self.lose(1, msg);
        }
    }

    /// Queue the indices from `next_index` up to `end` (excluded), which no
    /// frame came out for: lost when their packet was read, after an error,
    /// before the first frame, or from a live source (a camera or network
    /// that skips a timestamp dropped the frame); else held (the file has
    /// a variable frame rate).
    fn fill_gap(&mut self, end: usize, error: Option<String>) {
        let live = self.is_live();
        while self.next_index < end {
            let i = self.next_index;
            let packet = self.unanswered.remove(&i);
            match (&self.last_frame, &error, packet) {
                (Some(prev), None, None) if !live => {
                    let frame = prev.clone();
                    self.held.push(i);
                    self.next_index += 1;
                    let timestamp = self.grid_fps.map(|fps| {
                        self.start_pts.unwrap_or(0) as f64 * self.time_base + i as f64 / fps
                    });
                    self.queue.push_back(Slot::Frame {
                        index: i,
                        timestamp,
                        frame,
                    });
                }
                (_, error, packet) => {
                    let msg = match (error, packet) {
                        (Some(e), _) => e.clone(),
                        (None, Some(at)) => {
                            format!("the decoder gave no frame for the packet {at}")
                        }
                        (None, None) if live && self.last_frame.is_some() => {
                            "no frame for it in the stream (the source dropped it)".into()
                        }
                        (None, None) => {
                            "no packet for it in the container before the first frame".into()
                        }
                    };
                    self.lose(1, msg);
                }
            }
        }
    }

    fn lose(&mut self, n: usize, msg: String) {
        let msg = super::ffmpeg_log::with_recent(msg);
        for _ in 0..n {
            let index = self.next_index;
            self.next_index += 1;
            self.queue.push_back(Slot::Lost {
                index,
                error: Error::video(&self.path, Some(index), msg.clone()),
            });
        }
    }

    /// Queue a decoded frame, after the frames lost before it.
    fn place(&mut self, frame: ffmpeg::frame::Video) {
        let timestamp = frame
            .timestamp()
            .filter(|_| self.time_base > 0.0)
            .map(|t| t as f64 * self.time_base);
        if let Some(pts) = frame.timestamp().filter(|_| self.grid_fps.is_some()) {
            let start = *self.start_pts.get_or_insert(pts);
            let index = self.index_of(pts).unwrap_or(0);
            if index < self.next_index as i64 {
                // Before the start, or on an index already given out.
                if pts >= start {
                    self.extra += 1;
                }
                return;
            }
            let index = index as usize;
            let error = self.pending_error.take();
            self.fill_gap(index, error);
            // Packets of earlier indices are answered (or were lost above).
            self.unanswered = self.unanswered.split_off(&(index + 1));
            self.last_frame = Some(frame.clone());
            self.next_index = index + 1;
            self.queue.push_back(Slot::Frame {
                index,
                timestamp,
                frame,
            });
            return;
        }
        if let Some(msg) = self.pending_error.take() {
            let lost = match (timestamp, self.info.frame_rate) {
                (Some(t), Some(fps)) => {
                    let gap = (t - self.last_timestamp.unwrap_or(0.0)) * fps;
                    let expected = if self.last_timestamp.is_some() {
                        1.0
                    } else {
                        0.0
                    };
                    (gap.round() - expected).max(0.0) as usize
                }
                _ => 1,
            };
            self.lose(lost, msg);
        }
        self.last_timestamp = timestamp;
        let index = self.next_index;
        self.next_index += 1;
        self.queue.push_back(Slot::Frame {
            index,
            timestamp,
            frame,
        });
    }

    /// Send the next packet of our stream to the decoder, or end of stream.
    /// Returns what is wrong with a packet the decoder rejects.
    fn feed(&mut self) -> Result<Option<String>> {
        let mut packet = ffmpeg::Packet::empty();
        loop {
            if self.is_live() {
                self.watchdog.arm();
            }
            match packet.read(&mut self.input) {
                Ok(()) => {
                    if packet.stream() != self.stream_index {
                        continue;
                    }
                    if let Some(i) = packet.pts().and_then(|p| self.index_of(p)) {
                        if i >= self.next_index as i64 {
                            let at = format!(
                                "at byte {} (pts {})",
                                packet.position(),
                                packet.pts().unwrap_or(0)
                            );
                            self.unanswered.insert(i as usize, at);
                        }
                    }
                    return Ok(self.decoder.send_packet(&packet).err().map(|e| {
                        format!(
                            "corrupt packet at byte {} (pts {:?}): {e}",
                            packet.position(),
                            packet.pts()
                        )
                    }));
                }
                Err(ffmpeg::Error::Eof) => return self.drain(),
                // A live source that stalls, or whose connection fails
                // after frames came, has ended; its frames so far stand.
                Err(e) if self.is_live() && self.last_frame.is_some() => {
                    self.stopped = Some(match e {
                        ffmpeg::Error::Exit => format!(
                            "nothing arrived for {:.1} s after frame {}: the stream stopped",
                            self.watchdog.timeout().as_secs_f64(),
                            self.next_index.saturating_sub(1)
                        ),
                        e => format!(
                            "reading failed after frame {}: {e}",
                            self.next_index.saturating_sub(1)
                        ),
                    });
                    return self.drain();
                }
                Err(ffmpeg::Error::Exit) if self.is_live() => {
                    return Err(self.error(format!(
                        "nothing arrived for {:.1} s before the first frame: the stream stalled",
                        self.watchdog.timeout().as_secs_f64()
                    )))
                }
                Err(e) => return Err(self.error(format!("reading the container: {e}"))),
            }
        }
    }

    /// End of input: the decoder gives out what it holds.
    fn drain(&mut self) -> Result<Option<String>> {
        self.eof_sent = true;
        self.decoder
            .send_eof()
            .map(|()| None)
            .map_err(|e| self.error(format!("flushing the decoder: {e}")))
    }

    fn error(&self, msg: String) -> Error {
        Error::video(&self.path, Some(self.next_index), msg)
    }

    fn convert(&mut self, decoded: &ffmpeg::frame::Video, index: usize) -> Result<RgbImage> {
        let path = self.path.clone();
        let err = |msg: String| Error::video(&path, Some(index), msg);
        let (fmt, w, h) = (decoded.format(), decoded.width(), decoded.height());
        if w == 0 || h == 0 {
            return Err(err("the decoder returned an empty frame".into()));
        }
        // Rebuild the converter when the stream changes size or format mid-way.
        let stale =
            !matches!(&self.scaler, Some((_, f, sw, sh)) if *f == fmt && *sw == w && *sh == h);
        if stale {
            let ctx = scaling::Context::get(fmt, w, h, Pixel::RGB24, w, h, scaling::Flags::BICUBIC)
                .map_err(|e| err(format!("no RGB conversion from {fmt:?}: {e}")))?;
            self.scaler = Some((ctx, fmt, w, h));
        }
        let mut rgb = ffmpeg::frame::Video::empty();
        let (scaler, ..) = self.scaler.as_mut().expect("set above");
        scaler
            .run(decoded, &mut rgb)
            .map_err(|e| err(format!("converting to RGB: {e}")))?;
        // Rows are padded to the stride; copy them out tightly.
        let stride = rgb.stride(0);
        let row = w as usize * 3;
        let data = rgb.data(0);
        let mut pixels = Vec::with_capacity(row * h as usize);
        for y in 0..h as usize {
            pixels.extend_from_slice(&data[y * stride..y * stride + row]);
        }
        Ok(RgbImage::from_raw(w, h, pixels).expect("buffer sized to w*h*3"))
    }
}

impl Iterator for VideoReader {
    type Item = Result<VideoFrame>;

    fn next(&mut self) -> Option<Self::Item> {
        match self.next_frame() {
            Ok(Some(f)) => Some(Ok(f)),
            Ok(None) => None,
            Err(e) => {
                // One error ends the iteration: the decoder state is unknown.
                self.finished = true;
                Some(Err(e))
            }
        }
    }
}
