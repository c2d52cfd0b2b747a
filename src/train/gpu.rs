//! The training graph on the device: every op of a step (forward, loss,
//! backward, Adam) is recorded into one `Pass`, one submission, and only the
//! loss is read back.

use super::graph::{BnLayer, ConvGrads, ConvLayer, Graph, TrainOps};
use crate::engine::{Gpu, GpuTensor, Pass};
use crate::error::{Error, Result};
use crate::ops::activation::{activation, relu_backward};
use crate::ops::adam::{adam, AdamConfig};
use crate::ops::add::add;
use crate::ops::batch_norm::{
    batch_norm_apply, batch_norm_frozen_backward, batch_norm_stats, batch_norm_train_backward,
    update_running_stats, BnBatchStats,
};
use crate::ops::conv2d::{ConvAlgo, TrainConv2d};
use crate::ops::linear::{linear, linear_backward};
use crate::ops::loss::mse_loss;
use crate::ops::pool::{global_avg_pool, global_avg_pool_backward, max_pool2d, max_pool2d_backward};
use crate::ops::shape::window_out;
use crate::ops::Activation;
use crate::tensor::Tensor;

/// Slot buffers, Adam's moments and the packed convolutions on the device.
pub struct GpuOps<'g> {
    gpu: &'g Gpu,
    /// A conv's weight slot shares its buffer with its `TrainConv2d`'s master
    /// weight, so Adam's in-place update is what the next pack reads.
    pub slots: Vec<GpuTensor>,
    pub m: Vec<Option<GpuTensor>>,
    pub v: Vec<Option<GpuTensor>>,
    convs: Vec<TrainConv2d>,
    pub adam: AdamConfig,
    pass: Option<Pass<'g>>,
}

impl<'g> GpuOps<'g> {
    /// Upload `values` (the graph's slots) and zero moments for trained slots.
    pub fn new(gpu: &'g Gpu, graph: &Graph, values: &[Tensor], adam: AdamConfig) -> Result<Self> {
        let mut slots: Vec<Option<GpuTensor>> = vec![None; values.len()];
        let mut convs = Vec::new();
        for c in graph.convs() {
            let tc = TrainConv2d::new(
                gpu,
                &values[c.weight],
                c.bias.map(|b| &values[b]),
                (c.stride, c.stride),
                (c.pad, c.pad),
            )?;
            slots[c.weight] = Some(tc.weight().clone());
            if let (Some(b), Some(t)) = (c.bias, tc.bias()) {
                slots[b] = Some(t.clone());
            }
            debug_assert_eq!(convs.len(), c.index);
            convs.push(tc);
        }
        let slots = slots
            .into_iter()
            .zip(values)
            .map(|(s, v)| match s {
                Some(s) => Ok(s),
                None => gpu.upload(v),
            })
            .collect::<Result<Vec<_>>>()?;
        let zeros = |i: usize| -> Result<Option<GpuTensor>> {
            if graph.trained[i] {
                Ok(Some(gpu.upload(&Tensor::zeros(values[i].shape()))?))
            } else {
                Ok(None)
            }
        };
        let m = (0..values.len()).map(zeros).collect::<Result<_>>()?;
        let v = (0..values.len()).map(zeros).collect::<Result<_>>()?;
        Ok(GpuOps {
            gpu,
            slots,
            m,
            v,
            convs,
            adam,
            pass: None,
        })
    }

    pub fn gpu(&self) -> &'g Gpu {
        self.gpu
    }

    /// Start recording: the convolutions' packed weights from their masters first.
    pub fn begin(&mut self) -> Result<()> {
        let mut pass = self.gpu.pass();
        for c in &self.convs {
            c.record_pack(&mut pass)?;
        }
        self.pass = Some(pass);
        Ok(())
    }

    /// Submit what was recorded and read `outputs` back.
    pub fn finish(&mut self, outputs: &[&GpuTensor]) -> Result<Vec<Tensor>> {
        let pass = self
            .pass
            .take()
            .ok_or_else(|| Error::Invalid("no training pass was begun".into()))?;
        pass.finish(outputs)
    }

    fn pass(&mut self) -> &mut Pass<'g> {
        self.pass.as_mut().expect("begin() before recording")
    }
}

