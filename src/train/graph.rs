//! The DTP ResNet-18 as a training graph, written once over `TrainOps` so the
//! device and the CPU references run the same forward, backward and update.
//!
//! Every tensor of the state dict is one parameter slot, in torchvision's
//! order (`ResNet18::named_tensors`); layers refer to slots by index. The
//! backend owns the slots (and Adam's moments), so each can keep them where
//! its kernels want them.

use crate::error::Result;
use crate::models::resnet18::{Conv, ResNet18};
use crate::ops::nn::batch_norm::BatchNorm;
use crate::ops::train::batch_norm::BnBatchStats;
use crate::tensor::Tensor;

/// Which batch norms train. TSN partial BN (`Partial`) is the paper's
/// choice and the default: with small, strongly correlated batches of one
/// pedestrian's flow, batch statistics deep in the network are noisy, and
/// the ImageNet statistics of the deeper layers are kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BnMode {
    /// bn1 trains on batch statistics and updates its running statistics;
    /// every other BN uses its running statistics, affine frozen.
    Partial,
    /// Every BN trains (PyTorch `model.train()`).
    Train,
    /// Every BN uses its running statistics, affine frozen.
    Frozen,
}

impl BnMode {
    pub fn name(self) -> &'static str {
        match self {
            BnMode::Partial => "partial",
            BnMode::Train => "train",
            BnMode::Frozen => "frozen",
        }
    }
}

/// A convolution's slots and geometry.
#[derive(Clone, Debug)]
pub struct ConvLayer {
    /// The module path (`layer1.0.conv1`), for profiles.
    pub name: String,
    /// Position among the network's convolutions (backends keep per-conv state).
    pub index: usize,
    pub weight: usize,
    pub bias: Option<usize>,
    pub stride: usize,
    pub pad: usize,
}

/// A batch norm's slots, and whether it trains on batch statistics.
#[derive(Clone, Debug)]
pub struct BnLayer {
    pub gamma: usize,
    pub beta: usize,
    pub mean: usize,
    pub var: usize,
    /// Batch statistics, running-statistics update, affine trained.
    /// Otherwise running statistics and a frozen affine.
    pub train: bool,
    pub eps: f32,
}

#[derive(Clone, Debug)]
pub struct Block {
    pub conv1: ConvLayer,
    pub bn1: BnLayer,
    pub conv2: ConvLayer,
    pub bn2: BnLayer,
    pub downsample: Option<(ConvLayer, BnLayer)>,
}

/// The network: layers over parameter slots.
#[derive(Clone, Debug)]
pub struct Graph {
    pub in_channels: usize,
    pub conv1: ConvLayer,
    pub bn1: BnLayer,
    pub blocks: Vec<Block>,
    pub fc_weight: usize,
    pub fc_bias: usize,
    /// Slot names (torchvision's), shapes and whether Adam updates them.
    pub names: Vec<String>,
    pub trained: Vec<bool>,
}

/// Builds slots in state-dict order while the graph is laid out.
struct Slots<'a> {
    names: Vec<String>,
    values: Vec<&'a Tensor>,
    trained: Vec<bool>,
    convs: usize,
}

impl<'a> Slots<'a> {
    fn push(&mut self, name: String, t: &'a Tensor, trained: bool) -> usize {
        self.names.push(name);
        self.values.push(t);
        self.trained.push(trained);
        self.names.len() - 1
    }

    fn conv(&mut self, p: &str, c: &'a Conv) -> ConvLayer {
        let weight = self.push(format!("{p}.weight"), &c.weight, true);
        let bias = c
            .bias
            .as_ref()
            .map(|b| self.push(format!("{p}.bias"), b, true));
        self.convs += 1;
        ConvLayer {
            name: p.to_string(),
            index: self.convs - 1,
            weight,
            bias,
            stride: c.stride,
            pad: c.pad,
        }
    }

    fn bn(&mut self, p: &str, b: &'a BatchNorm, train: bool) -> BnLayer {
        BnLayer {
            gamma: self.push(format!("{p}.weight"), &b.gamma, train),
            beta: self.push(format!("{p}.bias"), &b.beta, train),
            mean: self.push(format!("{p}.running_mean"), &b.mean, false),
            var: self.push(format!("{p}.running_var"), &b.var, false),
            train,
            eps: b.eps,
        }
    }
}

