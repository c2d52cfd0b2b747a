//! The per-step forecasting state machine on the device.
//!
//! Each step brings the frame's flow `F[s]` (already on the device, computed
//! once per frame, not per pedestrian) and the boxes visible at `s`. Every
//! visible pedestrian's crop goes into its row of the flow ring; pedestrians
//! with 10 consecutive centroids get CV and CA forecasts, and those with m
//! consecutive flow crops as well get DTP: one batched ResNet-18 pass and
//! the head, recorded into the same submission as the crops, with only the
//! final coordinates read back. A model of the RGB input variant gets the
//! step's frame instead (`step_frame`): its one crop per pedestrian is cut
//! on the CPU and uploaded. The head follows the model's target: the CV
//! correction or the displacement from L[t].
//!
//! A crowd does not fit one storage binding: the ring is held in chunks of
//! rows and the ResNet-18 runs in batches, each within the adapter's largest
//! binding (`ForecasterConfig::max_binding` lowers it). Without a model
//! nothing is put on the device, and `baselines` needs no device at all.

use std::collections::{HashMap, VecDeque};

use glam::Vec2;
use image::RgbImage;

use crate::engine::{Gpu, GpuTensor, Pass};
use crate::error::{Error, Result};
use crate::models::dtp::{IMAGENET_MEAN, IMAGENET_STD};
use crate::models::{DtpInput, DtpModel, DtpTarget, GpuResNet18};
use crate::ops::image::crop::{crop_region, crop_rgb, CropJob, FlowRing};
use crate::ops::nn::cv_head::{cv_head, displacement_head};
use crate::tensor::Tensor;
use crate::trajectory::{
    constant_acceleration, constant_velocity, BBox, CaParams, CvParams, Forecast, FUTURE, PAST,
};

#[derive(Clone, Copy, Debug)]
pub struct ForecasterConfig {
    pub cv: CvParams,
    pub ca: CaParams,
    /// Ring rows allocated at start; the ring grows when more pedestrians are visible.
    pub initial_rows: usize,
    /// Bytes a ring chunk or a ResNet-18 batch's largest activation may
    /// take; `None`: the adapter's largest storage binding. Lower it to
    /// force chunks (tests), never above the adapter's.
    pub max_binding: Option<u64>,
}

impl Default for ForecasterConfig {
    fn default() -> Self {
        ForecasterConfig {
            cv: CvParams::default(),
            ca: CaParams::default(),
            initial_rows: 8,
            max_binding: None,
        }
    }
}

struct Pedestrian {
    row: usize,
    last_step: u64,
    centroids: VecDeque<Vec2>,
    /// Consecutive steps (ending now) with a crop (in the ring, for flow).
    flows: usize,
    /// This step's crop region (RGB input).
    region: Option<[usize; 4]>,
}

/// What a step brings for the crops.
#[derive(Clone, Copy)]
enum Source<'a> {
    Flow(Option<&'a GpuTensor>),
    Frame(Option<&'a RgbImage>),
}

/// What DTP keeps on the device: only with a model.
struct Device<'g> {
    gpu: &'g Gpu,
    model: GpuResNet18,
    /// Side the crops are resized to: the size the model was trained at
    /// (`DtpModel::input_size`).
    input_size: usize,
    /// The flow ring as chunks of `chunk_rows` rows (the last may have
    /// fewer); row r is row r % chunk_rows of chunk r / chunk_rows. Empty
    /// for the RGB input, whose crops are cut on the CPU.
    rings: Vec<FlowRing>,
    chunk_rows: usize,
    /// Pedestrians per ResNet-18 batch.
    batch: usize,
}

/// How many items of `item_bytes` each fit in `limit` bytes (at least 1:
/// a single one too big is the allocation's error, which names its shape).
fn fit(limit: u64, item_bytes: u64) -> usize {
    (limit / item_bytes.max(1)).clamp(1, usize::MAX as u64) as usize
}

