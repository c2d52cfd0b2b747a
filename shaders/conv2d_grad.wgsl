// Convolution training kernels, NCHW, PyTorch weight layout
// [cout, cin, kh, kw]: the packing of a master weight into the layouts the
// forward conv and input-gradient deconv kernels read, and the weight
// gradient as a GEMM
//   dw[co, k] = sum over pixels p = (img, oy, ox) of dy[img, co, oy, ox] * col[p, k],
// k = (ci * kh + ky) * kw + kx, col the implicit im2col of the input
// (never materialised). The pixels are split into `splits` ranges (split-K)
// so small K x cout layers with many pixels still fill the device; each
// range writes its own partial [cout, K] slice and conv_grad_sum_splits adds
// them in split order, so the result is the same bits on every run.
// Bindings: the output first, then the inputs, so every entry point uses a
// prefix of them.

struct ConvGradParams {
    n: u32, cin: u32, h: u32, w: u32,
    cout: u32, ho: u32, wo: u32, kh: u32,
    kw: u32, stride_h: u32, stride_w: u32, pad_h: u32,
    pad_w: u32, k: u32, splits: u32, pixels_per_split: u32,
    // transpose_pad: src [batches, rows, cols] -> out [batches, cols, rows_pad]
    batches: u32, rows: u32, cols: u32, rows_pad: u32,
}

@group(0) @binding(0) var<uniform> p: ConvGradParams;
@group(0) @binding(1) var<storage, read_write> out: array<f32>;
@group(0) @binding(2) var<storage, read> src: array<f32>;
@group(0) @binding(3) var<storage, read> dy: array<f32>;

// Transpose each [rows, cols] matrix of src to [cols, rows_pad], zero-filling
// rows rows..rows_pad. The conv kernels' wt[k][cout_pad] is one such matrix
// (rows = cout, cols = K); the deconv kernels' wt[co * kh * kw + tap][cin_pad]
// is one per output channel (rows = cin, cols = taps).
// One invocation per element of out, folded into 2-D.
@compute @workgroup_size(64)
fn transpose_pad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.batches * p.cols * p.rows_pad) {
        return;
    }
    let r = i % p.rows_pad;
    let c = (i / p.rows_pad) % p.cols;
    let b = i / (p.rows_pad * p.cols);
    var v = 0.0;
    if (r < p.rows) {
        v = src[(b * p.rows + r) * p.cols + c];
    }
    out[i] = v;
}

// acc[j][i] = a[i] * b[j]: 16 products of 4 channels by 4 taps.
fn outer(a: vec4<f32>, b: vec4<f32>) -> mat4x4<f32> {
    return mat4x4<f32>(a * b.x, a * b.y, a * b.z, a * b.w);
}

// Four input values of one image at input offsets `off` (channel planes plus
// tap rows and columns) from the pixel's window corner (iy0, ix0); zero in
// the padding.
fn taps4(img_base: u32, off: vec4<u32>, ky: vec4<i32>, kx: vec4<i32>, iy0: i32, ix0: i32) -> vec4<f32> {
    let iy = vec4<i32>(iy0) + ky;
    let ix = vec4<i32>(ix0) + kx;
    let ok = (iy >= vec4<i32>(0)) & (iy < vec4<i32>(i32(p.h))) & (ix >= vec4<i32>(0)) & (ix < vec4<i32>(i32(p.w)));
    let idx = vec4<i32>(img_base + off) + iy * i32(p.w) + ix;
    let safe = vec4<u32>(select(vec4<i32>(0), idx, ok));
    let v = vec4<f32>(src[safe.x], src[safe.y], src[safe.z], src[safe.w]);
    return select(vec4<f32>(0.0), v, ok);
}

// The channel-plane offset, row and column of tap k (clamped to the last
// tap, so blocks past K read valid memory; their sums are not stored).
fn tap_offset(k: u32) -> vec3<u32> {
    let kk = min(k, p.k - 1u);
    let taps = p.kh * p.kw;
    let ci = kk / taps;
    return vec3<u32>(ci * p.h * p.w, (kk % taps) / p.kw, kk % p.kw);
}