impl Graph {
    /// The graph of `model` under `bn`, and the initial value of every slot.
    pub fn new(model: &ResNet18, bn: BnMode) -> (Graph, Vec<Tensor>) {
        let mut s = Slots {
            names: Vec::new(),
            values: Vec::new(),
            trained: Vec::new(),
            convs: 0,
        };
        let stem_trains = bn != BnMode::Frozen;
        let rest_trains = bn == BnMode::Train;
        let conv1 = s.conv("conv1", &model.conv1);
        let bn1 = s.bn("bn1", &model.bn1, stem_trains);
        let mut blocks = Vec::new();
        for (li, layer) in model.layers.iter().enumerate() {
            for (bi, b) in layer.iter().enumerate() {
                let p = format!("layer{}.{bi}", li + 1);
                let conv1 = s.conv(&format!("{p}.conv1"), &b.conv1);
                let bn1 = s.bn(&format!("{p}.bn1"), &b.bn1, rest_trains);
                let conv2 = s.conv(&format!("{p}.conv2"), &b.conv2);
                let bn2 = s.bn(&format!("{p}.bn2"), &b.bn2, rest_trains);
                let downsample = b.downsample.as_ref().map(|(c, n)| {
                    (
                        s.conv(&format!("{p}.downsample.0"), c),
                        s.bn(&format!("{p}.downsample.1"), n, rest_trains),
                    )
                });
                blocks.push(Block {
                    conv1,
                    bn1,
                    conv2,
                    bn2,
                    downsample,
                });
            }
        }
        let fc_weight = s.push("fc.weight".into(), &model.fc_weight, true);
        let fc_bias = s.push("fc.bias".into(), &model.fc_bias, true);
        let values = s.values.iter().map(|&t| t.clone()).collect();
        (
            Graph {
                in_channels: model.in_channels,
                conv1,
                bn1,
                blocks,
                fc_weight,
                fc_bias,
                names: s.names,
                trained: s.trained,
            },
            values,
        )
    }

    /// Every convolution, in slot order.
    pub fn convs(&self) -> Vec<&ConvLayer> {
        let mut out = vec![&self.conv1];
        for b in &self.blocks {
            out.push(&b.conv1);
            out.push(&b.conv2);
            if let Some((c, _)) = &b.downsample {
                out.push(c);
            }
        }
        out
    }

    /// The model with the slot values `values` (same order as `new` gave).
    pub fn to_model(&self, template: &ResNet18, values: Vec<Tensor>) -> ResNet18 {
        let mut model = template.clone();
        // Slots were laid out in named_tensors order, which this visits too.
        let mut it = values.into_iter();
        model.for_each_tensor_mut(|_, t| *t = it.next().expect("one value per slot"));
        model
    }
}

/// Gradients of one convolution.
pub struct ConvGrads<T> {
    /// `None` where the input needs no gradient (the network input).
    pub dx: Option<T>,
    pub dw: T,
    pub db: Option<T>,
}

/// What the graph needs from a backend. Parameters are named by slot; the
/// backend owns their values and Adam's moments.
pub trait TrainOps {
    type T: Clone;

    /// Convolution with bias (when the layer has one), no activation.
    fn conv(&mut self, c: &ConvLayer, x: &Self::T) -> Result<Self::T>;
    fn conv_backward(
        &mut self,
        c: &ConvLayer,
        x: &Self::T,
        dy: &Self::T,
        input_grad: bool,
    ) -> Result<ConvGrads<Self::T>>;
    /// Batch statistics, normalisation with them, and the running-statistics
    /// update (momentum, unbiased variance), as PyTorch's train mode.
    fn bn_train(
        &mut self,
        bn: &BnLayer,
        x: &Self::T,
        momentum: f64,
    ) -> Result<(Self::T, BnBatchStats<Self::T>)>;
    /// Normalisation with the running statistics.
    fn bn_eval(&mut self, bn: &BnLayer, x: &Self::T) -> Result<Self::T>;
    /// (dx, dgamma, dbeta) of a training-mode norm.
    fn bn_train_backward(
        &mut self,
        bn: &BnLayer,
        x: &Self::T,
        dy: &Self::T,
        stats: &BnBatchStats<Self::T>,
    ) -> Result<(Self::T, Self::T, Self::T)>;
    /// dx of a norm with running statistics and a frozen affine.
    fn bn_frozen_backward(&mut self, bn: &BnLayer, dy: &Self::T) -> Result<Self::T>;
    fn relu(&mut self, x: &Self::T) -> Result<Self::T>;
    fn relu_backward(&mut self, y: &Self::T, dy: &Self::T) -> Result<Self::T>;
    fn max_pool(&mut self, x: &Self::T) -> Result<Self::T>;
    fn max_pool_backward(&mut self, x: &Self::T, dy: &Self::T) -> Result<Self::T>;
    fn avg_pool(&mut self, x: &Self::T) -> Result<Self::T>;
    fn avg_pool_backward(&mut self, dy: &Self::T, h: usize, w: usize) -> Result<Self::T>;
    fn add(&mut self, a: &Self::T, b: &Self::T) -> Result<Self::T>;
    fn linear(&mut self, weight: usize, bias: usize, x: &Self::T) -> Result<Self::T>;
    /// (dx, dw, db).
    fn linear_backward(
        &mut self,
        weight: usize,
        x: &Self::T,
        dy: &Self::T,
    ) -> Result<(Self::T, Self::T, Self::T)>;
    /// The MSE loss (a one-element tensor) and its gradient.
    fn mse(&mut self, pred: &Self::T, target: &Self::T) -> Result<(Self::T, Self::T)>;
    /// One Adam update of slot `slot` with `grad`; `step` counts from 1.
    fn adam(&mut self, slot: usize, grad: &Self::T, step: u64) -> Result<()>;
    /// Spatial size `(h, w)` of an NCHW tensor.
    fn hw(&self, t: &Self::T) -> (usize, usize);
}

