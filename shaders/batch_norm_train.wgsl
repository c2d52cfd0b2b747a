// Training-mode batch norm over NCHW: the batch statistics, the running
// statistics update and the backward pass (the normalisation itself is
// batch_norm in batch_norm.wgsl, fed the statistics made here). Per channel
// there are M = n * hw values. Reductions run one workgroup per channel:
// each of the 64 lanes sums the elements lid, lid + 64, ... in order, then a
// shared-memory tree adds the 64 partial sums in a fixed order, so every run
// gives the same bits (no atomics).
// Bindings: the output first, then the inputs each kernel reads, in this
// order, so every entry point uses a prefix of them.

struct BatchNormTrainParams {
    n: u32,
    channels: u32,
    hw: u32,
    eps: f32,
    // What a reduction's total is multiplied by (1 / M for a mean), or what
    // the running update multiplies the batch statistic by.
    scale: f32,
    momentum: f32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: BatchNormTrainParams;
@group(0) @binding(1) var<storage, read_write> out: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read> mean: array<f32>;
@group(0) @binding(4) var<storage, read> variance: array<f32>;
@group(0) @binding(5) var<storage, read> dy: array<f32>;
@group(0) @binding(6) var<storage, read> gamma: array<f32>;
@group(0) @binding(7) var<storage, read> dgamma: array<f32>;
@group(0) @binding(8) var<storage, read> dbeta: array<f32>;

var<workgroup> partial: array<f32, 64>;

// Index of the e-th value (image-major) of channel c.
fn channel_index(c: u32, e: u32) -> u32 {
    return ((e / p.hw) * p.channels + c) * p.hw + e % p.hw;
}

// The sum of every lane's `v`, added pairwise in a fixed tree order.
fn workgroup_sum(lid: u32, v: f32) -> f32 {
    partial[lid] = v;
    workgroupBarrier();
    for (var stride = 32u; stride > 0u; stride /= 2u) {
        if (lid < stride) {
            partial[lid] += partial[lid + stride];
        }
        workgroupBarrier();
    }
    return partial[0];
}

// out[c] = scale * sum of channel c of x (a mean with scale 1 / M, a bias
// gradient or dbeta with scale 1). Workgroups: one per channel, folded into 2-D.
@compute @workgroup_size(64)
fn bn_channel_sum(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let c = wid.x + wid.y * nwg.x;
    if (c >= p.channels) {
        return;
    }
    let m = p.n * p.hw;
    var acc = 0.0;
    for (var e = lid; e < m; e += 64u) {
        acc += x[channel_index(c, e)];
    }
    let total = workgroup_sum(lid, acc);
    if (lid == 0u) {
        out[c] = total * p.scale;
    }
}

// out[c] = scale * sum of (x - mean[c])^2 over channel c: the variance's
// second pass (scale 1 / M, biased), accurate where E[x^2] - E[x]^2 is not.
@compute @workgroup_size(64)
fn bn_variance(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let c = wid.x + wid.y * nwg.x;
    if (c >= p.channels) {
        return;
    }
    let m = p.n * p.hw;
    let mu = mean[c];
    var acc = 0.0;
    for (var e = lid; e < m; e += 64u) {
        let d = x[channel_index(c, e)] - mu;
        acc += d * d;
    }
    let total = workgroup_sum(lid, acc);
    if (lid == 0u) {
        out[c] = total * p.scale;
    }
}

// dgamma[c] = sum of dy * xhat over channel c, xhat = (x - mean) / sqrt(var + eps);
// the 1 / sqrt factor is common to the channel, so it multiplies the total.
@compute @workgroup_size(64)
fn bn_dgamma(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let c = wid.x + wid.y * nwg.x;
    if (c >= p.channels) {
        return;
    }
    let m = p.n * p.hw;
    let mu = mean[c];
    var acc = 0.0;
    for (var e = lid; e < m; e += 64u) {
        let i = channel_index(c, e);
        acc += dy[i] * (x[i] - mu);
    }
    let total = workgroup_sum(lid, acc);
    if (lid == 0u) {
        out[c] = total / sqrt(variance[c] + p.eps);
    }
}

// dx = gamma * invstd * (dy - (dbeta + xhat * dgamma) / M), one invocation
// per element (the batch statistics depend on x, hence the two sums).
@compute @workgroup_size(64)
fn bn_train_dx(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.n * p.channels * p.hw) {
        return;
    }
    let c = (i / p.hw) % p.channels;
    let invstd = 1.0 / sqrt(variance[c] + p.eps);
    let xhat = (x[i] - mean[c]) * invstd;
    out[i] = gamma[c] * invstd * (dy[i] - (dbeta[c] + xhat * dgamma[c]) * p.scale);
}

// In place: out[c] = (1 - momentum) * out[c] + momentum * scale * x[c], the
// running mean (scale 1) or variance (scale M / (M - 1), unbiased) update.
@compute @workgroup_size(64)
fn bn_running_update(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let c = gid.x + gid.y * nwg.x * 64u;
    if (c >= p.channels) {
        return;
    }
    out[c] = (1.0 - p.momentum) * out[c] + p.momentum * p.scale * x[c];
}
