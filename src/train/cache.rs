//! The crop cache: each pedestrian-step's crop computed once and kept on
//! disk, so an epoch reads crops instead of computing flow. A flow crop
//! (SPEC.md "Flow input") is `[2, size, size]`, already clipped and scaled
//! to 0..1; an RGB crop (the RGB input variant) `[3, size, size]`,
//! ImageNet-normalised (`ops::image::crop::crop_rgb`).
//!
//! One file per crop, `DIR/<video>/<track>/<step>-<size>.crop` for flow and
//! `.rgb` for RGB (names percent-encoded where they hold characters unsafe
//! in a file name):
//!
//! ```text
//! b"DTPCROP2"          magic
//! u32 size             crop side
//! f32 x1, y1, x2, y2   the box the crop was taken from (1280x720 pixels)
//! u32 n, n bytes       the flow method (`farneback`, `flownet2css:W`) or `rgb`
//! C*size*size f32      the planes (u then v; or R, G, B), row-major
//! u64                  FNV-1a of the planes' bytes
//! ```
//!
//! All little-endian; f32 keeps the crops exactly as computed. A file whose
//! box or flow method differs from what is asked (or of the older
//! `DTPCROP1` format, without a checksum) counts as missing and is
//! rewritten. A file whose checksum fails, or whose values leave the range
//! its input has (flow 0..1; RGB the ImageNet-normalised 0..1), is corrupt:
//! filling the cache recomputes it with a warning naming it, and a read
//! during training is an error naming it. Files are written atomically
//! (temporary file, fsync, rename); a failed write (a full disk) removes its
//! temporary file and is an error naming the crop's file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::RgbImage;

use super::data::TrainSample;
use super::flow_source::FlowSource;
use crate::data::atomic::write_atomic;
use crate::data::timebase::{WORK_H, WORK_W};
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::flow::FlowBackend;
use crate::models::dtp::{IMAGENET_MEAN, IMAGENET_STD};
use crate::models::DtpInput;
use crate::ops::image::crop::{crop_region, crop_rgb};
use crate::pipeline::source::{Decoder, Event, Picture, SourceOptions};
use crate::tensor::Tensor;
use crate::trajectory::BBox;

const MAGIC: &[u8; 8] = b"DTPCROP2";
/// Slack on the documented ranges for f32 rounding in the crop's scaling.
const RANGE_SLACK: f32 = 1e-4;

/// Bytes of one cached crop of `channels` planes of side `size` taken with
/// `method` (the flow method, or `rgb`).
pub fn crop_file_bytes(size: usize, method: &str, channels: usize) -> usize {
    MAGIC.len() + 4 + 16 + 4 + method.len() + channels * size * size * 4 + 8
}

/// FNV-1a (64 bit) of `bytes`: catches a flipped or overwritten value.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// What the cache holds for a key.
#[derive(Debug, PartialEq)]
pub enum Stored {
    /// Nothing, or a crop of another box, flow method or format: computed
    /// again.
    Missing,
    /// A file of the right key whose checksum or values are wrong.
    Corrupt(String),
    Valid(Tensor),
}

/// What identifies a crop.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CropKey<'a> {
    pub video: &'a str,
    pub track: &'a str,
    pub step: u64,
    pub size: usize,
    pub bbox: BBox,
}

