// RoIAlign as torchvision.ops.roi_align, for the boxes of one pyramid
// level: box rows[r] of boxes [K, 4] is pooled from the map [C, H, W] into
// row rows[r] of out [K, C, P, P], or, channel-major, into column rows[r]
// of out [C * P * P, K] (the input of a 1x1 convolution over the boxes). Each bin averages grid_h x grid_w
// bilinear samples; a sample beyond -1 or past H (W) counts 0, one within
// a pixel of the edge is clamped onto it. Coordinates are computed in f32
// in torchvision's order.

struct RoiAlignParams {
    count: u32, c: u32, h: u32, w: u32,
    pooled: u32, sampling_ratio: u32, aligned: u32, spatial_scale: f32,
    total: u32, channel_major: u32, _pad0: u32, _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: RoiAlignParams;
@group(0) @binding(1) var<storage, read> feature: array<f32>;
@group(0) @binding(2) var<storage, read> boxes: array<f32>;
@group(0) @binding(3) var<storage, read> rows: array<u32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

// Channels per invocation: the sample positions and weights are computed
// once and applied to all of them.
const CB: u32 = 16u;

// One bilinear sample: the four source offsets within a plane and their
// weights, all zero outside the map.
struct Taps {
    pos: vec4<u32>,
    wt: vec4<f32>,
}

fn taps(y_in: f32, x_in: f32) -> Taps {
    var t: Taps;
    t.pos = vec4<u32>(0u);
    t.wt = vec4<f32>(0.0);
    if (y_in < -1.0 || y_in > f32(p.h) || x_in < -1.0 || x_in > f32(p.w)) {
        return t;
    }
    var y = max(y_in, 0.0);
    var x = max(x_in, 0.0);
    var y0 = u32(y);
    var x0 = u32(x);
    var y1: u32;
    var x1: u32;
    if (y0 >= p.h - 1u) {
        y0 = p.h - 1u;
        y1 = y0;
        y = f32(y0);
    } else {
        y1 = y0 + 1u;
    }
    if (x0 >= p.w - 1u) {
        x0 = p.w - 1u;
        x1 = x0;
        x = f32(x0);
    } else {
        x1 = x0 + 1u;
    }
    let ly = y - f32(y0);
    let lx = x - f32(x0);
    let hy = 1.0 - ly;
    let hx = 1.0 - lx;
    t.pos = vec4<u32>(y0 * p.w + x0, y0 * p.w + x1, y1 * p.w + x0, y1 * p.w + x1);
    t.wt = vec4<f32>(hy * hx, hy * lx, ly * hx, ly * lx);
    return t;
}

// One invocation per (box, block of CB channels, bin).
@compute @workgroup_size(64)
fn roi_align(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    let pp = p.pooled * p.pooled;
    let blocks = (p.c + CB - 1u) / CB;
    if (id >= p.count * blocks * pp) {
        return;
    }
    let bin = id % pp;
    let pw = bin % p.pooled;
    let ph = bin / p.pooled;
    let c0 = ((id / pp) % blocks) * CB;
    let row = rows[id / (pp * blocks)];
    let off = select(0.0, 0.5, p.aligned != 0u);
    let x_start = boxes[row * 4u] * p.spatial_scale - off;
    let y_start = boxes[row * 4u + 1u] * p.spatial_scale - off;
    let x_end = boxes[row * 4u + 2u] * p.spatial_scale - off;
    let y_end = boxes[row * 4u + 3u] * p.spatial_scale - off;
    var roi_w = x_end - x_start;
    var roi_h = y_end - y_start;
    if (p.aligned == 0u) {
        roi_w = max(roi_w, 1.0);
        roi_h = max(roi_h, 1.0);
    }
    let pf = f32(p.pooled);
    let bin_h = roi_h / pf;
    let bin_w = roi_w / pf;
    var grid_h = p.sampling_ratio;
    var grid_w = p.sampling_ratio;
    if (p.sampling_ratio == 0u) {
        grid_h = u32(ceil(roi_h / pf));
        grid_w = u32(ceil(roi_w / pf));
    }
    let nc = min(CB, p.c - c0);
    let hw = p.h * p.w;
    var acc: array<f32, 16>;
    for (var j = 0u; j < CB; j++) {
        acc[j] = 0.0;
    }
    for (var iy = 0u; iy < grid_h; iy++) {
        let y = y_start + f32(ph) * bin_h + (f32(iy) + 0.5) * bin_h / f32(grid_h);
        for (var ix = 0u; ix < grid_w; ix++) {
            let x = x_start + f32(pw) * bin_w + (f32(ix) + 0.5) * bin_w / f32(grid_w);
            let t = taps(y, x);
            for (var j = 0u; j < nc; j++) {
                let base = (c0 + j) * hw;
                acc[j] += t.wt.x * feature[base + t.pos.x] + t.wt.y * feature[base + t.pos.y]
                    + t.wt.z * feature[base + t.pos.z] + t.wt.w * feature[base + t.pos.w];
            }
        }
    }
    let count = f32(max(grid_h * grid_w, 1u));
    for (var j = 0u; j < nc; j++) {
        let feature_index = (c0 + j) * pp + bin;
        let i = select(row * p.c * pp + feature_index, feature_index * p.total + row,
                       p.channel_major != 0u);
        out[i] = acc[j] / count;
    }
}
