// Batch norm in inference form over NCHW:
// y = (x - mean) / sqrt(var + eps) * gamma + beta, per channel.
// Models fold it into the preceding convolution at load time; this kernel is
// the op on its own (and what a backward pass will pair with).

struct BatchNormParams {
    len: u32,
    channels: u32,
    hw: u32,
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: BatchNormParams;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> mean: array<f32>;
@group(0) @binding(3) var<storage, read> variance: array<f32>;
@group(0) @binding(4) var<storage, read> gamma: array<f32>;
@group(0) @binding(5) var<storage, read> beta: array<f32>;
@group(0) @binding(6) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(64)
fn batch_norm(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.len) {
        return;
    }
    let c = (i / p.hw) % p.channels;
    y[i] = (x[i] - mean[c]) / sqrt(variance[c] + p.eps) * gamma[c] + beta[c];
}