impl Device<'_> {
    /// Ring rows covered by the chunks.
    fn ring_rows(&self) -> usize {
        self.rings.iter().map(|r| r.rows).sum()
    }

    /// Grow the ring to at least `rows` rows, keeping every row's crops: the
    /// last chunk doubles (copied) up to `chunk_rows`, then new chunks follow.
    fn reserve(&mut self, rows: usize, m: usize, size: usize) -> Result<()> {
        while self.ring_rows() < rows {
            let need = rows - self.ring_rows();
            match self.rings.last_mut() {
                Some(last) if last.rows < self.chunk_rows => {
                    let grown = (last.rows * 2).max(last.rows + need).min(self.chunk_rows);
                    let bigger = FlowRing::new(self.gpu, grown, m, size)?;
                    let mut encoder = self.gpu.device.create_command_encoder(&Default::default());
                    encoder.copy_buffer_to_buffer(
                        &last.ring.buffer,
                        0,
                        &bigger.ring.buffer,
                        0,
                        last.ring.bytes(),
                    );
                    self.gpu.queue.submit([encoder.finish()]);
                    *last = bigger;
                }
                _ => {
                    let rows = need.min(self.chunk_rows);
                    self.rings.push(FlowRing::new(self.gpu, rows, m, size)?);
                }
            }
        }
        Ok(())
    }
}

pub struct Forecaster<'g> {
    device: Option<Device<'g>>,
    input: DtpInput,
    target: DtpTarget,
    m: usize,
    config: ForecasterConfig,
    /// Row slots handed to pedestrians (the ring's rows, with a flow model).
    rows: usize,
    free_rows: Vec<usize>,
    peds: HashMap<i64, Pedestrian>,
    /// Time the stages of each step (`set_profile`).
    profile: bool,
    last_profile: Vec<(&'static str, f64)>,
}

