// Farneback dense optical flow as OpenCV's calcOpticalFlowFarneback computes
// it (CPU path, box-filter window): Gaussian pre-blur, bilinear pyramid,
// polynomial expansion, matrix update (the box filter and solve are in
// farneback_box.wgsl). See src/ops/image/farneback/ for the CPU references.

struct FbParams {
    src_w: u32, src_h: u32, w: u32, h: u32,
    radius: u32, channels: u32, _pad0: u32, _pad1: u32,
    mul: f32, _pad2: u32, _pad3: u32, _pad4: u32,
}

@group(0) @binding(0) var<uniform> p: FbParams;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<storage, read> a: array<f32>;
@group(0) @binding(3) var<storage, read> b: array<f32>;
@group(0) @binding(4) var<storage, read> c: array<f32>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}

// BORDER_REFLECT_101 for any offset (radii may exceed small images).
fn reflect101(i: i32, n: u32) -> u32 {
    if (n == 1u) {
        return 0u;
    }
    let m = i32(n);
    var j = i;
    loop {
        if (j < 0) {
            j = -j;
        } else if (j >= m) {
            j = 2 * m - 2 - j;
        } else {
            break;
        }
    }
    return u32(j);
}

// Gaussian pre-blur, row pass: a = [H, W] image, b = 2r+1 taps.
@compute @workgroup_size(64)
fn fb_blur_horz(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.w * p.h) {
        return;
    }
    let x = i32(i % p.w);
    let row = i - u32(x);
    let r = i32(p.radius);
    var s = 0.0;
    for (var k = -r; k <= r; k++) {
        s += a[row + reflect101(x + k, p.w)] * b[u32(k + r)];
    }
    dst[i] = s;
}

// Gaussian pre-blur, column pass.
@compute @workgroup_size(64)
fn fb_blur_vert(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.w * p.h) {
        return;
    }
    let x = i % p.w;
    let y = i32(i / p.w);
    let r = i32(p.radius);
    var s = 0.0;
    for (var k = -r; k <= r; k++) {
        s += a[reflect101(y + k, p.h) * p.w + x] * b[u32(k + r)];
    }
    dst[i] = s;
}

// Pre-blur and resize in one, for a level below the original size: only the
// blurred pixels the bilinear resize reads are computed (the same sums in the
// same order as blur then resize). Row pass: a = [src_h, src_w] image, b =
// taps, c = the resize table; out [src_h, w, 2], the row-blurred values at the
// two source columns of each output column.
@compute @workgroup_size(64)
fn fb_blur_horz_cols(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.w * p.src_h) {
        return;
    }
    let dx = i % p.w;
    let row = (i / p.w) * p.src_w;
    let r = i32(p.radius);
    for (var j = 0u; j < 2u; j++) {
        let x = i32(c[dx * 3u + j]);
        var s = 0.0;
        for (var k = -r; k <= r; k++) {
            s += a[row + reflect101(x + k, p.src_w)] * b[u32(k + r)];
        }
        dst[i * 2u + j] = s;
    }
}

// Column pass of the above and the bilinear weights: a = its output.
@compute @workgroup_size(64)
fn fb_blur_vert_resize(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.w * p.h) {
        return;
    }
    let dx = i % p.w;
    let dy = i / p.w;
    let fx = c[dx * 3u + 2u];
    let cy = (p.w + dy) * 3u;
    let fy = c[cy + 2u];
    let r = i32(p.radius);
    var v: array<f32, 4>;
    for (var q = 0u; q < 4u; q++) {
        let y = i32(c[cy + q / 2u]);
        let j = q % 2u;
        var s = 0.0;
        for (var k = -r; k <= r; k++) {
            s += a[(reflect101(y + k, p.src_h) * p.w + dx) * 2u + j] * b[u32(k + r)];
        }
        v[q] = s;
    }
    let h0 = v[0] * (1.0 - fx) + v[1] * fx;
    let h1 = v[2] * (1.0 - fx) + v[3] * fx;
    dst[i] = h0 * (1.0 - fy) + h1 * fy;
}

