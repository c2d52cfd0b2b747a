//! The per-step forecasting state machine on the device.
//!
//! Each step brings the frame's flow `F[s]` (already on the device, computed
//! once per frame, not per pedestrian) and the boxes visible at `s`. Every
//! visible pedestrian's crop goes into its row of the flow ring; pedestrians
//! with 10 consecutive centroids get CV and CA forecasts, and those with 9
//! consecutive flow crops as well get DTP: one batched ResNet-18 pass and
//! the CV-corrected head, recorded into the same submission as the crops,
//! with only the final coordinates read back.

use std::collections::{HashMap, VecDeque};
use std::io::Read;
use std::path::Path;

use glam::Vec2;

use crate::engine::{Gpu, GpuTensor};
use crate::error::{Error, Result};
use crate::models::{GpuResNet18, ResNet18};
use crate::ops::crop::{crop_region, CropJob, FlowRing, CROP};
use crate::ops::cv_head::cv_head;
use crate::trajectory::{
    constant_acceleration, constant_velocity, BBox, CaParams, CvParams, FUTURE, PAST,
};

/// One pedestrian's forecast at one step.
#[derive(Clone, Debug, PartialEq)]
pub struct Forecast {
    pub id: i64,
    pub step: u64,
    pub bbox: BBox,
    /// `L[t-9..=t]`.
    pub past: [Vec2; PAST],
    pub cv: [Vec2; FUTURE],
    pub ca: [Vec2; FUTURE],
    /// With a model and 9 consecutive flows.
    pub dtp: Option<[Vec2; FUTURE]>,
}

#[derive(Clone, Copy, Debug)]
pub struct ForecasterConfig {
    pub cv: CvParams,
    pub ca: CaParams,
    /// Ring rows allocated at start; the ring grows when more pedestrians are visible.
    pub initial_rows: usize,
    /// Side the crops are resized to: the size the model was trained at
    /// (`load_dtp`), 224 by default.
    pub input_size: usize,
}

impl Default for ForecasterConfig {
    fn default() -> Self {
        ForecasterConfig {
            cv: CvParams::default(),
            ca: CaParams::default(),
            initial_rows: 8,
            input_size: CROP,
        }
    }
}

struct Pedestrian {
    row: usize,
    last_step: u64,
    centroids: VecDeque<Vec2>,
    /// Consecutive steps (ending now) whose flow crop is in the ring.
    flows: usize,
}

/// DTP weights and the crop side they were trained at: `input_size` in the
/// file's safetensors metadata (what `dtp train` writes), else 224.
pub fn load_dtp(path: &Path) -> Result<(ResNet18, usize)> {
    let model = ResNet18::load(path)?;
    let mut header = [0u8; 8];
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    file.read_exact(&mut header)
        .map_err(|e| Error::io(path, e))?;
    // The header is checked by `ResNet18::load` above; only its JSON is read here.
    let len = u64::from_le_bytes(header) as usize;
    let mut json = vec![0u8; len];
    file.read_exact(&mut json).map_err(|e| Error::io(path, e))?;
    let meta: serde_json::Value = serde_json::from_slice(&json)
        .map_err(|e| Error::file(path, format!("safetensors header: {e}")))?;
    let size = match meta["__metadata__"]["input_size"].as_str() {
        None => CROP,
        Some(s) => s.parse().ok().filter(|&n: &usize| n > 0).ok_or_else(|| {
            Error::file(
                path,
                format!("metadata input_size `{s}` is not a positive number"),
            )
        })?,
    };
    Ok((model, size))
}

pub struct Forecaster<'g> {
    gpu: &'g Gpu,
    model: Option<GpuResNet18>,
    m: usize,
    config: ForecasterConfig,
    ring: FlowRing,
    free_rows: Vec<usize>,
    peds: HashMap<i64, Pedestrian>,
}

impl<'g> Forecaster<'g> {
    /// Without a model only CV and CA are forecast.
    pub fn new(gpu: &'g Gpu, model: Option<&ResNet18>, config: ForecasterConfig) -> Result<Self> {
        let m = model.map_or(9, |m| m.m);
        let model = model.map(|m| GpuResNet18::new(gpu, m)).transpose()?;
        let rows = config.initial_rows.max(1);
        Ok(Forecaster {
            gpu,
            model,
            m,
            config,
            ring: FlowRing::new(gpu, rows, m, config.input_size)?,
            free_rows: (0..rows).rev().collect(),
            peds: HashMap::new(),
        })
    }

    pub fn has_model(&self) -> bool {
        self.model.is_some()
    }

    /// Flows per stack.
    pub fn m(&self) -> usize {
        self.m
    }

    /// Double the ring, keeping every row's crops.
    fn grow(&mut self) -> Result<()> {
        let old = self.ring.rows;
        let bigger = FlowRing::new(self.gpu, old * 2, self.m, self.config.input_size)?;
        let mut encoder = self.gpu.device.create_command_encoder(&Default::default());
        encoder.copy_buffer_to_buffer(
            &self.ring.ring.buffer,
            0,
            &bigger.ring.buffer,
            0,
            self.ring.ring.bytes(),
        );
        self.gpu.queue.submit([encoder.finish()]);
        self.ring = bigger;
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
        let (fh, fw) = match flow.map(|f| f.shape.as_slice()) {
            None => (0, 0),
            Some([2, h, w]) => (*h, *w),
            Some(s) => {
                return Err(Error::Invalid(format!(
                    "step {step}: flow must be [2, H, W], got {s:?}"
                )))
            }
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
            let region = flow.and_then(|_| crop_region([b.x1, b.y1, b.x2, b.y2], fw, fh));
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

        let mut pass = self.gpu.pass();
        if let Some(f) = flow {
            self.ring.record_crops(&mut pass, f, &jobs)?;
        }
        let mut dtp: Vec<Option<[Vec2; FUTURE]>> = vec![None; ready.len()];
        match (&self.model, with_stack.is_empty()) {
            (Some(model), false) => {
                let stacks: Vec<(usize, usize)> = with_stack
                    .iter()
                    .map(|&i| (self.peds[&ready[i].0].row, slot))
                    .collect();
                let batch = self.ring.record_stacks(&mut pass, &stacks, self.m)?;
                let corrections = model.record(&mut pass, &batch)?;
                let past: Vec<f32> = with_stack
                    .iter()
                    .flat_map(|&i| ready[i].2.iter().flat_map(|v| [v.x, v.y]))
                    .collect();
                let past = self.gpu.upload_slice(&[with_stack.len(), PAST, 2], &past)?;
                let out = cv_head(&mut pass, &past, &corrections, self.config.cv.steps())?;
                let points = pass.finish(&[&out])?.remove(0);
                for (j, &i) in with_stack.iter().enumerate() {
                    let d = &points.data()[j * 2 * FUTURE..(j + 1) * 2 * FUTURE];
                    dtp[i] = Some(std::array::from_fn(|k| Vec2::new(d[2 * k], d[2 * k + 1])));
                }
            }
            _ => pass.submit()?,
        }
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
            })
            .collect())
    }
}