impl TrainOps for GpuOps<'_> {
    type T = GpuTensor;

    fn conv(&mut self, c: &ConvLayer, x: &GpuTensor) -> Result<GpuTensor> {
        let ws = &self.slots[c.weight].shape;
        let wo = window_out("conv2d", x.shape[3], ws[3], c.stride, c.pad)?;
        let algo = ConvAlgo::for_layer(self.gpu, ws[0], wo);
        let pass = self.pass.as_mut().expect("begin() before recording");
        self.convs[c.index].record_forward(pass, x, algo)
    }

    fn conv_backward(
        &mut self,
        c: &ConvLayer,
        x: &GpuTensor,
        dy: &GpuTensor,
        input_grad: bool,
    ) -> Result<ConvGrads<GpuTensor>> {
        let conv = &self.convs[c.index];
        let pass = self.pass.as_mut().expect("begin() before recording");
        let dx = if input_grad {
            Some(conv.record_backward_input(pass, dy, &x.shape)?)
        } else {
            None
        };
        let dw = conv.record_backward_weight(pass, x, dy)?;
        let db = match c.bias {
            Some(_) => Some(crate::ops::conv2d::channel_sum(pass, dy)?),
            None => None,
        };
        Ok(ConvGrads { dx, dw, db })
    }

    fn bn_train(
        &mut self,
        bn: &BnLayer,
        x: &GpuTensor,
        momentum: f64,
    ) -> Result<(GpuTensor, BnBatchStats<GpuTensor>)> {
        let (mean, var, gamma, beta) = (
            self.slots[bn.mean].clone(),
            self.slots[bn.var].clone(),
            self.slots[bn.gamma].clone(),
            self.slots[bn.beta].clone(),
        );
        let pass = self.pass();
        let stats = batch_norm_stats(pass, x)?;
        let count = x.len() / x.shape[1];
        update_running_stats(pass, &mean, &var, &stats, count, momentum)?;
        let y = batch_norm_apply(pass, x, &stats.mean, &stats.var, &gamma, &beta, bn.eps)?;
        Ok((y, stats))
    }

    fn bn_eval(&mut self, bn: &BnLayer, x: &GpuTensor) -> Result<GpuTensor> {
        let (mean, var, gamma, beta) = (
            self.slots[bn.mean].clone(),
            self.slots[bn.var].clone(),
            self.slots[bn.gamma].clone(),
            self.slots[bn.beta].clone(),
        );
        batch_norm_apply(self.pass(), x, &mean, &var, &gamma, &beta, bn.eps)
    }

    fn bn_train_backward(
        &mut self,
        bn: &BnLayer,
        x: &GpuTensor,
        dy: &GpuTensor,
        stats: &BnBatchStats<GpuTensor>,
    ) -> Result<(GpuTensor, GpuTensor, GpuTensor)> {
        let gamma = self.slots[bn.gamma].clone();
        batch_norm_train_backward(self.pass(), x, dy, &gamma, stats, bn.eps)
    }

    fn bn_frozen_backward(&mut self, bn: &BnLayer, dy: &GpuTensor) -> Result<GpuTensor> {
        let (gamma, var) = (self.slots[bn.gamma].clone(), self.slots[bn.var].clone());
        batch_norm_frozen_backward(self.pass(), dy, &gamma, &var, bn.eps)
    }

    fn relu(&mut self, x: &GpuTensor) -> Result<GpuTensor> {
        activation(self.pass(), x, Activation::Relu)
    }

    fn relu_backward(&mut self, y: &GpuTensor, dy: &GpuTensor) -> Result<GpuTensor> {
        relu_backward(self.pass(), y, dy)
    }

    fn max_pool(&mut self, x: &GpuTensor) -> Result<GpuTensor> {
        max_pool2d(self.pass(), x, 3, 2, 1)
    }

    fn max_pool_backward(&mut self, x: &GpuTensor, dy: &GpuTensor) -> Result<GpuTensor> {
        max_pool2d_backward(self.pass(), x, dy, 3, 2, 1)
    }

    fn avg_pool(&mut self, x: &GpuTensor) -> Result<GpuTensor> {
        global_avg_pool(self.pass(), x)
    }

    fn avg_pool_backward(&mut self, dy: &GpuTensor, h: usize, w: usize) -> Result<GpuTensor> {
        global_avg_pool_backward(self.pass(), dy, h, w)
    }

    fn add(&mut self, a: &GpuTensor, b: &GpuTensor) -> Result<GpuTensor> {
        add(self.pass(), a, b)
    }

    fn linear(&mut self, weight: usize, bias: usize, x: &GpuTensor) -> Result<GpuTensor> {
        let (w, b) = (self.slots[weight].clone(), self.slots[bias].clone());
        linear(self.pass(), x, &w, Some(&b))
    }

    fn linear_backward(
        &mut self,
        weight: usize,
        x: &GpuTensor,
        dy: &GpuTensor,
    ) -> Result<(GpuTensor, GpuTensor, GpuTensor)> {
        let w = self.slots[weight].clone();
        let g = linear_backward(self.pass(), x, &w, dy)?;
        Ok((g.dx, g.dw, g.db))
    }

    fn mse(&mut self, pred: &GpuTensor, target: &GpuTensor) -> Result<(GpuTensor, GpuTensor)> {
        mse_loss(self.pass(), pred, target)
    }

    fn adam(&mut self, slot: usize, grad: &GpuTensor, step: u64) -> Result<()> {
        let (Some(m), Some(v)) = (self.m[slot].clone(), self.v[slot].clone()) else {
            return Err(Error::Invalid(format!(
                "slot {slot} has no Adam state: it is not trained"
            )));
        };
        let (param, cfg) = (self.slots[slot].clone(), self.adam);
        adam(self.pass(), &param, grad, &m, &v, step, &cfg)
    }

    fn hw(&self, t: &GpuTensor) -> (usize, usize) {
        (t.shape[2], t.shape[3])
    }
}
