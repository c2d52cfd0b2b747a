// Fully connected layer: y[n, o] = b[o] + sum_k x[n, k] * w[o, k]
// (PyTorch's Linear weight layout [out, in]), and its backward. The output
// comes first (binding 1) so every entry point binds a prefix.

struct LinearParams {
    n: u32,
    in_features: u32,
    out_features: u32,
    has_bias: u32,
}

@group(0) @binding(0) var<uniform> p: LinearParams;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
// x for the forward; dy [N, out] for the backward kernels.
@group(0) @binding(2) var<storage, read> a: array<f32>;
// The weight for the forward and for dx; x for dw.
@group(0) @binding(3) var<storage, read> b: array<f32>;
@group(0) @binding(4) var<storage, read> bias: array<f32>;

@compute @workgroup_size(64)
fn linear(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.n * p.out_features) {
        return;
    }
    let o = i % p.out_features;
    let row = i / p.out_features;
    var s = 0.0;
    if (p.has_bias != 0u) {
        s = bias[o];
    }
    for (var k = 0u; k < p.in_features; k++) {
        s = fma(a[row * p.in_features + k], b[o * p.in_features + k], s);
    }
    dst[i] = s;
}

// dx[n, k] = sum_o dy[n, o] * w[o, k]: one invocation per element of dx.
@compute @workgroup_size(64)
fn linear_backward_input(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.n * p.in_features) {
        return;
    }
    let k = i % p.in_features;
    let row = i / p.in_features;
    var s = 0.0;
    for (var o = 0u; o < p.out_features; o++) {
        s = fma(a[row * p.out_features + o], b[o * p.in_features + k], s);
    }
    dst[i] = s;
}

// dw[o, k] = sum_n dy[n, o] * x[n, k]: one invocation per element of dw.
@compute @workgroup_size(64)
fn linear_backward_weight(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.out_features * p.in_features) {
        return;
    }
    let k = i % p.in_features;
    let o = i / p.in_features;
    var s = 0.0;
    for (var row = 0u; row < p.n; row++) {
        s = fma(a[row * p.out_features + o], b[row * p.in_features + k], s);
    }
    dst[i] = s;
}

// db[o] = sum_n dy[n, o].
@compute @workgroup_size(64)
fn linear_backward_bias(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let o = gid.x + gid.y * nwg.x * 64u;
    if (o >= p.out_features) {
        return;
    }
    var s = 0.0;
    for (var row = 0u; row < p.n; row++) {
        s += a[row * p.out_features + o];
    }
    dst[o] = s;
}