// Bilinear resize of [src_h, src_w, channels] to [h, w, channels], times mul.
// b holds (x0, x1, fx) per output column, then (y0, y1, fy) per row.
@compute @workgroup_size(64)
fn fb_resize(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.w * p.h) {
        return;
    }
    let x = i % p.w;
    let y = i / p.w;
    let x0 = u32(b[x * 3u]);
    let x1 = u32(b[x * 3u + 1u]);
    let fx = b[x * 3u + 2u];
    let cy = (p.w + y) * 3u;
    let y0 = u32(b[cy]);
    let y1 = u32(b[cy + 1u]);
    let fy = b[cy + 2u];
    let nc = p.channels;
    for (var ch = 0u; ch < nc; ch++) {
        let h0 = a[(y0 * p.src_w + x0) * nc + ch] * (1.0 - fx) + a[(y0 * p.src_w + x1) * nc + ch] * fx;
        let h1 = a[(y1 * p.src_w + x0) * nc + ch] * (1.0 - fx) + a[(y1 * p.src_w + x1) * nc + ch] * fx;
        dst[i * nc + ch] = (h0 * (1.0 - fy) + h1 * fy) * p.mul;
    }
}

// Polynomial expansion, vertical part: per pixel the three column sums
// [g*I, xg*(I(y+k)-I(y-k)), xxg*(I(y+k)+I(y-k))], rows clamped to the edge.
// b = [g[0..=n], xg[0..=n], xxg[0..=n], ig11, ig03, ig33, ig55].
@compute @workgroup_size(64)
fn fb_poly_vert(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.w * p.h) {
        return;
    }
    let x = i % p.w;
    let y = i32(i / p.w);
    let n = p.radius;
    var t0 = a[i] * b[0];
    var t1 = 0.0;
    var t2 = 0.0;
    for (var k = 1u; k <= n; k++) {
        let up = a[u32(max(y - i32(k), 0)) * p.w + x];
        let down = a[u32(min(y + i32(k), i32(p.h) - 1)) * p.w + x];
        let s = up + down;
        t0 += b[k] * s;
        t1 += b[n + 1u + k] * (down - up);
        t2 += b[2u * n + 2u + k] * s;
    }
    dst[i * 3u] = t0;
    dst[i * 3u + 1u] = t1;
    dst[i * 3u + 2u] = t2;
}

// Polynomial expansion, horizontal part: the five coefficients
// [r_y, r_x, r_yy, r_xx, r_xy] (OpenCV's channel order), columns clamped.
@compute @workgroup_size(64)
fn fb_poly_horz(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.w * p.h) {
        return;
    }
    let x = i32(i % p.w);
    let row = i - u32(x);
    let n = p.radius;
    let g0 = b[0];
    var b1 = a[i * 3u] * g0;
    var b2 = 0.0;
    var b3 = a[i * 3u + 1u] * g0;
    var b4 = 0.0;
    var b5 = a[i * 3u + 2u] * g0;
    var b6 = 0.0;
    for (var k = 1u; k <= n; k++) {
        let l = (row + u32(max(x - i32(k), 0))) * 3u;
        let r = (row + u32(min(x + i32(k), i32(p.w) - 1))) * 3u;
        let g = b[k];
        let xg = b[n + 1u + k];
        let xxg = b[2u * n + 2u + k];
        let tg = a[r] + a[l];
        b1 += tg * g;
        b4 += tg * xxg;
        b2 += (a[r] - a[l]) * xg;
        b3 += (a[r + 1u] + a[l + 1u]) * g;
        b6 += (a[r + 1u] - a[l + 1u]) * xg;
        b5 += (a[r + 2u] + a[l + 2u]) * g;
    }
    let ig = 3u * n + 3u;
    let ig11 = b[ig];
    let ig03 = b[ig + 1u];
    let ig33 = b[ig + 2u];
    let ig55 = b[ig + 3u];
    dst[i * 5u] = b3 * ig11;
    dst[i * 5u + 1u] = b2 * ig11;
    dst[i * 5u + 2u] = b1 * ig03 + b5 * ig33;
    dst[i * 5u + 3u] = b1 * ig03 + b4 * ig33;
    dst[i * 5u + 4u] = b6 * ig55;
}

