//! Detections read from a MOTChallenge `det.txt` (`data::mot`), replayed frame
//! by frame: the n-th frame the caller passes (detected or skipped) gets the
//! records of frame n (1-based). Any external detector can feed the tracker
//! this way. Track ids in the file, if any, are ignored.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::{Detection, Detector};
use crate::data::mot::{read_mot, MotRecord};
use crate::error::Result;

pub struct FileDetector {
    path: PathBuf,
    /// Detections by 1-based frame; a frame's entry is taken when it is reached.
    frames: BTreeMap<u32, Vec<Detection>>,
    last_frame: Option<u32>,
    /// 1-based frame the next call is for.
    next: u64,
}

impl FileDetector {
    /// Reads `path`; a malformed line is an error naming the file and line.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        Ok(Self::from_records(&read_mot(path)?, path))
    }

    /// Replays `records`; `path` is only their name.
    pub fn from_records(records: &[MotRecord], path: impl Into<PathBuf>) -> Self {
        let mut frames: BTreeMap<u32, Vec<Detection>> = BTreeMap::new();
        for r in records {
            frames.entry(r.frame).or_default().push(Detection {
                x: r.x,
                y: r.y,
                w: r.w,
                h: r.h,
                score: r.conf,
            });
        }
        FileDetector {
            path: path.into(),
            last_frame: frames.keys().next_back().copied(),
            frames,
            next: 1,
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The last (1-based) frame with a detection, if any.
    pub fn last_frame(&self) -> Option<u32> {
        self.last_frame
    }
}

impl Detector for FileDetector {
    fn detect(&mut self, _frame: &image::RgbImage) -> Result<Vec<Detection>> {
        let dets = u32::try_from(self.next)
            .ok()
            .and_then(|f| self.frames.remove(&f))
            .unwrap_or_default();
        self.next += 1;
        Ok(dets)
    }

    fn skip_frame(&mut self) {
        if let Ok(f) = u32::try_from(self.next) {
            self.frames.remove(&f);
        }
        self.next += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::mot::parse_mot_str;

    #[test]
    fn replays_frames_in_order_with_skips() {
        let text = "1,-1,10,20,30,60,0.9,-1,-1,-1\n3,-1,1,2,3,4,0.5,-1,-1,-1\n3,7,5,6,7,8,1\n";
        let recs = parse_mot_str(text, Path::new("det.txt")).unwrap();
        let mut d = FileDetector::from_records(&recs, "det.txt");
        assert_eq!(d.last_frame(), Some(3));
        let img = image::RgbImage::new(4, 4);
        let f1 = d.detect(&img).unwrap();
        assert_eq!(
            f1,
            [Detection {
                x: 10.0,
                y: 20.0,
                w: 30.0,
                h: 60.0,
                score: 0.9
            }]
        );
        d.skip_frame();
        let f3 = d.detect(&img).unwrap();
        assert_eq!(f3.len(), 2);
        assert_eq!((f3[1].x, f3[1].score), (5.0, 1.0));
        assert!(d.detect(&img).unwrap().is_empty());
    }

    #[test]
    fn skipped_frames_are_not_detected_later() {
        let recs = parse_mot_str("2,-1,1,1,5,9,1\n", Path::new("d")).unwrap();
        let mut d = FileDetector::from_records(&recs, "d");
        let img = image::RgbImage::new(1, 1);
        assert!(d.detect(&img).unwrap().is_empty());
        d.skip_frame();
        assert!(d.detect(&img).unwrap().is_empty());
    }
}
