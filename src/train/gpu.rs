//! The training graph on the device: every op of a step (forward, loss,
//! backward, Adam) is recorded into one `Pass`, one submission, and only the
//! loss is read back.
//!
//! A batch's activations are held as slices along N (`Slices`), each small
//! enough for one storage binding: lavapipe and many mobile GPUs bind at most
//! 128 MiB, less than one conv1 output of a batch of 64 at 224x224. Ops run
//! slice by slice; what sums over the batch (batch statistics, weight and
//! bias gradients, the loss) is reduced per slice and added in slice order,
//! so the result is the whole batch's, not gradient accumulation. Parameter
//! gradients are one-slice values.

use super::graph::{BnLayer, ConvGrads, ConvLayer, DeconvLayer, TrainOps};
use crate::engine::{Gpu, GpuTensor, Pass, StepTime};
use crate::error::{Error, Result};
use crate::ops::concat::{concat_channels, slice_channels};
use crate::ops::conv::grad::{channel_sum, TrainConv2d, TrainDeconv2d};
use crate::ops::conv::weight_grad::WeightGradScratch;
use crate::ops::nn::activation::relu_backward;
use crate::ops::nn::add::add;
use crate::ops::nn::batch_norm::{batch_norm_frozen_backward, batch_norm_fused, BnEpilogue};
use crate::ops::nn::linear::{linear, linear_backward};
use crate::ops::nn::pool::{
    global_avg_pool, global_avg_pool_backward, max_pool2d, max_pool2d_backward,
};
use crate::ops::train::adam::{adam, AdamConfig};
use crate::ops::train::batch_norm::{
    batch_norm_stats_slices, batch_norm_train_backward_slices, update_running_stats, BnBatchStats,
};
use crate::ops::train::loss::mse_loss_slice;
use crate::ops::KernelPolicy;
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
    /// Likewise a transposed convolution's weight and bias slots.
    deconvs: Vec<TrainDeconv2d>,
    /// The weight gradients' rows, one set of buffers for every layer
    /// (boxed: `Engine` holds a `GpuOps` or the CPU's ops by value).
    scratch: Box<WeightGradScratch>,
    pub adam: AdamConfig,
    pass: Option<Pass<'g>>,
}

impl<'g> GpuOps<'g> {
    /// Upload `values` (a graph's slots; `trained` says which Adam updates)
    /// and zero moments for trained slots; `convs` and `deconvs` are the
    /// graph's layers, each in its `index` order.
    pub fn new(
        gpu: &'g Gpu,
        convs_in: &[&ConvLayer],
        deconvs_in: &[&DeconvLayer],
        trained: &[bool],
        values: &[Tensor],
        adam: AdamConfig,
    ) -> Result<Self> {
        let mut slots: Vec<Option<GpuTensor>> = vec![None; values.len()];
        let mut convs = Vec::new();
        for c in convs_in {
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
        let mut deconvs = Vec::new();
        for d in deconvs_in {
            let td = TrainDeconv2d::new(
                gpu,
                &values[d.weight],
                &values[d.bias],
                (d.stride, d.stride),
                (d.pad, d.pad),
            )?;
            slots[d.weight] = Some(td.weight().clone());
            slots[d.bias] = Some(td.bias().clone());
            debug_assert_eq!(deconvs.len(), d.index);
            deconvs.push(td);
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
            if trained[i] {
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
            deconvs,
            scratch: Box::default(),
            adam,
            pass: None,
        })
    }

    pub fn gpu(&self) -> &'g Gpu {
        self.gpu
    }

    /// Samples per slice of a batch of `input`'s shape: as many as fit the
    /// largest storage binding in the biggest activation (the input or
    /// conv1's output), at most `max` when given.
    fn slice_rows(&self, shape: &[usize], max: Option<usize>) -> usize {
        let per_sample =
            crate::models::resnet18::largest_activation_bytes(shape[1], shape[2], shape[3]);
        let limit = self.gpu.max_binding();
        let fit = (limit / per_sample.max(1)).max(1) as usize;
        max.map_or(fit, |m| m.min(fit))
    }

    /// `t` split along N into slices of `rows` samples, uploaded.
    fn upload_rows(&self, t: &Tensor, rows: usize) -> Result<Slices> {
        let per: usize = t.shape()[1..].iter().product();
        t.data()
            .chunks(rows * per)
            .map(|part| {
                let mut shape = t.shape().to_vec();
                shape[0] = part.len() / per;
                self.gpu.upload_slice(&shape, part)
            })
            .collect()
    }

    /// A batch in one slice (a network whose activations are small).
    pub fn upload_whole(&self, t: &Tensor) -> Result<Slices> {
        self.upload_rows(t, t.shape()[0].max(1))
    }