// Register blocking for CPU adapters (every storage load is a gather there):
// each invocation computes 16 output channels x 8 taps of one split, so each
// pixel costs 8 input loads (the gathers with their padding checks) and 16
// dy loads for 128 FMAs.
// Writes out[split][cout][K] (the partial sums, or dw itself when splits = 1).
// Invocations: splits x ceil(cout / 16) x ceil(K / 8), 1-D folded.
@compute @workgroup_size(64)
fn conv2d_weight_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    let k_blocks = (p.k + 7u) / 8u;
    let co_blocks = (p.cout + 15u) / 16u;
    if (id >= p.splits * co_blocks * k_blocks) {
        return;
    }
    let k0 = (id % k_blocks) * 8u;
    let co0 = ((id / k_blocks) % co_blocks) * 16u;
    let split = id / (k_blocks * co_blocks);

    // Per-tap offsets, rows and columns of this block's 8 taps.
    var off_lo: vec4<u32>;
    var off_hi: vec4<u32>;
    var ky_lo: vec4<i32>;
    var ky_hi: vec4<i32>;
    var kx_lo: vec4<i32>;
    var kx_hi: vec4<i32>;
    for (var j = 0u; j < 4u; j++) {
        let lo = tap_offset(k0 + j);
        let hi = tap_offset(k0 + 4u + j);
        off_lo[j] = lo.x;
        ky_lo[j] = i32(lo.y);
        kx_lo[j] = i32(lo.z);
        off_hi[j] = hi.x;
        ky_hi[j] = i32(hi.y);
        kx_hi[j] = i32(hi.z);
    }
    // dy plane offsets of the block's four groups of 4 channels (clamped
    // like the taps).
    let hw_out = p.ho * p.wo;
    let co_a = planes4(co0, hw_out);
    let co_b = planes4(co0 + 4u, hw_out);
    let co_c = planes4(co0 + 8u, hw_out);
    let co_d = planes4(co0 + 12u, hw_out);

    var acc_a_lo = mat4x4<f32>();
    var acc_a_hi = mat4x4<f32>();
    var acc_b_lo = mat4x4<f32>();
    var acc_b_hi = mat4x4<f32>();
    var acc_c_lo = mat4x4<f32>();
    var acc_c_hi = mat4x4<f32>();
    var acc_d_lo = mat4x4<f32>();
    var acc_d_hi = mat4x4<f32>();
    let pixels = p.n * hw_out;
    let first = split * p.pixels_per_split;
    let end = min(first + p.pixels_per_split, pixels);
    // Walk the split's pixels in order, carrying (img, oy, ox) instead of
    // dividing at every pixel.
    var img = first / hw_out;
    var oy = (first % hw_out) / p.wo;
    var ox = first % p.wo;
    for (var pix = first; pix < end; pix++) {
        let img_base = img * p.cin * p.h * p.w;
        let iy0 = i32(oy * p.stride_h) - i32(p.pad_h);
        let ix0 = i32(ox * p.stride_w) - i32(p.pad_w);
        let x_lo = taps4(img_base, off_lo, ky_lo, kx_lo, iy0, ix0);
        let x_hi = taps4(img_base, off_hi, ky_hi, kx_hi, iy0, ix0);
        let d = vec4<u32>(img * p.cout * hw_out + oy * p.wo + ox);
        let da = d + co_a;
        let db = d + co_b;
        let dc = d + co_c;
        let dd = d + co_d;
        let dy_a = vec4<f32>(dy[da.x], dy[da.y], dy[da.z], dy[da.w]);
        let dy_b = vec4<f32>(dy[db.x], dy[db.y], dy[db.z], dy[db.w]);
        let dy_c = vec4<f32>(dy[dc.x], dy[dc.y], dy[dc.z], dy[dc.w]);
        let dy_d = vec4<f32>(dy[dd.x], dy[dd.y], dy[dd.z], dy[dd.w]);
        acc_a_lo += outer(dy_a, x_lo);
        acc_a_hi += outer(dy_a, x_hi);
        acc_b_lo += outer(dy_b, x_lo);
        acc_b_hi += outer(dy_b, x_hi);
        acc_c_lo += outer(dy_c, x_lo);
        acc_c_hi += outer(dy_c, x_hi);
        acc_d_lo += outer(dy_d, x_lo);
        acc_d_hi += outer(dy_d, x_hi);
        ox++;
        if (ox == p.wo) {
            ox = 0u;
            oy++;
            if (oy == p.ho) {
                oy = 0u;
                img++;
            }
        }
    }
    let base = split * p.cout * p.k;
    store_block(base, co0, k0, acc_a_lo);
    store_block(base, co0, k0 + 4u, acc_a_hi);
    store_block(base, co0 + 4u, k0, acc_b_lo);
    store_block(base, co0 + 4u, k0 + 4u, acc_b_hi);
    store_block(base, co0 + 8u, k0, acc_c_lo);
    store_block(base, co0 + 8u, k0 + 4u, acc_c_hi);
    store_block(base, co0 + 12u, k0, acc_d_lo);
    store_block(base, co0 + 12u, k0 + 4u, acc_d_hi);
}

// The dy plane offsets of channels co0 .. co0 + 3, each clamped to the
// last channel (their sums are not stored).
fn planes4(co0: u32, hw_out: u32) -> vec4<u32> {
    let last = p.cout - 1u;
    return vec4<u32>(min(co0, last), min(co0 + 1u, last), min(co0 + 2u, last), min(co0 + 3u, last)) * hw_out;
}

// Store acc[j][i] at channel co0 + i, tap k0 + j, where both exist.
fn store_block(base: u32, co0: u32, k0: u32, acc: mat4x4<f32>) {
    for (var j = 0u; j < 4u; j++) {
        for (var i = 0u; i < 4u; i++) {
            if (co0 + i < p.cout && k0 + j < p.k) {
                out[base + (co0 + i) * p.k + k0 + j] = acc[j][i];
            }
        }
    }
}

// out[i] = sum over splits s, in order, of src[s][i] (src: [splits, cout * K]).
@compute @workgroup_size(64)
fn conv_grad_sum_splits(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    let len = p.cout * p.k;
    if (i >= len) {
        return;
    }
    var acc = 0.0;
    for (var s = 0u; s < p.splits; s++) {
        acc += src[s * len + i];
    }
    out[i] = acc;
}