/// Seconds per stage of `STAGES`.
type Profile = Vec<(&'static str, f64)>;

/// The stages of a step with DTP, as `last_profile` names them.
pub const STAGES: [&str; 4] = ["crop/stack", "resnet18", "head", "read-back"];

/// Finish a step's pass: at once, or with `profile` each dispatch as its own
/// submission, waited for, and the seconds of each of `STAGES` (what `finish`
/// spends besides the dispatches is the read-back).
/// Several batches add their seconds to `stages` (zeros at first).
fn finish(
    pass: Pass,
    out: &GpuTensor,
    profile: bool,
    stages: &mut [(&'static str, f64)],
) -> Result<Tensor> {
    if !profile {
        return Ok(pass.finish(&[out])?.remove(0));
    }
    let start = std::time::Instant::now();
    let (mut y, steps) = pass.finish_profiled(&[out])?;
    let total = start.elapsed().as_secs_f64();
    for step in &steps {
        if let Some(s) = stages.iter_mut().find(|(s, _)| *s == step.label) {
            s.1 += step.seconds;
        }
    }
    let dispatches: f64 = steps.iter().map(|s| s.seconds).sum();
    stages[3].1 += total - dispatches;
    Ok(y.remove(0))
}

impl<'g> Forecaster<'g> {
    /// Without a model only CV and CA are forecast, and nothing is
    /// allocated on `gpu` (`baselines` does the same without one).
    pub fn new(gpu: &'g Gpu, model: Option<&DtpModel>, config: ForecasterConfig) -> Result<Self> {
        let mut fc = Self::baselines(config);
        let Some(model) = model else {
            return Ok(fc);
        };
        fc.input = model.input;
        fc.target = model.target;
        fc.m = model.input.steps();
        let size = model.input_size;
        let limit = gpu
            .max_binding()
            .min(config.max_binding.unwrap_or(u64::MAX));
        let per_sample =
            crate::models::resnet18::largest_activation_bytes(model.input.channels(), size, size);
        let mut device = Device {
            gpu,
            model: GpuResNet18::new(gpu, &model.net)?,
            input_size: size,
            rings: Vec::new(),
            chunk_rows: fit(limit, (4 * fc.m * 2 * size * size) as u64),
            batch: fit(limit, per_sample),
        };
        if model.input != DtpInput::Rgb {
            device.reserve(fc.rows, fc.m, size)?;
        }
        // The model's compile when it is built, not in the first step.
        device
            .model
            .prepare(gpu, &[1, model.input.channels(), size, size])?;
        fc.device = Some(device);
        Ok(fc)
    }

    /// CV and CA only, on the CPU: no device is needed.
    pub fn baselines(config: ForecasterConfig) -> Forecaster<'static> {
        let rows = config.initial_rows.max(1);
        Forecaster {
            device: None,
            input: DtpInput::Flow(9),
            target: DtpTarget::Correction,
            m: DtpInput::Flow(9).steps(),
            config,
            rows,
            free_rows: (0..rows).rev().collect(),
            peds: HashMap::new(),
            profile: false,
            last_profile: Vec::new(),
        }
    }

    pub fn has_model(&self) -> bool {
        self.device.is_some()
    }

    /// With a model: the ring rows per chunk and the pedestrians per
    /// ResNet-18 batch, as derived from the binding limit.
    pub fn chunk_sizes(&self) -> Option<(usize, usize)> {
        self.device.as_ref().map(|d| (d.chunk_rows, d.batch))
    }

    /// Consecutive crops the model needs (m flows, or 1 RGB crop).
    pub fn m(&self) -> usize {
        self.m
    }

    pub fn input(&self) -> DtpInput {
        self.input
    }

    /// Time every later step stage by stage (`last_profile`): each dispatch
    /// becomes its own submission, waited for, so steps get slower. For
    /// `dtp bench pipeline`, which times this code rather than a copy.
    pub fn set_profile(&mut self, on: bool) {
        self.profile = on;
    }

    /// The seconds of each of `STAGES` in the last step, when profiled and
    /// it ran the model; empty otherwise.
    pub fn last_profile(&self) -> &[(&'static str, f64)] {
        &self.last_profile
    }

    /// Double the rows, keeping every row's crops.
    fn grow(&mut self) -> Result<()> {
        let old = self.rows;
        if let Some(d) = &mut self.device {
            if self.input != DtpInput::Rgb {
                let size = d.input_size;
                d.reserve(old * 2, self.m, size)?;
            }
        }
        self.rows = old * 2;
        self.free_rows.extend((old..old * 2).rev());
        Ok(())
    }

    /// Advance to `step` with its flow `F[step]` (`[2, H, W]` on the device,
    /// `None` at the first frame) and the boxes visible at it (1280x720
    /// pixels). Returns the forecasts of every pedestrian with enough history.
    pub fn step(
        &mut self,
        step: u64,
        flow: Option<&GpuTensor>,
        boxes: &[(i64, BBox)],
    ) -> Result<Vec<Forecast>> {
        if self.device.is_some() && self.input == DtpInput::Rgb {
            return Err(Error::Invalid(format!(
                "step {step}: the model takes RGB crops: give frames (step_frame), not flow"
            )));
        }
        self.advance(step, Source::Flow(flow), boxes)
    }

    /// `step` for a model of the RGB input: the step's working frame
    /// (1280x720; `None` when it was lost) instead of the flow.
    pub fn step_frame(
        &mut self,
        step: u64,
        frame: Option<&RgbImage>,
        boxes: &[(i64, BBox)],
    ) -> Result<Vec<Forecast>> {
        if self.input != DtpInput::Rgb {
            return Err(Error::Invalid(format!(
                "step {step}: the model takes flow stacks: give the flow (step), not frames"
            )));
        }
        self.advance(step, Source::Frame(frame), boxes)
    }

    /// The device work of a step: this step's crops into the ring, then
    /// the DTP forecasts of `ready[i]` for each i of `with_stack`, in
    /// batches of `device.batch` (a batch's stacks from one ring chunk).
    /// Returns one entry per `ready` pedestrian, and the seconds of each of
    /// `STAGES` when profiled and the model ran.
    fn record_dtp(
        &self,
        device: &Device,
        slot: usize,
        source: Source,
        jobs: &[CropJob],
        ready: &[(i64, BBox, [Vec2; PAST])],
        with_stack: &[usize],
    ) -> Result<(Vec<Option<[Vec2; FUTURE]>>, Profile)> {
        let gpu = device.gpu;
        let (rows, size) = (device.chunk_rows, device.input_size);
        let mut pass = gpu.pass();
        pass.set_label(STAGES[0]);
        if let Source::Flow(Some(f)) = source {
            for (c, ring) in device.rings.iter().enumerate() {
                let local: Vec<CropJob> = jobs
                    .iter()
                    .filter(|j| j.row / rows == c)
                    .map(|j| CropJob {
                        row: j.row % rows,
                        ..*j
                    })
                    .collect();
                ring.record_crops(&mut pass, f, &local)?;
            }
        }
        // Batches: by ring chunk for flow stacks (one chunk for RGB), then
        // at most `device.batch` each.
        let chunk_of = |i: usize| match source {
            Source::Flow(_) => self.peds[&ready[i].0].row / rows,
            Source::Frame(_) => 0,
        };
        let mut batches: Vec<Vec<usize>> = Vec::new();
        let mut sorted = with_stack.to_vec();
        sorted.sort_by_key(|&i| chunk_of(i));
        for group in sorted.chunk_by(|&a, &b| chunk_of(a) == chunk_of(b)) {
            batches.extend(group.chunks(device.batch).map(<[usize]>::to_vec));
        }
        let mut stages: Vec<(&'static str, f64)> = STAGES.iter().map(|&s| (s, 0.0)).collect();
        let mut dtp: Vec<Option<[Vec2; FUTURE]>> = vec![None; ready.len()];
        // The first batch shares the crops' submission; each later one is
        // its own, so only one batch's activations are alive at a time.
        let mut pass = Some(pass);
        for batch in &batches {
            let mut pass = pass.take().unwrap_or_else(|| gpu.pass());
            pass.set_label(STAGES[0]);
            let input = match source {
                Source::Flow(_) => {
                    let c = chunk_of(batch[0]);
                    let stacks: Vec<(usize, usize)> = batch
                        .iter()
                        .map(|&i| (self.peds[&ready[i].0].row % rows, slot))
                        .collect();
                    device.rings[c].record_stacks(&mut pass, &stacks, self.m)?
                }
                Source::Frame(frame) => {
                    let frame = frame.expect("crops were taken, so there is a frame");
                    let mut data = Vec::with_capacity(batch.len() * 3 * size * size);
                    for &i in batch {
                        let region = self.peds[&ready[i].0].region.expect("has a crop");
                        let crop = crop_rgb(frame, region, size, IMAGENET_MEAN, IMAGENET_STD)?;
                        data.extend_from_slice(crop.data());
                    }
                    gpu.upload_slice(&[batch.len(), 3, size, size], &data)?
                }
            };
            pass.set_label(STAGES[1]);
            let outputs = device.model.record(&mut pass, &input)?;
            pass.set_label(STAGES[2]);
            let past: Vec<f32> = batch
                .iter()
                .flat_map(|&i| ready[i].2.iter().flat_map(|v| [v.x, v.y]))
                .collect();
            let past = gpu.upload_slice(&[batch.len(), PAST, 2], &past)?;
            let out = match self.target {
                DtpTarget::Correction => {
                    cv_head(&mut pass, &past, &outputs, self.config.cv.steps())?
                }
                DtpTarget::Displacement => displacement_head(&mut pass, &past, &outputs)?,
            };
            let points = finish(pass, &out, self.profile, &mut stages)?;
            for (j, &i) in batch.iter().enumerate() {
                let d = &points.data()[j * 2 * FUTURE..(j + 1) * 2 * FUTURE];
                dtp[i] = Some(std::array::from_fn(|k| Vec2::new(d[2 * k], d[2 * k + 1])));
            }
        }
        if let Some(pass) = pass {
            pass.submit()?;
        }
        let profiled = self.profile && !batches.is_empty();
        Ok((dtp, if profiled { stages } else { Vec::new() }))
    }

    fn advance(
        &mut self,
        step: u64,
        source: Source,
        boxes: &[(i64, BBox)],
    ) -> Result<Vec<Forecast>> {
        let flow = match source {
            Source::Flow(f) => f,
            Source::Frame(_) => None,
        };
        let (fh, fw) = match (source, flow.map(|f| f.shape.as_slice())) {
            (Source::Frame(Some(img)), _) => (img.height() as usize, img.width() as usize),
            (_, None) => (0, 0),
            (_, Some([2, h, w])) => (*h, *w),
            (_, Some(s)) => {
                return Err(Error::Invalid(format!(
                    "step {step}: flow must be [2, H, W], got {s:?}"
                )))
            }
        };
        let has_source = match source {
            Source::Flow(f) => f.is_some(),
            Source::Frame(f) => f.is_some(),
        };
        let mut seen = std::collections::HashSet::new();
        for (id, b) in boxes {
            if !seen.insert(*id) {
                return Err(Error::Invalid(format!(
                    "step {step}: pedestrian {id} has two boxes"
                )));
            }
            if ![b.x1, b.y1, b.x2, b.y2].iter().all(|v| v.is_finite()) {
                return Err(Error::Invalid(format!(
                    "step {step}: pedestrian {id} has a non-finite box {b:?}"
                )));
            }
        }
        // Pedestrians not seen now lose their history (a gap breaks a track).
        let gone: Vec<i64> = self
            .peds
            .keys()
            .filter(|id| !seen.contains(id))
            .copied()
            .collect();
        for id in gone {
            let p = self.peds.remove(&id).expect("listed");
            self.free_rows.push(p.row);
        }
        let slot = (step % self.m as u64) as usize;
        let mut jobs = Vec::new();
        for (id, b) in boxes {
            if !self.peds.contains_key(id) {
                if self.free_rows.is_empty() {
                    self.grow()?;
                }
                let row = self.free_rows.pop().expect("grown");
                self.peds.insert(
                    *id,
                    Pedestrian {
                        row,
                        last_step: step,
                        centroids: VecDeque::new(),
                        flows: 0,
                        region: None,
                    },
                );
            }
            let p = self.peds.get_mut(id).expect("inserted");
            if p.last_step + 1 != step && !p.centroids.is_empty() {
                p.centroids.clear();
                p.flows = 0;
            }
            p.last_step = step;
            p.centroids.push_back(b.centroid());
            if p.centroids.len() > PAST {
                p.centroids.pop_front();
            }
            let region = has_source
                .then(|| crop_region([b.x1, b.y1, b.x2, b.y2], fw, fh))
                .flatten();
            p.region = region;
            match region {
                Some(region) => {
                    jobs.push(CropJob {
                        row: p.row,
                        slot,
                        region,
                    });
                    p.flows += 1;
                }
                // No flow, or a box wholly outside the image: no crop, and the
                // next 9 steps have no full stack for this pedestrian.
                None => p.flows = 0,
            }
        }

        let mut ready: Vec<(i64, BBox, [Vec2; PAST])> = Vec::new();
        let mut with_stack: Vec<usize> = Vec::new();
        for (id, b) in boxes {
            let p = &self.peds[id];
            if p.centroids.len() < PAST {
                continue;
            }
            let past: [Vec2; PAST] = std::array::from_fn(|i| p.centroids[i]);
            if p.flows >= self.m {
                with_stack.push(ready.len());
            }
            ready.push((*id, *b, past));
        }

        let (dtp, profile) = match &self.device {
            Some(device) => self.record_dtp(device, slot, source, &jobs, &ready, &with_stack)?,
            None => (vec![None; ready.len()], Vec::new()),
        };
        self.last_profile = profile;
        Ok(ready
            .into_iter()
            .zip(dtp)
            .map(|((id, bbox, past), dtp)| Forecast {
                id,
                step,
                bbox,
                cv: constant_velocity(&past, &self.config.cv),
                ca: constant_acceleration(&past, &self.config.ca),
                past,
                dtp,
                fpl: None,
            })
            .collect())
    }
}
