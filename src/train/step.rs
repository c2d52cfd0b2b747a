//! One training step of the DTP ResNet-18 (forward in training mode, MSE
//! loss, backward, Adam), on the device or on the CPU references, behind one
//! type: `Trainer`. `dtp train step` and `dtp train` both use it.

use super::cpu::CpuOps;
use super::gpu::GpuOps;
use super::graph::{BnMode, Graph, TrainOps};
use crate::error::{Error, Result};
use crate::models::resnet18::OUTPUTS;
use crate::models::ResNet18;
use crate::ops::train::adam::AdamConfig;
use crate::ops::Backend;
use crate::tensor::Tensor;

#[derive(Clone, Debug)]
pub struct StepConfig {
    pub bn: BnMode,
    pub adam: AdamConfig,
    /// Running-statistics momentum (PyTorch's 0.1).
    pub momentum: f64,
}

impl Default for StepConfig {
    fn default() -> Self {
        StepConfig {
            bn: BnMode::Partial,
            adam: AdamConfig::default(),
            momentum: 0.1,
        }
    }
}

/// Adam's state: the step count and the moments of every trained tensor,
/// under the model's tensor names.
#[derive(Clone, Debug)]
pub struct AdamState {
    pub step: u64,
    pub m: Vec<(String, Tensor)>,
    pub v: Vec<(String, Tensor)>,
}

/// Where a trainer's slots and moments live (DTP's and FPL's).
pub(super) enum Engine<'g> {
    Cpu(CpuOps),
    Gpu(GpuOps<'g>),
}

impl Engine<'_> {
    /// Every slot's value, on the host.
    pub(super) fn slot_values(&self) -> Result<Vec<Tensor>> {
        match self {
            Engine::Cpu(c) => Ok(c.slots.clone()),
            Engine::Gpu(g) => g.slots.iter().map(|t| g.gpu().download(t)).collect(),
        }
    }

    pub(super) fn slot_shape(&self, slot: usize) -> Vec<usize> {
        match self {
            Engine::Cpu(c) => c.slots[slot].shape().to_vec(),
            Engine::Gpu(g) => g.slots[slot].shape.clone(),
        }
    }

    /// Adam's first (`first`) or second moment of `slot`.
    pub(super) fn set_moment(&mut self, first: bool, slot: usize, value: &Tensor) -> Result<()> {
        match self {
            Engine::Cpu(c) => {
                let dst = if first { &mut c.m } else { &mut c.v };
                dst[slot] = Some(value.clone());
            }
            Engine::Gpu(g) => {
                let t = g.gpu().upload(value)?;
                let dst = if first { &mut g.m } else { &mut g.v };
                dst[slot] = Some(t);
            }
        }
        Ok(())
    }

    pub(super) fn set_lr(&mut self, lr: f64) {
        match self {
            Engine::Cpu(c) => c.adam.lr = lr,
            Engine::Gpu(g) => g.adam.lr = lr,
        }
    }
}

pub struct Trainer<'g> {
    graph: Graph,
    /// Geometry and layer structure the slots are put back into.
    template: ResNet18,
    engine: Engine<'g>,
    config: StepConfig,
    /// Adam steps taken so far.
    step: u64,
    /// Most samples per device slice; `None`: as many as the adapter's
    /// largest storage binding holds.
    max_slice: Option<usize>,
}

impl<'g> Trainer<'g> {
    /// A trainer starting from `model` with fresh Adam moments.
    pub fn new(backend: Backend<'g>, model: &ResNet18, config: StepConfig) -> Result<Self> {
        let (graph, values) = Graph::new(model, config.bn);
        let engine = match backend {
            Backend::Cpu => {
                let zeros = |i: usize| graph.trained[i].then(|| Tensor::zeros(values[i].shape()));
                Engine::Cpu(CpuOps {
                    m: (0..values.len()).map(zeros).collect(),
                    v: (0..values.len()).map(zeros).collect(),
                    slots: values,
                    adam: config.adam,
                })
            }
            Backend::Gpu(gpu) => Engine::Gpu(GpuOps::new(
                gpu,
                &graph.convs(),
                &[],
                &graph.trained,
                &values,
                config.adam,
            )?),
        };
        Ok(Trainer {
            graph,
            template: model.clone(),
            engine,
            config,
            step: 0,
            max_slice: None,
        })
    }

