//! A DTP weights file scored on samples beside CV and CA on the same
//! samples: the network runs in inference form (batch norm folded), as
//! `dtp forecast` runs it, on crops from the training cache at the input
//! size. `dtp train --test-samples` writes the result as OUTDIR/test.json,
//! which `dtp train summary` reads.

use std::path::Path;

use crate::data::atomic::write_atomic;
use crate::flow::FlowBackend;

use serde::{Deserialize, Serialize};

use super::cache::{assemble, fill_cache, CropCache};
use super::data::TrainSample;
use super::data::{find_videos, read_samples};
use crate::engine::Gpu;
use crate::error::{Error, Result};
use glam::Vec2;

use crate::models::{DtpModel, DtpTarget, GpuResNet18};
use crate::trajectory::{
    apply_correction, constant_acceleration, constant_velocity, CaParams, CvParams, Metrics,
    MetricsAccumulator, CORRECTION_DIM, FUTURE, PAST,
};

/// One method's errors in 1280x720 pixels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Score {
    pub method: String,
    pub samples: u64,
    pub mse: f64,
    pub de5: f64,
    pub de10: f64,
    pub de15: f64,
}

impl Score {
    pub fn new(method: &str, m: &Metrics) -> Score {
        Score {
            method: method.to_string(),
            samples: m.samples,
            mse: m.mse,
            de5: m.de5(),
            de10: m.de10(),
            de15: m.de15(),
        }
    }
}

/// What OUTDIR/test.json holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TestReport {
    /// The weights scored and the samples file.
    pub weights: String,
    pub samples_file: String,
    /// DTP, CV and CA, in that order.
    pub rows: Vec<Score>,
}

impl TestReport {
    pub fn read(path: &Path) -> Result<TestReport> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let report: TestReport = serde_json::from_str(&text)
            .map_err(|e| Error::file(path, format!("not a `dtp train` test report: {e}")))?;
        // Errors in pixels of a 1280x720 frame: anything past 1e12 (squared
        // pixels) is not a score, and would overflow the interval's sums.
        for r in &report.rows {
            for (name, v) in [
                ("mse", r.mse),
                ("de5", r.de5),
                ("de10", r.de10),
                ("de15", r.de15),
            ] {
                if !(0.0..=1e12).contains(&v) {
                    return Err(Error::file(
                        path,
                        format!(
                            "method {}: {name} {v:e} is not a score (0 to 1e12)",
                            r.method
                        ),
                    ));
                }
            }
        }
        Ok(report)
    }

    pub fn row(&self, method: &str) -> Option<&Score> {
        self.rows.iter().find(|r| r.method == method)
    }
}

/// Samples per forward: the input stays within 64 MiB, far below the
/// 128 MiB storage binding every adapter offers.
fn chunk(channels: usize, size: usize) -> usize {
    ((64 << 20) / (channels * size * size * 4)).max(1)
}

/// The forecast from the network's 30 outputs, as its target reads them.
pub fn forecast(
    target: DtpTarget,
    past: &[Vec2; PAST],
    out: &[f32; CORRECTION_DIM],
) -> [Vec2; FUTURE] {
    match target {
        DtpTarget::Correction => {
            apply_correction(&constant_velocity(past, &CvParams::default()), out)
        }
        DtpTarget::Displacement => {
            let last = past[PAST - 1];
            std::array::from_fn(|k| last + Vec2::new(out[k], out[FUTURE + k]))
        }
    }
}

/// DTP, CV (K = 5) and CA metrics of `model` on `samples` (every crop of
/// theirs in `cache` at the model's input size). `gpu` `None` runs the CPU
/// reference.
pub fn score(
    model: &DtpModel,
    gpu: Option<&Gpu>,
    cache: &CropCache,
    samples: &[TrainSample],
) -> Result<[Metrics; 3]> {
    let size = model.input_size;
    let device = gpu
        .map(|g| GpuResNet18::new(g, &model.net).map(|n| (g, n)))
        .transpose()?;
    let mut acc = [(); 3].map(|()| MetricsAccumulator::new());
    // CA as SPEC.md writes it and the paper reports it: the default, the
    // mean velocity, as in `dtp baselines`.
    let cv_params = CvParams::default();
    let ca_params = CaParams::default();
    for part in samples.chunks(chunk(model.input.channels(), size)) {
        let refs: Vec<&TrainSample> = part.iter().collect();
        let input = assemble(
            cache,
            &refs,
            &vec![(0, 0); refs.len()],
            model.input,
            size,
            size,
        )?;
        let out = match &device {
            Some((g, net)) => net.forward(g, &input)?,
            None => model.net.forward_cpu(&input)?,
        };
        for (i, s) in part.iter().enumerate() {
            let c: [f32; CORRECTION_DIM] = out.data()[i * CORRECTION_DIM..(i + 1) * CORRECTION_DIM]
                .try_into()
                .expect("[N, 30]");
            let cv = constant_velocity(&s.past, &cv_params);
            acc[0].add(&forecast(model.target, &s.past, &c), &s.future);
            acc[1].add(&cv, &s.future);
            acc[2].add(&constant_acceleration(&s.past, &ca_params), &s.future);
        }
    }
    Ok(acc.map(|a| a.finish()))
}

/// Where `score_file` finds what it needs.
pub struct ScoreOptions<'a> {
    pub weights: &'a Path,
    pub samples: &'a Path,
    pub videos: &'a Path,
    pub flow: &'a FlowBackend,
    pub cache: &'a Path,
}

/// Scores the weights file on a samples CSV, computing missing crops into
/// the cache first.
pub fn score_file(o: &ScoreOptions, gpu: Option<&Gpu>) -> Result<TestReport> {
    let model = DtpModel::load(o.weights)?;
    let samples = read_samples(o.samples, model.input)?;
    let videos = find_videos(&samples, o.samples, o.videos)?;
    let cache = CropCache::open(o.cache, model.input, o.flow)?;
    fill_cache(
        &cache,
        &[(o.samples, &samples, model.input_size)],
        model.input,
        &videos,
        o.flow,
        gpu,
    )?;
    let metrics = score(&model, gpu, &cache, &samples)?;
    Ok(TestReport::new(o.weights, o.samples, &metrics))
}

impl TestReport {
    pub fn new(weights: &Path, samples: &Path, metrics: &[Metrics; 3]) -> TestReport {
        Self::with_methods(weights, samples, ["DTP", "CV", "CA"], metrics)
    }

    /// Rows named `methods` (the model's name, then CV and CA).
    pub fn with_methods(
        weights: &Path,
        samples: &Path,
        methods: [&str; 3],
        metrics: &[Metrics; 3],
    ) -> TestReport {
        TestReport {
            weights: weights.display().to_string(),
            samples_file: samples.display().to_string(),
            rows: methods
                .iter()
                .zip(metrics)
                .map(|(name, m)| Score::new(name, m))
                .collect(),
        }
    }

    /// Written atomically as pretty JSON.
    pub fn write(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).expect("plain data");
        write_atomic(path, format!("{text}\n").as_bytes())
    }
}