/// A norm's output, and its batch statistics when it trains.
type NormOut<T> = (T, Option<BnBatchStats<T>>);

/// A norm's forward in the graph's mode; the batch statistics when training.
fn bn_forward<O: TrainOps>(
    ops: &mut O,
    bn: &BnLayer,
    x: &O::T,
    momentum: f64,
) -> Result<NormOut<O::T>> {
    if bn.train {
        let (y, s) = ops.bn_train(bn, x, momentum)?;
        Ok((y, Some(s)))
    } else {
        Ok((ops.bn_eval(bn, x)?, None))
    }
}

/// A norm's backward: dx, and (slot, gradient) pairs for a trained affine.
fn bn_backward<O: TrainOps>(
    ops: &mut O,
    bn: &BnLayer,
    x: &O::T,
    dy: &O::T,
    stats: &Option<BnBatchStats<O::T>>,
    grads: &mut Vec<(usize, O::T)>,
) -> Result<O::T> {
    match stats {
        Some(s) => {
            let (dx, dgamma, dbeta) = ops.bn_train_backward(bn, x, dy, s)?;
            grads.push((bn.gamma, dgamma));
            grads.push((bn.beta, dbeta));
            Ok(dx)
        }
        None => ops.bn_frozen_backward(bn, dy),
    }
}

fn conv_backward<O: TrainOps>(
    ops: &mut O,
    c: &ConvLayer,
    x: &O::T,
    dy: &O::T,
    input_grad: bool,
    grads: &mut Vec<(usize, O::T)>,
) -> Result<Option<O::T>> {
    let g = ops.conv_backward(c, x, dy, input_grad)?;
    grads.push((c.weight, g.dw));
    if let (Some(slot), Some(db)) = (c.bias, g.db) {
        grads.push((slot, db));
    }
    Ok(g.dx)
}

/// What one block's backward needs from its forward.
struct BlockSaved<T> {
    input: T,
    a1: T,
    s1: Option<BnBatchStats<T>>,
    r1: T,
    a2: T,
    s2: Option<BnBatchStats<T>>,
    down: Option<(T, Option<BnBatchStats<T>>)>,
    out: T,
}

/// The activations the backward pass reads.
pub struct Saved<T> {
    input: T,
    a0: T,
    s0: Option<BnBatchStats<T>>,
    r0: T,
    blocks: Vec<BlockSaved<T>>,
    pooled: T,
    /// Spatial size of the last block's output.
    last_hw: (usize, usize),
}

impl Graph {
    /// Forward in training mode; the output `[N, 30]` and what backward needs.
    pub fn forward_train<O: TrainOps>(
        &self,
        ops: &mut O,
        x: &O::T,
        momentum: f64,
    ) -> Result<(O::T, Saved<O::T>)> {
        let a0 = ops.conv(&self.conv1, x)?;
        let (b0, s0) = bn_forward(ops, &self.bn1, &a0, momentum)?;
        let r0 = ops.relu(&b0)?;
        let mut h = ops.max_pool(&r0)?;
        let mut blocks = Vec::with_capacity(self.blocks.len());
        for b in &self.blocks {
            let (identity, down) = match &b.downsample {
                Some((c, n)) => {
                    let ad = ops.conv(c, &h)?;
                    let (bd, sd) = bn_forward(ops, n, &ad, momentum)?;
                    (bd, Some((ad, sd)))
                }
                None => (h.clone(), None),
            };
            let a1 = ops.conv(&b.conv1, &h)?;
            let (b1, s1) = bn_forward(ops, &b.bn1, &a1, momentum)?;
            let r1 = ops.relu(&b1)?;
            let a2 = ops.conv(&b.conv2, &r1)?;
            let (b2, s2) = bn_forward(ops, &b.bn2, &a2, momentum)?;
            let sum = ops.add(&b2, &identity)?;
            let out = ops.relu(&sum)?;
            blocks.push(BlockSaved {
                input: h,
                a1,
                s1,
                r1,
                a2,
                s2,
                down,
                out: out.clone(),
            });
            h = out;
        }
        let last_hw = ops.hw(&h);
        let pooled = ops.avg_pool(&h)?;
        let y = ops.linear(self.fc_weight, self.fc_bias, &pooled)?;
        Ok((
            y,
            Saved {
                input: x.clone(),
                a0,
                s0,
                r0,
                blocks,
                pooled,
                last_hw,
            },
        ))
    }

