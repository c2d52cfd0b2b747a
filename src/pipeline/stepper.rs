//! One 15 fps step at a time: the flow into the step's working frame, then
//! the `Forecaster`. The per-step half of the main loop, shared by
//! `run::run_with_tracks` (steps from the decode thread, boxes from a tracks
//! file) and the online pipeline (steps from pushed frames, boxes from the
//! tracker), so both compute the same numbers the same way. With an FPL
//! model the step's grid flow and boxes go to its `FplForecaster` too.

use image::RgbImage;

use super::fpl::{FplForecaster, FplSetup};
use super::source::Picture;
use super::{Forecaster, ForecasterConfig};
use crate::data::timebase::{WORK_H, WORK_W};
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::flow::egomotion::grid_flow;
use crate::flow::{FlowBackend, FlowEngine};
use crate::models::{DtpInput, DtpModel};
use crate::tensor::Tensor;
use crate::trajectory::{BBox, Forecast};

pub struct Stepper<'g> {
    gpu: Option<&'g Gpu>,
    flow: Option<FlowEngine<'g>>,
    forecaster: Forecaster<'g>,
    fpl: Option<FplForecaster<'g>>,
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
    /// `gpu` is needed with a DTP model, and with an FPL model's ego
    /// stream (the flow); CV and CA are CPU work, and without either
    /// nothing is put on the device. FPL runs on `gpu` when given.
    pub fn new(
        gpu: Option<&'g Gpu>,
        model: Option<&DtpModel>,
        fpl: Option<FplSetup>,
        flow: &FlowBackend,
    ) -> Result<Self> {
        if model.is_some() && gpu.is_none() {
            return Err(Error::Invalid(
                "DTP weights need a GPU adapter, and none was given".into(),
            ));
        }
        let fpl_flow = fpl.as_ref().is_some_and(FplSetup::needs_flow);
        if fpl_flow && gpu.is_none() {
            return Err(Error::Invalid(
                "the FPL model's ego stream needs the flow, on a GPU adapter, and none was given"
                    .into(),
            ));
        }
        let rgb = model.is_some_and(|m| m.input == DtpInput::Rgb);
        let dtp_flow = model.is_some() && !rgb;
        let flow = gpu
            .filter(|_| dtp_flow || fpl_flow)
            .map(|g| FlowEngine::new(g, flow))
            .transpose()?;
        let config = ForecasterConfig::default();
        let forecaster = match (gpu, model) {
            (Some(g), Some(_)) => Forecaster::new(g, model, config)?,
            _ => Forecaster::baselines(config),
        };
        let fpl = fpl.map(|f| FplForecaster::new(gpu, f)).transpose()?;
        Ok(Stepper {
            gpu,
            flow,
            forecaster,
            fpl,
            rgb,
            prev: None,
            last_flow_seconds: 0.0,
            last_forecast_seconds: 0.0,
        })
    }

    /// Whether steps need their 1280x720 working frame (DTP reads it, and
    /// the flow FPL's ego stream reads).
    pub fn needs_work_frames(&self) -> bool {
        self.forecaster.has_model() || self.flow.is_some()
    }

    /// Step `step` (source frame `frame`) with its picture (`Picture::New`'s
    /// `work` frame when `needs_work_frames`; its `source` is not used) and
    /// the boxes visible at it, in 1280x720 pixels. Returns the step's
    /// forecasts.
    pub fn step(
        &mut self,
        step: u64,
        frame: u64,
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
        // FPL's ego feature: the flow's 4x3 cell means, on the CPU.
        let ego = match (&mut self.fpl, self.gpu, &flow) {
            (Some(f), Some(gpu), Some(field)) if f.needs_flow() => {
                Some(grid_flow(&gpu.download(field)?)?)
            }
            _ => None,
        };
        let flowed = std::time::Instant::now();
        self.last_flow_seconds = (flowed - started).as_secs_f64();
        let mut forecasts = if self.rgb {
            // `prev` is now this step's frame: the new one, the repeated
            // one, or none after a lost frame.
            self.forecaster.step_frame(step, self.prev.as_ref(), boxes)
        } else {
            self.forecaster.step(step, flow.as_ref(), boxes)
        }?;
        if let Some(fpl) = &mut self.fpl {
            let mut by_id = fpl.step(step, frame, ego, boxes)?;
            for f in &mut forecasts {
                f.fpl = by_id.remove(&f.id);
            }
        }
        self.last_forecast_seconds = flowed.elapsed().as_secs_f64();
        Ok(forecasts)
    }
}