    /// Continue with saved Adam state: every trained tensor's moments must be
    /// there, under its name and with its shape.
    pub fn with_state(
        backend: Backend<'g>,
        model: &ResNet18,
        state: AdamState,
        config: StepConfig,
    ) -> Result<Self> {
        let mut t = Self::new(backend, model, config)?;
        t.step = state.step;
        for (which, moments) in [("m", &state.m), ("v", &state.v)] {
            let extra: Vec<&str> = moments
                .iter()
                .map(|(n, _)| n.as_str())
                .filter(|n| !t.trained_names().iter().any(|k| k == n))
                .collect();
            if !extra.is_empty() {
                return Err(Error::Invalid(format!(
                    "Adam state has moments `adam.{which}.{}` for tensors this batch-norm mode ({}) does not train",
                    extra.join("`, `"),
                    t.config.bn.name()
                )));
            }
            for slot in 0..t.graph.names.len() {
                if !t.graph.trained[slot] {
                    continue;
                }
                let name = &t.graph.names[slot];
                let value = moments
                    .iter()
                    .find(|(n, _)| n == name)
                    .map(|(_, v)| v)
                    .ok_or_else(|| {
                        Error::Invalid(format!("Adam state lacks `adam.{which}.{name}`"))
                    })?;
                let want = t.engine.slot_shape(slot);
                if value.shape() != want.as_slice() {
                    return Err(Error::Invalid(format!(
                        "Adam state `adam.{which}.{name}` has shape {:?}, the tensor {want:?}",
                        value.shape()
                    )));
                }
                t.engine.set_moment(which == "m", slot, value)?;
            }
        }
        Ok(t)
    }

    fn check_batch(&self, input: &Tensor, target: Option<&Tensor>) -> Result<()> {
        let channels = self.graph.in_channels();
        let n = match input.shape() {
            [n, c, h, w] if *n > 0 && *c == channels && *h > 0 && *w > 0 => *n,
            s => {
                return Err(Error::Invalid(format!(
                    "training input must be [N, {channels}, H, W] (the model's input channels), got {s:?}"
                )))
            }
        };
        if let Some(i) = input.first_non_finite() {
            return Err(Error::Invalid(format!(
                "training input has a non-finite value at {:?}",
                input.unravel(i)
            )));
        }
        if let Some(t) = target {
            if t.shape() != [n, OUTPUTS] {
                return Err(Error::Invalid(format!(
                    "training target must be [{n}, {OUTPUTS}] for {n} inputs, got {:?}",
                    t.shape()
                )));
            }
            if let Some(i) = t.first_non_finite() {
                return Err(Error::Invalid(format!(
                    "training target has a non-finite value at {:?}",
                    t.unravel(i)
                )));
            }
        }
        Ok(())
    }

    /// `step` on the device with every dispatch timed on its own, labelled
    /// by layer and phase (`dtp bench train --profile`): the loss and the
    /// times. Slower than `step`; for finding hot spots.
    pub fn step_profiled(
        &mut self,
        input: &Tensor,
        target: &Tensor,
    ) -> Result<(f64, Vec<crate::engine::StepTime>)> {
        self.run_step(input, target, true)
    }

    /// One Adam step on `input` `[N, 2m, H, W]` and `target` `[N, 30]`;
    /// returns the MSE loss before the update.
    pub fn step(&mut self, input: &Tensor, target: &Tensor) -> Result<f64> {
        self.run_step(input, target, false).map(|(loss, _)| loss)
    }

    /// `step`, its dispatches timed one by one when `profiled` (device only).
    fn run_step(
        &mut self,
        input: &Tensor,
        target: &Tensor,
        profiled: bool,
    ) -> Result<(f64, Vec<crate::engine::StepTime>)> {
        self.check_batch(input, Some(target))?;
        let step = self.step + 1;
        let momentum = self.config.momentum;
        let (loss, times) = match &mut self.engine {
            Engine::Cpu(_) if profiled => {
                return Err(Error::Invalid(
                    "a profiled training step runs on the device (--backend gpu)".into(),
                ))
            }
            Engine::Cpu(ops) => {
                let loss = self.graph.train_step(ops, input, target, step, momentum)?;
                (loss.data()[0], Vec::new())
            }
            Engine::Gpu(ops) => {
                let (x, t) = ops.upload_batch(input, target, self.max_slice)?;
                ops.begin()?;
                let loss = self.graph.train_step(ops, &x, &t, step, momentum)?;
                let (out, times) = if profiled {
                    ops.finish_profiled(&[&loss[0]])?
                } else {
                    (ops.finish(&[&loss[0]])?, Vec::new())
                };
                (out[0].data()[0], times)
            }
        };
        if !loss.is_finite() {
            return Err(Error::Invalid(format!(
                "the loss became {loss} at step {step}; lower the learning rate"
            )));
        }
        self.step = step;
        Ok((loss as f64, times))
    }

