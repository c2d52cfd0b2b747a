// Mean squared error (PyTorch's MSELoss, reduction "mean") and its gradient.

struct LossParams {
    len: u32,
    // Elements the mean is over (len, or the whole batch's of which pred is a slice).
    count: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: LossParams;
// The loss [1] for mse_loss, the gradient (shaped like pred) for mse_loss_grad.
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<storage, read> pred: array<f32>;
@group(0) @binding(3) var<storage, read> targets: array<f32>;

const REDUCE: u32 = 64u;
var<workgroup> partial: array<f32, REDUCE>;

// One workgroup: each invocation sums a fixed stride of the squared
// differences, then a tree halves the partial sums in a fixed order, so the
// loss is the same bits on every run.
@compute @workgroup_size(64)
fn mse_loss(@builtin(local_invocation_index) lid: u32) {
    var s = 0.0;
    for (var i = lid; i < p.len; i += REDUCE) {
        let d = pred[i] - targets[i];
        s = fma(d, d, s);
    }
    partial[lid] = s;
    workgroupBarrier();
    for (var half = REDUCE / 2u; half > 0u; half /= 2u) {
        if (lid < half) {
            partial[lid] += partial[lid + half];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        dst[0] = partial[0] / f32(p.count);
    }
}

// grad = 2 (pred - targets) / count.
@compute @workgroup_size(64)
fn mse_loss_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.len) {
        return;
    }
    dst[i] = 2.0 * (pred[i] - targets[i]) / f32(p.count);
}