    /// An input batch as device slices.
    pub fn upload_slices(&self, input: &Tensor, max: Option<usize>) -> Result<Slices> {
        self.upload_rows(input, self.slice_rows(input.shape(), max))
    }

    /// An input batch and its targets, sliced alike.
    pub fn upload_batch(
        &self,
        input: &Tensor,
        target: &Tensor,
        max: Option<usize>,
    ) -> Result<(Slices, Slices)> {
        let rows = self.slice_rows(input.shape(), max);
        Ok((
            self.upload_rows(input, rows)?,
            self.upload_rows(target, rows)?,
        ))
    }

    /// Start recording: the convolutions' packed weights from their masters first.
    pub fn begin(&mut self) -> Result<()> {
        let mut pass = self.gpu.pass();
        pass.set_label("pack weights");
        for c in &self.convs {
            c.record_pack(&mut pass)?;
        }
        for d in &self.deconvs {
            d.record_pack(&mut pass)?;
        }
        self.pass = Some(pass);
        Ok(())
    }

    /// Submit what was recorded and read `outputs` back.
    pub fn finish(&mut self, outputs: &[&GpuTensor]) -> Result<Vec<Tensor>> {
        self.take_pass()?.finish(outputs)
    }

    /// `finish`, each dispatch timed on its own (`Pass::finish_profiled`).
    pub fn finish_profiled(
        &mut self,
        outputs: &[&GpuTensor],
    ) -> Result<(Vec<Tensor>, Vec<StepTime>)> {
        self.take_pass()?.finish_profiled(outputs)
    }

    fn take_pass(&mut self) -> Result<Pass<'g>> {
        self.pass
            .take()
            .ok_or_else(|| Error::Invalid("no training pass was begun".into()))
    }

    fn pass(&mut self) -> &mut Pass<'g> {
        self.pass.as_mut().expect("begin() before recording")
    }

    /// Names the dispatches recorded from now on, for profiles.
    fn label(&mut self, label: &str) -> &mut Pass<'g> {
        let pass = self.pass();
        pass.set_label(label);
        pass
    }

    /// `f` on every slice of `xs`.
    fn map(
        &mut self,
        xs: &Slices,
        mut f: impl FnMut(&mut Pass<'g>, &GpuTensor) -> Result<GpuTensor>,
    ) -> Result<Slices> {
        let pass = self.pass();
        xs.iter().map(|x| f(pass, x)).collect()
    }

    /// `f` on every pair of slices of `xs` and `ys` (split alike).
    fn map2(
        &mut self,
        xs: &Slices,
        ys: &Slices,
        mut f: impl FnMut(&mut Pass<'g>, &GpuTensor, &GpuTensor) -> Result<GpuTensor>,
    ) -> Result<Slices> {
        if xs.len() != ys.len() {
            return Err(Error::Invalid(format!(
                "a batch in {} slices met one in {}",
                xs.len(),
                ys.len()
            )));
        }
        let pass = self.pass();
        xs.iter().zip(ys).map(|(x, y)| f(pass, x, y)).collect()
    }

    /// The sum of per-slice parts, added in slice order.
    fn sum(&mut self, parts: Slices) -> Result<GpuTensor> {
        let mut it = parts.into_iter();
        let mut total = it
            .next()
            .ok_or_else(|| Error::Invalid("an empty batch".into()))?;
        for p in it {
            total = add(self.pass(), &total, &p)?;
        }
        Ok(total)
    }
}

/// A batch as slices along N (a parameter's value or gradient: one slice).
pub type Slices = Vec<GpuTensor>;

/// Slice `i`'s part of an epilogue over slices (split alike).
fn slice_epilogue<'a>(e: &BnEpilogue<'a, Slices>, i: usize) -> BnEpilogue<'a, GpuTensor> {
    BnEpilogue {
        mask: e.mask.map(|m| &m[i]),
        residual: e.residual.map(|r| &r[i]),
        relu: e.relu,
    }
}

