//! The DTP ResNet-18 as a training graph: the network's one forward pass
//! (`Net::forward`) run over `TrainOps`, keeping what backward needs, and
//! the backward pass and update, so the device and the CPU references run
//! the same step.
//!
//! Every tensor of the state dict is one parameter slot, in torchvision's
//! order (`ResNet18::named_tensors`); layers refer to slots by index. The
//! backend owns the slots (and Adam's moments), so each can keep them where
//! its kernels want them.

use crate::error::Result;
use crate::models::resnet18::{Conv, Forward, LayerId, Net, ResNet18};
use crate::ops::nn::batch_norm::{BatchNorm, BnEpilogue};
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

/// A transposed convolution's slots and geometry (FPL's decoder).
#[derive(Clone, Debug)]
pub struct DeconvLayer {
    /// The module path (`decoder.0.deconv`), for profiles.
    pub name: String,
    /// Position among the network's transposed convolutions.
    pub index: usize,
    pub weight: usize,
    pub bias: usize,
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

/// The head's slots.
#[derive(Clone, Copy, Debug)]
pub struct FcLayer {
    pub weight: usize,
    pub bias: usize,
}

/// The network: layers over parameter slots.
#[derive(Clone, Debug)]
pub struct Graph {
    pub net: Net<ConvLayer, BnLayer, FcLayer>,
    /// Slot names (torchvision's) and whether Adam updates them.
    pub names: Vec<String>,
    pub trained: Vec<bool>,
}

/// Builds slots in state-dict order while the graph is laid out.
struct Slots {
    names: Vec<String>,
    values: Vec<Tensor>,
    trained: Vec<bool>,
    convs: usize,
}

impl Slots {
    fn push(&mut self, name: String, t: &Tensor, trained: bool) -> usize {
        self.names.push(name);
        self.values.push(t.clone());
        self.trained.push(trained);
        self.names.len() - 1
    }

