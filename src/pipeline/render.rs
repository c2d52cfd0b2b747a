//! Drawing forecasts on frames: the box, the past track, and the DTP, CV,
//! CA and FPL forecasts in distinct colours, with a legend; and the render thread
//! that writes the drawn frames as PNGs or a video.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::thread::JoinHandle;

use glam::Vec2;
use image::{Rgb, RgbImage};

use crate::data::atomic::PngFolder;
use crate::data::timebase::{WORK_H, WORK_W};
use crate::data::video_writer::VideoWriter;
use crate::error::{Error, Result};
use crate::trajectory::Forecast;

pub const BOX: Rgb<u8> = Rgb([255, 255, 255]);
pub const PAST: Rgb<u8> = Rgb([255, 220, 0]);
pub const DTP: Rgb<u8> = Rgb([230, 40, 40]);
pub const CV: Rgb<u8> = Rgb([40, 200, 60]);
pub const CA: Rgb<u8> = Rgb([40, 120, 255]);
pub const FPL: Rgb<u8> = Rgb([220, 60, 220]);

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// A line `thick` pixels wide, clipped to the image.
pub fn line(img: &mut RgbImage, a: Vec2, b: Vec2, c: Rgb<u8>, thick: i64) {
    let n = (b - a).abs().max_element().ceil().max(1.0) as i64;
    for i in 0..=n {
        let p = a + (b - a) * (i as f32 / n as f32);
        for dy in -(thick / 2)..=(thick / 2) {
            for dx in -(thick / 2)..=(thick / 2) {
                put(img, p.x.round() as i64 + dx, p.y.round() as i64 + dy, c);
            }
        }
    }
}

fn polyline(img: &mut RgbImage, pts: &[Vec2], c: Rgb<u8>, thick: i64) {
    for w in pts.windows(2) {
        line(img, w[0], w[1], c, thick);
    }
    if let Some(&last) = pts.last() {
        for d in [Vec2::new(-3.0, -3.0), Vec2::new(3.0, 3.0)] {
            line(img, last + d, last - d, c, thick);
        }
    }
}

/// 3x5 glyphs for the legends' letters and the loss plot's numbers.
fn glyph(ch: char) -> [u8; 5] {
    match ch {
        '0' => [0b111, 0b101, 0b101, 0b101, 0b111],
        '1' => [0b010, 0b110, 0b010, 0b010, 0b111],
        '2' => [0b110, 0b001, 0b010, 0b100, 0b111],
        '3' => [0b110, 0b001, 0b010, 0b001, 0b110],
        '4' => [0b101, 0b101, 0b111, 0b001, 0b001],
        '5' => [0b111, 0b100, 0b110, 0b001, 0b110],
        '6' => [0b011, 0b100, 0b111, 0b101, 0b111],
        '7' => [0b111, 0b001, 0b010, 0b010, 0b010],
        '8' => [0b111, 0b101, 0b111, 0b101, 0b111],
        '9' => [0b111, 0b101, 0b111, 0b001, 0b110],
        '.' => [0b000, 0b000, 0b000, 0b000, 0b010],
        'E' => [0b111, 0b100, 0b110, 0b100, 0b111],
        'H' => [0b101, 0b101, 0b111, 0b101, 0b101],
        'I' => [0b111, 0b010, 0b010, 0b010, 0b111],
        'L' => [0b100, 0b100, 0b100, 0b100, 0b111],
        'F' => [0b111, 0b100, 0b110, 0b100, 0b100],
        'M' => [0b101, 0b111, 0b111, 0b101, 0b101],
        'N' => [0b101, 0b111, 0b111, 0b111, 0b101],
        'O' => [0b010, 0b101, 0b101, 0b101, 0b010],
        'R' => [0b110, 0b101, 0b110, 0b101, 0b101],
        'D' => [0b110, 0b101, 0b101, 0b101, 0b110],
        'T' => [0b111, 0b010, 0b010, 0b010, 0b010],
        'P' => [0b110, 0b101, 0b110, 0b100, 0b100],
        'C' => [0b011, 0b100, 0b100, 0b100, 0b011],
        'V' => [0b101, 0b101, 0b101, 0b101, 0b010],
        'A' => [0b010, 0b101, 0b111, 0b101, 0b101],
        'S' => [0b011, 0b100, 0b010, 0b001, 0b110],
        _ => [0; 5],
    }
}

