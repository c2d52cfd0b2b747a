//! Flow between consecutive working frames for training's caches (the
//! flow crops and FPL's ego-motion feature), on the device or on the CPU
//! references.

use std::path::Path;

use image::RgbImage;

use crate::engine::Gpu;
use crate::error::Result;
use crate::flow::{gray_from_rgb, Farneback, FarnebackParams, FlowBackend, FlowEngine};
use crate::models::FlowNet2Css;
use crate::ops::image::crop::{crop_flow_ref, CropJob, FlowRing, CLIP};
use crate::ops::Backend;
use crate::tensor::Tensor;

pub enum FlowSource<'g> {
    Device(FlowEngine<'g>, &'g Gpu),
    Farneback(Box<Farneback<'static>>),
    FlowNet2Css(Box<FlowNet2Css>),
}

impl<'g> FlowSource<'g> {
    /// `flow` on the device, or (`gpu` `None`) on the CPU references.
    pub fn new(flow: &FlowBackend, gpu: Option<&'g Gpu>) -> Result<Self> {
        Ok(match (gpu, flow) {
            (Some(gpu), f) => FlowSource::Device(FlowEngine::new(gpu, f)?, gpu),
            (None, FlowBackend::Farneback) => FlowSource::Farneback(Box::new(Farneback::new(
                Backend::Cpu,
                FarnebackParams::default(),
            )?)),
            (None, FlowBackend::FlowNet2Css { weights }) => {
                FlowSource::FlowNet2Css(Box::new(FlowNet2Css::load(weights)?))
            }
        })
    }

    /// `F = flow(a, b)` as a host `[2, H, W]` (u plane, then v).
    pub fn field(&self, a: &RgbImage, b: &RgbImage) -> Result<Tensor> {
        let (w, h) = (a.width() as usize, a.height() as usize);
        match self {
            FlowSource::Device(engine, gpu) => {
                gpu.download(&engine.flow(a, b)?)?.reshape(&[2, h, w])
            }
            FlowSource::Farneback(fb) => Ok(fb
                .compute(&gray_from_rgb(a), &gray_from_rgb(b))?
                .to_planar()),
            FlowSource::FlowNet2Css(net) => {
                let x =
                    crate::flow::frame_pair(a, b, [Path::new("frame t-1"), Path::new("frame t")])?;
                net.forward_cpu(&x)?.reshape(&[2, h, w])
            }
        }
    }

    /// The crops of `jobs` (region, side) from `flow(a, b)`; on the device
    /// through the forecaster's crop kernel, without reading the field back.
    pub fn crops(
        &self,
        a: &RgbImage,
        b: &RgbImage,
        jobs: &[([usize; 4], usize)],
    ) -> Result<Vec<Tensor>> {
        if let FlowSource::Device(engine, gpu) = self {
            let flow = engine.flow(a, b)?;
            let mut out = Vec::with_capacity(jobs.len());
            // One ring per crop: jobs of a step are few and sizes differ.
            for &(region, size) in jobs {
                let ring = FlowRing::new(gpu, 1, 1, size)?;
                let mut pass = gpu.pass();
                ring.record_crops(
                    &mut pass,
                    &flow,
                    &[CropJob {
                        row: 0,
                        slot: 0,
                        region,
                    }],
                )?;
                let crop = pass.finish(&[&ring.ring])?.remove(0);
                out.push(crop.reshape(&[2, size, size])?);
            }
            return Ok(out);
        }
        let host = self.field(a, b)?;
        jobs.iter()
            .map(|&(region, size)| crop_flow_ref(&host, region, size, CLIP))
            .collect()
    }
}
