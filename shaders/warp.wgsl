// Warping and channel norms between the FlowNet2 stages.
//
// warp: out[c, y, x] = bilinear sample of src[c] at (x + s*u, y + s*v), with
// (u, v) = aux[0..2, y, x] (the flow) and s = flow_scale. As in the public
// port's Resample2d: the four neighbours are floor and floor + 1 of each
// coordinate, each index clamped to the image, weights from the unclamped
// fraction. Clamping the coordinate to [0, size - 1] first gives the same
// result (outside the image both neighbours coincide) and keeps the integer
// conversion in range for any flow.
//
// channel_norm: out[0, y, x] = sqrt(sum_c (src[c, y, x] - aux[c, y, x])^2),
// or of src alone when has_aux is 0.
//
// stage_input: the FlowNetS input between stages in one pass. src holds x0
// (channels src_c_offset..+c) then x1 (the next c), aux the flow in pixels;
// writes, from out_c_offset: warp(x1) (c channels), the flow / flow_div
// (2 channels), then the norm of x0 - warp(x1) (1 channel).
//
// Every tensor is a channel range (offset, total) of a larger NCHW tensor,
// so the kernels read and write inside concatenations without copies. One invocation per pixel, looping over channels, so the
// sampling weights are computed once per pixel.

struct WarpParams {
    n: u32, c: u32, h: u32, w: u32,
    src_c_offset: u32, src_c_total: u32, aux_c_offset: u32, aux_c_total: u32,
    out_c_offset: u32, out_c_total: u32, flow_scale: f32, has_aux: u32,
    flow_div: f32, _pad0: u32, _pad1: u32, _pad2: u32,
}

// The bilinear sample position of pixel `pix` of image `n`: neighbour
// indices (xl, xr, yt, yb) and fractions (ax, ay).
struct Sample {
    xl: u32, xr: u32, yt: u32, yb: u32,
    ax: f32, ay: f32,
}

fn sample_at(n: u32, pix: u32) -> Sample {
    let hw = p.h * p.w;
    let y = pix / p.w;
    let x = pix % p.w;
    let fbase = (n * p.aux_c_total + p.aux_c_offset) * hw + pix;
    let xf = clamp(f32(x) + p.flow_scale * aux[fbase], 0.0, f32(p.w - 1u));
    let yf = clamp(f32(y) + p.flow_scale * aux[fbase + hw], 0.0, f32(p.h - 1u));
    let x0 = floor(xf);
    let y0 = floor(yf);
    var s: Sample;
    s.ax = xf - x0;
    s.ay = yf - y0;
    s.xl = u32(x0);
    s.yt = u32(y0);
    s.xr = min(s.xl + 1u, p.w - 1u);
    s.yb = min(s.yt + 1u, p.h - 1u);
    return s;
}

// Channel `ch` of `src` (absolute channel index) sampled at `s`.
fn bilinear(n: u32, ch: u32, s: Sample) -> f32 {
    let base = (n * p.src_c_total + ch) * p.h * p.w;
    var v = (1.0 - s.ax) * (1.0 - s.ay) * src[base + s.yt * p.w + s.xl];
    v += s.ax * (1.0 - s.ay) * src[base + s.yt * p.w + s.xr];
    v += (1.0 - s.ax) * s.ay * src[base + s.yb * p.w + s.xl];
    v += s.ax * s.ay * src[base + s.yb * p.w + s.xr];
    return v;
}

@group(0) @binding(0) var<uniform> p: WarpParams;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read> aux: array<f32>;
@group(0) @binding(3) var<storage, read_write> output: array<f32>;

@compute @workgroup_size(64)
fn warp(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    let hw = p.h * p.w;
    if (i >= p.n * hw) {
        return;
    }
    let n = i / hw;
    let pix = i % hw;
    let s = sample_at(n, pix);
    for (var c = 0u; c < p.c; c++) {
        output[(n * p.out_c_total + p.out_c_offset + c) * hw + pix] = bilinear(n, p.src_c_offset + c, s);
    }
}

@compute @workgroup_size(64)
fn stage_input(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    let hw = p.h * p.w;
    if (i >= p.n * hw) {
        return;
    }
    let n = i / hw;
    let pix = i % hw;
    let s = sample_at(n, pix);
    let obase = n * p.out_c_total + p.out_c_offset;
    var norm = 0.0;
    for (var c = 0u; c < p.c; c++) {
        let wv = bilinear(n, p.src_c_offset + p.c + c, s);
        output[(obase + c) * hw + pix] = wv;
        let d = src[(n * p.src_c_total + p.src_c_offset + c) * hw + pix] - wv;
        norm = fma(d, d, norm);
    }
    let fbase = (n * p.aux_c_total + p.aux_c_offset) * hw + pix;
    output[(obase + p.c) * hw + pix] = aux[fbase] / p.flow_div;
    output[(obase + p.c + 1u) * hw + pix] = aux[fbase + hw] / p.flow_div;
    output[(obase + p.c + 2u) * hw + pix] = sqrt(norm);
}

@compute @workgroup_size(64)
fn channel_norm(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    let hw = p.h * p.w;
    if (i >= p.n * hw) {
        return;
    }
    let n = i / hw;
    let pix = i % hw;
    var s = 0.0;
    for (var c = 0u; c < p.c; c++) {
        var v = src[(n * p.src_c_total + p.src_c_offset + c) * hw + pix];
        if (p.has_aux != 0u) {
            v -= aux[(n * p.aux_c_total + p.aux_c_offset + c) * hw + pix];
        }
        s = fma(v, v, s);
    }
    output[(n * p.out_c_total + p.out_c_offset) * hw + pix] = sqrt(s);
}
