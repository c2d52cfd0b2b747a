//! Batch norm in training form: the batch's own statistics, the running
//! statistics' update and the gradients, each beside its CPU reference.

use crate::engine::{grid_1d, GpuTensor, Kernel, Pass, Shader};
use crate::error::{Error, Result};
use crate::ops::channels::channel_layout;
use crate::ops::dispatch_linear;
use crate::ops::nn::batch_norm::expect_per_channel;
use crate::ops::shape::dims4;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new(
    "batch_norm_train.wgsl",
    include_str!("../../../shaders/batch_norm_train.wgsl"),
);
/// One workgroup per channel, fixed-order tree reduction (means, bias grads).
pub const BN_CHANNEL_SUM: Kernel = Kernel::new(&SHADER, "bn_channel_sum");
pub const BN_VARIANCE: Kernel = Kernel::new(&SHADER, "bn_variance");
pub const BN_DGAMMA: Kernel = Kernel::new(&SHADER, "bn_dgamma");
pub const BN_TRAIN_DX: Kernel = Kernel::new(&SHADER, "bn_train_dx");
/// Running mean or variance, in place.
pub const BN_RUNNING_UPDATE: Kernel = Kernel::new(&SHADER, "bn_running_update");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[
    BN_CHANNEL_SUM,
    BN_VARIANCE,
    BN_DGAMMA,
    BN_TRAIN_DX,
    BN_RUNNING_UPDATE,
];

/// Per-channel statistics of one training batch; `var` is biased (divides
/// by the count, as the normalisation uses it).
#[derive(Clone, Debug)]
pub struct BnBatchStats<T> {
    pub mean: T,
    pub var: T,
}

/// Values of channel `ch` of an NCHW tensor with `hw` values per plane, in
/// image order.
fn channel_values(
    data: &[f32],
    n: usize,
    c: usize,
    hw: usize,
    ch: usize,
) -> impl Iterator<Item = f32> + '_ {
    (0..n).flat_map(move |img| data[(img * c + ch) * hw..][..hw].iter().copied())
}

/// CPU reference of training-mode batch norm: normalise with the batch's own
/// mean and (biased) variance, then the affine transform. The variance is a
/// second pass over the squared deviations (f64 throughout).
pub fn batch_norm_train_ref(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f32,
) -> Result<(Tensor, BnBatchStats<Tensor>)> {
    const OP: &str = "batch_norm_train";
    let [n, c, h, w] = dims4(OP, x.shape())?;
    expect_per_channel(OP, "gamma", gamma.shape(), c)?;
    expect_per_channel(OP, "beta", beta.shape(), c)?;
    let (hw, count) = (h * w, n * h * w);
    if count == 0 {
        return Err(Error::op(
            OP,
            format!("input {:?} has no values per channel", x.shape()),
        ));
    }
    let mut y = x.clone();
    let mut mean = Tensor::zeros(&[c]);
    let mut var = Tensor::zeros(&[c]);
    for ch in 0..c {
        let m = channel_values(x.data(), n, c, hw, ch)
            .map(|v| v as f64)
            .sum::<f64>()
            / count as f64;
        let v = channel_values(x.data(), n, c, hw, ch)
            .map(|v| (v as f64 - m).powi(2))
            .sum::<f64>()
            / count as f64;
        let inv = 1.0 / (v + eps as f64).sqrt();
        let (g, b) = (gamma.data()[ch] as f64, beta.data()[ch] as f64);
        for img in 0..n {
            for y in &mut y.data_mut()[(img * c + ch) * hw..][..hw] {
                *y = ((*y as f64 - m) * inv * g + b) as f32;
            }
        }
        mean.data_mut()[ch] = m as f32;
        var.data_mut()[ch] = v as f32;
    }
    Ok((y, BnBatchStats { mean, var }))
}

/// PyTorch's running-statistics update after a training batch of `count`
/// values per channel: `rm = (1 - momentum) rm + momentum mean`,
/// `rv = (1 - momentum) rv + momentum var count / (count - 1)` (the running
/// variance is unbiased).
pub fn update_running_stats_ref(
    running_mean: &mut Tensor,
    running_var: &mut Tensor,
    stats: &BnBatchStats<Tensor>,
    count: usize,
    momentum: f64,
) -> Result<()> {
    const OP: &str = "update_running_stats";
    let c = running_mean.len();
    expect_per_channel(OP, "running mean", running_mean.shape(), c)?;
    expect_per_channel(OP, "running variance", running_var.shape(), c)?;
    expect_per_channel(OP, "batch mean", stats.mean.shape(), c)?;
    expect_per_channel(OP, "batch variance", stats.var.shape(), c)?;
    let unbias = unbias_factor(OP, count)?;
    let blend = |r: &mut f32, v: f32, scale: f64| {
        *r = ((1.0 - momentum) * *r as f64 + momentum * v as f64 * scale) as f32;
    };
    for (r, &m) in running_mean.data_mut().iter_mut().zip(stats.mean.data()) {
        blend(r, m, 1.0);
    }
    for (r, &v) in running_var.data_mut().iter_mut().zip(stats.var.data()) {
        blend(r, v, unbias);
    }
    Ok(())
}