impl TrainOps for GpuOps<'_> {
    type T = Slices;

    fn conv(&mut self, c: &ConvLayer, x: &Slices) -> Result<Slices> {
        let first = x
            .first()
            .ok_or_else(|| Error::Invalid("an empty batch".into()))?;
        let conv = &self.convs[c.index];
        // Winograd on 3x3 stride-1 layers where the policy chooses it.
        let algo = conv.choose(&KernelPolicy::for_gpu(self.gpu)?, &first.shape)?;
        let pass = self.pass.as_mut().expect("begin() before recording");
        pass.set_label(&format!("{} forward", c.name));
        x.iter()
            .map(|x| conv.record_forward(pass, x, algo))
            .collect()
    }

    fn conv_backward(
        &mut self,
        c: &ConvLayer,
        x: &Slices,
        dy: &Slices,
        input_grad: bool,
    ) -> Result<ConvGrads<Slices>> {
        let conv = &self.convs[c.index];
        let pass = self.pass.as_mut().expect("begin() before recording");
        pass.set_label(&format!("{} input grad", c.name));
        let dx = if input_grad {
            let dx = x
                .iter()
                .zip(dy)
                .map(|(x, dy)| conv.record_backward_input(pass, dy, &x.shape))
                .collect::<Result<Slices>>()?;
            Some(dx)
        } else {
            None
        };
        pass.set_label(&format!("{} weight grad", c.name));
        let dw = x
            .iter()
            .zip(dy)
            .map(|(x, dy)| conv.record_backward_weight(pass, x, dy, &mut self.scratch))
            .collect::<Result<Slices>>()?;
        let db = match c.bias {
            Some(_) => {
                let parts = dy
                    .iter()
                    .map(|dy| channel_sum(pass, dy))
                    .collect::<Result<Slices>>()?;
                Some(vec![self.sum(parts)?])
            }
            None => None,
        };
        Ok(ConvGrads {
            dx,
            dw: vec![self.sum(dw)?],
            db,
        })
    }

    fn deconv(&mut self, d: &DeconvLayer, x: &Slices) -> Result<Slices> {
        let deconv = &self.deconvs[d.index];
        let pass = self.pass.as_mut().expect("begin() before recording");
        pass.set_label(&format!("{} forward", d.name));
        x.iter().map(|x| deconv.record_forward(pass, x)).collect()
    }

    fn deconv_backward(
        &mut self,
        d: &DeconvLayer,
        x: &Slices,
        dy: &Slices,
    ) -> Result<ConvGrads<Slices>> {
        let deconv = &self.deconvs[d.index];
        let pass = self.pass.as_mut().expect("begin() before recording");
        pass.set_label(&format!("{} input grad", d.name));
        let dx = x
            .iter()
            .zip(dy)
            .map(|(x, dy)| deconv.record_backward_input(pass, x, dy))
            .collect::<Result<Slices>>()?;
        pass.set_label(&format!("{} weight grad", d.name));
        let dw = x
            .iter()
            .zip(dy)
            .map(|(x, dy)| deconv.record_backward_weight(pass, x, dy, &mut self.scratch))
            .collect::<Result<Slices>>()?;
        let db = dy
            .iter()
            .map(|dy| channel_sum(pass, dy))
            .collect::<Result<Slices>>()?;
        Ok(ConvGrads {
            dx: Some(dx),
            dw: vec![self.sum(dw)?],
            db: Some(vec![self.sum(db)?]),
        })
    }

    fn concat(&mut self, parts: &[Slices]) -> Result<Slices> {
        let slices = parts.first().map_or(0, |p| p.len());
        if parts.iter().any(|p| p.len() != slices) {
            return Err(Error::Invalid(
                "concatenated batches are sliced differently".into(),
            ));
        }
        let pass = self.label("concat");
        (0..slices)
            .map(|i| concat_channels(pass, &parts.iter().map(|p| &p[i]).collect::<Vec<_>>()))
            .collect()
    }

    fn slice_channels(&mut self, x: &Slices, offset: usize, count: usize) -> Result<Slices> {
        self.label("concat backward");
        self.map(x, |p, x| slice_channels(p, x, offset, count))
    }

    fn bn_train(
        &mut self,
        bn: &BnLayer,
        x: &Slices,
        momentum: f64,
        e: BnEpilogue<Slices>,
    ) -> Result<(Slices, BnBatchStats<Slices>)> {
        let (mean, var, gamma, beta) = (
            self.slots[bn.mean].clone(),
            self.slots[bn.var].clone(),
            self.slots[bn.gamma].clone(),
            self.slots[bn.beta].clone(),
        );
        let pass = self.label("batch norm");
        let stats = batch_norm_stats_slices(pass, x)?;
        let count = x.iter().map(|t| t.len()).sum::<usize>() / x[0].shape[1];
        update_running_stats(pass, &mean, &var, &stats, count, momentum)?;
        let y = x
            .iter()
            .enumerate()
            .map(|(i, x)| {
                let s = [&stats.mean, &stats.var, &gamma, &beta];
                batch_norm_fused(pass, x, s, bn.eps, slice_epilogue(&e, i))
            })
            .collect::<Result<Slices>>()?;
        Ok((
            y,
            BnBatchStats {
                mean: vec![stats.mean],
                var: vec![stats.var],
            },
        ))
    }

    fn bn_eval(&mut self, bn: &BnLayer, x: &Slices, e: BnEpilogue<Slices>) -> Result<Slices> {
        let (mean, var, gamma, beta) = (
            self.slots[bn.mean].clone(),
            self.slots[bn.var].clone(),
            self.slots[bn.gamma].clone(),
            self.slots[bn.beta].clone(),
        );
        let pass = self.label("batch norm");
        x.iter()
            .enumerate()
            .map(|(i, x)| {
                let s = [&mean, &var, &gamma, &beta];
                batch_norm_fused(pass, x, s, bn.eps, slice_epilogue(&e, i))
            })
            .collect()
    }

    fn bn_train_backward(
        &mut self,
        bn: &BnLayer,
        x: &Slices,
        dy: &Slices,
        stats: &BnBatchStats<Slices>,
    ) -> Result<(Slices, Slices, Slices)> {
        let gamma = self.slots[bn.gamma].clone();
        let stats = BnBatchStats {
            mean: stats.mean[0].clone(),
            var: stats.var[0].clone(),
        };
        let (dx, dgamma, dbeta) = batch_norm_train_backward_slices(
            self.label("batch norm backward"),
            x,
            dy,
            &gamma,
            &stats,
            bn.eps,
        )?;
        Ok((dx, vec![dgamma], vec![dbeta]))
    }

    fn bn_frozen_backward(
        &mut self,
        bn: &BnLayer,
        dy: &Slices,
        relu_output: Option<&Slices>,
    ) -> Result<Slices> {
        let (gamma, var) = (self.slots[bn.gamma].clone(), self.slots[bn.var].clone());
        let pass = self.label("batch norm backward");
        dy.iter()
            .enumerate()
            .map(|(i, dy)| {
                let mask = relu_output.map(|y| &y[i]);
                batch_norm_frozen_backward(pass, dy, &gamma, &var, bn.eps, mask)
            })
            .collect()
    }

    fn relu_backward(&mut self, y: &Slices, dy: &Slices) -> Result<Slices> {
        self.label("relu backward");
        self.map2(y, dy, relu_backward)
    }

    fn max_pool(&mut self, x: &Slices) -> Result<Slices> {
        self.label("max pool");
        self.map(x, |p, x| max_pool2d(p, x, 3, 2, 1))
    }

    fn max_pool_backward(&mut self, x: &Slices, dy: &Slices) -> Result<Slices> {
        self.label("max pool backward");
        self.map2(x, dy, |p, x, dy| max_pool2d_backward(p, x, dy, 3, 2, 1))
    }

    fn avg_pool(&mut self, x: &Slices) -> Result<Slices> {
        self.label("avg pool");
        self.map(x, global_avg_pool)
    }

    fn avg_pool_backward(&mut self, dy: &Slices, h: usize, w: usize) -> Result<Slices> {
        self.label("avg pool backward");
        self.map(dy, |p, dy| global_avg_pool_backward(p, dy, h, w))
    }

    fn add(&mut self, a: &Slices, b: &Slices) -> Result<Slices> {
        self.label("residual add");
        self.map2(a, b, add)
    }

    fn linear(&mut self, weight: usize, bias: usize, x: &Slices) -> Result<Slices> {
        let (w, b) = (self.slots[weight].clone(), self.slots[bias].clone());
        self.label("fc");
        self.map(x, |p, x| linear(p, x, &w, Some(&b)))
    }

    fn linear_backward(
        &mut self,
        weight: usize,
        x: &Slices,
        dy: &Slices,
    ) -> Result<(Slices, Slices, Slices)> {
        let w = self.slots[weight].clone();
        self.label("fc backward");
        let (mut dx, mut dw, mut db) = (Vec::new(), Vec::new(), Vec::new());
        for (x, dy) in x.iter().zip(dy) {
            let g = linear_backward(self.pass(), x, &w, dy)?;
            dx.push(g.dx);
            dw.push(g.dw);
            db.push(g.db);
        }
        Ok((dx, vec![self.sum(dw)?], vec![self.sum(db)?]))
    }

    fn mse(&mut self, pred: &Slices, target: &Slices) -> Result<(Slices, Slices)> {
        let count: usize = pred.iter().map(|t| t.len()).sum();
        self.label("mse");
        let (mut losses, mut grads) = (Vec::new(), Vec::new());
        for (p, t) in pred.iter().zip(target) {
            let (l, g) = mse_loss_slice(self.pass(), p, t, count)?;
            losses.push(l);
            grads.push(g);
        }
        Ok((vec![self.sum(losses)?], grads))
    }

    fn adam(&mut self, slot: usize, grad: &Slices, step: u64) -> Result<()> {
        let (Some(m), Some(v)) = (self.m[slot].clone(), self.v[slot].clone()) else {
            return Err(Error::Invalid(format!(
                "slot {slot} has no Adam state: it is not trained"
            )));
        };
        let (param, cfg) = (self.slots[slot].clone(), self.adam);
        adam(self.label("adam"), &param, &grad[0], &m, &v, step, &cfg)
    }

    fn hw(&self, t: &Slices) -> (usize, usize) {
        (t[0].shape[2], t[0].shape[3])
    }
}
