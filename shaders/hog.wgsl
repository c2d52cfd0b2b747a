// HOG as OpenCV's HOGDescriptor computes it (see src/ops/image/hog.rs and
// ../shared/data/hog/README.md): bit-exact pyramid resize, gradients, block
// histograms with L2-Hys (window scores are in hog_scores.wgsl).
//
// Every per-pixel value is one vec4 (an image pixel is (r, g, b, 0), a
// gradient (mag*(1-frac), mag*frac, bin0, 0)) and a block histogram is 9
// vec4s, one per bin, holding its 4 cells: on CPU adapters such as lavapipe
// each per-invocation load is a gather, so one load per pixel instead of
// three or four matters, and the histogram accumulates in registers.

struct HogParams {
    src_w: u32, src_h: u32, w: u32, h: u32,
    nbx: u32, nby: u32, _pad0: u32, _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: HogParams;
@group(0) @binding(1) var<storage, read_write> dst: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> src: array<vec4<f32>>;
// Resize: coefficient table. Gradient and blocks: constant tables.
@group(0) @binding(3) var<storage, read> aux: array<f32>;

// Offsets into the constant table (src/ops/image/hog.rs `tables`).
const GAUSS: u32 = 0u;
const ATAN: u32 = 256u;
const NBINS: u32 = 9u;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}

// cv::resize INTER_LINEAR_EXACT on 8-bit values, in integers: horizontal
// pass, vertical pass, (v + 2^15) >> 16. aux holds i0 * 512 + w per output
// column, then per row; the second tap is i0 + 1 clamped (its weight is 0
// wherever the clamp matters).
@compute @workgroup_size(64)
fn hog_resize(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.w * p.h) {
        return;
    }
    let x = i % p.w;
    let y = i / p.w;
    let cx = u32(aux[x]);
    let cy = u32(aux[p.w + y]);
    let x0 = cx >> 9u;
    let x1 = min(x0 + 1u, p.src_w - 1u);
    let wx = vec4<u32>(cx & 511u);
    let y0 = cy >> 9u;
    let y1 = min(y0 + 1u, p.src_h - 1u);
    let wy = vec4<u32>(cy & 511u);
    let full = vec4<u32>(256u);
    let h0 = vec4<u32>(src[y0 * p.src_w + x0]) * (full - wx) + vec4<u32>(src[y0 * p.src_w + x1]) * wx;
    let h1 = vec4<u32>(src[y1 * p.src_w + x0]) * (full - wx) + vec4<u32>(src[y1 * p.src_w + x1]) * wx;
    let v = h0 * (full - wy) + h1 * wy;
    dst[i] = vec4<f32>((v + vec4<u32>(32768u)) >> vec4<u32>(16u));
}

fn reflect101(i: i32, n: u32) -> u32 {
    if (n == 1u) {
        return 0u;
    }
    var j = i;
    if (j < 0) {
        j = -j;
    }
    if (j >= i32(n)) {
        j = 2 * i32(n) - 2 - j;
    }
    return u32(j);
}

// cv::cartToPolar's vectorised polynomial atan2, in radians.
fn fast_atan(y: f32, x: f32) -> f32 {
    let ax = abs(x);
    let ay = abs(y);
    let c = min(ax, ay) / (max(ax, ay) + aux[ATAN + 6u]);
    let cc = c * c;
    var a = fma(fma(fma(cc, aux[ATAN + 3u], aux[ATAN + 2u]), cc, aux[ATAN + 1u]), cc, aux[ATAN]) * c;
    if (ax < ay) {
        a = 90.0 - a;
    }
    if (x < 0.0) {
        a = 180.0 - a;
    }
    if (y < 0.0) {
        a = 360.0 - a;
    }
    return a * aux[ATAN + 4u];
}

// Per pixel: the gradient of the channel with the largest magnitude (of the
// sqrt-gamma image), split into two orientation bins.
@compute @workgroup_size(64)
fn hog_gradient(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.w * p.h) {
        return;
    }
    let x = i % p.w;
    let y = i / p.w;
    let xm = reflect101(i32(x) - 1, p.w);
    let xp = reflect101(i32(x) + 1, p.w);
    let ym = reflect101(i32(y) - 1, p.h);
    let yp = reflect101(i32(y) + 1, p.h);
    // sqrt of 0..255 is correctly rounded here and in Rust, as OpenCV's table.
    let dx = sqrt(src[y * p.w + xp]) - sqrt(src[y * p.w + xm]);
    let dy = sqrt(src[yp * p.w + x]) - sqrt(src[ym * p.w + x]);
    let m = dx * dx + dy * dy;
    // Channels: r, g, b = 0, 1, 2; OpenCV's order is B, G, R.
    var bx: f32;
    var by: f32;
    if (x < p.w / 4u * 4u) {
        // OpenCV's SIMD loop: ties go to the lowest BGR index.
        let r_wins = m.x > m.y;
        let gx = select(dx.y, dx.x, r_wins);
        let gy = select(dy.y, dy.x, r_wins);
        let b_loses = max(m.x, m.y) > m.z;
        bx = select(dx.z, gx, b_loses);
        by = select(dy.z, gy, b_loses);
    } else {
        // Its scalar tail: ties go to the highest.
        bx = dx.x;
        by = dy.x;
        var bm = m.x;
        if (bm < m.y) {
            bx = dx.y;
            by = dy.y;
            bm = m.y;
        }
        if (bm < m.z) {
            bx = dx.z;
            by = dy.z;
        }
    }
    let mag = sqrt(fma(bx, bx, by * by));
    let a = fast_atan(by, bx) * aux[ATAN + 5u] - 0.5;
    let hidx = floor(a);
    let frac = a - hidx;
    var bin = i32(hidx);
    if (bin < 0) {
        bin += i32(NBINS);
    } else if (bin >= i32(NBINS)) {
        bin -= i32(NBINS);
    }
    dst[i] = vec4<f32>(mag * (1.0 - frac), mag * frac, f32(bin), 0.0);
}

