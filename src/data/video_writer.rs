//! Encoding RGB frames to a video file through FFmpeg (ffmpeg-next): H.264
//! through libx264 when the FFmpeg build has it (Debian's does), else
//! FFmpeg's own MPEG-4 Part 2 encoder (or any encoder by name); yuv420p,
//! which needs even frame sizes, so an odd width or height gets its last
//! column or row repeated.
//! The container follows the file name's extension (`.mp4`, `.mkv`, `.avi`).
//! The file is written under a temporary name and renamed at `finish`, so a
//! failed or interrupted run leaves no half-written video behind.

use std::path::{Path, PathBuf};

use ffmpeg::format::Pixel;
use ffmpeg::software::scaling;
use ffmpeg::{codec, encoder, format, Dictionary, Packet, Rational};
use ffmpeg_next as ffmpeg;
use image::RgbImage;

use super::atomic::{resolve, Target, Temporary};
use crate::error::{Error, Result};

struct Encoding {
    output: format::context::Output,
    encoder: encoder::Video,
    scaler: scaling::Context,
    /// Encoder time base: one tick per frame.
    time_base: Rational,
    stream_time_base: Rational,
}

pub struct VideoWriter {
    path: PathBuf,
    /// Where `finish` renames the temporary: `path`'s final target.
    target: PathBuf,
    /// Removed when dropped unfinished, or on a signal.
    tmp: Option<Temporary>,
    /// `None` once finished.
    inner: Option<Encoding>,
    /// Size of the frames passed in, and as encoded (padded to even for yuv420p).
    width: u32,
    height: u32,
    padded: (u32, u32),
    frames: usize,
    codec: String,
}

/// `dir/.name.partial-PID.ext`: same folder (so the rename is atomic) and
/// same extension (FFmpeg picks the container from it).
fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_stem().and_then(|s| s.to_str()).unwrap_or("video");
    let ext = path.extension().and_then(|s| s.to_str()).unwrap_or("mp4");
    path.with_file_name(format!(".{name}.partial-{}.{ext}", std::process::id()))
}

fn even(v: u32) -> u32 {
    v + (v & 1)
}

impl VideoWriter {
    /// A writer of `width` x `height` RGB frames at `fps` frames per second,
    /// in H.264 (libx264) or, without it, MPEG-4 Part 2.
    pub fn create(path: impl AsRef<Path>, width: u32, height: u32, fps: u32) -> Result<Self> {
        let encoder = if encoder::find_by_name("libx264").is_some() {
            "libx264"
        } else {
            "mpeg4"
        };
        Self::create_with(path, width, height, fps, encoder)
    }

    /// With the FFmpeg encoder of that name (`libx264`, `mpeg4`, `png`,
    /// `ffv1`, ...): yuv420p when it takes it, else RGB24 as it is.
    pub fn create_with(
        path: impl AsRef<Path>,
        width: u32,
        height: u32,
        fps: u32,
        encoder_name: &str,
    ) -> Result<Self> {
        super::ffmpeg_log::init();
        let path = path.as_ref().to_path_buf();
        let err = |msg: String| Error::video(&path, None, msg);
        if width == 0 || height == 0 || fps == 0 {
            return Err(err(format!("cannot encode {width}x{height} at {fps} fps")));
        }
        let codec = encoder::find_by_name(encoder_name)
            .ok_or_else(|| err(format!("this FFmpeg build has no encoder `{encoder_name}`")))?;
        let takes = |p: Pixel| {
            codec
                .video()
                .ok()
                .and_then(|v| v.formats())
                .is_some_and(|mut f| f.any(|x| x == p))
        };
        let pixel = if takes(Pixel::YUV420P) {
            Pixel::YUV420P
        } else if takes(Pixel::RGB24) {
            Pixel::RGB24
        } else {
            return Err(err(format!(
                "the encoder `{encoder_name}` takes neither yuv420p nor rgb24"
            )));
        };
        // Through a symlink to its target; a FIFO or device cannot take a
        // container that is finished by seeking back.
        let target = match resolve(&path)? {
            Target::Regular(p) => p,
            Target::Special(_) => {
                return Err(err(
                    "not a regular file: a video is written under a temporary name and renamed"
                        .into(),
                ))
            }
        };
        let (tmp, mut output) = Temporary::create(temp_path(&target), false, |p| {
            format::output(p).map_err(std::io::Error::other)
        })
        .map_err(|e| err(format!("cannot create a video container here: {e}")))?;
        let global_header = output
            .format()
            .flags()
            .contains(format::Flags::GLOBAL_HEADER);
        // yuv420p halves the chroma planes: it needs even sizes.
        let (w, h) = if pixel == Pixel::YUV420P {
            (even(width), even(height))
        } else {
            (width, height)
        };
        let time_base = Rational::new(1, fps as i32);
        let mut enc = codec::context::Context::new_with_codec(codec)
            .encoder()
            .video()
            .map_err(|e| err(format!("{encoder_name} encoder: {e}")))?;
        enc.set_width(w);
        enc.set_height(h);
        enc.set_format(pixel);
        enc.set_time_base(time_base);
        enc.set_frame_rate(Some(Rational::new(fps as i32, 1)));
        enc.set_gop(fps);
        if global_header {
            enc.set_flags(codec::Flags::GLOBAL_HEADER);
        }
        let mut opts = Dictionary::new();
        if encoder_name == "libx264" {
            opts.set("preset", "veryfast");
            opts.set("crf", "20");
        } else if encoder_name == "mpeg4" {
            // About 0.3 bits per pixel: drawn lines stay sharp.
            enc.set_bit_rate((w as usize * h as usize * fps as usize) * 3 / 10);
        }
        let encoder = enc.open_with(opts).map_err(|e| {
            err(format!(
                "opening the {encoder_name} encoder at {w}x{h}: {e}"
            ))
        })?;
        let mut stream = output
            .add_stream(codec)
            .map_err(|e| err(format!("adding the video stream: {e}")))?;
        stream.set_parameters(&encoder);
        stream.set_time_base(time_base);
        output
            .write_header()
            .map_err(|e| err(format!("writing the container header: {e}")))?;
        let stream_time_base = output.stream(0).expect("added above").time_base();
        let scaler =
            scaling::Context::get(Pixel::RGB24, w, h, pixel, w, h, scaling::Flags::BICUBIC)
                .map_err(|e| err(format!("no RGB to {pixel:?} conversion: {e}")))?;
        Ok(VideoWriter {
            path,
            target,
            tmp: Some(tmp),
            inner: Some(Encoding {
                output,
                encoder,
                scaler,
                time_base,
                stream_time_base,
            }),
            width,
            height,
            padded: (w, h),
            frames: 0,
            codec: encoder_name.to_string(),
        })
    }