/// A name as one safe path component: ASCII letters, digits, `-` and `_`
/// stay, everything else (`.` included, so no `..`) becomes `%XX`.
fn component(name: &str) -> String {
    let mut out = String::new();
    for b in name.bytes() {
        if b.is_ascii_alphanumeric() || b == b'-' || b == b'_' {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    if out.is_empty() {
        out.push('%');
    }
    out
}

pub struct CropCache {
    dir: PathBuf,
    /// The flow method, or `rgb`.
    method: String,
    /// 2 (u, v) or 3 (R, G, B).
    channels: usize,
}

impl CropCache {
    /// The cache in `dir` (created) for the crops `input` needs: flow crops
    /// of method `flow`, or RGB crops.
    pub fn open(dir: &Path, input: DtpInput, flow: &FlowBackend) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let (method, channels) = match input {
            DtpInput::Flow(_) => (flow.to_string(), 2),
            DtpInput::Rgb => ("rgb".to_string(), 3),
        };
        Ok(CropCache {
            dir: dir.to_path_buf(),
            method,
            channels,
        })
    }

    pub fn path(&self, key: &CropKey) -> PathBuf {
        let ext = if self.channels == 3 { "rgb" } else { "crop" };
        self.dir
            .join(component(key.video))
            .join(component(key.track))
            .join(format!("{}-{}.{ext}", key.step, key.size))
    }

    fn file_bytes(&self, size: usize) -> usize {
        crop_file_bytes(size, &self.method, self.channels)
    }

    fn encode(&self, key: &CropKey, crop: &Tensor) -> Vec<u8> {
        let mut bytes = Vec::with_capacity(self.file_bytes(key.size));
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&(key.size as u32).to_le_bytes());
        for v in [key.bbox.x1, key.bbox.y1, key.bbox.x2, key.bbox.y2] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes.extend_from_slice(&(self.method.len() as u32).to_le_bytes());
        bytes.extend_from_slice(self.method.as_bytes());
        let start = bytes.len();
        for v in crop.data() {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let sum = fnv1a(&bytes[start..]);
        bytes.extend_from_slice(&sum.to_le_bytes());
        bytes
    }

    /// The header a crop for `key` starts with.
    fn header(&self, key: &CropKey) -> Vec<u8> {
        let mut h = self.encode(key, &Tensor::zeros(&[0]));
        h.truncate(h.len() - 8);
        h
    }

    /// The range a value of channel `c` lies in: flow 0..1; RGB (0..1 - mean) / std.
    fn range(&self, c: usize) -> (f32, f32) {
        if self.channels == 3 {
            let (m, s) = (IMAGENET_MEAN[c], IMAGENET_STD[c]);
            (-m / s - RANGE_SLACK, (1.0 - m) / s + RANGE_SLACK)
        } else {
            (-RANGE_SLACK, 1.0 + RANGE_SLACK)
        }
    }

    /// What the cache holds for `key`, read and checked whole.
    pub fn load(&self, key: &CropKey) -> Result<Stored> {
        let path = self.path(key);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Stored::Missing),
            Err(e) => return Err(Error::io(&path, e)),
        };
        let header = self.header(key);
        if bytes.len() != self.file_bytes(key.size) || !bytes.starts_with(&header) {
            return Ok(Stored::Missing);
        }
        let (planes, sum) = bytes[header.len()..].split_at(bytes.len() - header.len() - 8);
        let sum = u64::from_le_bytes(sum.try_into().expect("8 bytes"));
        if fnv1a(planes) != sum {
            return Ok(Stored::Corrupt(
                "its checksum does not match its values".into(),
            ));
        }
        let data: Vec<f32> = planes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let plane = key.size * key.size;
        for (i, &v) in data.iter().enumerate() {
            let (lo, hi) = self.range(i / plane);
            // `!(..)` so that NaN is caught too.
            if !(v >= lo && v <= hi) {
                return Ok(Stored::Corrupt(format!(
                    "value {i} is {v}, outside the {lo:.4}..{hi:.4} a crop of this input holds"
                )));
            }
        }
        Tensor::new(vec![self.channels, key.size, key.size], data).map(Stored::Valid)
    }

    /// The cached crop, or `None` when there is none for this key (or it was
    /// taken from another box or with another flow method). A corrupt file
    /// is an error naming it.
    pub fn get(&self, key: &CropKey) -> Result<Option<Tensor>> {
        match self.load(key)? {
            Stored::Missing => Ok(None),
            Stored::Valid(t) => Ok(Some(t)),
            Stored::Corrupt(why) => Err(Error::file(
                self.path(key),
                format!(
                    "corrupt cached crop: {why}; it changed after the cache was checked \
                     (delete it, or run again to recompute it)"
                ),
            )),
        }
    }

    /// Store `crop` (`[C, size, size]`) under `key`.
    pub fn put(&self, key: &CropKey, crop: &Tensor) -> Result<()> {
        if crop.shape() != [self.channels, key.size, key.size] {
            return Err(Error::op(
                "crop_cache",
                format!(
                    "crop of shape {:?} stored as size {}",
                    crop.shape(),
                    key.size
                ),
            ));
        }
        let path = self.path(key);
        let dir = path.parent().expect("cache files live in a folder");
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        write_atomic(&path, &self.encode(key, crop))
    }
}

