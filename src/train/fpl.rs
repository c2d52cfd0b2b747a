//! Training FPL (docs/fpl.md): the network's one forward
//! (`FplNet::forward`) run over `TrainOps`, keeping what backward needs,
//! the backward pass written once beside it, Adam with coupled L2 decay on
//! every weight, bias and batch-norm affine, and `FplTrainer`, the step on
//! the device or on the CPU references, with its state saved and restored
//! so that a resumed run continues exactly.
//!
//! Every batch norm trains on batch statistics (Chainer's train mode);
//! inference uses the running statistics (momentum `FPL_BN_MOMENTUM`).

use std::collections::HashMap;
use std::path::Path;

use super::cpu::CpuOps;
use super::gpu::GpuOps;
use super::graph::{BnLayer, ConvLayer, DeconvLayer, TrainOps};
use super::step::{AdamState, Engine};
use crate::engine::StepTime;
use crate::error::{Error, Result};
use crate::models::fpl::{
    input_4d, prepare_inputs, Fpl, FplForward, FplLayer, FplNet, ENCODER_WIDTHS, FPL_BN_MOMENTUM,
    FPL_OUT, FPL_PRED,
};
use crate::models::weights::Weights;
use crate::ops::nn::batch_norm::BnEpilogue;
use crate::ops::train::adam::AdamConfig;
use crate::ops::train::batch_norm::BnBatchStats;
use crate::ops::Backend;
use crate::tensor::Tensor;

/// FPL's optimiser as the brief and Chainer's defaults set it: Adam, lr
/// 1e-3, betas 0.9 / 0.999, eps 1e-8 (Chainer's `Adam` default), L2 decay
/// 1e-4 added to the gradient (Chainer's `WeightDecay` hook, torch's Adam
/// `weight_decay`).
pub const FPL_ADAM: AdamConfig = AdamConfig {
    lr: 1e-3,
    beta1: 0.9,
    beta2: 0.999,
    eps: 1e-8,
    weight_decay: 1e-4,
};

/// FPL over parameter slots (the weights file's order and names).
pub struct FplGraph {
    net: FplNet<ConvLayer, BnLayer, DeconvLayer>,
    /// Slot names (the weights file's) and whether Adam updates them.
    pub names: Vec<String>,
    pub trained: Vec<bool>,
}

struct Slots {
    names: Vec<String>,
    trained: Vec<bool>,
    convs: usize,
    deconvs: usize,
}

impl Slots {
    fn push(&mut self, name: String, trained: bool) -> usize {
        self.names.push(name);
        self.trained.push(trained);
        self.names.len() - 1
    }
}

impl FplGraph {
    /// The graph of `model` and the initial value of every slot (in
    /// `Fpl::layer_tensors` order, which `FplNet::map` gives both).
    pub fn new(model: &Fpl) -> Result<(FplGraph, Vec<Tensor>)> {
        let mut s = Slots {
            names: Vec::new(),
            trained: Vec::new(),
            convs: 0,
            deconvs: 0,
        };
        let net = model.net.map(
            &mut s,
            |s, l, _| {
                let p = l.layer_path();
                let c = ConvLayer {
                    name: p.clone(),
                    index: s.convs,
                    weight: s.push(format!("{p}.weight"), true),
                    bias: Some(s.push(format!("{p}.bias"), true)),
                    stride: 1,
                    pad: 0,
                };
                s.convs += 1;
                Ok(c)
            },
            |s, l, _| {
                let p = l.layer_path();
                let d = DeconvLayer {
                    name: p.clone(),
                    index: s.deconvs,
                    weight: s.push(format!("{p}.weight"), true),
                    bias: s.push(format!("{p}.bias"), true),
                    stride: 1,
                    pad: 0,
                };
                s.deconvs += 1;
                Ok(d)
            },
            |s, l, n| {
                let p = l.norm_path();
                Ok(BnLayer {
                    gamma: s.push(format!("{p}.weight"), true),
                    beta: s.push(format!("{p}.bias"), true),
                    mean: s.push(format!("{p}.running_mean"), false),
                    var: s.push(format!("{p}.running_var"), false),
                    train: true,
                    eps: n.eps,
                })
            },
        )?;
        let values: Vec<Tensor> = model
            .layer_tensors()
            .into_iter()
            .map(|(_, t)| t.clone())
            .collect();
        debug_assert_eq!(values.len(), s.names.len());
        Ok((
            FplGraph {
                net,
                names: s.names,
                trained: s.trained,
            },
            values,
        ))
    }

