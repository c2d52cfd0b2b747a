// Farneback's box-filtered solve (see src/ops/image/farneback/): the matrices
// [G11, G12, G22, h1, h2, 0, 0, 0] per pixel are read as two vec4s, since on
// CPU adapters such as lavapipe every per-invocation load is a gather and
// the 15x15 window makes these the heaviest kernels of the flow.

struct FbBoxParams {
    w: u32, h: u32, radius: u32, block: u32,
}

@group(0) @binding(0) var<uniform> p: FbBoxParams;
// Box sums (vertical pass), or the flow [H, W, 2] written as pixel pairs.
@group(0) @binding(1) var<storage, read_write> dst: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> m: array<vec4<f32>>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}

// Rows one invocation of the vertical pass covers: the first sum is direct,
// the next ones slide (add the entering row, subtract the leaving one), so a
// run reads RUN + 2r rows instead of RUN * (2r + 1), and rounding drifts over
// RUN steps only.
const RUN: u32 = 8u;

fn row_of(y: i32) -> u32 {
    return u32(clamp(y, 0, i32(p.h) - 1));
}

// Vertical part: sums of 2r+1 rows, rows clamped to the edge. One
// invocation per column and run of RUN rows.
@compute @workgroup_size(64)
fn fb_box_vert(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    let runs = (p.h + RUN - 1u) / RUN;
    if (i >= p.w * runs) {
        return;
    }
    let x = i % p.w;
    let y0 = (i / p.w) * RUN;
    let r = i32(p.radius);
    var s0 = vec4<f32>(0.0);
    var s1 = 0.0;
    for (var k = -r; k <= r; k++) {
        let o = (row_of(i32(y0) + k) * p.w + x) * 2u;
        s0 += m[o];
        s1 += m[o + 1u].x;
    }
    let y1 = min(y0 + RUN, p.h);
    for (var y = y0; y < y1; y++) {
        if (y > y0) {
            let add = (row_of(i32(y) + r) * p.w + x) * 2u;
            let sub = (row_of(i32(y) - r - 1) * p.w + x) * 2u;
            s0 += m[add] - m[sub];
            s1 += m[add + 1u].x - m[sub + 1u].x;
        }
        let o = (y * p.w + x) * 2u;
        dst[o] = s0;
        dst[o + 1u] = vec4<f32>(s1, 0.0, 0.0, 0.0);
    }
}

// a*b - c*d with one rounding (Kahan's fma trick): the determinant of a
// nearly singular G cancels, and OpenCV computes it in double.
fn diff_of_products(a: f32, b: f32, c: f32, d: f32) -> f32 {
    let w = c * d;
    let e = fma(-c, d, w);
    let f = fma(a, b, -w);
    return f + e;
}

fn col_of(x: i32) -> u32 {
    return u32(clamp(x, 0, i32(p.w) - 1));
}

// Horizontal part (runs of RUN columns, sliding as the vertical part), then
// the 2x2 solve of blur(G) d = blur(h) with OpenCV's 1e-3 regularisation of
// the determinant. The flow is [H, W, 2]: pixel i is half of vec4 i / 2.
@compute @workgroup_size(64)
fn fb_box_horz_solve(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    let runs = (p.w + RUN - 1u) / RUN;
    if (i >= runs * p.h) {
        return;
    }
    let x0 = (i % runs) * RUN;
    let row = (i / runs) * p.w;
    let r = i32(p.radius);
    var s0 = vec4<f32>(0.0);
    var s1 = 0.0;
    for (var k = -r; k <= r; k++) {
        let o = (row + col_of(i32(x0) + k)) * 2u;
        s0 += m[o];
        s1 += m[o + 1u].x;
    }
    let scale = 1.0 / f32(p.block * p.block);
    let x1 = min(x0 + RUN, p.w);
    for (var x = x0; x < x1; x++) {
        if (x > x0) {
            let add = (row + col_of(i32(x) + r)) * 2u;
            let sub = (row + col_of(i32(x) - r - 1)) * 2u;
            s0 += m[add] - m[sub];
            s1 += m[add + 1u].x - m[sub + 1u].x;
        }
        let g = s0 * scale;
        let h2 = s1 * scale;
        let idet = 1.0 / (diff_of_products(g.x, g.z, g.y, g.y) + 1e-3);
        let u = diff_of_products(g.x, h2, g.y, g.w) * idet;
        let v = diff_of_products(g.z, g.w, g.y, h2) * idet;
        let px = row + x;
        let half = (px & 1u) * 2u;
        dst[px / 2u][half] = u;
        dst[px / 2u][half + 1u] = v;
    }
}
