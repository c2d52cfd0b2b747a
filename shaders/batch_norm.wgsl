// Batch norm with given statistics over NCHW, with the training step's
// neighbours fused in so each is not a pass of its own over memory:
//   v = x, or 0 where the mask (a ReLU's output) is not positive
//   v = (v - mean) / sqrt(var + eps) * gamma + beta, per channel
//   v = v + residual                (flags bit 0)
//   v = max(v, 0)                   (flags bit 1)
// The mask (flags bit 2) is the ReLU backward in front of a frozen norm's
// input gradient; the residual and ReLU are a block's epilogue. Inference
// folds the norm into the preceding convolution; this kernel is the op on
// its own, in training and wherever a norm stays unfolded.

struct BatchNormParams {
    len: u32,
    channels: u32,
    hw: u32,
    eps: f32,
    flags: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: BatchNormParams;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> mean: array<f32>;
@group(0) @binding(3) var<storage, read> variance: array<f32>;
@group(0) @binding(4) var<storage, read> gamma: array<f32>;
@group(0) @binding(5) var<storage, read> beta: array<f32>;
// Bound to x when the flags do not read them.
@group(0) @binding(6) var<storage, read> residual: array<f32>;
@group(0) @binding(7) var<storage, read> mask: array<f32>;
@group(0) @binding(8) var<storage, read_write> y: array<f32>;

const RESIDUAL: u32 = 1u;
const RELU: u32 = 2u;
const MASK: u32 = 4u;

@compute @workgroup_size(64)
fn batch_norm(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.len) {
        return;
    }
    let c = (i / p.hw) % p.channels;
    var v = x[i];
    if ((p.flags & MASK) != 0u && mask[i] <= 0.0) {
        v = 0.0;
    }
    v = (v - mean[c]) / sqrt(variance[c] + p.eps) * gamma[c] + beta[c];
    if ((p.flags & RESIDUAL) != 0u) {
        v = v + residual[i];
    }
    if ((p.flags & RELU) != 0u) {
        v = max(v, 0.0);
    }
    y[i] = v;
}
