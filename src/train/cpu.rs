//! The training graph on the plain-Rust references (f64 accumulation): the
//! twin every device step is checked against.

use super::graph::{BnLayer, ConvGrads, ConvLayer, DeconvLayer, TrainOps};
use crate::error::{Error, Result};
use crate::ops::concat::{concat_channels_ref, slice_channels_ref};
use crate::ops::conv::conv2d::conv2d_ref;
use crate::ops::conv::deconv2d::deconv2d_ref;
use crate::ops::conv::grad::{
    channel_sum_ref, conv2d_backward_input_ref, conv2d_backward_weight_ref, deconv2d_backward_ref,
};
use crate::ops::nn::activation::{activation_ref, relu_backward_ref};
use crate::ops::nn::add::add_ref;
use crate::ops::nn::batch_norm::{
    batch_norm_frozen_backward_ref, batch_norm_fused_ref, BatchNorm, BnEpilogue,
};
use crate::ops::nn::linear::{linear_backward_ref, linear_ref};
use crate::ops::nn::pool::{
    global_avg_pool_backward_ref, global_avg_pool_ref, max_pool2d_backward_ref, max_pool2d_ref,
};
use crate::ops::train::adam::{adam_ref, AdamConfig};
use crate::ops::train::batch_norm::{
    batch_norm_train_backward_ref, batch_norm_train_ref, update_running_stats_ref, BnBatchStats,
};
use crate::ops::train::loss::mse_loss_ref;
use crate::ops::Activation;
use crate::tensor::Tensor;

/// Slot values and Adam moments on the host.
pub struct CpuOps {
    pub slots: Vec<Tensor>,
    /// Adam's moments, for trained slots only.
    pub m: Vec<Option<Tensor>>,
    pub v: Vec<Option<Tensor>>,
    pub adam: AdamConfig,
}

impl CpuOps {
    fn bn(&self, bn: &BnLayer) -> BatchNorm {
        BatchNorm {
            mean: self.slots[bn.mean].clone(),
            var: self.slots[bn.var].clone(),
            gamma: self.slots[bn.gamma].clone(),
            beta: self.slots[bn.beta].clone(),
            eps: bn.eps,
        }
    }
}

impl TrainOps for CpuOps {
    type T = Tensor;

    fn conv(&mut self, c: &ConvLayer, x: &Tensor) -> Result<Tensor> {
        conv2d_ref(
            x,
            &self.slots[c.weight],
            c.bias.map(|b| &self.slots[b]),
            (c.stride, c.stride),
            (c.pad, c.pad),
        )
    }

    fn conv_backward(
        &mut self,
        c: &ConvLayer,
        x: &Tensor,
        dy: &Tensor,
        input_grad: bool,
    ) -> Result<ConvGrads<Tensor>> {
        let w = &self.slots[c.weight];
        let k = (w.shape()[2], w.shape()[3]);
        let s = (c.stride, c.stride);
        let p = (c.pad, c.pad);
        let dx = if input_grad {
            Some(conv2d_backward_input_ref(
                dy,
                w,
                (x.shape()[2], x.shape()[3]),
                s,
                p,
            )?)
        } else {
            None
        };
        Ok(ConvGrads {
            dx,
            dw: conv2d_backward_weight_ref(x, dy, k, s, p)?,
            db: c.bias.map(|_| channel_sum_ref(dy)).transpose()?,
        })
    }

    fn deconv(&mut self, d: &DeconvLayer, x: &Tensor) -> Result<Tensor> {
        deconv2d_ref(
            x,
            &self.slots[d.weight],
            Some(&self.slots[d.bias]),
            (d.stride, d.stride),
            (d.pad, d.pad),
        )
    }

    fn deconv_backward(
        &mut self,
        d: &DeconvLayer,
        x: &Tensor,
        dy: &Tensor,
    ) -> Result<ConvGrads<Tensor>> {
        let (dx, dw) = deconv2d_backward_ref(
            x,
            dy,
            &self.slots[d.weight],
            (d.stride, d.stride),
            (d.pad, d.pad),
        )?;
        Ok(ConvGrads {
            dx: Some(dx),
            dw,
            db: Some(channel_sum_ref(dy)?),
        })
    }