    fn conv(&mut self, p: &str, c: &Conv) -> ConvLayer {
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

    fn bn(&mut self, p: &str, b: &BatchNorm, train: bool) -> BnLayer {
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
        let net = model
            .map(
                &mut s,
                |s, layer, c, n| {
                    let trains = match layer {
                        LayerId::Stem => bn != BnMode::Frozen,
                        _ => bn == BnMode::Train,
                    };
                    let conv = s.conv(&layer.conv_path(), c);
                    Ok((conv, s.bn(&layer.norm_path(), n, trains)))
                },
                |s, fc| {
                    Ok(FcLayer {
                        weight: s.push("fc.weight".into(), &fc.weight, true),
                        bias: s.push("fc.bias".into(), &fc.bias, true),
                    })
                },
            )
            .expect("slot layout cannot fail");
        let graph = Graph {
            net,
            names: s.names,
            trained: s.trained,
        };
        (graph, s.values)
    }

    pub fn in_channels(&self) -> usize {
        self.net.in_channels
    }

    /// Every convolution, in slot order.
    pub fn convs(&self) -> Vec<&ConvLayer> {
        self.net.layers().into_iter().map(|(_, c, _)| c).collect()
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
    /// Transposed convolution with bias, no activation.
    fn deconv(&mut self, d: &DeconvLayer, x: &Self::T) -> Result<Self::T>;
    /// Its gradients (dx always, `db` always).
    fn deconv_backward(
        &mut self,
        d: &DeconvLayer,
        x: &Self::T,
        dy: &Self::T,
    ) -> Result<ConvGrads<Self::T>>;
    /// Concatenation along channels.
    fn concat(&mut self, parts: &[Self::T]) -> Result<Self::T>;
    /// Channels `offset..offset + count` (the concatenation's backward).
    fn slice_channels(&mut self, x: &Self::T, offset: usize, count: usize) -> Result<Self::T>;
    /// Batch statistics, normalisation with them, and the running-statistics
    /// update (momentum, unbiased variance), as PyTorch's train mode; then
    /// the epilogue's residual and ReLU (its mask is never set here).
    fn bn_train(
        &mut self,
        bn: &BnLayer,
        x: &Self::T,
        momentum: f64,
        epilogue: BnEpilogue<Self::T>,
    ) -> Result<(Self::T, BnBatchStats<Self::T>)>;
    /// Normalisation with the running statistics, then the epilogue's
    /// residual and ReLU.
    fn bn_eval(
        &mut self,
        bn: &BnLayer,
        x: &Self::T,
        epilogue: BnEpilogue<Self::T>,
    ) -> Result<Self::T>;
    /// (dx, dgamma, dbeta) of a training-mode norm.
    fn bn_train_backward(
        &mut self,
        bn: &BnLayer,
        x: &Self::T,
        dy: &Self::T,
        stats: &BnBatchStats<Self::T>,
    ) -> Result<(Self::T, Self::T, Self::T)>;
    /// dx of a norm with running statistics and a frozen affine; with
    /// `relu_output`, of the norm and the ReLU after it (dy masked where
    /// that output is not positive).
    fn bn_frozen_backward(
        &mut self,
        bn: &BnLayer,
        dy: &Self::T,
        relu_output: Option<&Self::T>,
    ) -> Result<Self::T>;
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

/// What backward needs from one convolution-and-norm pair's forward.
struct ConvNormSaved<T> {
    input: T,
    /// The convolution's output, the norm's input.
    conv: T,
    stats: Option<BnBatchStats<T>>,
    /// The output after its ReLU, where it has one.
    relu: Option<T>,
}

/// The activations the backward pass reads, in forward order.
pub struct Saved<T> {
    layers: Vec<ConvNormSaved<T>>,
    /// The max pool's input.
    pool_input: Option<T>,
    /// The head's pooled input, and the spatial size before pooling.
    head: Option<(T, (usize, usize))>,
}

impl<T> Saved<T> {
    fn empty() -> Self {
        Saved {
            layers: Vec::new(),
            pool_input: None,
            head: None,
        }
    }
}

/// `Forward` over a `TrainOps` backend: with `momentum`, batch statistics
/// where a norm trains and everything backward reads kept in `saved`;
/// without, running statistics everywhere and nothing kept.
struct Recording<'o, O: TrainOps> {
    ops: &'o mut O,
    momentum: Option<f64>,
    saved: Saved<O::T>,
}

impl<O: TrainOps> Forward for Recording<'_, O> {
    type T = O::T;
    type Conv = ConvLayer;
    type Norm = BnLayer;
    type Fc = FcLayer;

    fn conv_norm(
        &mut self,
        _: LayerId,
        c: &ConvLayer,
        n: &BnLayer,
        x: &O::T,
        residual: Option<&O::T>,
        relu: bool,
    ) -> Result<O::T> {
        let a = self.ops.conv(c, x)?;
        // The residual and ReLU in the norm's pass over memory.
        let e = BnEpilogue {
            mask: None,
            residual,
            relu,
        };
        let (y, stats) = match self.momentum {
            Some(momentum) if n.train => {
                let (y, s) = self.ops.bn_train(n, &a, momentum, e)?;
                (y, Some(s))
            }
            _ => (self.ops.bn_eval(n, &a, e)?, None),
        };
        if self.momentum.is_some() {
            self.saved.layers.push(ConvNormSaved {
                input: x.clone(),
                conv: a,
                stats,
                relu: relu.then(|| y.clone()),
            });
        }
        Ok(y)
    }

    fn max_pool(&mut self, x: &O::T) -> Result<O::T> {
        if self.momentum.is_some() {
            self.saved.pool_input = Some(x.clone());
        }
        self.ops.max_pool(x)
    }

    fn head(&mut self, fc: &FcLayer, x: &O::T) -> Result<O::T> {
        let pooled = self.ops.avg_pool(x)?;
        let y = self.ops.linear(fc.weight, fc.bias, &pooled)?;
        if self.momentum.is_some() {
            self.saved.head = Some((pooled, self.ops.hw(x)));
        }
        Ok(y)
    }
}

/// The gradient before a pair's ReLU (when asked for) and its input's.
type Grads2<T> = (Option<T>, Option<T>);

/// Backward through one convolution-and-norm pair from the gradient of its
/// output (after the ReLU, where it has one): with `want_dsum` the gradient
/// before the ReLU (what a residual receives), and with `input_grad` the
/// input's. A frozen norm whose pre-ReLU gradient nobody wants takes the
/// ReLU's backward into its own pass.
fn conv_norm_backward<O: TrainOps>(
    ops: &mut O,
    (c, n): (&ConvLayer, &BnLayer),
    saved: ConvNormSaved<O::T>,
    dy: &O::T,
    (want_dsum, input_grad): (bool, bool),
    grads: &mut Vec<(usize, O::T)>,
) -> Result<Grads2<O::T>> {
    let (dsum, da) = match (&saved.stats, &saved.relu) {
        (None, Some(y)) if !want_dsum => (None, ops.bn_frozen_backward(n, dy, Some(y))?),
        (stats, relu) => {
            let dsum = match relu {
                Some(y) => ops.relu_backward(y, dy)?,
                None => dy.clone(),
            };
            let da = match stats {
                Some(s) => {
                    let (dx, dgamma, dbeta) = ops.bn_train_backward(n, &saved.conv, &dsum, s)?;
                    grads.push((n.gamma, dgamma));
                    grads.push((n.beta, dbeta));
                    dx
                }
                None => ops.bn_frozen_backward(n, &dsum, None)?,
            };
            (want_dsum.then_some(dsum), da)
        }
    };
    let g = ops.conv_backward(c, &saved.input, &da, input_grad)?;
    grads.push((c.weight, g.dw));
    if let (Some(slot), Some(db)) = (c.bias, g.db) {
        grads.push((slot, db));
    }
    Ok((dsum, g.dx))
}

impl Graph {
    /// Forward in training mode; the output `[N, 30]` and what backward needs.
    pub fn forward_train<O: TrainOps>(
        &self,
        ops: &mut O,
        x: &O::T,
        momentum: f64,
    ) -> Result<(O::T, Saved<O::T>)> {
        let mut run = Recording {
            ops,
            momentum: Some(momentum),
            saved: Saved::empty(),
        };
        let y = self.net.forward(&mut run, x)?;
        Ok((y, run.saved))
    }