/// The inputs of `samples` as one `[N, channels, size, size]` batch: each
/// crop from the cache at `stored` size, cut to `size` at each sample's
/// window; a flow stack's crops oldest first.
pub fn assemble(
    cache: &CropCache,
    samples: &[&TrainSample],
    windows: &[(usize, usize)],
    input: DtpInput,
    stored: usize,
    size: usize,
) -> Result<Tensor> {
    let channels = input.channels();
    let mut data = Vec::with_capacity(samples.len() * channels * size * size);
    for (s, &(ox, oy)) in samples.iter().zip(windows) {
        for (step, bbox) in s.crop_steps(input.steps()) {
            let key = CropKey {
                video: &s.video,
                track: &s.track,
                step,
                size: stored,
                bbox,
            };
            let crop = cache.get(&key)?.ok_or_else(|| {
                Error::file(
                    cache.path(&key),
                    "the crop vanished from the cache during the run",
                )
            })?;
            for c in 0..cache.channels {
                for y in oy..oy + size {
                    let row = (c * stored + y) * stored + ox;
                    data.extend_from_slice(&crop.data()[row..row + size]);
                }
            }
        }
    }
    Tensor::new(vec![samples.len(), channels, size, size], data)
}

/// A crop the cache lacks: which sample (file and line) needs it, for messages.
struct Missing<'a> {
    key: CropKey<'a>,
    samples: &'a Path,
    line: usize,
}

/// What filling the cache did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FillReport {
    /// Crops the run needs, and those that were computed now.
    pub needed: usize,
    pub computed: usize,
    /// Flow fields computed: one per step that lacked a crop, except steps
    /// that repeat the frame before (zero flow).
    pub flows: usize,
}