    fn convs(&self) -> Vec<&ConvLayer> {
        let mut out: Vec<&ConvLayer> = self
            .net
            .encoders
            .iter()
            .flatten()
            .map(|s| &s.layer)
            .collect();
        out.extend(self.net.fusion.iter().map(|s| &s.layer));
        out.push(&self.net.head);
        out.sort_by_key(|c| c.index);
        out
    }

    fn deconvs(&self) -> Vec<&DeconvLayer> {
        self.net.decoder.iter().map(|s| &s.layer).collect()
    }
}

/// What backward needs of one layer-norm-ReLU stage.
struct StageSaved<T> {
    input: T,
    /// The layer's output, the norm's input.
    pre: T,
    stats: Option<BnBatchStats<T>>,
    /// After the ReLU.
    out: T,
}

/// `FplForward` over a `TrainOps` backend: with `momentum`, batch
/// statistics and everything backward reads kept; without, running
/// statistics and nothing kept.
struct Recording<'o, O: TrainOps> {
    ops: &'o mut O,
    momentum: Option<f64>,
    /// Stages in forward order (encoders, fusion, decoder).
    stages: Vec<StageSaved<O::T>>,
    head_input: Option<O::T>,
}

impl<O: TrainOps> Recording<'_, O> {
    fn norm_relu(&mut self, bn: &BnLayer, x: &O::T, pre: O::T) -> Result<O::T> {
        // The ReLU in the norm's pass over memory.
        let e = BnEpilogue {
            relu: true,
            ..BnEpilogue::default()
        };
        let (out, stats) = match self.momentum {
            Some(m) => {
                let (y, s) = self.ops.bn_train(bn, &pre, m, e)?;
                (y, Some(s))
            }
            None => (self.ops.bn_eval(bn, &pre, e)?, None),
        };
        if self.momentum.is_some() {
            self.stages.push(StageSaved {
                input: x.clone(),
                pre,
                stats,
                out: out.clone(),
            });
        }
        Ok(out)
    }
}

impl<O: TrainOps> FplForward for Recording<'_, O> {
    type T = O::T;
    type Conv = ConvLayer;
    type Norm = BnLayer;
    type Deconv = DeconvLayer;

    fn conv_norm_relu(
        &mut self,
        _: FplLayer,
        c: &ConvLayer,
        n: &BnLayer,
        x: &O::T,
    ) -> Result<O::T> {
        let pre = self.ops.conv(c, x)?;
        self.norm_relu(n, x, pre)
    }

    fn deconv_norm_relu(
        &mut self,
        _: FplLayer,
        d: &DeconvLayer,
        n: &BnLayer,
        x: &O::T,
    ) -> Result<O::T> {
        let pre = self.ops.deconv(d, x)?;
        self.norm_relu(n, x, pre)
    }

    fn concat(&mut self, parts: &[O::T]) -> Result<O::T> {
        self.ops.concat(parts)
    }

    fn head(&mut self, c: &ConvLayer, x: &O::T) -> Result<O::T> {
        if self.momentum.is_some() {
            self.head_input = Some(x.clone());
        }
        self.ops.conv(c, x)
    }
}

/// A stage's backward from the gradient of its output (after the ReLU):
/// the gradient of its input when `input_grad`; parameter gradients pushed.
fn stage_backward<O: TrainOps>(
    ops: &mut O,
    layer: Layer<'_>,
    bn: &BnLayer,
    saved: StageSaved<O::T>,
    dy: &O::T,
    input_grad: bool,
    grads: &mut Vec<(usize, O::T)>,
) -> Result<Option<O::T>> {
    let dsum = ops.relu_backward(&saved.out, dy)?;
    let stats = saved
        .stats
        .as_ref()
        .ok_or_else(|| Error::Invalid("backward without a training forward".into()))?;
    let (dpre, dgamma, dbeta) = ops.bn_train_backward(bn, &saved.pre, &dsum, stats)?;
    grads.push((bn.gamma, dgamma));
    grads.push((bn.beta, dbeta));
    let (g, weight, bias) = match layer {
        Layer::Conv(c) => (
            ops.conv_backward(c, &saved.input, &dpre, input_grad)?,
            c.weight,
            c.bias,
        ),
        Layer::Deconv(d) => (
            ops.deconv_backward(d, &saved.input, &dpre)?,
            d.weight,
            Some(d.bias),
        ),
    };
    grads.push((weight, g.dw));
    if let (Some(slot), Some(db)) = (bias, g.db) {
        grads.push((slot, db));
    }
    Ok(g.dx)
}

