// Pointwise activations over flat f32 arrays, and the ReLU's backward.
// The output comes first (binding 1) so every entry point binds a prefix.

struct ActivationParams {
    len: u32,
    alpha: f32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: ActivationParams;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
// The input of the forward kernels; the ReLU output for relu_backward.
@group(0) @binding(2) var<storage, read> src: array<f32>;
// The gradient with respect to the ReLU output (relu_backward only).
@group(0) @binding(3) var<storage, read> dy: array<f32>;

@compute @workgroup_size(64)
fn relu(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.len) {
        return;
    }
    dst[i] = max(src[i], 0.0);
}

@compute @workgroup_size(64)
fn leaky_relu(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.len) {
        return;
    }
    let v = src[i];
    dst[i] = select(v * p.alpha, v, v >= 0.0);
}

// dx = dy where the ReLU output is positive (PyTorch's threshold_backward).
@compute @workgroup_size(64)
fn relu_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.len) {
        return;
    }
    dst[i] = select(0.0, dy[i], src[i] > 0.0);
}
