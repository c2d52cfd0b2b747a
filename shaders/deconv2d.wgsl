// Transposed 2-D convolution (PyTorch ConvTranspose2d, dilation 1), NCHW,
// written as a gather: each output pixel sums the input taps that land on it,
//   out[co, oy, ox] = sum_{ci, ky, kx} x[ci, iy, ix] * w[ci, co, ky, kx]
//   where oy + pad_h - ky = iy * stride_h (and the same along x).
// Weights are pre-transposed on the host to wt[(ci * kh + ky) * kw + kx][cout_pad]
// (cout_pad a multiple of 64, zero-filled). The epilogue adds the bias and
// applies the activation; input and output may be channel slices of larger
// tensors, so a deconvolution writes straight into a concatenation.
// Output padding needs nothing of its own: ho and wo include it, every
// kernel bound-checks the input rows and columns it reads, and the phase
// kernels cover ceil(ho / stride) rows per phase.

struct Deconv2dParams {
    n: u32, cin: u32, h: u32, w: u32,
    cout: u32, ho: u32, wo: u32, kh: u32,
    kw: u32, stride_h: u32, stride_w: u32, pad_h: u32,
    pad_w: u32, cout_pad: u32, in_c_offset: u32, in_c_total: u32,
    out_c_offset: u32, out_c_total: u32, has_bias: u32, activation: u32,
    alpha: f32, qh: u32, qw: u32, _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Deconv2dParams;
@group(0) @binding(1) var<storage, read> input: array<f32>;
@group(0) @binding(2) var<storage, read> wt: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> output: array<f32>;

const ACT_RELU: u32 = 1u;
const ACT_LEAKY: u32 = 2u;

fn weight(k: u32, co: u32) -> f32 {
    let i = k * p.cout_pad + co;
    return wt[i / 4u][i % 4u];
}

fn store(img: u32, co: u32, oy: u32, ox: u32, acc: f32) {
    var v = acc;
    if (p.has_bias != 0u) {
        v += bias[co];
    }
    if (p.activation == ACT_RELU) {
        v = max(v, 0.0);
    } else if (p.activation == ACT_LEAKY) {
        v = select(v * p.alpha, v, v >= 0.0);
    }
    output[((img * p.out_c_total + p.out_c_offset + co) * p.ho + oy) * p.wo + ox] = v;
}

// Reference kernel: one invocation per output element.
@compute @workgroup_size(64)
fn deconv2d_direct(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    let hw = p.ho * p.wo;
    if (id >= p.n * p.cout * hw) {
        return;
    }
    let ox = id % p.wo;
    let oy = (id / p.wo) % p.ho;
    let co = (id / hw) % p.cout;
    let img = id / (hw * p.cout);
    var acc = 0.0;
    for (var ci = 0u; ci < p.cin; ci++) {
        let cbase = (img * p.in_c_total + p.in_c_offset + ci) * p.h * p.w;
        for (var ky = 0u; ky < p.kh; ky++) {
            let ty = i32(oy + p.pad_h) - i32(ky);
            if (ty < 0 || u32(ty) % p.stride_h != 0u || u32(ty) / p.stride_h >= p.h) {
                continue;
            }
            let iy = u32(ty) / p.stride_h;
            for (var kx = 0u; kx < p.kw; kx++) {
                let tx = i32(ox + p.pad_w) - i32(kx);
                if (tx < 0 || u32(tx) % p.stride_w != 0u || u32(tx) / p.stride_w >= p.w) {
                    continue;
                }
                let ix = u32(tx) / p.stride_w;
                acc += input[cbase + iy * p.w + ix] * weight((ci * p.kh + ky) * p.kw + kx, co);
            }
        }
    }
    store(img, co, oy, ox, acc);
}

// The first q of phase r with a non-negative output q * stride + r - pad.
fn first_q(pad: u32, r: u32, stride: u32) -> u32 {
    return select(0u, (pad - r + stride - 1u) / stride, pad > r);
}

// Register tiling for CPU adapters, split by output phase. The output
// pixels with (oy + pad_h) % stride_h == ry and (ox + pad_w) % stride_w == rx
// all use the same taps ky = ry + j * stride_h, kx = rx + i * stride_w, at
// input (qy - j, qx - i) where oy = qy * stride_h + ry - pad_h. Each phase
// has at most qh = ceil(ho / stride_h) rows from first_q on (qw likewise). A workgroup
// holds one phase, 64 such pixels and 16 output channels, so the weight
// loads are uniform (broadcasts) and each input value loaded feeds 16 FMAs,
// as in conv2d_register_tiled.
// Workgroups: phases x channel tiles x (n * qh * qw / 64), folded into 2-D.
@compute @workgroup_size(64)
fn deconv2d_register_tiled(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let qhw = p.qh * p.qw;
    let pixels = p.n * qhw;
    let pixel_groups = (pixels + 63u) / 64u;
    let co_tiles = (p.cout + 15u) / 16u;
    let phases = p.stride_h * p.stride_w;
    let group = wid.x + wid.y * nwg.x;
    if (group >= pixel_groups * co_tiles * phases) {
        return;
    }
    let pix = (group % pixel_groups) * 64u + lid;
    let co_tile = (group / pixel_groups) % co_tiles;
    let phase = group / (pixel_groups * co_tiles);
    let ry = phase / p.stride_w;
    let rx = phase % p.stride_w;
    let q = min(pix, pixels - 1u);
    let img = q / qhw;
    let qy = i32(first_q(p.pad_h, ry, p.stride_h) + (q % qhw) / p.qw);
    let qx = i32(first_q(p.pad_w, rx, p.stride_w) + q % p.qw);
    let oy = qy * i32(p.stride_h) + i32(ry) - i32(p.pad_h);
    let ox = qx * i32(p.stride_w) + i32(rx) - i32(p.pad_w);
    let valid = pix < pixels && oy >= 0 && oy < i32(p.ho) && ox >= 0 && ox < i32(p.wo);
    // Taps of this phase along each axis.
    let ty = select(0u, (p.kh - ry + p.stride_h - 1u) / p.stride_h, ry < p.kh);
    let tx = select(0u, (p.kw - rx + p.stride_w - 1u) / p.stride_w, rx < p.kw);
    let in_hw = p.h * p.w;
    let base = (img * p.in_c_total + p.in_c_offset) * in_hw;
    let wrow = p.cout_pad / 4u;
    let co4 = co_tile * 4u;

    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var ci = 0u; ci < p.cin; ci++) {
        let cbase = base + ci * in_hw;
        for (var j = 0u; j < ty; j++) {
            let iy = qy - i32(j);
            let row_ok = iy >= 0 && iy < i32(p.h);
            let rbase = cbase + u32(max(iy, 0)) * p.w;
            let ky = ry + j * p.stride_h;
            for (var i = 0u; i < tx; i++) {
                let ix = qx - i32(i);
                var v = 0.0;
                if (row_ok && ix >= 0 && ix < i32(p.w)) {
                    v = input[rbase + u32(ix)];
                }
                let kx = rx + i * p.stride_w;
                let wk = ((ci * p.kh + ky) * p.kw + kx) * wrow + co4;
                let vv = vec4<f32>(v);
                acc0 = fma(vv, wt[wk], acc0);
                acc1 = fma(vv, wt[wk + 1u], acc1);
                acc2 = fma(vv, wt[wk + 2u], acc2);
                acc3 = fma(vv, wt[wk + 3u], acc3);
            }
        }
    }
    if (!valid) {
        return;
    }
    let co0 = co_tile * 16u;
    for (var c = 0u; c < 4u; c++) {
        if (co0 + c < p.cout) {
            store(img, co0 + c, u32(oy), u32(ox), acc0[c]);
        }
        if (co0 + 4u + c < p.cout) {
            store(img, co0 + 4u + c, u32(oy), u32(ox), acc1[c]);
        }
        if (co0 + 8u + c < p.cout) {
            store(img, co0 + 8u + c, u32(oy), u32(ox), acc2[c]);
        }
        if (co0 + 12u + c < p.cout) {
            store(img, co0 + 12u + c, u32(oy), u32(ox), acc3[c]);
        }
    }
}