enum Layer<'a> {
    Conv(&'a ConvLayer),
    Deconv(&'a DeconvLayer),
}

/// Saved activations of a training forward.
pub struct FplSaved<T> {
    stages: Vec<StageSaved<T>>,
    head_input: Option<T>,
}

impl FplGraph {
    /// Forward in training mode: `[N, 2, 1, 15]` and what backward needs.
    pub fn forward_train<O: TrainOps>(
        &self,
        ops: &mut O,
        inputs: &[O::T],
        momentum: f64,
    ) -> Result<(O::T, FplSaved<O::T>)> {
        let mut run = Recording {
            ops,
            momentum: Some(momentum),
            stages: Vec::new(),
            head_input: None,
        };
        let y = self.net.forward(&mut run, inputs)?;
        Ok((
            y,
            FplSaved {
                stages: run.stages,
                head_input: run.head_input,
            },
        ))
    }

    /// Forward with running statistics everywhere (inference).
    pub fn forward_eval<O: TrainOps>(&self, ops: &mut O, inputs: &[O::T]) -> Result<O::T> {
        let mut run = Recording {
            ops,
            momentum: None,
            stages: Vec::new(),
            head_input: None,
        };
        self.net.forward(&mut run, inputs)
    }

    /// Backward from `dy` (`[N, 2, 1, 15]`): (slot, gradient) for every
    /// trained slot. Walks `FplNet::forward`'s order in reverse.
    pub fn backward<O: TrainOps>(
        &self,
        ops: &mut O,
        saved: FplSaved<O::T>,
        dy: &O::T,
    ) -> Result<Vec<(usize, O::T)>> {
        let missing = || Error::Invalid("backward without a training forward".into());
        let mut grads = Vec::new();
        let head = &self.net.head;
        let x = saved.head_input.ok_or_else(missing)?;
        let g = ops.conv_backward(head, &x, dy, true)?;
        grads.push((head.weight, g.dw));
        if let (Some(slot), Some(db)) = (head.bias, g.db) {
            grads.push((slot, db));
        }
        let mut dh = g.dx.ok_or_else(missing)?;
        let mut stages = saved.stages;
        let mut pop = || stages.pop().ok_or_else(missing);
        for st in self.net.decoder.iter().rev() {
            let s = pop()?;
            dh = stage_backward(
                ops,
                Layer::Deconv(&st.layer),
                &st.bn,
                s,
                &dh,
                true,
                &mut grads,
            )?
            .ok_or_else(missing)?;
        }
        for st in self.net.fusion.iter().rev() {
            let s = pop()?;
            dh = stage_backward(
                ops,
                Layer::Conv(&st.layer),
                &st.bn,
                s,
                &dh,
                true,
                &mut grads,
            )?
            .ok_or_else(missing)?;
        }
        // The concatenation's backward: each stream's part of the gradient.
        let streams = self.net.encoders.len();
        let width = ENCODER_WIDTHS[ENCODER_WIDTHS.len() - 1];
        let mut parts = Vec::new();
        if streams == 1 {
            parts.push(dh);
        } else {
            for s in 0..streams {
                parts.push(ops.slice_channels(&dh, s * width, width)?);
            }
        }
        // Stages were saved encoder by encoder; pop the last encoder first.
        for (enc, d) in self.net.encoders.iter().zip(parts).rev() {
            let mut d = d;
            for (i, st) in enc.iter().enumerate().rev() {
                let s = pop()?;
                // The network input needs no gradient.
                if let Some(dx) = stage_backward(
                    ops,
                    Layer::Conv(&st.layer),
                    &st.bn,
                    s,
                    &d,
                    i > 0,
                    &mut grads,
                )? {
                    d = dx;
                }
            }
        }
        Ok(grads)
    }

    /// One training step: forward, MSE, backward, Adam on every trained
    /// slot. The loss tensor (one element, before the update).
    pub fn train_step<O: TrainOps>(
        &self,
        ops: &mut O,
        inputs: &[O::T],
        target: &O::T,
        step: u64,
    ) -> Result<O::T> {
        let (y, saved) = self.forward_train(ops, inputs, FPL_BN_MOMENTUM)?;
        let (loss, dy) = ops.mse(&y, target)?;
        let grads = self.backward(ops, saved, &dy)?;
        for (slot, g) in &grads {
            debug_assert!(self.trained[*slot], "{} is not trained", self.names[*slot]);
            ops.adam(*slot, g, step)?;
        }
        Ok(loss)
    }
}

/// Training FPL, on the device or the CPU references.
pub struct FplTrainer<'g> {
    graph: FplGraph,
    /// Streams, target and normalisation the slots are put back with.
    template: Fpl,
    engine: Engine<'g>,
    adam: AdamConfig,
    /// Adam steps taken so far.
    step: u64,
}

