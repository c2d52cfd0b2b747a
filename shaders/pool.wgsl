// Pooling over NCHW, and its backward. The output comes first (binding 1)
// so every entry point binds a prefix.

struct PoolParams {
    n: u32, c: u32, h: u32, w: u32,
    ho: u32, wo: u32, kernel: u32, stride: u32,
    pad: u32, _pad0: u32, _pad1: u32, _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: PoolParams;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
// The pool's input x; dy for global_avg_pool_backward.
@group(0) @binding(2) var<storage, read> src: array<f32>;
// The gradient with respect to the max pool's output (max_pool2d_backward only).
@group(0) @binding(3) var<storage, read> dy: array<f32>;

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
            m = max(m, src[base + u32(iy) * p.w + u32(ix)]);
        }
    }
    dst[i] = m;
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
        s += src[base + k];
    }
    dst[i] = s / f32(hw);
}

// The in-plane index of window (oy, ox)'s first maximum in scan order
// (ky outer, kx inner; strictly greater wins, so ties keep the earlier
// element, and padding never wins), as PyTorch's max_pool2d records it.
fn window_argmax(base: u32, oy: u32, ox: u32) -> u32 {
    var best = 0u;
    var m = 0.0;
    var found = false;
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
            let at = u32(iy) * p.w + u32(ix);
            let v = src[base + at];
            if (!found || v > m) {
                best = at;
                m = v;
                found = true;
            }
        }
    }
    return best;
}

// Each window's argmax (window_argmax's in-plane index, exact as an f32
// below 2^24 pixels a plane), for max_pool2d_backward: found once per
// window instead of once per window and input element under it.
@compute @workgroup_size(64)
fn max_pool2d_argmax(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.n * p.c * p.ho * p.wo) {
        return;
    }
    let ox = i % p.wo;
    let oy = (i / p.wo) % p.ho;
    let plane = i / (p.wo * p.ho);
    dst[i] = f32(window_argmax(plane * p.h * p.w, oy, ox));
}

// Gather form: one invocation per input element sums, in window order, the
// dy of every window whose argmax (src, from max_pool2d_argmax) it is. No
// atomics, so it is deterministic.
@compute @workgroup_size(64)
fn max_pool2d_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.n * p.c * p.h * p.w) {
        return;
    }
    let at = i % (p.h * p.w);
    let plane = i / (p.h * p.w);
    let iy = at / p.w;
    let ix = at % p.w;
    // Windows oy with oy * stride - pad <= iy <= oy * stride - pad + kernel - 1.
    let py = iy + p.pad;
    let px = ix + p.pad;
    let oy0 = select(0u, (py + 1u - p.kernel + p.stride - 1u) / p.stride, py + 1u > p.kernel);
    let ox0 = select(0u, (px + 1u - p.kernel + p.stride - 1u) / p.stride, px + 1u > p.kernel);
    let oy1 = min(py / p.stride + 1u, p.ho);
    let ox1 = min(px / p.stride + 1u, p.wo);
    var s = 0.0;
    for (var oy = oy0; oy < oy1; oy++) {
        for (var ox = ox0; ox < ox1; ox++) {
            let o = (plane * p.ho + oy) * p.wo + ox;
            if (u32(src[o]) == at) {
                s += dy[o];
            }
        }
    }
    dst[i] = s;
}

// dx[n, c, y, x] = dy[n, c] / (H * W): one invocation per input element.
@compute @workgroup_size(64)
fn global_avg_pool_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    let hw = p.h * p.w;
    if (i >= p.n * p.c * hw) {
        return;
    }
    dst[i] = src[i / hw] / f32(hw);
}