// One block: Gaussian-weighted votes with bilinear cell weights (cell
// coordinate (j+0.5)/8 - 0.5, votes outside the block dropped), then L2-Hys.
// h[k] holds bin k of the 4 cells (top-left, bottom-left, top-right,
// bottom-right); a pixel adds to every bin through selects rather than an
// indexed store, which CPU adapters scatter lane by lane.
@compute @workgroup_size(64)
fn hog_blocks(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = index(gid, nwg);
    if (b >= p.nbx * p.nby) {
        return;
    }
    let bx = b % p.nbx;
    let by = b / p.nbx;
    // Nine named accumulators, not an array: CPU adapters keep an indexed
    // array in memory.
    var h0 = vec4<f32>(0.0);
    var h1 = vec4<f32>(0.0);
    var h2 = vec4<f32>(0.0);
    var h3 = vec4<f32>(0.0);
    var h4 = vec4<f32>(0.0);
    var h5 = vec4<f32>(0.0);
    var h6 = vec4<f32>(0.0);
    var h7 = vec4<f32>(0.0);
    var h8 = vec4<f32>(0.0);
    for (var i = 0u; i < 16u; i++) {
        // Weights of cell rows 0 and 1 for this pixel row.
        let cy = (f32(i) + 0.5) / 8.0 - 0.5;
        let fy = cy - floor(cy);
        var wy = vec2<f32>(1.0 - fy, fy);
        if (i < 4u) {
            wy = vec2<f32>(fy, 0.0);
        } else if (i >= 12u) {
            wy = vec2<f32>(0.0, 1.0 - fy);
        }
        for (var j = 0u; j < 16u; j++) {
            let cx = (f32(j) + 0.5) / 8.0 - 0.5;
            let fx = cx - floor(cx);
            var wx = vec2<f32>(1.0 - fx, fx);
            if (j < 4u) {
                wx = vec2<f32>(fx, 0.0);
            } else if (j >= 12u) {
                wx = vec2<f32>(0.0, 1.0 - fx);
            }
            let g = src[(by * 8u + i) * p.w + bx * 8u + j];
            let gw = aux[GAUSS + i * 16u + j];
            // Cell order: (x0, y0), (x0, y1), (x1, y0), (x1, y1).
            let w = gw * vec4<f32>(wx.x * wy.x, wx.x * wy.y, wx.y * wy.x, wx.y * wy.y);
            let b0 = u32(g.z);
            let b1 = select(b0 + 1u, 0u, b0 + 1u == NBINS);
            h0 += vote(g, b0, b1, 0u) * w;
            h1 += vote(g, b0, b1, 1u) * w;
            h2 += vote(g, b0, b1, 2u) * w;
            h3 += vote(g, b0, b1, 3u) * w;
            h4 += vote(g, b0, b1, 4u) * w;
            h5 += vote(g, b0, b1, 5u) * w;
            h6 += vote(g, b0, b1, 6u) * w;
            h7 += vote(g, b0, b1, 7u) * w;
            h8 += vote(g, b0, b1, 8u) * w;
        }
    }
    var sq = h0 * h0 + h1 * h1 + h2 * h2 + h3 * h3 + h4 * h4 + h5 * h5 + h6 * h6 + h7 * h7 + h8 * h8;
    var scale = 1.0 / (sqrt((sq.x + sq.y) + (sq.z + sq.w)) + f32(4u * NBINS) * 0.1);
    let clip = vec4<f32>(0.2);
    h0 = min(h0 * scale, clip);
    h1 = min(h1 * scale, clip);
    h2 = min(h2 * scale, clip);
    h3 = min(h3 * scale, clip);
    h4 = min(h4 * scale, clip);
    h5 = min(h5 * scale, clip);
    h6 = min(h6 * scale, clip);
    h7 = min(h7 * scale, clip);
    h8 = min(h8 * scale, clip);
    sq = h0 * h0 + h1 * h1 + h2 * h2 + h3 * h3 + h4 * h4 + h5 * h5 + h6 * h6 + h7 * h7 + h8 * h8;
    scale = 1.0 / (sqrt((sq.x + sq.y) + (sq.z + sq.w)) + 1e-3);
    let o = b * NBINS;
    dst[o] = h0 * scale;
    dst[o + 1u] = h1 * scale;
    dst[o + 2u] = h2 * scale;
    dst[o + 3u] = h3 * scale;
    dst[o + 4u] = h4 * scale;
    dst[o + 5u] = h5 * scale;
    dst[o + 6u] = h6 * scale;
    dst[o + 7u] = h7 * scale;
    dst[o + 8u] = h8 * scale;
}

// The magnitude share pixel gradient `g` gives bin `k`.
fn vote(g: vec4<f32>, b0: u32, b1: u32, k: u32) -> f32 {
    return select(0.0, g.x, k == b0) + select(0.0, g.y, k == b1);
}