/// The format tag of `FplTrainer::save_state`'s file.
const STATE_FORMAT: &str = "dtp-fpl-train-state-1";

impl<'g> FplTrainer<'g> {
    /// A trainer starting from `model` with fresh Adam moments.
    pub fn new(backend: Backend<'g>, model: &Fpl, adam: AdamConfig) -> Result<Self> {
        let (graph, values) = FplGraph::new(model)?;
        let engine = match backend {
            Backend::Cpu => {
                let zeros = |i: usize| graph.trained[i].then(|| Tensor::zeros(values[i].shape()));
                Engine::Cpu(CpuOps {
                    m: (0..values.len()).map(zeros).collect(),
                    v: (0..values.len()).map(zeros).collect(),
                    slots: values,
                    adam,
                })
            }
            Backend::Gpu(gpu) => Engine::Gpu(GpuOps::new(
                gpu,
                &graph.convs(),
                &graph.deconvs(),
                &graph.trained,
                &values,
                adam,
            )?),
        };
        Ok(FplTrainer {
            graph,
            template: model.clone(),
            engine,
            adam,
            step: 0,
        })
    }

    /// `[N, D, 10]` per stream and, for a step, `[N, 2, 15]`: N.
    fn check_batch(&self, inputs: &[Tensor], target: Option<&Tensor>) -> Result<usize> {
        let n = prepare_inputs(self.template.streams(), inputs)?;
        if let Some(t) = target {
            if t.shape() != [n, FPL_OUT, FPL_PRED] {
                return Err(Error::Invalid(format!(
                    "FPL training target must be [{n}, {FPL_OUT}, {FPL_PRED}] for {n} inputs, got {:?}",
                    t.shape()
                )));
            }
            if let Some(i) = t.first_non_finite() {
                return Err(Error::Invalid(format!(
                    "FPL training target has a non-finite value at {:?}",
                    t.unravel(i)
                )));
            }
        }
        Ok(n)
    }

    /// One Adam step on one `[N, D, 10]` tensor per stream (the model's
    /// streams, in order) and the target `[N, 2, 15]`: the MSE loss before
    /// the update.
    pub fn step(&mut self, inputs: &[Tensor], target: &Tensor) -> Result<f64> {
        self.run_step(inputs, target, false).map(|(loss, _)| loss)
    }

    /// `step` on the device with every dispatch timed on its own, labelled
    /// by layer and phase: the loss and the times. Slower than `step`; for
    /// finding hot spots (examples/fpl_step_times.rs --profile).
    pub fn step_profiled(
        &mut self,
        inputs: &[Tensor],
        target: &Tensor,
    ) -> Result<(f64, Vec<StepTime>)> {
        self.run_step(inputs, target, true)
    }

