//! One 15 fps step at a time: the flow into the step's working frame, then
//! the `Forecaster`. The per-step half of the main loop, shared by
//! `run::run_with_tracks` (steps from the decode thread, boxes from a tracks
//! file) and the online pipeline (steps from pushed frames, boxes from the
//! tracker), so both compute the same numbers the same way.

use image::RgbImage;

use super::source::Picture;
use super::{Forecaster, ForecasterConfig};
use crate::data::timebase::{WORK_H, WORK_W};
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::flow::{FlowBackend, FlowEngine};
use crate::models::{DtpInput, DtpModel};
use crate::tensor::Tensor;
use crate::trajectory::{BBox, Forecast};

pub struct Stepper<'g> {
    gpu: Option<&'g Gpu>,
    flow: Option<FlowEngine<'g>>,
    forecaster: Forecaster<'g>,
    /// The model reads RGB crops of the frame rather than flow.
    rgb: bool,
    /// The previous step's working frame; `None` after a lost frame.
    prev: Option<RgbImage>,
    /// Seconds the last step spent on flow (device work waited for) and
    /// on the forecasts (crops, ResNet-18, CV and CA).
    pub last_flow_seconds: f64,
    pub last_forecast_seconds: f64,
}

impl<'g> Stepper<'g> {
    /// `gpu` is needed with a model only: CV and CA are CPU work, and then
    /// nothing is put on the device.
    pub fn new(gpu: Option<&'g Gpu>, model: Option<&DtpModel>, flow: &FlowBackend) -> Result<Self> {
        let gpu = match (model, gpu) {
            (Some(_), None) => {
                return Err(Error::Invalid(
                    "DTP weights need a GPU adapter, and none was given".into(),
                ))
            }
            (Some(_), g) => g,
            (None, _) => None,
        };
        let rgb = model.is_some_and(|m| m.input == DtpInput::Rgb);
        let flow = gpu
            .filter(|_| !rgb)
            .map(|g| FlowEngine::new(g, flow))
            .transpose()?;
        let config = ForecasterConfig::default();
        let forecaster = match gpu {
            Some(g) => Forecaster::new(g, model, config)?,
            None => Forecaster::baselines(config),
        };
        Ok(Stepper {
            gpu,
            flow,
            forecaster,
            rgb,
            prev: None,
            last_flow_seconds: 0.0,
            last_forecast_seconds: 0.0,
        })
    }

    /// Whether steps need their 1280x720 working frame (only DTP reads it).
    pub fn needs_work_frames(&self) -> bool {
        self.forecaster.has_model()
    }

    /// Step `step` with its picture (`Picture::New`'s `work` frame when
    /// `needs_work_frames`; its `source` is not used) and the boxes visible
    /// at it, in 1280x720 pixels. Returns the step's forecasts.
    pub fn step(
        &mut self,
        step: u64,
        picture: Picture,
        boxes: &[(i64, BBox)],
    ) -> Result<Vec<Forecast>> {
        let started = std::time::Instant::now();
        let flow = match picture {
            Picture::New { work, .. } => {
                let flow = match (&self.flow, &self.prev, &work) {
                    (Some(engine), Some(p), Some(w)) => Some(engine.flow(p, w)?),
                    _ => None,
                };
                self.prev = work;
                flow
            }
            // A source slower than 15 fps repeats frames: the flow between a
            // frame and itself is zero, no need to compute it.
            Picture::Repeat => match (self.gpu.filter(|_| self.flow.is_some()), &self.prev) {
                (Some(gpu), Some(_)) => {
                    Some(gpu.upload(&Tensor::zeros(&[2, WORK_H as usize, WORK_W as usize]))?)
                }
                _ => None,
            },
            // No flow into or out of a lost frame: flow histories restart.
            Picture::Lost => {
                self.prev = None;
                None
            }
        };
        if let (Some(gpu), Some(_)) = (self.gpu, &flow) {
            gpu.wait_idle()?;
        }
        let flowed = std::time::Instant::now();
        self.last_flow_seconds = (flowed - started).as_secs_f64();
        let forecasts = if self.rgb {
            // `prev` is now this step's frame: the new one, the repeated
            // one, or none after a lost frame.
            self.forecaster.step_frame(step, self.prev.as_ref(), boxes)
        } else {
            self.forecaster.step(step, flow.as_ref(), boxes)
        };
        self.last_forecast_seconds = flowed.elapsed().as_secs_f64();
        forecasts
    }
}