    /// Backward from `dy` (`[N, 30]`): (slot, gradient) for every trained slot.
    pub fn backward<O: TrainOps>(
        &self,
        ops: &mut O,
        saved: Saved<O::T>,
        dy: &O::T,
    ) -> Result<Vec<(usize, O::T)>> {
        let mut grads = Vec::new();
        let (dpooled, dw, db) = ops.linear_backward(self.fc_weight, &saved.pooled, dy)?;
        grads.push((self.fc_weight, dw));
        grads.push((self.fc_bias, db));
        let (h, w) = saved.last_hw;
        let mut dh = ops.avg_pool_backward(&dpooled, h, w)?;
        for (b, s) in self.blocks.iter().zip(saved.blocks).rev() {
            let dsum = ops.relu_backward(&s.out, &dh)?;
            let da2 = bn_backward(ops, &b.bn2, &s.a2, &dsum, &s.s2, &mut grads)?;
            let dr1 = conv_backward(ops, &b.conv2, &s.r1, &da2, true, &mut grads)?
                .expect("input gradient asked for");
            let db1 = ops.relu_backward(&s.r1, &dr1)?;
            let da1 = bn_backward(ops, &b.bn1, &s.a1, &db1, &s.s1, &mut grads)?;
            let dmain = conv_backward(ops, &b.conv1, &s.input, &da1, true, &mut grads)?
                .expect("input gradient asked for");
            let dskip = match (&b.downsample, s.down) {
                (Some((c, n)), Some((ad, sd))) => {
                    let dad = bn_backward(ops, n, &ad, &dsum, &sd, &mut grads)?;
                    conv_backward(ops, c, &s.input, &dad, true, &mut grads)?
                        .expect("input gradient asked for")
                }
                _ => dsum,
            };
            dh = ops.add(&dmain, &dskip)?;
        }
        let dr0 = ops.max_pool_backward(&saved.r0, &dh)?;
        let db0 = ops.relu_backward(&saved.r0, &dr0)?;
        let da0 = bn_backward(ops, &self.bn1, &saved.a0, &db0, &saved.s0, &mut grads)?;
        conv_backward(ops, &self.conv1, &saved.input, &da0, false, &mut grads)?;
        Ok(grads)
    }

    /// Forward with running statistics everywhere (what `dtp forecast` runs).
    pub fn forward_eval<O: TrainOps>(&self, ops: &mut O, x: &O::T) -> Result<O::T> {
        let a0 = ops.conv(&self.conv1, x)?;
        let b0 = ops.bn_eval(&self.bn1, &a0)?;
        let r0 = ops.relu(&b0)?;
        let mut h = ops.max_pool(&r0)?;
        for b in &self.blocks {
            let identity = match &b.downsample {
                Some((c, n)) => {
                    let ad = ops.conv(c, &h)?;
                    ops.bn_eval(n, &ad)?
                }
                None => h.clone(),
            };
            let a1 = ops.conv(&b.conv1, &h)?;
            let b1 = ops.bn_eval(&b.bn1, &a1)?;
            let r1 = ops.relu(&b1)?;
            let a2 = ops.conv(&b.conv2, &r1)?;
            let b2 = ops.bn_eval(&b.bn2, &a2)?;
            let sum = ops.add(&b2, &identity)?;
            h = ops.relu(&sum)?;
        }
        let pooled = ops.avg_pool(&h)?;
        ops.linear(self.fc_weight, self.fc_bias, &pooled)
    }

    /// One training step: forward, loss, backward, Adam on every trained
    /// slot. Returns the loss tensor (one element, before the update).
    pub fn train_step<O: TrainOps>(
        &self,
        ops: &mut O,
        x: &O::T,
        target: &O::T,
        step: u64,
        momentum: f64,
    ) -> Result<O::T> {
        let (y, saved) = self.forward_train(ops, x, momentum)?;
        let (loss, dy) = ops.mse(&y, target)?;
        let grads = self.backward(ops, saved, &dy)?;
        for (slot, g) in &grads {
            debug_assert!(self.trained[*slot], "{} is not trained", self.names[*slot]);
            ops.adam(*slot, g, step)?;
        }
        Ok(loss)
    }
}
