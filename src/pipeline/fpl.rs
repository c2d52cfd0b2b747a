//! FPL in the streaming pipeline: per step, every pedestrian with 10
//! consecutive steps (and what its other streams need) gets an FPL forecast
//! beside DTP's, CV's and CA's, from the same inputs training saw
//! (`models::fpl::streams`, docs/fpl.md "Running"):
//!
//! - loc: the tracked boxes, in 1280x720 pixels;
//! - ego: the grid flow of the pipeline's own flow into each step
//!   (`flow::egomotion`), so steps t-8..=t must each have a flow (none
//!   after a lost frame, or at the video's first step);
//! - pose: a `dtp pose` file of the same video and tracks, looked up by the
//!   source frame of each observed step; a pose missing for a tracked box
//!   is an error naming the file, track and frame.
//!
//! All ready pedestrians of a step run as one batch, on the device with
//! batch norms folded (`GpuFpl`), or on the CPU references without one.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::Path;

use glam::Vec2;

use crate::data::poses::Poses;
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::models::fpl::{
    ego_stream, forecast, loc_stream, pose_stream, Fpl, FplStream, GpuFpl, EGO_DIM, TARGET_LEN,
};
use crate::tensor::Tensor;
use crate::trajectory::{BBox, FUTURE, PAST};

/// What an FPL forecast needs besides the pipeline's boxes and flow.
#[derive(Clone, Debug)]
pub struct FplSetup {
    pub model: Fpl,
    /// `dtp pose`'s poses of the video's tracks: needed by a model with
    /// the pose stream.
    pub poses: Option<Poses>,
}

impl FplSetup {
    /// `model` (read from `weights`) with `poses`, refused when the pose
    /// stream has none.
    pub fn new(model: Fpl, poses: Option<Poses>, weights: &Path) -> Result<Self> {
        Self::check_poses(&model, poses.is_some(), weights)?;
        Ok(FplSetup { model, poses })
    }

    /// `new`'s check alone, for callers that read the poses later (one
    /// file per video): a pose model without poses is an error naming
    /// `weights`.
    pub fn check_poses(model: &Fpl, has_poses: bool, weights: &Path) -> Result<()> {
        if model.streams().contains(FplStream::Pose) && !has_poses {
            return Err(Error::file(
                weights,
                format!(
                    "this FPL model reads streams {}: its pose stream needs the poses of the \
                     tracks (--poses, written by `dtp pose`)",
                    model.streams()
                ),
            ));
        }
        Ok(())
    }

    /// Whether the ego stream needs the pipeline's flow.
    pub fn needs_flow(&self) -> bool {
        self.model.streams().contains(FplStream::Ego)
    }
}

struct History {
    last_step: u64,
    /// Source frame and box of the consecutive steps ending at `last_step`.
    steps: VecDeque<(u64, BBox)>,
}

pub struct FplForecaster<'g> {
    setup: FplSetup,
    device: Option<(&'g Gpu, GpuFpl)>,
    tracks: HashMap<i64, History>,
    /// Grid flow into each recent step that had a flow.
    ego: BTreeMap<u64, [f32; EGO_DIM]>,
}

impl<'g> FplForecaster<'g> {
    /// On `gpu` when given, else on the CPU references.
    pub fn new(gpu: Option<&'g Gpu>, setup: FplSetup) -> Result<Self> {
        let device = gpu
            .map(|g| Ok::<_, Error>((g, GpuFpl::new(g, &setup.model)?)))
            .transpose()?;
        Ok(FplForecaster {
            setup,
            device,
            tracks: HashMap::new(),
            ego: BTreeMap::new(),
        })
    }

    pub fn needs_flow(&self) -> bool {
        self.setup.needs_flow()
    }

    /// Step `step` (source frame `frame`) with the grid flow into it, when
    /// it has one, and its boxes (ids unique, as the `Forecaster` checks):
    /// the FPL forecast of every pedestrian that has its inputs.
    pub fn step(
        &mut self,
        step: u64,
        frame: u64,
        ego: Option<[f32; EGO_DIM]>,
        boxes: &[(i64, BBox)],
    ) -> Result<HashMap<i64, [Vec2; FUTURE]>> {
        if let Some(g) = ego {
            self.ego.insert(step, g);
        }
        let oldest = (step + 1).saturating_sub(PAST as u64);
        self.ego = self.ego.split_off(&oldest);
        self.tracks
            .retain(|id, _| boxes.iter().any(|(other, _)| other == id));
        // The flows into t-8..=t, which the ego stream accumulates.
        let has_ego = !self.needs_flow() || (oldest + 1..=step).all(|s| self.ego.contains_key(&s));
        let mut ready = Vec::new();
        for (id, b) in boxes {
            let h = self.tracks.entry(*id).or_insert(History {
                last_step: step,
                steps: VecDeque::new(),
            });
            // A gap breaks a track, as for CV and DTP.
            if h.last_step + 1 != step {
                h.steps.clear();
            }
            h.last_step = step;
            h.steps.push_back((frame, *b));
            if h.steps.len() > PAST {
                h.steps.pop_front();
            }
            if h.steps.len() == PAST && has_ego {
                ready.push(*id);
            }
        }
        if ready.is_empty() {
            return Ok(HashMap::new());
        }
        let model = &self.setup.model;
        let mut inputs = Vec::new();
        for s in model.streams().iter() {
            let stats = model.norm.stream(s).expect("every stream has its norm");
            let mut data = Vec::with_capacity(ready.len() * s.dim() * PAST);
            for id in &ready {
                let mut row = self.stream(s, step, *id)?;
                stats.normalise(&mut row);
                data.extend(row);
            }
            inputs.push(Tensor::new(vec![ready.len(), s.dim(), PAST], data)?);
        }
        let out = match &self.device {
            Some((gpu, net)) => net.forward(gpu, &inputs)?,
            None => model.forward(&inputs)?,
        };
        let std = [model.norm.target.std[0], model.norm.target.std[1]];
        Ok(ready
            .iter()
            .enumerate()
            .map(|(j, id)| {
                let y = &out.data()[j * TARGET_LEN..(j + 1) * TARGET_LEN];
                (*id, forecast(&self.past(*id), model.target, std, y))
            })
            .collect())
    }

    fn past(&self, id: i64) -> [Vec2; PAST] {
        let h = &self.tracks[&id];
        std::array::from_fn(|i| h.steps[i].1.centroid())
    }

    /// Pedestrian `id`'s raw stream `s` at `step`, `[channels][PAST]`.
    fn stream(&self, s: FplStream, step: u64, id: i64) -> Result<Vec<f32>> {
        let h = &self.tracks[&id];
        Ok(match s {
            FplStream::Loc => {
                let boxes = std::array::from_fn(|i| h.steps[i].1);
                loc_stream(&self.past(id), &boxes).concat()
            }
            FplStream::Ego => {
                let first = step + 2 - PAST as u64;
                let flows = std::array::from_fn(|i| self.ego[&(first + i as u64)]);
                ego_stream(&flows).concat()
            }
            FplStream::Pose => {
                let poses = self.setup.poses.as_ref().expect("checked by FplSetup::new");
                let observed = h
                    .steps
                    .iter()
                    .map(|(frame, _)| poses.get(id, *frame))
                    .collect::<Result<Vec<_>>>()?;
                pose_stream(&observed.try_into().expect("PAST steps")).concat()
            }
        })
    }
}
