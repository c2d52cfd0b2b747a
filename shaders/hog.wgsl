// HOG as OpenCV's HOGDescriptor computes it (see src/ops/hog.rs and
// ../shared/data/hog/README.md): bit-exact pyramid resize, gradients, block
// histograms with L2-Hys, linear-SVM window scores. Images are [H, W, 3] f32
// holding 0..255 in RGB order.

struct HogParams {
    src_w: u32, src_h: u32, w: u32, h: u32,
    nbx: u32, nby: u32, nwx: u32, nwy: u32,
    out_offset: u32, _pad0: u32, _pad1: u32, _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: HogParams;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<storage, read> src: array<f32>;
// Resize: coefficient table. Gradient and blocks: constant tables. Scores: SVM.
@group(0) @binding(3) var<storage, read> aux: array<f32>;

// Offsets into the constant table (src/ops/hog.rs `tables`).
const LUT: u32 = 0u;
const GAUSS: u32 = 256u;
const ATAN: u32 = 512u;
const NBINS: u32 = 9u;
const BLOCK_HIST: u32 = 36u;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}

// cv::resize INTER_LINEAR_EXACT on 8-bit values, in integers: horizontal
// pass, vertical pass, (v + 2^15) >> 16. One invocation per output pixel.
@compute @workgroup_size(64)
fn hog_resize(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.w * p.h) {
        return;
    }
    let x = i % p.w;
    let y = i / p.w;
    let x0 = u32(aux[x * 3u]);
    let x1 = u32(aux[x * 3u + 1u]);
    let wx = u32(aux[x * 3u + 2u]);
    let cy = (p.w + y) * 3u;
    let y0 = u32(aux[cy]);
    let y1 = u32(aux[cy + 1u]);
    let wy = u32(aux[cy + 2u]);
    for (var c = 0u; c < 3u; c++) {
        let h0 = u32(src[(y0 * p.src_w + x0) * 3u + c]) * (256u - wx)
            + u32(src[(y0 * p.src_w + x1) * 3u + c]) * wx;
        let h1 = u32(src[(y1 * p.src_w + x0) * 3u + c]) * (256u - wx)
            + u32(src[(y1 * p.src_w + x1) * 3u + c]) * wx;
        let v = h0 * (256u - wy) + h1 * wy;
        dst[i * 3u + c] = f32((v + 32768u) >> 16u);
    }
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

fn gamma(x: u32, y: u32, c: u32) -> f32 {
    return aux[LUT + u32(src[(y * p.w + x) * 3u + c])];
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

// Per pixel: the gradient of the channel with the largest magnitude, split
// into two orientation bins: [mag*(1-frac), mag*frac, bin0].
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
    // (dx, dy, dx^2 + dy^2) per channel; B, G, R are rgb indices 2, 1, 0.
    var d: array<vec3<f32>, 3>;
    for (var c = 0u; c < 3u; c++) {
        let dx = gamma(xp, y, c) - gamma(xm, y, c);
        let dy = gamma(x, yp, c) - gamma(x, ym, c);
        d[c] = vec3<f32>(dx, dy, dx * dx + dy * dy);
    }
    let r = d[0];
    let g = d[1];
    let b = d[2];
    var best: vec3<f32>;
    if (x < p.w / 4u * 4u) {
        // OpenCV's SIMD loop: ties go to the lowest BGR index.
        let gr = select(g, r, r.z > g.z);
        best = select(b, gr, max(r.z, g.z) > b.z);
    } else {
        // Its scalar tail: ties go to the highest.
        best = r;
        if (best.z < g.z) {
            best = g;
        }
        if (best.z < b.z) {
            best = b;
        }
    }
    let mag = sqrt(fma(best.x, best.x, best.y * best.y));
    let a = fast_atan(best.y, best.x) * aux[ATAN + 5u] - 0.5;
    let hidx = floor(a);
    let frac = a - hidx;
    var bin = i32(hidx);
    if (bin < 0) {
        bin += i32(NBINS);
    } else if (bin >= i32(NBINS)) {
        bin -= i32(NBINS);
    }
    dst[i * 3u] = mag * (1.0 - frac);
    dst[i * 3u + 1u] = mag * frac;
    dst[i * 3u + 2u] = f32(bin);
}

