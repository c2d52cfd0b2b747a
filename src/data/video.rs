//! Video decoding through FFmpeg (libavformat/libavcodec/libswscale via
//! ffmpeg-next): frames come out as RGB images with their 0-based index and
//! presentation time.
//!
//! The colour conversion uses swscale with bicubic flags, the flags the
//! `ffmpeg` command line uses by default, so `ffmpeg -i V frame%06d.png` and
//! this reader give the same pixels (tests/video.rs checks that when the
//! reference frames exist). Frame rate conversion and resizing are left to
//! the caller.

use std::path::{Path, PathBuf};
use std::sync::Once;

use ffmpeg::format::Pixel;
use ffmpeg::media::Type;
use ffmpeg::software::scaling;
use ffmpeg_next as ffmpeg;
use image::RgbImage;

use crate::error::{Error, Result};

/// One decoded frame.
#[derive(Clone, Debug)]
pub struct VideoFrame {
    /// 0-based position in decoding output order.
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
    /// Average frame rate, when known.
    pub frame_rate: Option<f64>,
    /// Frame count from the container header, when it has one (0 means unknown
    /// in FFmpeg and is reported as `None`).
    pub frames: Option<u64>,
    pub codec: String,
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
}

fn init() {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        // Only fails when FFmpeg's network layer cannot start, which reading
        // local files does not need.
        let _ = ffmpeg::init();
        ffmpeg::util::log::set_level(ffmpeg::util::log::Level::Error);
    });
}

fn rational(r: ffmpeg::Rational) -> Option<f64> {
    (r.numerator() != 0 && r.denominator() != 0)
        .then(|| r.numerator() as f64 / r.denominator() as f64)
}

impl VideoReader {
    /// Open `path` and its best video stream.
    pub fn open(path: impl AsRef<Path>) -> Result<VideoReader> {
        init();
        let path = path.as_ref().to_path_buf();
        // FFmpeg's own message for a missing file is a bare errno; check first
        // so the error says what happened.
        std::fs::metadata(&path).map_err(|e| Error::io(&path, e))?;
        let input = ffmpeg::format::input(&path).map_err(|e| {
            Error::video(
                &path,
                None,
                format!("cannot open as a video container: {e}"),
            )
        })?;
        let stream = input
            .streams()
            .best(Type::Video)
            .ok_or_else(|| Error::video(&path, None, "the file has no video stream"))?;
        let stream_index = stream.index();
        let time_base = rational(stream.time_base()).unwrap_or(0.0);
        let frame_rate = rational(stream.avg_frame_rate()).or_else(|| rational(stream.rate()));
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
        })
    }

    pub fn info(&self) -> &VideoInfo {
        &self.info
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The next frame, or `None` after the last one.
    pub fn next_frame(&mut self) -> Result<Option<VideoFrame>> {
        let mut decoded = ffmpeg::frame::Video::empty();
        if !self.decode(&mut decoded)? {
            return Ok(None);
        }
        self.convert(&decoded).map(Some)
    }

    /// Decodes the next frame without converting it to RGB (for frames the
    /// caller drops); false after the last one.
    pub fn skip_frame(&mut self) -> Result<bool> {
        let mut decoded = ffmpeg::frame::Video::empty();
        if !self.decode(&mut decoded)? {
            return Ok(false);
        }
        self.next_index += 1;
        Ok(true)
    }

    /// 0-based index of the frame the next call returns or skips.
    pub fn position(&self) -> usize {
        self.next_index
    }

    /// Reads packets until the decoder gives a frame; false at the end.
    fn decode(&mut self, decoded: &mut ffmpeg::frame::Video) -> Result<bool> {
        if self.finished {
            return Ok(false);
        }
        loop {
            match self.decoder.receive_frame(decoded) {
                Ok(()) => return Ok(true),
                Err(ffmpeg::Error::Eof) => {
                    self.finished = true;
                    return Ok(false);
                }
                Err(ffmpeg::Error::Other { errno }) if errno == ffmpeg::util::error::EAGAIN => {}
                Err(e) => return Err(self.error(format!("decoding: {e}"))),
            }
            if self.eof_sent {
                // The decoder asked for more input after being drained.
                self.finished = true;
                return Ok(false);
            }
            self.feed()?;
        }
    }

    /// Send the next packet of our stream to the decoder, or end of stream.
    fn feed(&mut self) -> Result<()> {
        let mut packet = ffmpeg::Packet::empty();
        loop {
            match packet.read(&mut self.input) {
                Ok(()) => {
                    if packet.stream() != self.stream_index {
                        continue;
                    }
                    return self.decoder.send_packet(&packet).map_err(|e| {
                        self.error(format!(
                            "corrupt packet at byte {} (pts {:?}): {e}",
                            packet.position(),
                            packet.pts()
                        ))
                    });
                }
                Err(ffmpeg::Error::Eof) => {
                    self.eof_sent = true;
                    return self
                        .decoder
                        .send_eof()
                        .map_err(|e| self.error(format!("flushing the decoder: {e}")));
                }
                Err(e) => return Err(self.error(format!("reading the container: {e}"))),
            }
        }
    }

    fn error(&self, msg: String) -> Error {
        Error::video(&self.path, Some(self.next_index), msg)
    }

    fn convert(&mut self, decoded: &ffmpeg::frame::Video) -> Result<VideoFrame> {
        let (fmt, w, h) = (decoded.format(), decoded.width(), decoded.height());
        if w == 0 || h == 0 {
            return Err(self.error("the decoder returned an empty frame".into()));
        }
        // Rebuild the converter when the stream changes size or format mid-way.
        let stale =
            !matches!(&self.scaler, Some((_, f, sw, sh)) if *f == fmt && *sw == w && *sh == h);
        if stale {
            let ctx = scaling::Context::get(fmt, w, h, Pixel::RGB24, w, h, scaling::Flags::BICUBIC)
                .map_err(|e| self.error(format!("no RGB conversion from {fmt:?}: {e}")))?;
            self.scaler = Some((ctx, fmt, w, h));
        }
        let mut rgb = ffmpeg::frame::Video::empty();
        let (scaler, ..) = self.scaler.as_mut().expect("set above");
        scaler.run(decoded, &mut rgb).map_err(|e| {
            Error::video(
                &self.path,
                Some(self.next_index),
                format!("converting to RGB: {e}"),
            )
        })?;
        // Rows are padded to the stride; copy them out tightly.
        let stride = rgb.stride(0);
        let row = w as usize * 3;
        let data = rgb.data(0);
        let mut pixels = Vec::with_capacity(row * h as usize);
        for y in 0..h as usize {
            pixels.extend_from_slice(&data[y * stride..y * stride + row]);
        }
        let image = RgbImage::from_raw(w, h, pixels).expect("buffer sized to w*h*3");
        let timestamp = decoded
            .timestamp()
            .filter(|_| self.time_base > 0.0)
            .map(|t| t as f64 * self.time_base);
        let index = self.next_index;
        self.next_index += 1;
        Ok(VideoFrame {
            index,
            timestamp,
            image,
        })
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