/// `count / (count - 1)`: turns a biased variance of `count` values into
/// the unbiased one; a single value has no unbiased variance.
fn unbias_factor(op: &'static str, count: usize) -> Result<f64> {
    if count < 2 {
        return Err(Error::op(
            op,
            format!("{count} values per channel: the unbiased variance needs at least 2"),
        ));
    }
    Ok(count as f64 / (count - 1) as f64)
}

/// CPU reference of the training-mode norm's gradients `(dx, dgamma, dbeta)`:
/// `dbeta = sum dy`, `dgamma = sum dy xhat`,
/// `dx = gamma invstd / M (M dy - dbeta - xhat dgamma)` with M values per
/// channel (the batch statistics depend on x too, hence the two sums).
pub fn batch_norm_train_backward_ref(
    x: &Tensor,
    dy: &Tensor,
    gamma: &Tensor,
    stats: &BnBatchStats<Tensor>,
    eps: f32,
) -> Result<(Tensor, Tensor, Tensor)> {
    const OP: &str = "batch_norm_train_backward";
    let [n, c, h, w] = dims4(OP, x.shape())?;
    if dy.shape() != x.shape() {
        return Err(Error::op(
            OP,
            format!(
                "gradient shape {:?} differs from the input's {:?}",
                dy.shape(),
                x.shape()
            ),
        ));
    }
    expect_per_channel(OP, "gamma", gamma.shape(), c)?;
    expect_per_channel(OP, "batch mean", stats.mean.shape(), c)?;
    expect_per_channel(OP, "batch variance", stats.var.shape(), c)?;
    let (hw, count) = (h * w, (n * h * w) as f64);
    let mut dx = Tensor::zeros(x.shape());
    let mut dgamma = Tensor::zeros(&[c]);
    let mut dbeta = Tensor::zeros(&[c]);
    for ch in 0..c {
        let m = stats.mean.data()[ch] as f64;
        let inv = 1.0 / (stats.var.data()[ch] as f64 + eps as f64).sqrt();
        let pairs =
            || channel_values(x.data(), n, c, hw, ch).zip(channel_values(dy.data(), n, c, hw, ch));
        let db: f64 = pairs().map(|(_, g)| g as f64).sum();
        let dg: f64 = pairs().map(|(v, g)| g as f64 * (v as f64 - m) * inv).sum();
        let scale = gamma.data()[ch] as f64 * inv / count;
        for img in 0..n {
            let at = (img * c + ch) * hw;
            let (xs, gs) = (&x.data()[at..][..hw], &dy.data()[at..][..hw]);
            for ((d, &v), &g) in dx.data_mut()[at..][..hw].iter_mut().zip(xs).zip(gs) {
                let xhat = (v as f64 - m) * inv;
                *d = (scale * (count * g as f64 - db - xhat * dg)) as f32;
            }
        }
        dgamma.data_mut()[ch] = dg as f32;
        dbeta.data_mut()[ch] = db as f32;
    }
    Ok((dx, dgamma, dbeta))
}

/// Mirrors `BatchNormTrainParams` in shaders/batch_norm_train.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BatchNormTrainParams {
    pub n: u32,
    pub channels: u32,
    pub hw: u32,
    pub eps: f32,
    pub scale: f32,
    pub momentum: f32,
    pub _pad0: u32,
    pub _pad1: u32,
}

impl BatchNormTrainParams {
    fn new(n: usize, channels: usize, hw: usize, eps: f32, scale: f64) -> Self {
        BatchNormTrainParams {
            n: n as u32,
            channels: channels as u32,
            hw: hw as u32,
            eps,
            scale: scale as f32,
            ..Default::default()
        }
    }
}

/// Record a per-channel reduction (one workgroup per channel) into a new
/// `[channels]` tensor; `buffers` are the kernel's inputs after the output.
fn record_channel_reduction(
    pass: &mut Pass,
    kernel: Kernel,
    params: &BatchNormTrainParams,
    buffers: &[&GpuTensor],
) -> Result<GpuTensor> {
    // One workgroup per channel: each invocation loops over a 64th of the
    // channel's N x HW values, plus the workgroup sum's 6 halvings.
    let m = params.n as u64 * params.hw as u64;
    pass.gpu().check_loop_count(
        "batch_norm",
        &format!(
            "a channel reduction over {} x {} values",
            params.n, params.hw
        ),
        m.div_ceil(64) + 6,
    )?;
    let out = pass.gpu().alloc(&[params.channels as usize])?;
    let mut all = vec![&out];
    all.extend_from_slice(buffers);
    let groups = grid_1d(pass.gpu(), params.channels as usize, 1)?;
    pass.dispatch(kernel, params, &all, groups);
    Ok(out)
}