    fn concat(&mut self, parts: &[Tensor]) -> Result<Tensor> {
        concat_channels_ref(&parts.iter().collect::<Vec<_>>())
    }

    fn slice_channels(&mut self, x: &Tensor, offset: usize, count: usize) -> Result<Tensor> {
        slice_channels_ref(x, offset, count)
    }

    fn bn_train(
        &mut self,
        bn: &BnLayer,
        x: &Tensor,
        momentum: f64,
        e: BnEpilogue<Tensor>,
    ) -> Result<(Tensor, BnBatchStats<Tensor>)> {
        let (mut y, stats) =
            batch_norm_train_ref(x, &self.slots[bn.gamma], &self.slots[bn.beta], bn.eps)?;
        if let Some(r) = e.residual {
            y = add_ref(&y, r)?;
        }
        if e.relu {
            y = activation_ref(&y, Activation::Relu);
        }
        let count = x.len() / x.shape()[1];
        let (mut mean, mut var) = (self.slots[bn.mean].clone(), self.slots[bn.var].clone());
        update_running_stats_ref(&mut mean, &mut var, &stats, count, momentum)?;
        self.slots[bn.mean] = mean;
        self.slots[bn.var] = var;
        Ok((y, stats))
    }

    fn bn_eval(&mut self, bn: &BnLayer, x: &Tensor, e: BnEpilogue<Tensor>) -> Result<Tensor> {
        batch_norm_fused_ref(x, &self.bn(bn), e)
    }

    fn bn_train_backward(
        &mut self,
        bn: &BnLayer,
        x: &Tensor,
        dy: &Tensor,
        stats: &BnBatchStats<Tensor>,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        batch_norm_train_backward_ref(x, dy, &self.slots[bn.gamma], stats, bn.eps)
    }

    fn bn_frozen_backward(
        &mut self,
        bn: &BnLayer,
        dy: &Tensor,
        relu_output: Option<&Tensor>,
    ) -> Result<Tensor> {
        let dy = match relu_output {
            Some(y) => relu_backward_ref(y, dy)?,
            None => dy.clone(),
        };
        batch_norm_frozen_backward_ref(&dy, &self.slots[bn.gamma], &self.slots[bn.var], bn.eps)
    }

    fn relu_backward(&mut self, y: &Tensor, dy: &Tensor) -> Result<Tensor> {
        relu_backward_ref(y, dy)
    }

    fn max_pool(&mut self, x: &Tensor) -> Result<Tensor> {
        max_pool2d_ref(x, 3, 2, 1)
    }

    fn max_pool_backward(&mut self, x: &Tensor, dy: &Tensor) -> Result<Tensor> {
        max_pool2d_backward_ref(x, dy, 3, 2, 1)
    }

    fn avg_pool(&mut self, x: &Tensor) -> Result<Tensor> {
        global_avg_pool_ref(x)
    }

    fn avg_pool_backward(&mut self, dy: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        global_avg_pool_backward_ref(dy, h, w)
    }

    fn add(&mut self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        add_ref(a, b)
    }

    fn linear(&mut self, weight: usize, bias: usize, x: &Tensor) -> Result<Tensor> {
        linear_ref(x, &self.slots[weight], Some(&self.slots[bias]))
    }

    fn linear_backward(
        &mut self,
        weight: usize,
        x: &Tensor,
        dy: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let g = linear_backward_ref(x, &self.slots[weight], dy)?;
        Ok((g.dx, g.dw, g.db))
    }

    fn mse(&mut self, pred: &Tensor, target: &Tensor) -> Result<(Tensor, Tensor)> {
        let (loss, grad) = mse_loss_ref(pred, target)?;
        Ok((Tensor::new(vec![1], vec![loss as f32])?, grad))
    }

    fn adam(&mut self, slot: usize, grad: &Tensor, step: u64) -> Result<()> {
        let (Some(m), Some(v)) = (self.m[slot].as_mut(), self.v[slot].as_mut()) else {
            return Err(Error::Invalid(format!(
                "slot {slot} has no Adam state: it is not trained"
            )));
        };
        adam_ref(&mut self.slots[slot], grad, m, v, step, &self.adam)
    }

    fn hw(&self, t: &Tensor) -> (usize, usize) {
        (t.shape()[2], t.shape()[3])
    }
}