    /// Forward with running statistics everywhere (what `dtp forecast` runs).
    pub fn forward_eval<O: TrainOps>(&self, ops: &mut O, x: &O::T) -> Result<O::T> {
        let mut run = Recording {
            ops,
            momentum: None,
            saved: Saved::empty(),
        };
        self.net.forward(&mut run, x)
    }

    /// Backward from `dy` (`[N, 30]`): (slot, gradient) for every trained
    /// slot. Walks `Net::forward`'s order in reverse.
    pub fn backward<O: TrainOps>(
        &self,
        ops: &mut O,
        saved: Saved<O::T>,
        dy: &O::T,
    ) -> Result<Vec<(usize, O::T)>> {
        let missing = || crate::error::Error::Invalid("backward without a training forward".into());
        let mut grads = Vec::new();
        let (pooled, (h, w)) = saved.head.ok_or_else(missing)?;
        let fc = &self.net.fc;
        let (dpooled, dw, db) = ops.linear_backward(fc.weight, &pooled, dy)?;
        grads.push((fc.weight, dw));
        grads.push((fc.bias, db));
        let mut dh = ops.avg_pool_backward(&dpooled, h, w)?;
        let mut layers = saved.layers;
        let mut pop = || layers.pop().ok_or_else(missing);
        for b in self.net.blocks.iter().rev() {
            // Forward kept the downsample (if any), then conv1, then conv2.
            let (s2, s1) = (pop()?, pop()?);
            let sd = b.downsample.as_ref().map(|_| pop()).transpose()?;
            let (dsum, dr1) =
                conv_norm_backward(ops, (&b.conv2, &b.bn2), s2, &dh, (true, true), &mut grads)?;
            let (dsum, dr1) = (dsum.expect("asked for"), dr1.expect("asked for"));
            let (_, dmain) =
                conv_norm_backward(ops, (&b.conv1, &b.bn1), s1, &dr1, (false, true), &mut grads)?;
            let dmain = dmain.expect("input gradient asked for");
            let dskip = match (&b.downsample, sd) {
                (Some((c, n)), Some(sd)) => {
                    conv_norm_backward(ops, (c, n), sd, &dsum, (false, true), &mut grads)?
                        .1
                        .expect("input gradient asked for")
                }
                _ => dsum,
            };
            dh = ops.add(&dmain, &dskip)?;
        }
        let pool_input = saved.pool_input.ok_or_else(missing)?;
        let dr0 = ops.max_pool_backward(&pool_input, &dh)?;
        let stem = pop()?;
        let net = &self.net;
        conv_norm_backward(
            ops,
            (&net.conv1, &net.bn1),
            stem,
            &dr0,
            (false, false),
            &mut grads,
        )?;
        Ok(grads)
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