/// The sum over every axis but 1 of an `[N, C, H, W]` or `[N, C]` device
/// tensor, in a fixed order (the bias gradients of `conv2d::channel_sum`).
pub(crate) fn record_channel_sum(pass: &mut Pass, t: &GpuTensor) -> Result<GpuTensor> {
    let (n, c, hw) = channel_layout("channel_sum", &t.shape)?;
    let params = BatchNormTrainParams::new(n, c, hw, 0.0, 1.0);
    record_channel_reduction(pass, BN_CHANNEL_SUM, &params, &[t])
}

/// `(n, c, hw)` of an NCHW tensor with at least one value per channel.
fn train_layout(op: &'static str, x: &GpuTensor) -> Result<(usize, usize, usize)> {
    let [n, c, h, w] = dims4(op, &x.shape)?;
    if n * h * w == 0 {
        return Err(Error::op(
            op,
            format!("input {:?} has no values per channel", x.shape),
        ));
    }
    Ok((n, c, h * w))
}

/// The batch's per-channel mean and biased variance: two passes (the mean,
/// then the mean squared deviation from it), each one workgroup per channel
/// with a fixed reduction order.
pub fn batch_norm_stats(pass: &mut Pass, x: &GpuTensor) -> Result<BnBatchStats<GpuTensor>> {
    batch_norm_stats_slices(pass, std::slice::from_ref(x))
}

/// `(n, c, hw)` of each slice of a batch split along N (same C, H, W), and
/// the batch's total N.
fn slices_layout(op: &'static str, xs: &[GpuTensor]) -> Result<(Vec<usize>, usize, usize)> {
    let first = xs
        .first()
        .ok_or_else(|| Error::op(op, "no slices of a batch were given"))?;
    let (_, c, hw) = train_layout(op, first)?;
    let mut rows = Vec::with_capacity(xs.len());
    for x in xs {
        let (n, ci, hwi) = train_layout(op, x)?;
        if (ci, hwi) != (c, hw) || x.shape[2..] != first.shape[2..] {
            return Err(Error::op(
                op,
                format!(
                    "slices of one batch must agree but in N: {:?} and {:?}",
                    first.shape, x.shape
                ),
            ));
        }
        rows.push(n);
    }
    Ok((rows, c, hw))
}

/// The per-channel sums of `slices` (one reduction each, then added in
/// slice order): a batch too large for one buffer, reduced in a fixed order.
fn sum_over_slices(
    pass: &mut Pass,
    kernel: Kernel,
    params: impl Fn(usize) -> BatchNormTrainParams,
    inputs: &[Vec<&GpuTensor>],
) -> Result<GpuTensor> {
    let mut total: Option<GpuTensor> = None;
    for (i, bufs) in inputs.iter().enumerate() {
        let part = record_channel_reduction(pass, kernel, &params(i), bufs)?;
        total = Some(match total {
            None => part,
            Some(t) => crate::ops::nn::add::add(pass, &t, &part)?,
        });
    }
    total.ok_or_else(|| Error::op("batch_norm", "no slices of a batch were given"))
}

/// `batch_norm_stats` of a batch held as slices along N (each small enough
/// for one storage binding): the mean of the whole batch, then the mean
/// squared deviation from it, each a per-slice reduction scaled by the
/// batch's count and summed in slice order.
pub fn batch_norm_stats_slices(
    pass: &mut Pass,
    xs: &[GpuTensor],
) -> Result<BnBatchStats<GpuTensor>> {
    const OP: &str = "batch_norm_stats";
    let (rows, c, hw) = slices_layout(OP, xs)?;
    let per_count = 1.0 / (rows.iter().sum::<usize>() * hw) as f64;
    let params = |i: usize| BatchNormTrainParams::new(rows[i], c, hw, 0.0, per_count);
    let inputs: Vec<Vec<&GpuTensor>> = xs.iter().map(|x| vec![x]).collect();
    let mean = sum_over_slices(pass, BN_CHANNEL_SUM, params, &inputs)?;
    let inputs: Vec<Vec<&GpuTensor>> = xs.iter().map(|x| vec![x, &mean]).collect();
    let var = sum_over_slices(pass, BN_VARIANCE, params, &inputs)?;
    Ok(BnBatchStats { mean, var })
}

