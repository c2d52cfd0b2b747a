// Pooling over NCHW.

struct PoolParams {
    n: u32, c: u32, h: u32, w: u32,
    ho: u32, wo: u32, kernel: u32, stride: u32,
    pad: u32, _pad0: u32, _pad1: u32, _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: PoolParams;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

// Max over the window; padding is -inf (PyTorch's max_pool2d), so a window
// always holds at least one real element when pad < kernel.
@compute @workgroup_size(64)
fn max_pool2d(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.n * p.c * p.ho * p.wo) {
        return;
    }
    let ox = i % p.wo;
    let oy = (i / p.wo) % p.ho;
    let plane = i / (p.wo * p.ho);
    let base = plane * p.h * p.w;
    var m = -3.4028235e38;
    for (var ky = 0u; ky < p.kernel; ky++) {
        let iy = i32(oy * p.stride + ky) - i32(p.pad);
        if (iy < 0 || iy >= i32(p.h)) {
            continue;
        }
        for (var kx = 0u; kx < p.kernel; kx++) {
            let ix = i32(ox * p.stride + kx) - i32(p.pad);
            if (ix < 0 || ix >= i32(p.w)) {
                continue;
            }
            m = max(m, x[base + u32(iy) * p.w + u32(ix)]);
        }
    }
    y[i] = m;
}

// Mean over each H x W plane: one invocation per (n, c).
@compute @workgroup_size(64)
fn global_avg_pool(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.n * p.c) {
        return;
    }
    let hw = p.h * p.w;
    let base = i * hw;
    var s = 0.0;
    for (var k = 0u; k < hw; k++) {
        s += x[base + k];
    }
    y[i] = s / f32(hw);
}
