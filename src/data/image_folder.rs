//! A folder of numbered images as a video: `000001.png`, `frame_0002.jpg`,
//! ... (PNG or JPEG). The number is the last run of digits in the file
//! name; frame indices count from the smallest number, so `000001.png` is
//! frame 0, as `ffmpeg -i V %06d.png` numbers them. A number missing from
//! the sequence, or an image that cannot be read, is a corrupt frame (the
//! caller skips it or stops); a later image of another size is an error.
//! The frame rate is not in the files and comes from the caller.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::video::{Decoded, VideoFrame, VideoInfo};
use crate::error::{Error, Result};

pub struct ImageFolder {
    dir: PathBuf,
    /// File of each number.
    files: BTreeMap<u64, PathBuf>,
    first: u64,
    last: u64,
    next: u64,
    info: VideoInfo,
}

/// The last run of ASCII digits in a file stem.
fn number(stem: &str) -> Option<u64> {
    let end = stem.rfind(|c: char| c.is_ascii_digit())? + 1;
    let start = stem[..end]
        .rfind(|c: char| !c.is_ascii_digit())
        .map_or(0, |i| i + 1);
    stem[start..end].parse().ok()
}

fn is_image(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| ["png", "jpg", "jpeg"].contains(&e.to_ascii_lowercase().as_str()))
}

impl ImageFolder {
    pub fn open(dir: impl AsRef<Path>, fps: f64) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        if !(fps.is_finite() && fps > 0.0) {
            return Err(Error::file(
                &dir,
                format!("a folder of images needs a positive frame rate, got {fps}"),
            ));
        }
        let mut files = BTreeMap::new();
        for entry in std::fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))? {
            let path = entry.map_err(|e| Error::io(&dir, e))?.path();
            if !path.is_file() || !is_image(&path) {
                continue;
            }
            let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            let n = number(stem).ok_or_else(|| {
                Error::file(
                    &path,
                    "an image in a frame folder needs a frame number in its name",
                )
            })?;
            if let Some(other) = files.insert(n, path.clone()) {
                return Err(Error::file(
                    &path,
                    format!("frame number {n} is also {}", other.display()),
                ));
            }
        }
        let (Some((&first, first_path)), Some((&last, _))) =
            (files.first_key_value(), files.last_key_value())
        else {
            return Err(Error::video(
                &dir,
                None,
                "no PNG or JPEG images in the folder",
            ));
        };
        let (width, height) = image::image_dimensions(first_path)
            .map_err(|e| Error::file(first_path, format!("cannot read as an image: {e}")))?;
        let info = VideoInfo {
            width,
            height,
            frame_rate: Some(fps),
            frames: Some(last - first + 1),
            codec: "images".into(),
        };
        Ok(ImageFolder {
            dir,
            files,
            first,
            last,
            next: first,
            info,
        })
    }

    pub fn info(&self) -> &VideoInfo {
        &self.info
    }

    pub fn path(&self) -> &Path {
        &self.dir
    }

    /// The next frame, a corrupt (missing or unreadable) one, or `None`.
    pub fn next_decoded(&mut self) -> Result<Option<Decoded>> {
        if self.next > self.last {
            return Ok(None);
        }
        let n = self.next;
        self.next += 1;
        let index = (n - self.first) as usize;
        let corrupt = |msg: String| {
            Ok(Some(Decoded::Corrupt {
                index,
                error: Error::video(&self.dir, Some(index), msg),
            }))
        };
        let Some(path) = self.files.get(&n) else {
            return corrupt(format!("no image numbered {n}"));
        };
        let image = match image::open(path) {
            Ok(img) => img.to_rgb8(),
            Err(e) => return corrupt(format!("{}: cannot read: {e}", path.display())),
        };
        if image.dimensions() != (self.info.width, self.info.height) {
            return Err(Error::video(
                &self.dir,
                Some(index),
                format!(
                    "{} is {}x{}, the first image {}x{}",
                    path.display(),
                    image.width(),
                    image.height(),
                    self.info.width,
                    self.info.height
                ),
            ));
        }
        Ok(Some(Decoded::Frame(VideoFrame {
            index,
            timestamp: Some(index as f64 / self.info.frame_rate.expect("set")),
            image,
        })))
    }
}

/// An image as RGB 0..255.
pub fn read_rgb(path: &Path) -> Result<image::RgbImage> {
    let img = image::ImageReader::open(path)
        .map_err(|e| Error::io(path, e))?
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?
        .decode()
        .map_err(|e| Error::file(path, format!("cannot read the image: {e}")))?;
    Ok(img.to_rgb8())
}

#[cfg(test)]
mod tests {
    use super::number;

    #[test]
    fn frame_numbers_are_the_last_digits() {
        assert_eq!(number("000012"), Some(12));
        assert_eq!(number("frame_0007"), Some(7));
        assert_eq!(number("cam2_frame31_left"), Some(31));
        assert_eq!(number("frame"), None);
    }
}