/// Makes sure the cache holds every crop `sets` need: each set is samples
/// (from the file named) and the crop size they use. Missing crops are
/// computed video by video, decoding on the pipeline's 15 fps time base at
/// 1280x720 and computing the flow only at steps that lack a crop.
pub fn fill_cache(
    cache: &CropCache,
    sets: &[(&Path, &[TrainSample], usize)],
    input: DtpInput,
    videos: &BTreeMap<String, PathBuf>,
    flow: &FlowBackend,
    gpu: Option<&Gpu>,
) -> Result<FillReport> {
    let mut report = FillReport::default();
    // video -> step -> crops; a BTreeMap so videos and steps go in order.
    let mut missing: BTreeMap<&str, BTreeMap<u64, Vec<Missing>>> = BTreeMap::new();
    let mut seen = std::collections::HashSet::new();
    for &(path, samples, size) in sets {
        for s in samples {
            for (step, bbox) in s.crop_steps(input.steps()) {
                let key = CropKey {
                    video: &s.video,
                    track: &s.track,
                    step,
                    size,
                    bbox,
                };
                if !seen.insert(cache.path(&key)) {
                    continue;
                }
                report.needed += 1;
                let stored = cache.load(&key)?;
                if let Stored::Corrupt(why) = &stored {
                    eprintln!(
                        "warning: {}: corrupt cached crop ({why}); computing it again",
                        cache.path(&key).display()
                    );
                }
                if !matches!(stored, Stored::Valid(_)) {
                    missing
                        .entry(&s.video)
                        .or_default()
                        .entry(step)
                        .or_default()
                        .push(Missing {
                            key,
                            samples: path,
                            line: s.line,
                        });
                }
            }
        }
    }
    if missing.is_empty() {
        return Ok(report);
    }
    // Two runs filling one cache would compute (and write) the same crops;
    // runs that only read a filled cache do not need the lock.
    let _lock = crate::data::lock::FolderLock::acquire(&cache.dir, "filling the crop cache")?;
    let total_steps: usize = missing.values().map(|v| v.len()).sum();
    // RGB crops need no flow.
    let flow = match input {
        DtpInput::Rgb => None,
        _ => Some(FlowSource::new(flow, gpu)?),
    };
    let region_of = |n: &Missing| -> [usize; 4] {
        let b = n.key.bbox;
        crop_region([b.x1, b.y1, b.x2, b.y2], WORK_W as usize, WORK_H as usize)
            .expect("boxes were checked when the samples were read")
    };
    let start = std::time::Instant::now();
    let mut done_steps = 0;
    for (video, mut steps) in missing {
        let path = &videos[video];
        let last = *steps.keys().next_back().expect("not empty");
        let mut decoder = Decoder::spawn(SourceOptions::new(path))?;
        // The previous step's working frame; `None` after a lost frame.
        let mut prev: Option<RgbImage> = None;
        while let Some(event) = decoder.next_event()? {
            let Event::Step(sf) = event else { continue };
            if let Some(needs) = steps.remove(&sf.step) {
                let current = match &sf.picture {
                    Picture::New { work: Some(b), .. } => Some(b),
                    Picture::Repeat => prev.as_ref(),
                    _ => None,
                };
                let crops = match (&flow, &sf.picture, &prev, current) {
                    (None, _, _, Some(frame)) => needs
                        .iter()
                        .map(|n| {
                            crop_rgb(frame, region_of(n), n.key.size, IMAGENET_MEAN, IMAGENET_STD)
                        })
                        .collect::<Result<Vec<_>>>()?,
                    (None, ..) => {
                        let n = &needs[0];
                        return Err(Error::line(
                            n.samples,
                            n.line,
                            format!(
                                "{}: no frame at step {} (a corrupt frame), which the sample needs",
                                path.display(),
                                sf.step
                            ),
                        ));
                    }
                    (Some(flow), Picture::New { work: Some(b), .. }, Some(a), _) => {
                        let jobs: Vec<([usize; 4], usize)> =
                            needs.iter().map(|n| (region_of(n), n.key.size)).collect();
                        report.flows += 1;
                        flow.crops(a, b, &jobs)?
                    }
                    // The same frame again: zero flow, as in the pipeline,
                    // so every crop value is (0 + CLIP) / (2 CLIP).
                    (Some(_), Picture::Repeat, Some(_), _) => needs
                        .iter()
                        .map(|n| Tensor::from_fn(&[2, n.key.size, n.key.size], |_| 0.5))
                        .collect(),
                    _ => {
                        let n = &needs[0];
                        return Err(Error::line(
                            n.samples,
                            n.line,
                            format!(
                                "{}: no flow into step {} (the first or a corrupt frame), \
                                 which the sample's stack needs",
                                path.display(),
                                sf.step
                            ),
                        ));
                    }
                };
                for (n, crop) in needs.iter().zip(&crops) {
                    cache.put(&n.key, crop)?;
                }
                report.computed += needs.len();
                done_steps += 1;
                eprint!(
                    "\rflow crops: {video}, step {} of {total_steps} ({} flows, {:.2} steps/s)   ",
                    done_steps,
                    report.flows,
                    done_steps as f64 / start.elapsed().as_secs_f64().max(1e-9)
                );
            }
            if sf.step >= last {
                break;
            }
            match sf.picture {
                Picture::New { work, .. } => prev = work,
                Picture::Repeat => {}
                Picture::Lost => prev = None,
            }
        }
        if let Some(n) = steps.values().next().and_then(|v| v.first()) {
            return Err(Error::line(
                n.samples,
                n.line,
                format!(
                    "{} ends before step {}, which the sample's stack needs",
                    path.display(),
                    n.key.step
                ),
            ));
        }
    }
    eprintln!();
    Ok(report)
}