// OpenCV's fade-out weight of the pixel `k` steps in from an edge (k < 5).
fn border_weight(k: u32) -> f32 {
    return select(0.4472, 0.14, k < 2u);
}

// Per pixel: the normal-equation terms [G11, G12, G22, h1, h2, 0, 0, 0] for
// the current flow, from R0 (a), R1 (b) sampled bilinearly at the displaced
// position, and the flow (c).
@compute @workgroup_size(64)
fn fb_update_matrices(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.w * p.h) {
        return;
    }
    let x = i % p.w;
    let y = i / p.w;
    let dx = c[i * 2u];
    let dy = c[i * 2u + 1u];
    var fx = f32(x) + dx;
    var fy = f32(y) + dy;
    let x1 = i32(floor(fx));
    let y1 = i32(floor(fy));
    fx -= f32(x1);
    fy -= f32(y1);
    let r0 = i * 5u;
    var r2: f32;
    var r3: f32;
    var r4: f32;
    var r5: f32;
    var r6: f32;
    if (x1 >= 0 && y1 >= 0 && x1 < i32(p.w) - 1 && y1 < i32(p.h) - 1) {
        let a00 = (1.0 - fx) * (1.0 - fy);
        let a01 = fx * (1.0 - fy);
        let a10 = (1.0 - fx) * fy;
        let a11 = fx * fy;
        let q = (u32(y1) * p.w + u32(x1)) * 5u;
        let s = p.w * 5u;
        var v: array<f32, 5>;
        for (var k = 0u; k < 5u; k++) {
            v[k] = a00 * b[q + k] + a01 * b[q + 5u + k] + a10 * b[q + s + k] + a11 * b[q + s + 5u + k];
        }
        r2 = v[0];
        r3 = v[1];
        r4 = (a[r0 + 2u] + v[2]) * 0.5;
        r5 = (a[r0 + 3u] + v[3]) * 0.5;
        r6 = (a[r0 + 4u] + v[4]) * 0.25;
    } else {
        r2 = 0.0;
        r3 = 0.0;
        r4 = a[r0 + 2u];
        r5 = a[r0 + 3u];
        r6 = a[r0 + 4u] * 0.5;
    }
    r2 = (a[r0] - r2) * 0.5;
    r3 = (a[r0 + 1u] - r3) * 0.5;
    r2 += r4 * dy + r6 * dx;
    r3 += r6 * dy + r5 * dx;
    if (x < 5u || y < 5u || x + 5u >= p.w || y + 5u >= p.h) {
        var scale = 1.0;
        if (x < 5u) {
            scale *= border_weight(x);
        }
        if (x + 5u >= p.w) {
            scale *= border_weight(p.w - 1u - x);
        }
        if (y < 5u) {
            scale *= border_weight(y);
        }
        if (y + 5u >= p.h) {
            scale *= border_weight(p.h - 1u - y);
        }
        r2 *= scale;
        r3 *= scale;
        r4 *= scale;
        r5 *= scale;
        r6 *= scale;
    }
    // Eight channels per pixel (three zero) so the box filter reads vec4s.
    let o = i * 8u;
    dst[o] = r4 * r4 + r6 * r6;
    dst[o + 1u] = (r4 + r5) * r6;
    dst[o + 2u] = r5 * r5 + r6 * r6;
    dst[o + 3u] = r4 * r2 + r6 * r3;
    dst[o + 4u] = r6 * r2 + r5 * r3;
    dst[o + 5u] = 0.0;
    dst[o + 6u] = 0.0;
    dst[o + 7u] = 0.0;
}

// Interleaved [h, w, 2] flow (a) to planar [2, h, w] (dst), u plane first:
// the layout the pedestrian crops read, so the flow stays on the device.
@compute @workgroup_size(64)
fn fb_planar(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    let n = p.w * p.h;
    if (i >= n) {
        return;
    }
    dst[i] = a[2u * i];
    dst[n + i] = a[2u * i + 1u];
}