/// In place on the device: PyTorch's running-statistics update, as
/// `update_running_stats_ref`.
pub fn update_running_stats(
    pass: &mut Pass,
    running_mean: &GpuTensor,
    running_var: &GpuTensor,
    stats: &BnBatchStats<GpuTensor>,
    count: usize,
    momentum: f64,
) -> Result<()> {
    const OP: &str = "update_running_stats";
    let c = running_mean.len();
    expect_per_channel(OP, "running mean", &running_mean.shape, c)?;
    expect_per_channel(OP, "running variance", &running_var.shape, c)?;
    expect_per_channel(OP, "batch mean", &stats.mean.shape, c)?;
    expect_per_channel(OP, "batch variance", &stats.var.shape, c)?;
    let unbias = unbias_factor(OP, count)?;
    for (running, batch, scale) in [
        (running_mean, &stats.mean, 1.0),
        (running_var, &stats.var, unbias),
    ] {
        let params = BatchNormTrainParams {
            momentum: momentum as f32,
            ..BatchNormTrainParams::new(1, c, 1, 0.0, scale)
        };
        dispatch_linear(pass, BN_RUNNING_UPDATE, &params, &[running, batch], c)?;
    }
    Ok(())
}

/// `(dx, dgamma, dbeta)` of the training-mode norm on the device, as
/// `batch_norm_train_backward_ref`: the two sums per channel (fixed order),
/// then dx element-wise.
pub fn batch_norm_train_backward(
    pass: &mut Pass,
    x: &GpuTensor,
    dy: &GpuTensor,
    gamma: &GpuTensor,
    stats: &BnBatchStats<GpuTensor>,
    eps: f32,
) -> Result<(GpuTensor, GpuTensor, GpuTensor)> {
    let (mut dx, dgamma, dbeta) = batch_norm_train_backward_slices(
        pass,
        std::slice::from_ref(x),
        std::slice::from_ref(dy),
        gamma,
        stats,
        eps,
    )?;
    Ok((dx.remove(0), dgamma, dbeta))
}

/// `batch_norm_train_backward` of a batch held as slices along N: dgamma
/// and dbeta summed over the slices in order, then each slice's dx from
/// those totals and the batch's count.
pub fn batch_norm_train_backward_slices(
    pass: &mut Pass,
    xs: &[GpuTensor],
    dys: &[GpuTensor],
    gamma: &GpuTensor,
    stats: &BnBatchStats<GpuTensor>,
    eps: f32,
) -> Result<(Vec<GpuTensor>, GpuTensor, GpuTensor)> {
    const OP: &str = "batch_norm_train_backward";
    let (rows, c, hw) = slices_layout(OP, xs)?;
    if dys.len() != xs.len() || xs.iter().zip(dys).any(|(x, dy)| dy.shape != x.shape) {
        return Err(Error::op(
            OP,
            format!(
                "gradient slices {:?} differ from the input's {:?}",
                dys.iter().map(|d| &d.shape).collect::<Vec<_>>(),
                xs.iter().map(|x| &x.shape).collect::<Vec<_>>()
            ),
        ));
    }
    expect_per_channel(OP, "gamma", &gamma.shape, c)?;
    expect_per_channel(OP, "batch mean", &stats.mean.shape, c)?;
    expect_per_channel(OP, "batch variance", &stats.var.shape, c)?;
    let sum = |i: usize| BatchNormTrainParams::new(rows[i], c, hw, eps, 1.0);
    let inputs: Vec<Vec<&GpuTensor>> = dys.iter().map(|dy| vec![dy]).collect();
    let dbeta = sum_over_slices(pass, BN_CHANNEL_SUM, sum, &inputs)?;
    let inputs: Vec<Vec<&GpuTensor>> = xs
        .iter()
        .zip(dys)
        .map(|(x, dy)| vec![x, &stats.mean, &stats.var, dy])
        .collect();
    let dgamma = sum_over_slices(pass, BN_DGAMMA, sum, &inputs)?;
    let per_count = 1.0 / (rows.iter().sum::<usize>() * hw) as f64;
    let mut dxs = Vec::with_capacity(xs.len());
    for (i, (x, dy)) in xs.iter().zip(dys).enumerate() {
        let dx = pass.gpu().alloc(&x.shape)?;
        let params = BatchNormTrainParams::new(rows[i], c, hw, eps, per_count);
        dispatch_linear(
            pass,
            BN_TRAIN_DX,
            &params,
            &[&dx, x, &stats.mean, &stats.var, dy, gamma, &dgamma, &dbeta],
            x.len(),
        )?;
        dxs.push(dx);
    }
    Ok((dxs, dgamma, dbeta))
}