// Input value at column `ix` of the row starting at `rbase`, zero outside.
fn tap_row(row_ok: bool, rbase: u32, ix: i32) -> f32 {
    if (row_ok && ix >= 0 && ix < i32(p.w)) {
        return input[rbase + u32(ix)];
    }
    return 0.0;
}

fn store4(img: u32, co0: u32, oy: i32, ox: i32, v: vec4<f32>) {
    if (oy < 0 || oy >= i32(p.ho) || ox < 0 || ox >= i32(p.wo)) {
        return;
    }
    for (var c = 0u; c < 4u; c++) {
        if (co0 + c < p.cout) {
            store(img, co0 + c, u32(oy), u32(ox), v[c]);
        }
    }
}

// Register blocking for CPU adapters, split by output phase as
// deconv2d_register_tiled: each invocation computes 32 output channels of 8
// consecutive pixels of one phase row (64 named vec4 accumulators, as
// conv2d_blocked_deep), so each K step loads 8 vec4 of weights and 8 input
// values for 256 FMAs.
// Invocations: phases x ceil(cout / 32) x (n * qh * ceil(qw / 8)), 1-D folded.
@compute @workgroup_size(64)
fn deconv2d_blocked(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    let xblocks = (p.qw + 7u) / 8u;
    let pix_blocks = p.n * p.qh * xblocks;
    let co_blocks = (p.cout + 31u) / 32u;
    let phases = p.stride_h * p.stride_w;
    if (id >= pix_blocks * co_blocks * phases) {
        return;
    }
    let pb = id % pix_blocks;
    let cb = (id / pix_blocks) % co_blocks;
    let phase = id / (pix_blocks * co_blocks);
    let ry = phase / p.stride_w;
    let rx = phase % p.stride_w;
    let qx0 = i32(first_q(p.pad_w, rx, p.stride_w) + (pb % xblocks) * 8u);
    let qy = i32(first_q(p.pad_h, ry, p.stride_h) + (pb / xblocks) % p.qh);
    let img = pb / (xblocks * p.qh);
    let ty = select(0u, (p.kh - ry + p.stride_h - 1u) / p.stride_h, ry < p.kh);
    let tx = select(0u, (p.kw - rx + p.stride_w - 1u) / p.stride_w, rx < p.kw);
    let in_hw = p.h * p.w;
    let base = (img * p.in_c_total + p.in_c_offset) * in_hw;
    let wrow = p.cout_pad / 4u;
    let co4 = cb * 8u;
    var acc_0_0 = vec4<f32>(0.0);
    var acc_0_1 = vec4<f32>(0.0);
    var acc_0_2 = vec4<f32>(0.0);
    var acc_0_3 = vec4<f32>(0.0);
    var acc_0_4 = vec4<f32>(0.0);
    var acc_0_5 = vec4<f32>(0.0);
    var acc_0_6 = vec4<f32>(0.0);
    var acc_0_7 = vec4<f32>(0.0);
    var acc_1_0 = vec4<f32>(0.0);
    var acc_1_1 = vec4<f32>(0.0);
    var acc_1_2 = vec4<f32>(0.0);
    var acc_1_3 = vec4<f32>(0.0);
    var acc_1_4 = vec4<f32>(0.0);
    var acc_1_5 = vec4<f32>(0.0);
    var acc_1_6 = vec4<f32>(0.0);
    var acc_1_7 = vec4<f32>(0.0);
    var acc_2_0 = vec4<f32>(0.0);
    var acc_2_1 = vec4<f32>(0.0);
    var acc_2_2 = vec4<f32>(0.0);
    var acc_2_3 = vec4<f32>(0.0);
    var acc_2_4 = vec4<f32>(0.0);
    var acc_2_5 = vec4<f32>(0.0);
    var acc_2_6 = vec4<f32>(0.0);
    var acc_2_7 = vec4<f32>(0.0);
    var acc_3_0 = vec4<f32>(0.0);
    var acc_3_1 = vec4<f32>(0.0);
    var acc_3_2 = vec4<f32>(0.0);
    var acc_3_3 = vec4<f32>(0.0);
    var acc_3_4 = vec4<f32>(0.0);
    var acc_3_5 = vec4<f32>(0.0);
    var acc_3_6 = vec4<f32>(0.0);
    var acc_3_7 = vec4<f32>(0.0);
    var acc_4_0 = vec4<f32>(0.0);
    var acc_4_1 = vec4<f32>(0.0);
    var acc_4_2 = vec4<f32>(0.0);
    var acc_4_3 = vec4<f32>(0.0);
    var acc_4_4 = vec4<f32>(0.0);
    var acc_4_5 = vec4<f32>(0.0);
    var acc_4_6 = vec4<f32>(0.0);
    var acc_4_7 = vec4<f32>(0.0);
    var acc_5_0 = vec4<f32>(0.0);
    var acc_5_1 = vec4<f32>(0.0);
    var acc_5_2 = vec4<f32>(0.0);
    var acc_5_3 = vec4<f32>(0.0);
    var acc_5_4 = vec4<f32>(0.0);
    var acc_5_5 = vec4<f32>(0.0);
    var acc_5_6 = vec4<f32>(0.0);
    var acc_5_7 = vec4<f32>(0.0);
    var acc_6_0 = vec4<f32>(0.0);
    var acc_6_1 = vec4<f32>(0.0);
    var acc_6_2 = vec4<f32>(0.0);
    var acc_6_3 = vec4<f32>(0.0);
    var acc_6_4 = vec4<f32>(0.0);
    var acc_6_5 = vec4<f32>(0.0);
    var acc_6_6 = vec4<f32>(0.0);
    var acc_6_7 = vec4<f32>(0.0);
    var acc_7_0 = vec4<f32>(0.0);
    var acc_7_1 = vec4<f32>(0.0);
    var acc_7_2 = vec4<f32>(0.0);
    var acc_7_3 = vec4<f32>(0.0);
    var acc_7_4 = vec4<f32>(0.0);
    var acc_7_5 = vec4<f32>(0.0);
    var acc_7_6 = vec4<f32>(0.0);
    var acc_7_7 = vec4<f32>(0.0);
    for (var ci = 0u; ci < p.cin; ci++) {
        let cbase = base + ci * in_hw;
        for (var j = 0u; j < ty; j++) {
            let iy = qy - i32(j);
            let ky = ry + j * p.stride_h;
            let row_ok = iy >= 0 && iy < i32(p.h);
            let rbase = cbase + u32(max(iy, 0)) * p.w;
            for (var i = 0u; i < tx; i++) {
                let ix = qx0 - i32(i);
                let kx = rx + i * p.stride_w;
                let wk = ((ci * p.kh + ky) * p.kw + kx) * wrow + co4;
                let w0 = wt[wk + 0u];
                let w1 = wt[wk + 1u];
                let w2 = wt[wk + 2u];
                let w3 = wt[wk + 3u];
                let w4 = wt[wk + 4u];
                let w5 = wt[wk + 5u];
                let w6 = wt[wk + 6u];
                let w7 = wt[wk + 7u];
                let v0 = vec4<f32>(tap_row(row_ok, rbase, ix + 0));
                let v1 = vec4<f32>(tap_row(row_ok, rbase, ix + 1));
                let v2 = vec4<f32>(tap_row(row_ok, rbase, ix + 2));
                let v3 = vec4<f32>(tap_row(row_ok, rbase, ix + 3));
                let v4 = vec4<f32>(tap_row(row_ok, rbase, ix + 4));
                let v5 = vec4<f32>(tap_row(row_ok, rbase, ix + 5));
                let v6 = vec4<f32>(tap_row(row_ok, rbase, ix + 6));
                let v7 = vec4<f32>(tap_row(row_ok, rbase, ix + 7));
                acc_0_0 = fma(v0, w0, acc_0_0);
                acc_0_1 = fma(v0, w1, acc_0_1);
                acc_0_2 = fma(v0, w2, acc_0_2);
                acc_0_3 = fma(v0, w3, acc_0_3);
                acc_0_4 = fma(v0, w4, acc_0_4);
                acc_0_5 = fma(v0, w5, acc_0_5);
                acc_0_6 = fma(v0, w6, acc_0_6);
                acc_0_7 = fma(v0, w7, acc_0_7);
                acc_1_0 = fma(v1, w0, acc_1_0);
                acc_1_1 = fma(v1, w1, acc_1_1);
                acc_1_2 = fma(v1, w2, acc_1_2);
                acc_1_3 = fma(v1, w3, acc_1_3);
                acc_1_4 = fma(v1, w4, acc_1_4);
                acc_1_5 = fma(v1, w5, acc_1_5);
                acc_1_6 = fma(v1, w6, acc_1_6);
                acc_1_7 = fma(v1, w7, acc_1_7);
                acc_2_0 = fma(v2, w0, acc_2_0);
                acc_2_1 = fma(v2, w1, acc_2_1);
                acc_2_2 = fma(v2, w2, acc_2_2);
                acc_2_3 = fma(v2, w3, acc_2_3);
                acc_2_4 = fma(v2, w4, acc_2_4);
                acc_2_5 = fma(v2, w5, acc_2_5);
                acc_2_6 = fma(v2, w6, acc_2_6);
                acc_2_7 = fma(v2, w7, acc_2_7);
                acc_3_0 = fma(v3, w0, acc_3_0);
                acc_3_1 = fma(v3, w1, acc_3_1);
                acc_3_2 = fma(v3, w2, acc_3_2);
                acc_3_3 = fma(v3, w3, acc_3_3);
                acc_3_4 = fma(v3, w4, acc_3_4);
                acc_3_5 = fma(v3, w5, acc_3_5);
                acc_3_6 = fma(v3, w6, acc_3_6);
                acc_3_7 = fma(v3, w7, acc_3_7);
                acc_4_0 = fma(v4, w0, acc_4_0);
                acc_4_1 = fma(v4, w1, acc_4_1);
                acc_4_2 = fma(v4, w2, acc_4_2);
                acc_4_3 = fma(v4, w3, acc_4_3);
                acc_4_4 = fma(v4, w4, acc_4_4);
                acc_4_5 = fma(v4, w5, acc_4_5);
                acc_4_6 = fma(v4, w6, acc_4_6);
                acc_4_7 = fma(v4, w7, acc_4_7);
                acc_5_0 = fma(v5, w0, acc_5_0);
                acc_5_1 = fma(v5, w1, acc_5_1);
                acc_5_2 = fma(v5, w2, acc_5_2);
                acc_5_3 = fma(v5, w3, acc_5_3);
                acc_5_4 = fma(v5, w4, acc_5_4);
                acc_5_5 = fma(v5, w5, acc_5_5);
                acc_5_6 = fma(v5, w6, acc_5_6);
                acc_5_7 = fma(v5, w7, acc_5_7);
                acc_6_0 = fma(v6, w0, acc_6_0);
                acc_6_1 = fma(v6, w1, acc_6_1);
                acc_6_2 = fma(v6, w2, acc_6_2);
                acc_6_3 = fma(v6, w3, acc_6_3);
                acc_6_4 = fma(v6, w4, acc_6_4);
                acc_6_5 = fma(v6, w5, acc_6_5);
                acc_6_6 = fma(v6, w6, acc_6_6);
                acc_6_7 = fma(v6, w7, acc_6_7);
                acc_7_0 = fma(v7, w0, acc_7_0);
                acc_7_1 = fma(v7, w1, acc_7_1);
                acc_7_2 = fma(v7, w2, acc_7_2);
                acc_7_3 = fma(v7, w3, acc_7_3);
                acc_7_4 = fma(v7, w4, acc_7_4);
                acc_7_5 = fma(v7, w5, acc_7_5);
                acc_7_6 = fma(v7, w6, acc_7_6);
                acc_7_7 = fma(v7, w7, acc_7_7);
            }
        }
    }
    let oy = qy * i32(p.stride_h) + i32(ry) - i32(p.pad_h);
    let sx = i32(p.stride_w);
    let ox0 = qx0 * sx + i32(rx) - i32(p.pad_w);
    let co0 = cb * 32u;
    store4(img, co0 + 0u, oy, ox0 + 0 * sx, acc_0_0);
    store4(img, co0 + 4u, oy, ox0 + 0 * sx, acc_0_1);
    store4(img, co0 + 8u, oy, ox0 + 0 * sx, acc_0_2);
    store4(img, co0 + 12u, oy, ox0 + 0 * sx, acc_0_3);
    store4(img, co0 + 16u, oy, ox0 + 0 * sx, acc_0_4);
    store4(img, co0 + 20u, oy, ox0 + 0 * sx, acc_0_5);
    store4(img, co0 + 24u, oy, ox0 + 0 * sx, acc_0_6);
    store4(img, co0 + 28u, oy, ox0 + 0 * sx, acc_0_7);
    store4(img, co0 + 0u, oy, ox0 + 1 * sx, acc_1_0);
    store4(img, co0 + 4u, oy, ox0 + 1 * sx, acc_1_1);
    store4(img, co0 + 8u, oy, ox0 + 1 * sx, acc_1_2);
    store4(img, co0 + 12u, oy, ox0 + 1 * sx, acc_1_3);
    store4(img, co0 + 16u, oy, ox0 + 1 * sx, acc_1_4);
    store4(img, co0 + 20u, oy, ox0 + 1 * sx, acc_1_5);
    store4(img, co0 + 24u, oy, ox0 + 1 * sx, acc_1_6);
    store4(img, co0 + 28u, oy, ox0 + 1 * sx, acc_1_7);
    store4(img, co0 + 0u, oy, ox0 + 2 * sx, acc_2_0);
    store4(img, co0 + 4u, oy, ox0 + 2 * sx, acc_2_1);
    store4(img, co0 + 8u, oy, ox0 + 2 * sx, acc_2_2);
    store4(img, co0 + 12u, oy, ox0 + 2 * sx, acc_2_3);
    store4(img, co0 + 16u, oy, ox0 + 2 * sx, acc_2_4);
    store4(img, co0 + 20u, oy, ox0 + 2 * sx, acc_2_5);
    store4(img, co0 + 24u, oy, ox0 + 2 * sx, acc_2_6);
    store4(img, co0 + 28u, oy, ox0 + 2 * sx, acc_2_7);
    store4(img, co0 + 0u, oy, ox0 + 3 * sx, acc_3_0);
    store4(img, co0 + 4u, oy, ox0 + 3 * sx, acc_3_1);
    store4(img, co0 + 8u, oy, ox0 + 3 * sx, acc_3_2);
    store4(img, co0 + 12u, oy, ox0 + 3 * sx, acc_3_3);
    store4(img, co0 + 16u, oy, ox0 + 3 * sx, acc_3_4);
    store4(img, co0 + 20u, oy, ox0 + 3 * sx, acc_3_5);
    store4(img, co0 + 24u, oy, ox0 + 3 * sx, acc_3_6);
    store4(img, co0 + 28u, oy, ox0 + 3 * sx, acc_3_7);
    store4(img, co0 + 0u, oy, ox0 + 4 * sx, acc_4_0);
    store4(img, co0 + 4u, oy, ox0 + 4 * sx, acc_4_1);
    store4(img, co0 + 8u, oy, ox0 + 4 * sx, acc_4_2);
    store4(img, co0 + 12u, oy, ox0 + 4 * sx, acc_4_3);
    store4(img, co0 + 16u, oy, ox0 + 4 * sx, acc_4_4);
    store4(img, co0 + 20u, oy, ox0 + 4 * sx, acc_4_5);
    store4(img, co0 + 24u, oy, ox0 + 4 * sx, acc_4_6);
    store4(img, co0 + 28u, oy, ox0 + 4 * sx, acc_4_7);
    store4(img, co0 + 0u, oy, ox0 + 5 * sx, acc_5_0);
    store4(img, co0 + 4u, oy, ox0 + 5 * sx, acc_5_1);
    store4(img, co0 + 8u, oy, ox0 + 5 * sx, acc_5_2);
    store4(img, co0 + 12u, oy, ox0 + 5 * sx, acc_5_3);
    store4(img, co0 + 16u, oy, ox0 + 5 * sx, acc_5_4);
    store4(img, co0 + 20u, oy, ox0 + 5 * sx, acc_5_5);
    store4(img, co0 + 24u, oy, ox0 + 5 * sx, acc_5_6);
    store4(img, co0 + 28u, oy, ox0 + 5 * sx, acc_5_7);
    store4(img, co0 + 0u, oy, ox0 + 6 * sx, acc_6_0);
    store4(img, co0 + 4u, oy, ox0 + 6 * sx, acc_6_1);
    store4(img, co0 + 8u, oy, ox0 + 6 * sx, acc_6_2);
    store4(img, co0 + 12u, oy, ox0 + 6 * sx, acc_6_3);
    store4(img, co0 + 16u, oy, ox0 + 6 * sx, acc_6_4);
    store4(img, co0 + 20u, oy, ox0 + 6 * sx, acc_6_5);
    store4(img, co0 + 24u, oy, ox0 + 6 * sx, acc_6_6);
    store4(img, co0 + 28u, oy, ox0 + 6 * sx, acc_6_7);
    store4(img, co0 + 0u, oy, ox0 + 7 * sx, acc_7_0);
    store4(img, co0 + 4u, oy, ox0 + 7 * sx, acc_7_1);
    store4(img, co0 + 8u, oy, ox0 + 7 * sx, acc_7_2);
    store4(img, co0 + 12u, oy, ox0 + 7 * sx, acc_7_3);
    store4(img, co0 + 16u, oy, ox0 + 7 * sx, acc_7_4);
    store4(img, co0 + 20u, oy, ox0 + 7 * sx, acc_7_5);
    store4(img, co0 + 24u, oy, ox0 + 7 * sx, acc_7_6);
    store4(img, co0 + 28u, oy, ox0 + 7 * sx, acc_7_7);
}