    fn run_step(
        &mut self,
        inputs: &[Tensor],
        target: &Tensor,
        profiled: bool,
    ) -> Result<(f64, Vec<StepTime>)> {
        let n = self.check_batch(inputs, Some(target))?;
        let xs = inputs.iter().map(input_4d).collect::<Result<Vec<_>>>()?;
        let target = target.clone().reshape(&[n, FPL_OUT, 1, FPL_PRED])?;
        let step = self.step + 1;
        let (loss, times) = match &mut self.engine {
            Engine::Cpu(_) if profiled => {
                return Err(Error::Invalid(
                    "a profiled training step runs on the device".into(),
                ))
            }
            Engine::Cpu(ops) => (
                self.graph.train_step(ops, &xs, &target, step)?.data()[0],
                Vec::new(),
            ),
            Engine::Gpu(ops) => {
                let xs = xs
                    .iter()
                    .map(|x| ops.upload_whole(x))
                    .collect::<Result<Vec<_>>>()?;
                let t = ops.upload_whole(&target)?;
                ops.begin()?;
                let loss = self.graph.train_step(ops, &xs, &t, step)?;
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
                "the FPL loss became {loss} at step {step}; lower the learning rate"
            )));
        }
        self.step = step;
        Ok((loss as f64, times))
    }

    /// The loss and the gradient of every trained tensor (under the weights
    /// file's names, in the trainer's height-1 shapes) at the current
    /// weights, without updating them; the running statistics do update, as
    /// in any training forward. Where a parity failure starts.
    pub fn loss_and_gradients(
        &mut self,
        inputs: &[Tensor],
        target: &Tensor,
    ) -> Result<(f64, Vec<(String, Tensor)>)> {
        let n = self.check_batch(inputs, Some(target))?;
        let xs = inputs.iter().map(input_4d).collect::<Result<Vec<_>>>()?;
        let target = target.clone().reshape(&[n, FPL_OUT, 1, FPL_PRED])?;
        let graph = &self.graph;
        let (loss, grads) = match &mut self.engine {
            Engine::Cpu(ops) => {
                let (y, saved) = graph.forward_train(ops, &xs, FPL_BN_MOMENTUM)?;
                let (loss, dy) = ops.mse(&y, &target)?;
                (loss, graph.backward(ops, saved, &dy)?)
            }
            Engine::Gpu(ops) => {
                let xs = xs
                    .iter()
                    .map(|x| ops.upload_whole(x))
                    .collect::<Result<Vec<_>>>()?;
                let t = ops.upload_whole(&target)?;
                ops.begin()?;
                let (y, saved) = graph.forward_train(ops, &xs, FPL_BN_MOMENTUM)?;
                let (loss, dy) = ops.mse(&y, &t)?;
                let grads = graph.backward(ops, saved, &dy)?;
                let mut outs = vec![&loss[0]];
                outs.extend(grads.iter().map(|(_, g)| &g[0]));
                let mut host = ops.finish(&outs)?.into_iter();
                let loss = host.next().expect("the loss");
                (loss, grads.iter().map(|(s, _)| *s).zip(host).collect())
            }
        };
        let named = grads
            .into_iter()
            .map(|(slot, g)| (graph.names[slot].clone(), g))
            .collect();
        Ok((loss.data()[0] as f64, named))
    }

    /// Eval-mode forward (running statistics): `[N, 2, 15]`.
    pub fn predict(&mut self, inputs: &[Tensor]) -> Result<Tensor> {
        let n = self.check_batch(inputs, None)?;
        let xs = inputs.iter().map(input_4d).collect::<Result<Vec<_>>>()?;
        let y = match &mut self.engine {
            Engine::Cpu(ops) => self.graph.forward_eval(ops, &xs)?,
            Engine::Gpu(ops) => {
                let xs = xs
                    .iter()
                    .map(|x| ops.upload_whole(x))
                    .collect::<Result<Vec<_>>>()?;
                ops.begin()?;
                let y = self.graph.forward_eval(ops, &xs)?;
                ops.finish(&[&y[0]])?.remove(0)
            }
        };
        y.reshape(&[n, FPL_OUT, FPL_PRED])
    }

    /// Adam steps taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    pub fn lr(&self) -> f64 {
        self.adam.lr
    }

    /// The learning rate of the next steps (a schedule is the caller's).
    pub fn set_lr(&mut self, lr: f64) {
        self.adam.lr = lr;
        self.engine.set_lr(lr);
    }

    /// The current weights and running statistics, with the model's
    /// streams, target and normalisation.
    pub fn to_model(&self) -> Result<Fpl> {
        self.template.with_layer_tensors(self.engine.slot_values()?)
    }

    /// Adam's state under the weights file's tensor names, moments in the
    /// trainer's (height-1, 4-D) shapes.
    pub fn adam_state(&self) -> Result<AdamState> {
        let mut state = AdamState {
            step: self.step,
            m: Vec::new(),
            v: Vec::new(),
        };
        for (slot, name) in self.graph.names.iter().enumerate() {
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
            if let (Some(m), Some(v)) = (m, v) {
                state.m.push((name.clone(), m));
                state.v.push((name.clone(), v));
            }
        }
        Ok(state)
    }

    /// Continue from `model` with saved Adam state: every trained tensor's
    /// moments must be there, under its name, with its number of elements.
    pub fn with_state(
        backend: Backend<'g>,
        model: &Fpl,
        adam: AdamConfig,
        state: &AdamState,
    ) -> Result<Self> {
        let mut t = Self::new(backend, model, adam)?;
        t.step = state.step;
        for (first, moments, which) in [(true, &state.m, "m"), (false, &state.v, "v")] {
            let mut map: HashMap<&str, &Tensor> =
                moments.iter().map(|(n, t)| (n.as_str(), t)).collect();
            for slot in 0..t.graph.names.len() {
                if !t.graph.trained[slot] {
                    continue;
                }
                let name = t.graph.names[slot].clone();
                let value = map.remove(name.as_str()).ok_or_else(|| {
                    Error::Invalid(format!("FPL Adam state lacks `adam.{which}.{name}`"))
                })?;
                let shape = t.engine.slot_shape(slot);
                let value = value.clone().reshape(&shape).map_err(|_| {
                    Error::Invalid(format!(
                        "FPL Adam state `adam.{which}.{name}` has shape {:?}, the tensor {shape:?}",
                        value.shape()
                    ))
                })?;
                t.engine.set_moment(first, slot, &value)?;
            }
            if let Some(extra) = map.keys().next() {
                return Err(Error::Invalid(format!(
                    "FPL Adam state has `adam.{which}.{extra}`, which this model does not have"
                )));
            }
        }
        Ok(t)
    }

    /// Write the model, Adam's moments (`adam.m.<name>`, `adam.v.<name>`
    /// in the weights file's shapes) and step, the Adam settings (exact f64
    /// text) and `extra` metadata (the run loop's own), atomically. The file
    /// is also an FPL weights file for everything but `Fpl::load`'s check
    /// of unused tensors.
    pub fn save_state(&self, path: &Path, extra: &[(&str, String)]) -> Result<()> {
        let model = self.to_model()?;
        let mut tensors = model.named_tensors();
        let shapes: HashMap<String, Vec<usize>> = tensors
            .iter()
            .map(|(n, t)| (n.clone(), t.shape().to_vec()))
            .collect();
        let adam = self.adam_state()?;
        for (which, moments) in [("m", &adam.m), ("v", &adam.v)] {
            for (name, t) in moments {
                let t = t.clone().reshape(&shapes[name])?;
                tensors.push((format!("adam.{which}.{name}"), t));
            }
        }
        let mut meta = model.metadata();
        let a = &self.adam;
        for (k, v) in [
            ("format", STATE_FORMAT.to_string()),
            ("adam_step", self.step.to_string()),
            ("adam_lr", a.lr.to_string()),
            ("adam_beta1", a.beta1.to_string()),
            ("adam_beta2", a.beta2.to_string()),
            ("adam_eps", a.eps.to_string()),
            ("adam_weight_decay", a.weight_decay.to_string()),
        ] {
            meta.insert(k.to_string(), v);
        }
        for (k, v) in extra {
            meta.insert(k.to_string(), v.clone());
        }
        let refs: Vec<(String, &Tensor)> = tensors.iter().map(|(n, t)| (n.clone(), t)).collect();
        super::checkpoint::save_tensors(path, &refs, meta)
    }

    /// A trainer continuing `save_state`'s file exactly (weights, running
    /// statistics, moments, step, lr and Adam settings), and the file's
    /// metadata for the run loop's own keys.
    pub fn restore(
        backend: Backend<'g>,
        path: &Path,
    ) -> Result<(FplTrainer<'g>, HashMap<String, String>)> {
        let w = Weights::open(path)?;
        let meta = w.metadata().clone();
        if meta.get("format").map(String::as_str) != Some(STATE_FORMAT) {
            return Err(Error::file(
                path,
                format!("not an FPL training state (metadata format {STATE_FORMAT} missing)"),
            ));
        }
        let model = Fpl::from_weights(&w)?;
        let num = |k: &str| -> Result<f64> {
            meta.get(k)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| Error::file(path, format!("metadata `{k}` missing or not a number")))
        };
        let adam = AdamConfig {
            lr: num("adam_lr")?,
            beta1: num("adam_beta1")?,
            beta2: num("adam_beta2")?,
            eps: num("adam_eps")?,
            weight_decay: num("adam_weight_decay")?,
        };
        let step: u64 = meta
            .get("adam_step")
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| Error::file(path, "metadata `adam_step` missing or not a count"))?;
        let (mut m, mut v) = (Vec::new(), Vec::new());
        let mut names: Vec<&str> = w.keys().collect();
        names.sort_unstable();
        for name in names {
            if let Some(n) = name.strip_prefix("adam.m.") {
                m.push((n.to_string(), w.tensor_any(name)?));
            } else if let Some(n) = name.strip_prefix("adam.v.") {
                v.push((n.to_string(), w.tensor_any(name)?));
            }
        }
        w.finish()?;
        let state = AdamState { step, m, v };
        let trainer = Self::with_state(backend, &model, adam, &state)
            .map_err(|e| Error::file(path, e.to_string()))?;
        Ok((trainer, meta))
    }
}