/// `s` in 3x5 glyphs, `scale` pixels a dot, its top left at (x, y).
pub(crate) fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, c: Rgb<u8>, scale: i64) {
    for (i, ch) in s.chars().enumerate() {
        let g = glyph(ch);
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits & (0b100 >> col) != 0 {
                    for sy in 0..scale {
                        for sx in 0..scale {
                            put(
                                img,
                                x + (i as i64 * 4 + col) * scale + sx,
                                y + row as i64 * scale + sy,
                                c,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Draw every forecast of one step on its frame (coordinates in the
/// frame's own pixels: pass `scale` = frame size / 1280x720).
pub fn draw(img: &mut RgbImage, forecasts: &[Forecast], scale: Vec2) {
    let s = |p: Vec2| p * scale;
    let thick = if img.width() >= 960 { 3 } else { 1 };
    for f in forecasts {
        let b = f.bbox;
        let corners = [
            Vec2::new(b.x1, b.y1),
            Vec2::new(b.x2, b.y1),
            Vec2::new(b.x2, b.y2),
            Vec2::new(b.x1, b.y2),
            Vec2::new(b.x1, b.y1),
        ];
        for w in corners.windows(2) {
            line(img, s(w[0]), s(w[1]), BOX, 1);
        }
        let past: Vec<Vec2> = f.past.iter().map(|&p| s(p)).collect();
        polyline(img, &past, PAST, thick);
        let now = s(*f.past.last().expect("10 past points"));
        for (pts, c) in [
            (Some(f.ca), CA),
            (Some(f.cv), CV),
            (f.fpl, FPL),
            (f.dtp, DTP),
        ] {
            if let Some(pts) = pts {
                let mut v = vec![now];
                v.extend(pts.iter().map(|&p| s(p)));
                polyline(img, &v, c, thick);
            }
        }
    }
    // Legend, top left.
    let k = if img.width() >= 960 { 4 } else { 2 };
    let mut entries = vec![("PAST", PAST), ("DTP", DTP), ("CV", CV), ("CA", CA)];
    // FPL only where it runs: renders without it keep their legend.
    if forecasts.iter().any(|f| f.fpl.is_some()) {
        entries.push(("FPL", FPL));
    }
    for (i, (name, c)) in entries.iter().enumerate() {
        let y = 6 + i as i64 * 8 * k;
        for dy in 0..5 * k {
            for dx in 0..6 * k {
                put(img, 6 + dx, y + dy, *c);
            }
        }
        text(img, 6 + 8 * k, y, name, *c, k);
    }
}

/// Where `--render` goes: a video file (by its extension) or a folder of PNGs.
#[derive(Clone, Debug, PartialEq)]
pub enum RenderTarget {
    /// `step_NNNNN.png` per step.
    Pngs(PathBuf),
    /// One frame per step at 15 fps (H.264, or MPEG-4 without libx264).
    Video(PathBuf),
}

/// Extensions `--render` takes as a video file rather than a folder.
pub const VIDEO_EXTENSIONS: [&str; 4] = ["mp4", "mkv", "avi", "mov"];

impl RenderTarget {
    pub fn from_path(path: &Path) -> Self {
        let video = path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| VIDEO_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()));
        if video {
            RenderTarget::Video(path.to_path_buf())
        } else {
            RenderTarget::Pngs(path.to_path_buf())
        }
    }
}

/// One step to draw: its source frame (`None`: the frame before it again,
/// for a repeated or lost frame) and its forecasts.
type RenderJob = (u64, Option<RgbImage>, Vec<Forecast>);

/// Drawing and writing on a thread of its own, behind a bounded channel,
/// so PNG and H.264 encoding overlap the next steps.
pub struct RenderSink {
    tx: Option<SyncSender<RenderJob>>,
    handle: Option<JoinHandle<Result<usize>>>,
}

impl RenderSink {
    /// `size` is the source frame size: a step before any decoded frame is
    /// drawn on black of that size.
    pub fn spawn(target: RenderTarget, size: (u32, u32)) -> Result<Self> {
        if let RenderTarget::Pngs(dir) = &target {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let (tx, rx) = sync_channel::<RenderJob>(4);
        let handle = std::thread::Builder::new()
            .name("dtp-render".into())
            .spawn(move || render_thread(target, size, rx))
            .map_err(|e| Error::Invalid(format!("cannot start the render thread: {e}")))?;
        Ok(RenderSink {
            tx: Some(tx),
            handle: Some(handle),
        })
    }

    pub fn send(
        &mut self,
        step: u64,
        frame: Option<RgbImage>,
        forecasts: &[Forecast],
    ) -> Result<()> {
        let tx = self.tx.as_ref().expect("not finished");
        if tx.send((step, frame, forecasts.to_vec())).is_err() {
            // The thread stopped on an error: that error.
            self.join()?;
            return Err(Error::Invalid("the render thread stopped".into()));
        }
        Ok(())
    }

    /// Wait for every frame to be written; returns how many were.
    pub fn finish(mut self) -> Result<usize> {
        self.join()
    }

    fn join(&mut self) -> Result<usize> {
        self.tx = None;
        match self.handle.take().map(|h| h.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(Error::Invalid("the render thread panicked".into())),
            None => Err(Error::Invalid("the render thread has stopped".into())),
        }
    }
}

fn render_thread(target: RenderTarget, size: (u32, u32), rx: Receiver<RenderJob>) -> Result<usize> {
    enum Out {
        /// The PNGs replace the folder's earlier steps at the end.
        Pngs(PngFolder),
        Video(VideoWriter),
    }
    let mut out = match target {
        RenderTarget::Video(path) => Out::Video(VideoWriter::create(path, size.0, size.1, 15)?),
        RenderTarget::Pngs(dir) => Out::Pngs(PngFolder::create(&dir, is_step_png)?),
    };
    let mut last = RgbImage::new(size.0, size.1);
    let mut written = 0;
    for (step, frame, forecasts) in rx {
        if let Some(f) = frame {
            last = f;
        }
        let mut img = last.clone();
        let scale = Vec2::new(
            img.width() as f32 / WORK_W as f32,
            img.height() as f32 / WORK_H as f32,
        );
        draw(&mut img, &forecasts, scale);
        match &mut out {
            Out::Video(w) => w.write(&img)?,
            Out::Pngs(folder) => folder.save(&format!("step_{step:05}.png"), &img)?,
        }
        written += 1;
    }
    match out {
        Out::Video(w) => {
            w.finish()?;
        }
        Out::Pngs(folder) => folder.commit()?,
    }
    Ok(written)
}

/// `step_NNNNN.png`: the files a PNG render writes.
pub fn is_step_png(name: &str) -> bool {
    name.strip_prefix("step_")
        .and_then(|n| n.strip_suffix(".png"))
        .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
}
