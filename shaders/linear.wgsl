// Fully connected layer: y[n, o] = b[o] + sum_k x[n, k] * w[o, k]
// (PyTorch's Linear weight layout [out, in]).

struct LinearParams {
    n: u32,
    in_features: u32,
    out_features: u32,
    has_bias: u32,
}

@group(0) @binding(0) var<uniform> p: LinearParams;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> b: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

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
        s = b[o];
    }
    for (var k = 0u; k < p.in_features; k++) {
        s = fma(x[row * p.in_features + k], w[o * p.in_features + k], s);
    }
    y[i] = s;
}
