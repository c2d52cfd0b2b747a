// Farneback's box-filtered solve (see src/ops/farneback.rs): the matrices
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

// Vertical part: sums of 2r+1 rows, rows clamped to the edge.
@compute @workgroup_size(64)
fn fb_box_vert(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.w * p.h) {
        return;
    }
    let x = i % p.w;
    let y = i32(i / p.w);
    let r = i32(p.radius);
    var s0 = vec4<f32>(0.0);
    var s1 = 0.0;
    for (var k = -r; k <= r; k++) {
        let o = (u32(clamp(y + k, 0, i32(p.h) - 1)) * p.w + x) * 2u;
        s0 += m[o];
        s1 += m[o + 1u].x;
    }
    dst[i * 2u] = s0;
    dst[i * 2u + 1u] = vec4<f32>(s1, 0.0, 0.0, 0.0);
}

// a*b - c*d with one rounding (Kahan's fma trick): the determinant of a
// nearly singular G cancels, and OpenCV computes it in double.
fn diff_of_products(a: f32, b: f32, c: f32, d: f32) -> f32 {
    let w = c * d;
    let e = fma(-c, d, w);
    let f = fma(a, b, -w);
    return f + e;
}

// Horizontal part, then the 2x2 solve of blur(G) d = blur(h) with OpenCV's
// 1e-3 regularisation of the determinant. The flow is [H, W, 2]: pixel i is
// half of vec4 i / 2.
@compute @workgroup_size(64)
fn fb_box_horz_solve(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.w * p.h) {
        return;
    }
    let x = i32(i % p.w);
    let row = i - u32(x);
    let r = i32(p.radius);
    var s0 = vec4<f32>(0.0);
    var s1 = 0.0;
    for (var k = -r; k <= r; k++) {
        let o = (row + u32(clamp(x + k, 0, i32(p.w) - 1))) * 2u;
        s0 += m[o];
        s1 += m[o + 1u].x;
    }
    let scale = 1.0 / f32(p.block * p.block);
    let g = s0 * scale;
    let h2 = s1 * scale;
    let idet = 1.0 / (diff_of_products(g.x, g.z, g.y, g.y) + 1e-3);
    let u = diff_of_products(g.x, h2, g.y, g.w) * idet;
    let v = diff_of_products(g.z, g.w, g.y, h2) * idet;
    let half = (i & 1u) * 2u;
    dst[i / 2u][half] = u;
    dst[i / 2u][half + 1u] = v;
}