    /// The training-mode loss at the current weights, without a backward
    /// pass or an update (running statistics of training-mode norms update).
    pub fn loss(&mut self, input: &Tensor, target: &Tensor) -> Result<f64> {
        self.check_batch(input, Some(target))?;
        let momentum = self.config.momentum;
        let graph = &self.graph;
        let loss = match &mut self.engine {
            Engine::Cpu(ops) => {
                let (y, _) = graph.forward_train(ops, input, momentum)?;
                ops.mse(&y, target)?.0
            }
            Engine::Gpu(ops) => {
                let (x, t) = ops.upload_batch(input, target, self.max_slice)?;
                ops.begin()?;
                let (y, _) = graph.forward_train(ops, &x, momentum)?;
                let (loss, _) = ops.mse(&y, &t)?;
                ops.finish(&[&loss[0]])?.remove(0)
            }
        };
        Ok(loss.data()[0] as f64)
    }

    /// The loss and the gradient of every trained tensor at the current
    /// weights, without updating them (running statistics of training-mode
    /// norms do update, as in any training forward).
    pub fn loss_and_gradients(
        &mut self,
        input: &Tensor,
        target: &Tensor,
    ) -> Result<(f64, Vec<(String, Tensor)>)> {
        self.check_batch(input, Some(target))?;
        let momentum = self.config.momentum;
        let graph = &self.graph;
        let (loss, grads) = match &mut self.engine {
            Engine::Cpu(ops) => {
                let (y, saved) = graph.forward_train(ops, input, momentum)?;
                let (loss, dy) = ops.mse(&y, target)?;
                (loss, graph.backward(ops, saved, &dy)?)
            }
            Engine::Gpu(ops) => {
                let (x, t) = ops.upload_batch(input, target, self.max_slice)?;
                ops.begin()?;
                let (y, saved) = graph.forward_train(ops, &x, momentum)?;
                let (loss, dy) = ops.mse(&y, &t)?;
                let grads = graph.backward(ops, saved, &dy)?;
                let mut outs: Vec<&crate::engine::GpuTensor> = vec![&loss[0]];
                outs.extend(grads.iter().map(|(_, g)| &g[0]));
                let mut host = ops.finish(&outs)?.into_iter();
                let loss = host.next().expect("the loss");
                let grads = grads.iter().map(|(s, _)| *s).zip(host).collect();
                (loss, grads)
            }
        };
        let named = grads
            .into_iter()
            .map(|(slot, g)| (graph.names[slot].clone(), g))
            .collect();
        Ok((loss.data()[0] as f64, named))
    }

    /// Hold at most `rows` samples per device slice (the default is what
    /// the adapter's largest storage binding holds). The result is the same
    /// batch's step whatever the slicing; tests use small slices to show it.
    pub fn set_max_slice(&mut self, rows: usize) {
        self.max_slice = Some(rows.max(1));
    }

    /// Adam steps taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    pub fn set_lr(&mut self, lr: f64) {
        self.config.adam.lr = lr;
        self.engine.set_lr(lr);
    }

    pub fn config(&self) -> &StepConfig {
        &self.config
    }

    /// Eval-mode forward (running statistics everywhere): `[N, 30]`.
    pub fn predict(&mut self, input: &Tensor) -> Result<Tensor> {
        self.check_batch(input, None)?;
        match &mut self.engine {
            Engine::Cpu(ops) => self.graph.forward_eval(ops, input),
            Engine::Gpu(ops) => {
                let x = ops.upload_slices(input, self.max_slice)?;
                ops.begin()?;
                let y = self.graph.forward_eval(ops, &x)?;
                let parts = ops.finish(&y.iter().collect::<Vec<_>>())?;
                let data = parts.into_iter().flat_map(|t| t.into_data()).collect();
                Tensor::new(vec![input.shape()[0], OUTPUTS], data)
            }
        }
    }

    /// The current weights and running statistics.
    pub fn model(&self) -> Result<ResNet18> {
        Ok(self
            .graph
            .to_model(&self.template, self.engine.slot_values()?))
    }

    pub fn adam_state(&self) -> Result<AdamState> {
        let mut state = AdamState {
            step: self.step,
            m: Vec::new(),
            v: Vec::new(),
        };
        for slot in 0..self.graph.names.len() {
            let (m, v) = match &self.engine {
                Engine::Cpu(c) => (c.m[slot].clone(), c.v[slot].clone()),
                Engine::Gpu(g) => (
                    g.m[slot]
                        .as_ref()
                        .map(|t| g.gpu().download(t))
                        .transpose()?,
                    g.v[slot]
                        .as_ref()
                        .map(|t| g.gpu().download(t))
                        .transpose()?,
                ),
            };
            let name = &self.graph.names[slot];
            if let (Some(m), Some(v)) = (m, v) {
                state.m.push((name.clone(), m));
                state.v.push((name.clone(), v));
            }
        }
        Ok(state)
    }

    /// Names of the tensors this BN mode trains, in state-dict order.
    pub fn trained_names(&self) -> Vec<String> {
        self.graph
            .names
            .iter()
            .zip(&self.graph.trained)
            .filter(|(_, &t)| t)
            .map(|(n, _)| n.clone())
            .collect()
    }
}