    /// The FFmpeg encoder's name (`libx264`, `mpeg4`, ...).
    pub fn encoder(&self) -> &str {
        &self.codec
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Append one frame; every frame must have the size given to `create`.
    pub fn write(&mut self, img: &RgbImage) -> Result<()> {
        let index = self.frames;
        let err = |msg: String| Error::video(&self.path, Some(index), msg);
        if img.dimensions() != (self.width, self.height) {
            return Err(err(format!(
                "frame is {}x{}, the video {}x{}",
                img.width(),
                img.height(),
                self.width,
                self.height
            )));
        }
        let e = self.inner.as_mut().expect("not finished");
        let (w, h) = self.padded;
        let mut rgb = ffmpeg::frame::Video::new(Pixel::RGB24, w, h);
        let stride = rgb.stride(0);
        let data = rgb.data_mut(0);
        let src = img.as_raw();
        let row = self.width as usize * 3;
        for y in 0..h as usize {
            let sy = y.min(self.height as usize - 1);
            let dst = &mut data[y * stride..y * stride + w as usize * 3];
            dst[..row].copy_from_slice(&src[sy * row..(sy + 1) * row]);
            if w != self.width {
                // Repeat the last pixel into the padding column.
                dst.copy_within(row - 3..row, row);
            }
        }
        let mut yuv = ffmpeg::frame::Video::empty();
        e.scaler
            .run(&rgb, &mut yuv)
            .map_err(|x| err(format!("converting to yuv420p: {x}")))?;
        yuv.set_pts(Some(index as i64));
        e.encoder
            .send_frame(&yuv)
            .map_err(|x| err(format!("encoding: {x}")))?;
        drain(e).map_err(|x| err(format!("writing: {x}")))?;
        self.frames += 1;
        Ok(())
    }

    /// Flush the encoder, write the container's trailer and move the file
    /// to its name. Returns the number of frames written.
    pub fn finish(mut self) -> Result<usize> {
        let mut e = self.inner.take().expect("finished once");
        let err = |msg: String| Error::video(&self.path, None, msg);
        e.encoder
            .send_eof()
            .map_err(|x| err(format!("flushing the encoder: {x}")))?;
        drain(&mut e).map_err(|x| err(format!("writing: {x}")))?;
        e.output
            .write_trailer()
            .map_err(|x| err(format!("writing the container trailer: {x}")))?;
        // Closes the file before the rename.
        drop(e);
        let tmp = self.tmp.take().expect("finished once");
        tmp.persist(&self.target)
            .map_err(|x| Error::io(&self.path, x))?;
        Ok(self.frames)
    }
}

/// Write every packet the encoder has ready.
fn drain(e: &mut Encoding) -> std::result::Result<(), ffmpeg::Error> {
    let mut packet = Packet::empty();
    loop {
        match e.encoder.receive_packet(&mut packet) {
            Ok(()) => {
                packet.set_stream(0);
                // One frame long: without it the container's duration misses
                // the last frame and readers see a slightly higher average rate.
                packet.set_duration(1);
                packet.rescale_ts(e.time_base, e.stream_time_base);
                packet.write_interleaved(&mut e.output)?;
            }
            Err(ffmpeg::Error::Eof) => return Ok(()),
            Err(ffmpeg::Error::Other { errno }) if errno == ffmpeg::util::error::EAGAIN => {
                return Ok(())
            }
            Err(x) => return Err(x),
        }
    }
}

impl Drop for VideoWriter {
    fn drop(&mut self) {
        if let Some(e) = self.inner.take() {
            // Not finished: close, then the partial file goes with `tmp`.
            drop(e);
            self.tmp = None;
        }
    }
}