// One block: Gaussian-weighted votes with bilinear cell weights (cell
// coordinate (j+0.5)/8 - 0.5, votes outside the block dropped), then L2-Hys.
@compute @workgroup_size(64)
fn hog_blocks(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = index(gid, nwg);
    if (b >= p.nbx * p.nby) {
        return;
    }
    let bx = b % p.nbx;
    let by = b / p.nbx;
    var hist: array<f32, 36>;
    for (var k = 0u; k < BLOCK_HIST; k++) {
        hist[k] = 0.0;
    }
    for (var i = 0u; i < 16u; i++) {
        let cy = (f32(i) + 0.5) / 8.0 - 0.5;
        let cy0 = floor(cy);
        let fy = cy - cy0;
        for (var j = 0u; j < 16u; j++) {
            let cx = (f32(j) + 0.5) / 8.0 - 0.5;
            let cx0 = floor(cx);
            let fx = cx - cx0;
            let o = ((by * 8u + i) * p.w + bx * 8u + j) * 3u;
            let a0 = src[o];
            let a1 = src[o + 1u];
            let b0 = u32(src[o + 2u]);
            let b1 = select(b0 + 1u, 0u, b0 + 1u == NBINS);
            let gw = aux[GAUSS + i * 16u + j];
            for (var dxc = 0; dxc < 2; dxc++) {
                let cell_x = i32(cx0) + dxc;
                if (cell_x < 0 || cell_x > 1) {
                    continue;
                }
                let wx = select(fx, 1.0 - fx, dxc == 0);
                for (var dyc = 0; dyc < 2; dyc++) {
                    let cell_y = i32(cy0) + dyc;
                    if (cell_y < 0 || cell_y > 1) {
                        continue;
                    }
                    let wy = select(fy, 1.0 - fy, dyc == 0);
                    let w = gw * (wx * wy);
                    let k = u32(cell_x * 2 + cell_y) * NBINS;
                    hist[k + b0] += a0 * w;
                    hist[k + b1] += a1 * w;
                }
            }
        }
    }
    var sum = 0.0;
    for (var k = 0u; k < BLOCK_HIST; k++) {
        sum += hist[k] * hist[k];
    }
    var scale = 1.0 / (sqrt(sum) + f32(BLOCK_HIST) * 0.1);
    var sum2 = 0.0;
    for (var k = 0u; k < BLOCK_HIST; k++) {
        let v = min(hist[k] * scale, 0.2);
        hist[k] = v;
        sum2 += v * v;
    }
    scale = 1.0 / (sqrt(sum2) + 1e-3);
    for (var k = 0u; k < BLOCK_HIST; k++) {
        dst[b * BLOCK_HIST + k] = hist[k] * scale;
    }
}

// One window: bias + sum over its 7x15 blocks (column-major) of the block
// histogram dotted with its 36 SVM weights. Partial sums per block keep the
// f32 rounding close to OpenCV's per-block float sums added in double.
@compute @workgroup_size(64)
fn hog_scores(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let win = index(gid, nwg);
    if (win >= p.nwx * p.nwy) {
        return;
    }
    let wx = win % p.nwx;
    let wy = win / p.nwx;
    var s = aux[3780u];
    // Kahan compensation across blocks stands in for OpenCV's double.
    var comp = 0.0;
    for (var i = 0u; i < 7u; i++) {
        for (var j = 0u; j < 15u; j++) {
            let o = ((wy + j) * p.nbx + wx + i) * BLOCK_HIST;
            let wo = (i * 15u + j) * BLOCK_HIST;
            var part = 0.0;
            for (var k = 0u; k < BLOCK_HIST; k++) {
                part += src[o + k] * aux[wo + k];
            }
            let y = part - comp;
            let t = s + y;
            comp = (t - s) - y;
            s = t;
        }
    }
    dst[p.out_offset + win] = s;
}
