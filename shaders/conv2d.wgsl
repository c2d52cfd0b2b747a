// 2-D convolution, NCHW, as an implicit GEMM: M = output channels,
// N = output pixels (batch folded in), K = cin * kh * kw.
// Weights are pre-transposed on the host to wt[k][cout_pad] (cout_pad a
// multiple of 64, zero-filled), so any channel tile is whole vec4 loads.
// The epilogue adds bias, then a residual, then applies the activation, so a
// ResNet block is two dispatches; has_residual 2 adds the residual after the
// activation instead (Darknet's shortcut after a leaky convolution). Input,
// output and residual may be channel slices of larger tensors
// (in_c_offset/in_c_total, out_c_offset/out_c_total, res_c_offset/
// res_c_total), which is how concatenations are written without copies.

struct Conv2dParams {
    n: u32, cin: u32, h: u32, w: u32,
    cout: u32, ho: u32, wo: u32, kh: u32,
    kw: u32, stride_h: u32, stride_w: u32, pad_h: u32,
    pad_w: u32, cout_pad: u32, in_c_offset: u32, in_c_total: u32,
    out_c_offset: u32, out_c_total: u32, has_bias: u32, has_residual: u32,
    activation: u32, alpha: f32, res_c_offset: u32, res_c_total: u32,
}

@group(0) @binding(0) var<uniform> p: Conv2dParams;
@group(0) @binding(1) var<storage, read> input: array<f32>;
@group(0) @binding(2) var<storage, read> wt: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> residual: array<f32>;
@group(0) @binding(5) var<storage, read_write> output: array<f32>;

const ACT_NONE: u32 = 0u;
const ACT_RELU: u32 = 1u;
const ACT_LEAKY: u32 = 2u;
const RES_BEFORE_ACT: u32 = 1u;
const RES_AFTER_ACT: u32 = 2u;

fn weight(k: u32, co: u32) -> f32 {
    let i = k * p.cout_pad + co;
    return wt[i / 4u][i % 4u];
}

// Bias, residual and activation for output channel `co` of pixel `pix`
// (pix = (img * ho + oy) * wo + ox), then the store.
fn store(pix: u32, co: u32, acc: f32) {
    let hw = p.ho * p.wo;
    let img = pix / hw;
    let r = pix % hw;
    var v = acc;
    if (p.has_bias != 0u) {
        v += bias[co];
    }
    let res = (img * p.res_c_total + p.res_c_offset + co) * hw + r;
    if (p.has_residual == RES_BEFORE_ACT) {
        v += residual[res];
    }
    if (p.activation == ACT_RELU) {
        v = max(v, 0.0);
    } else if (p.activation == ACT_LEAKY) {
        v = select(v * p.alpha, v, v >= 0.0);
    }
    if (p.has_residual == RES_AFTER_ACT) {
        v += residual[res];
    }
    output[(img * p.out_c_total + p.out_c_offset + co) * hw + r] = v;
}

// Reference kernel: one invocation per output element.
@compute @workgroup_size(64)
fn conv2d_direct(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    let pixels = p.n * p.ho * p.wo;
    if (id >= pixels * p.cout) {
        return;
    }
    let co = id / pixels;
    let pix = id % pixels;
    let hw = p.ho * p.wo;
    let img = pix / hw;
    let oy = (pix % hw) / p.wo;
    let ox = pix % p.wo;
    var acc = 0.0;
    for (var ci = 0u; ci < p.cin; ci++) {
        let cbase = (img * p.in_c_total + p.in_c_offset + ci) * p.h * p.w;
        for (var ky = 0u; ky < p.kh; ky++) {
            let iy = i32(oy * p.stride_h + ky) - i32(p.pad_h);
            if (iy < 0 || iy >= i32(p.h)) {
                continue;
            }
            for (var kx = 0u; kx < p.kw; kx++) {
                let ix = i32(ox * p.stride_w + kx) - i32(p.pad_w);
                if (ix < 0 || ix >= i32(p.w)) {
                    continue;
                }
                let k = (ci * p.kh + ky) * p.kw + kx;
                acc += input[cbase + u32(iy) * p.w + u32(ix)] * weight(k, co);
            }
        }
    }
    store(pix, co, acc);
}

// Register tiling for CPU adapters (lavapipe): one output pixel per
// invocation and 16 output channels per workgroup. The channel tile depends
// only on the workgroup id, so weight loads are uniform and compile to one
// broadcast load instead of a per-lane gather; each input value loaded then
// feeds 16 FMAs. Four vec4 accumulators fit in the vector registers of an
// x86 CPU, where each invocation is one SIMD lane.
// Workgroups: (pixels / 64) x (channels / 16), folded into 2-D.
@compute @workgroup_size(64)
fn conv2d_register_tiled(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let pixels = p.n * p.ho * p.wo;
    let pixel_groups = (pixels + 63u) / 64u;
    let group = wid.x + wid.y * nwg.x;
    let pix = (group % pixel_groups) * 64u + lid;
    let co4 = (group / pixel_groups) * 4u;
    let valid = pix < pixels;
    let hw = p.ho * p.wo;
    let in_hw = p.h * p.w;
    let q = min(pix, pixels - 1u);
    let img = q / hw;
    let base = (img * p.in_c_total + p.in_c_offset) * in_hw;
    let iy0 = i32(((q % hw) / p.wo) * p.stride_h) - i32(p.pad_h);
    let ix0 = i32((q % p.wo) * p.stride_w) - i32(p.pad_w);
    let wrow = p.cout_pad / 4u;

    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    var k = 0u;
    for (var ci = 0u; ci < p.cin; ci++) {
        let cbase = base + ci * in_hw;
        for (var ky = 0u; ky < p.kh; ky++) {
            let iy = iy0 + i32(ky);
            let row_ok = iy >= 0 && iy < i32(p.h);
            let rbase = cbase + u32(max(iy, 0)) * p.w;
            for (var kx = 0u; kx < p.kw; kx++) {
                let ix = ix0 + i32(kx);
                var v = 0.0;
                if (row_ok && ix >= 0 && ix < i32(p.w)) {
                    v = input[rbase + u32(ix)];
                }
                let wk = k * wrow + co4;
                let vv = vec4<f32>(v);
                acc0 = fma(vv, wt[wk], acc0);
                acc1 = fma(vv, wt[wk + 1u], acc1);
                acc2 = fma(vv, wt[wk + 2u], acc2);
                acc3 = fma(vv, wt[wk + 3u], acc3);
                k++;
            }
        }
    }
    if (!valid) {
        return;
    }
    let co0 = co4 * 4u;
    for (var c = 0u; c < 4u; c++) {
        if (co0 + c < p.cout) {
            store(pix, co0 + c, acc0[c]);
        }
        if (co0 + 4u + c < p.cout) {
            store(pix, co0 + 4u + c, acc1[c]);
        }
        if (co0 + 8u + c < p.cout) {
            store(pix, co0 + 8u + c, acc2[c]);
        }
        if (co0 + 12u + c < p.cout) {
            store(pix, co0 + 12u + c, acc3[c]);
        }
    }
}

// Workgroup tiling for discrete GPUs: a workgroup of 64 invocations computes
// a 64-channel x 64-pixel tile; each step stages 8 K-rows of weights and of
// the implicit im2col matrix in shared memory, then every invocation
// accumulates its own 8x8 block from there.
var<workgroup> tile_w: array<vec4<f32>, 128>; // [8 k][64 co] as vec4
var<workgroup> tile_x: array<f32, 512>;       // [8 k][64 pixels]

@compute @workgroup_size(64)
fn conv2d_workgroup_tiled(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let tile_id = wid.x + wid.y * nwg.x;
    let pixels = p.n * p.ho * p.wo;
    let pixel_tiles = (pixels + 63u) / 64u;
    let co_tiles = (p.cout_pad + 63u) / 64u;
    // Uniform per workgroup, so the barriers below stay in uniform control flow.
    let in_range = tile_id < pixel_tiles * co_tiles;
    let pix_base = (tile_id % pixel_tiles) * 64u;
    let co_base = (tile_id / pixel_tiles) * 64u;
    let hw = p.ho * p.wo;
    let in_hw = p.h * p.w;
    let ksize = p.kh * p.kw;
    let kdim = p.cin * ksize;

    // The pixel this invocation stages into tile_x.
    let my_pix = pix_base + lid;
    var my_base = 0u;
    var my_iy0 = -1000000;
    var my_ix0 = -1000000;
    if (my_pix < pixels) {
        let img = my_pix / hw;
        my_base = (img * p.in_c_total + p.in_c_offset) * in_hw;
        my_iy0 = i32(((my_pix % hw) / p.wo) * p.stride_h) - i32(p.pad_h);
        my_ix0 = i32((my_pix % p.wo) * p.stride_w) - i32(p.pad_w);
    }
    let ty = lid / 8u; // channel block
    let tx = lid % 8u; // pixel block

    var acc: array<vec4<f32>, 16>;
    for (var i = 0u; i < 16u; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    let wrow = p.cout_pad / 4u;
    let steps = select(0u, (kdim + 7u) / 8u, in_range);
    for (var s = 0u; s < steps; s++) {
        let k0 = s * 8u;
        // Stage weights: 128 vec4 = 8 rows x 16 vec4; two per invocation.
        for (var r = 0u; r < 2u; r++) {
            let e = lid + r * 64u;
            let kk = e / 16u;
            let c4 = e % 16u;
            let k = k0 + kk;
            let co = co_base + c4 * 4u;
            var v = vec4<f32>(0.0);
            if (k < kdim && co < p.cout_pad) {
                v = wt[k * wrow + co / 4u];
            }
            tile_w[e] = v;
        }
        // Stage inputs: this invocation's pixel for the 8 K-rows.
        for (var kk = 0u; kk < 8u; kk++) {
            let k = k0 + kk;
            var v = 0.0;
            if (k < kdim) {
                let ci = k / ksize;
                let kr = k % ksize;
                let iy = my_iy0 + i32(kr / p.kw);
                let ix = my_ix0 + i32(kr % p.kw);
                if (iy >= 0 && iy < i32(p.h) && ix >= 0 && ix < i32(p.w)) {
                    v = input[my_base + ci * in_hw + u32(iy) * p.w + u32(ix)];
                }
            }
            tile_x[kk * 64u + lid] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < 8u; kk++) {
            let w0 = tile_w[kk * 16u + ty * 2u];
            let w1 = tile_w[kk * 16u + ty * 2u + 1u];
            for (var j = 0u; j < 8u; j++) {
                let v = vec4<f32>(tile_x[kk * 64u + tx * 8u + j]);
                acc[2u * j] = fma(v, w0, acc[2u * j]);
                acc[2u * j + 1u] = fma(v, w1, acc[2u * j + 1u]);
            }
        }
        workgroupBarrier();
    }
    if (!in_range) {
        return;
    }
    for (var j = 0u; j < 8u; j++) {
        let pix = pix_base + tx * 8u + j;
        if (pix >= pixels) {
            break;
        }
        for (var c = 0u; c < 8u; c++) {
            let co = co_base + ty * 8u + c;
            if (co < p.cout) {
                store(pix, co, acc[2u * j + c / 4u][c % 4u]);
            }
        }
    }
}

// Input value at column `ix` of the row starting at `rbase`, zero in the padding.
fn tap(row_ok: bool, rbase: u32, ix: i32) -> f32 {
    if (row_ok && ix >= 0 && ix < i32(p.w)) {
        return input[rbase + u32(ix)];
    }
    return 0.0;
}

// Register blocking for CPU adapters: each invocation computes 8 output
// channels of 8 consecutive pixels of one output row (an 8 x 8 block in 16
// named vec4 accumulators, as matmul_register_tiled). Per K step it loads
// 2 vec4 of weights and 8 input values for 64 FMAs; lavapipe runs this
// several times faster than one pixel per invocation, whose loads cost more
// than its 16 FMAs. Consecutive invocations take consecutive pixel blocks
// of the same channel block, so a workgroup mostly shares its weights.
// Invocations: (n * ho * ceil(wo / 8)) x ceil(cout / 8), 1-D folded.
@compute @workgroup_size(64)
fn conv2d_blocked(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    let xblocks = (p.wo + 7u) / 8u;
    let pix_blocks = p.n * p.ho * xblocks;
    let co_blocks = (p.cout + 7u) / 8u;
    if (id >= pix_blocks * co_blocks) {
        return;
    }
    let pb = id % pix_blocks;
    let cb = id / pix_blocks;
    let ox0 = (pb % xblocks) * 8u;
    let oy = (pb / xblocks) % p.ho;
    let img = pb / (xblocks * p.ho);
    let in_hw = p.h * p.w;
    let base = (img * p.in_c_total + p.in_c_offset) * in_hw;
    let iy0 = i32(oy * p.stride_h) - i32(p.pad_h);
    let ix0 = i32(ox0 * p.stride_w) - i32(p.pad_w);
    let sw = i32(p.stride_w);
    let wrow = p.cout_pad / 4u;
    let co4 = cb * 2u;
    var a0 = vec4<f32>(0.0);
    var b0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var b1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var b2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    var b3 = vec4<f32>(0.0);
    var a4 = vec4<f32>(0.0);
    var b4 = vec4<f32>(0.0);
    var a5 = vec4<f32>(0.0);
    var b5 = vec4<f32>(0.0);
    var a6 = vec4<f32>(0.0);
    var b6 = vec4<f32>(0.0);
    var a7 = vec4<f32>(0.0);
    var b7 = vec4<f32>(0.0);
    var k = 0u;
    for (var ci = 0u; ci < p.cin; ci++) {
        let cbase = base + ci * in_hw;
        for (var ky = 0u; ky < p.kh; ky++) {
            let iy = iy0 + i32(ky);
            let row_ok = iy >= 0 && iy < i32(p.h);
            let rbase = cbase + u32(max(iy, 0)) * p.w;
            for (var kx = 0u; kx < p.kw; kx++) {
                let ix = ix0 + i32(kx);
                let wlo = wt[k * wrow + co4];
                let whi = wt[k * wrow + co4 + 1u];
                let v0 = vec4<f32>(tap(row_ok, rbase, ix));
                let v1 = vec4<f32>(tap(row_ok, rbase, ix + sw));
                let v2 = vec4<f32>(tap(row_ok, rbase, ix + 2 * sw));
                let v3 = vec4<f32>(tap(row_ok, rbase, ix + 3 * sw));
                let v4 = vec4<f32>(tap(row_ok, rbase, ix + 4 * sw));
                let v5 = vec4<f32>(tap(row_ok, rbase, ix + 5 * sw));
                let v6 = vec4<f32>(tap(row_ok, rbase, ix + 6 * sw));
                let v7 = vec4<f32>(tap(row_ok, rbase, ix + 7 * sw));
                a0 = fma(v0, wlo, a0);
                b0 = fma(v0, whi, b0);
                a1 = fma(v1, wlo, a1);
                b1 = fma(v1, whi, b1);
                a2 = fma(v2, wlo, a2);
                b2 = fma(v2, whi, b2);
                a3 = fma(v3, wlo, a3);
                b3 = fma(v3, whi, b3);
                a4 = fma(v4, wlo, a4);
                b4 = fma(v4, whi, b4);
                a5 = fma(v5, wlo, a5);
                b5 = fma(v5, whi, b5);
                a6 = fma(v6, wlo, a6);
                b6 = fma(v6, whi, b6);
                a7 = fma(v7, wlo, a7);
                b7 = fma(v7, whi, b7);
                k++;
            }
        }
    }
    let row = (img * p.ho + oy) * p.wo;
    let co0 = cb * 8u;
    store_block(row, ox0, co0, a0, b0);
    store_block(row, ox0 + 1u, co0, a1, b1);
    store_block(row, ox0 + 2u, co0, a2, b2);
    store_block(row, ox0 + 3u, co0, a3, b3);
    store_block(row, ox0 + 4u, co0, a4, b4);
    store_block(row, ox0 + 5u, co0, a5, b5);
    store_block(row, ox0 + 6u, co0, a6, b6);
    store_block(row, ox0 + 7u, co0, a7, b7);
}

// Channels co0..co0 + 8 of pixel `ox` of the output row starting at `row`.
fn store_block(row: u32, ox: u32, co0: u32, lo: vec4<f32>, hi: vec4<f32>) {
    if (ox >= p.wo) {
        return;
    }
    for (var c = 0u; c < 4u; c++) {
        if (co0 + c < p.cout) {
            store(row + ox, co0 + c, lo[c]);
        }
        if (co0 + 4u + c < p.cout) {
            store(row + ox, co0 + 4u + c, hi[c]);
        }
    }
}

// The main CPU-adapter kernel: 32 output channels x 8 consecutive pixels of
// one output row per invocation, in 64 named vec4 accumulators (written out:
// lavapipe spills dynamically indexed private arrays, and the accumulators
// that spill anyway become plain vector loads and stores). Each K step loads
// 8 vec4 of weights and 8 input values for 256 FMAs. On lavapipe every
// storage load is a per-lane gather, even a uniform one, so FMAs per loaded
// value is what counts: 1 for conv2d_register_tiled, 4 for conv2d_blocked,
// 6.4 here (measured 15-17 GFLOP/s against 10 and 1-1.5 on 2 cores).
// Invocations: (n * ho * ceil(wo / 8)) x ceil(cout / 32), 1-D folded.
@compute @workgroup_size(64)
fn conv2d_blocked_deep(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    let xblocks = (p.wo + 7u) / 8u;
    let pix_blocks = p.n * p.ho * xblocks;
    let co_blocks = (p.cout + 31u) / 32u;
    if (id >= pix_blocks * co_blocks) {
        return;
    }
    let pb = id % pix_blocks;
    let cb = id / pix_blocks;
    let ox0 = (pb % xblocks) * 8u;
    let oy = (pb / xblocks) % p.ho;
    let img = pb / (xblocks * p.ho);
    let in_hw = p.h * p.w;
    let base = (img * p.in_c_total + p.in_c_offset) * in_hw;
    let iy0 = i32(oy * p.stride_h) - i32(p.pad_h);
    let ix0 = i32(ox0 * p.stride_w) - i32(p.pad_w);
    let sw = i32(p.stride_w);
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
    var k = 0u;
    for (var ci = 0u; ci < p.cin; ci++) {
        let cbase = base + ci * in_hw;
        for (var ky = 0u; ky < p.kh; ky++) {
            let iy = iy0 + i32(ky);
            let row_ok = iy >= 0 && iy < i32(p.h);
            let rbase = cbase + u32(max(iy, 0)) * p.w;
            for (var kx = 0u; kx < p.kw; kx++) {
                let ix = ix0 + i32(kx);
                let wk = k * wrow + co4;
                let w0 = wt[wk + 0u];
                let w1 = wt[wk + 1u];
                let w2 = wt[wk + 2u];
                let w3 = wt[wk + 3u];
                let w4 = wt[wk + 4u];
                let w5 = wt[wk + 5u];
                let w6 = wt[wk + 6u];
                let w7 = wt[wk + 7u];
                let v0 = vec4<f32>(tap(row_ok, rbase, ix + 0 * sw));
                let v1 = vec4<f32>(tap(row_ok, rbase, ix + 1 * sw));
                let v2 = vec4<f32>(tap(row_ok, rbase, ix + 2 * sw));
                let v3 = vec4<f32>(tap(row_ok, rbase, ix + 3 * sw));
                let v4 = vec4<f32>(tap(row_ok, rbase, ix + 4 * sw));
                let v5 = vec4<f32>(tap(row_ok, rbase, ix + 5 * sw));
                let v6 = vec4<f32>(tap(row_ok, rbase, ix + 6 * sw));
                let v7 = vec4<f32>(tap(row_ok, rbase, ix + 7 * sw));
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
                k++;
            }
        }
    }
    let row = (img * p.ho + oy) * p.wo;
    let co0 = cb * 32u;
    store_block(row, ox0 + 0u, co0 + 0u, acc_0_0, acc_0_1);
    store_block(row, ox0 + 0u, co0 + 8u, acc_0_2, acc_0_3);
    store_block(row, ox0 + 0u, co0 + 16u, acc_0_4, acc_0_5);
    store_block(row, ox0 + 0u, co0 + 24u, acc_0_6, acc_0_7);
    store_block(row, ox0 + 1u, co0 + 0u, acc_1_0, acc_1_1);
    store_block(row, ox0 + 1u, co0 + 8u, acc_1_2, acc_1_3);
    store_block(row, ox0 + 1u, co0 + 16u, acc_1_4, acc_1_5);
    store_block(row, ox0 + 1u, co0 + 24u, acc_1_6, acc_1_7);
    store_block(row, ox0 + 2u, co0 + 0u, acc_2_0, acc_2_1);
    store_block(row, ox0 + 2u, co0 + 8u, acc_2_2, acc_2_3);
    store_block(row, ox0 + 2u, co0 + 16u, acc_2_4, acc_2_5);
    store_block(row, ox0 + 2u, co0 + 24u, acc_2_6, acc_2_7);
    store_block(row, ox0 + 3u, co0 + 0u, acc_3_0, acc_3_1);
    store_block(row, ox0 + 3u, co0 + 8u, acc_3_2, acc_3_3);
    store_block(row, ox0 + 3u, co0 + 16u, acc_3_4, acc_3_5);
    store_block(row, ox0 + 3u, co0 + 24u, acc_3_6, acc_3_7);
    store_block(row, ox0 + 4u, co0 + 0u, acc_4_0, acc_4_1);
    store_block(row, ox0 + 4u, co0 + 8u, acc_4_2, acc_4_3);
    store_block(row, ox0 + 4u, co0 + 16u, acc_4_4, acc_4_5);
    store_block(row, ox0 + 4u, co0 + 24u, acc_4_6, acc_4_7);
    store_block(row, ox0 + 5u, co0 + 0u, acc_5_0, acc_5_1);
    store_block(row, ox0 + 5u, co0 + 8u, acc_5_2, acc_5_3);
    store_block(row, ox0 + 5u, co0 + 16u, acc_5_4, acc_5_5);
    store_block(row, ox0 + 5u, co0 + 24u, acc_5_6, acc_5_7);
    store_block(row, ox0 + 6u, co0 + 0u, acc_6_0, acc_6_1);
    store_block(row, ox0 + 6u, co0 + 8u, acc_6_2, acc_6_3);
    store_block(row, ox0 + 6u, co0 + 16u, acc_6_4, acc_6_5);
    store_block(row, ox0 + 6u, co0 + 24u, acc_6_6, acc_6_7);
    store_block(row, ox0 + 7u, co0 + 0u, acc_7_0, acc_7_1);
    store_block(row, ox0 + 7u, co0 + 8u, acc_7_2, acc_7_3);
    store_block(row, ox0 + 7u, co0 + 16u, acc_7_4, acc_7_5);
    store_block(row, ox0 + 7u, co0 + 24u, acc_7_6, acc_7_7);
}

// As conv2d_blocked_deep with 16 pixels per invocation (128 vec4
// accumulators; per K step 8 vec4 of
// weights and 16 input values for 512 FMAs): faster again on maps at least
// 32 pixels wide, slower on narrow ones where most of the 16 are padding.
// Invocations: (n * ho * ceil(wo / 16)) x ceil(cout / 32), 1-D folded.
@compute @workgroup_size(64)
fn conv2d_blocked_wide(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    let xblocks = (p.wo + 15u) / 16u;
    let pix_blocks = p.n * p.ho * xblocks;
    let co_blocks = (p.cout + 31u) / 32u;
    if (id >= pix_blocks * co_blocks) {
        return;
    }
    let pb = id % pix_blocks;
    let cb = id / pix_blocks;
    let ox0 = (pb % xblocks) * 16u;
    let oy = (pb / xblocks) % p.ho;
    let img = pb / (xblocks * p.ho);
    let in_hw = p.h * p.w;
    let base = (img * p.in_c_total + p.in_c_offset) * in_hw;
    let iy0 = i32(oy * p.stride_h) - i32(p.pad_h);
    let ix0 = i32(ox0 * p.stride_w) - i32(p.pad_w);
    let sw = i32(p.stride_w);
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
    var acc_8_0 = vec4<f32>(0.0);
    var acc_8_1 = vec4<f32>(0.0);
    var acc_8_2 = vec4<f32>(0.0);
    var acc_8_3 = vec4<f32>(0.0);
    var acc_8_4 = vec4<f32>(0.0);
    var acc_8_5 = vec4<f32>(0.0);
    var acc_8_6 = vec4<f32>(0.0);
    var acc_8_7 = vec4<f32>(0.0);
    var acc_9_0 = vec4<f32>(0.0);
    var acc_9_1 = vec4<f32>(0.0);
    var acc_9_2 = vec4<f32>(0.0);
    var acc_9_3 = vec4<f32>(0.0);
    var acc_9_4 = vec4<f32>(0.0);
    var acc_9_5 = vec4<f32>(0.0);
    var acc_9_6 = vec4<f32>(0.0);
    var acc_9_7 = vec4<f32>(0.0);
    var acc_10_0 = vec4<f32>(0.0);
    var acc_10_1 = vec4<f32>(0.0);
    var acc_10_2 = vec4<f32>(0.0);
    var acc_10_3 = vec4<f32>(0.0);
    var acc_10_4 = vec4<f32>(0.0);
    var acc_10_5 = vec4<f32>(0.0);
    var acc_10_6 = vec4<f32>(0.0);
    var acc_10_7 = vec4<f32>(0.0);
    var acc_11_0 = vec4<f32>(0.0);
    var acc_11_1 = vec4<f32>(0.0);
    var acc_11_2 = vec4<f32>(0.0);
    var acc_11_3 = vec4<f32>(0.0);
    var acc_11_4 = vec4<f32>(0.0);
    var acc_11_5 = vec4<f32>(0.0);
    var acc_11_6 = vec4<f32>(0.0);
    var acc_11_7 = vec4<f32>(0.0);
    var acc_12_0 = vec4<f32>(0.0);
    var acc_12_1 = vec4<f32>(0.0);
    var acc_12_2 = vec4<f32>(0.0);
    var acc_12_3 = vec4<f32>(0.0);
    var acc_12_4 = vec4<f32>(0.0);
    var acc_12_5 = vec4<f32>(0.0);
    var acc_12_6 = vec4<f32>(0.0);
    var acc_12_7 = vec4<f32>(0.0);
    var acc_13_0 = vec4<f32>(0.0);
    var acc_13_1 = vec4<f32>(0.0);
    var acc_13_2 = vec4<f32>(0.0);
    var acc_13_3 = vec4<f32>(0.0);
    var acc_13_4 = vec4<f32>(0.0);
    var acc_13_5 = vec4<f32>(0.0);
    var acc_13_6 = vec4<f32>(0.0);
    var acc_13_7 = vec4<f32>(0.0);
    var acc_14_0 = vec4<f32>(0.0);
    var acc_14_1 = vec4<f32>(0.0);
    var acc_14_2 = vec4<f32>(0.0);
    var acc_14_3 = vec4<f32>(0.0);
    var acc_14_4 = vec4<f32>(0.0);
    var acc_14_5 = vec4<f32>(0.0);
    var acc_14_6 = vec4<f32>(0.0);
    var acc_14_7 = vec4<f32>(0.0);
    var acc_15_0 = vec4<f32>(0.0);
    var acc_15_1 = vec4<f32>(0.0);
    var acc_15_2 = vec4<f32>(0.0);
    var acc_15_3 = vec4<f32>(0.0);
    var acc_15_4 = vec4<f32>(0.0);
    var acc_15_5 = vec4<f32>(0.0);
    var acc_15_6 = vec4<f32>(0.0);
    var acc_15_7 = vec4<f32>(0.0);
    var k = 0u;
    for (var ci = 0u; ci < p.cin; ci++) {
        let cbase = base + ci * in_hw;
        for (var ky = 0u; ky < p.kh; ky++) {
            let iy = iy0 + i32(ky);
            let row_ok = iy >= 0 && iy < i32(p.h);
            let rbase = cbase + u32(max(iy, 0)) * p.w;
            for (var kx = 0u; kx < p.kw; kx++) {
                let ix = ix0 + i32(kx);
                let wk = k * wrow + co4;
                let w0 = wt[wk + 0u];
                let w1 = wt[wk + 1u];
                let w2 = wt[wk + 2u];
                let w3 = wt[wk + 3u];
                let w4 = wt[wk + 4u];
                let w5 = wt[wk + 5u];
                let w6 = wt[wk + 6u];
                let w7 = wt[wk + 7u];
                let v0 = vec4<f32>(tap(row_ok, rbase, ix + 0 * sw));
                let v1 = vec4<f32>(tap(row_ok, rbase, ix + 1 * sw));
                let v2 = vec4<f32>(tap(row_ok, rbase, ix + 2 * sw));
                let v3 = vec4<f32>(tap(row_ok, rbase, ix + 3 * sw));
                let v4 = vec4<f32>(tap(row_ok, rbase, ix + 4 * sw));
                let v5 = vec4<f32>(tap(row_ok, rbase, ix + 5 * sw));
                let v6 = vec4<f32>(tap(row_ok, rbase, ix + 6 * sw));
                let v7 = vec4<f32>(tap(row_ok, rbase, ix + 7 * sw));
                let v8 = vec4<f32>(tap(row_ok, rbase, ix + 8 * sw));
                let v9 = vec4<f32>(tap(row_ok, rbase, ix + 9 * sw));
                let v10 = vec4<f32>(tap(row_ok, rbase, ix + 10 * sw));
                let v11 = vec4<f32>(tap(row_ok, rbase, ix + 11 * sw));
                let v12 = vec4<f32>(tap(row_ok, rbase, ix + 12 * sw));
                let v13 = vec4<f32>(tap(row_ok, rbase, ix + 13 * sw));
                let v14 = vec4<f32>(tap(row_ok, rbase, ix + 14 * sw));
                let v15 = vec4<f32>(tap(row_ok, rbase, ix + 15 * sw));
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
                acc_8_0 = fma(v8, w0, acc_8_0);
                acc_8_1 = fma(v8, w1, acc_8_1);
                acc_8_2 = fma(v8, w2, acc_8_2);
                acc_8_3 = fma(v8, w3, acc_8_3);
                acc_8_4 = fma(v8, w4, acc_8_4);
                acc_8_5 = fma(v8, w5, acc_8_5);
                acc_8_6 = fma(v8, w6, acc_8_6);
                acc_8_7 = fma(v8, w7, acc_8_7);
                acc_9_0 = fma(v9, w0, acc_9_0);
                acc_9_1 = fma(v9, w1, acc_9_1);
                acc_9_2 = fma(v9, w2, acc_9_2);
                acc_9_3 = fma(v9, w3, acc_9_3);
                acc_9_4 = fma(v9, w4, acc_9_4);
                acc_9_5 = fma(v9, w5, acc_9_5);
                acc_9_6 = fma(v9, w6, acc_9_6);
                acc_9_7 = fma(v9, w7, acc_9_7);
                acc_10_0 = fma(v10, w0, acc_10_0);
                acc_10_1 = fma(v10, w1, acc_10_1);
                acc_10_2 = fma(v10, w2, acc_10_2);
                acc_10_3 = fma(v10, w3, acc_10_3);
                acc_10_4 = fma(v10, w4, acc_10_4);
                acc_10_5 = fma(v10, w5, acc_10_5);
                acc_10_6 = fma(v10, w6, acc_10_6);
                acc_10_7 = fma(v10, w7, acc_10_7);
                acc_11_0 = fma(v11, w0, acc_11_0);
                acc_11_1 = fma(v11, w1, acc_11_1);
                acc_11_2 = fma(v11, w2, acc_11_2);
                acc_11_3 = fma(v11, w3, acc_11_3);
                acc_11_4 = fma(v11, w4, acc_11_4);
                acc_11_5 = fma(v11, w5, acc_11_5);
                acc_11_6 = fma(v11, w6, acc_11_6);
                acc_11_7 = fma(v11, w7, acc_11_7);
                acc_12_0 = fma(v12, w0, acc_12_0);
                acc_12_1 = fma(v12, w1, acc_12_1);
                acc_12_2 = fma(v12, w2, acc_12_2);
                acc_12_3 = fma(v12, w3, acc_12_3);
                acc_12_4 = fma(v12, w4, acc_12_4);
                acc_12_5 = fma(v12, w5, acc_12_5);
                acc_12_6 = fma(v12, w6, acc_12_6);
                acc_12_7 = fma(v12, w7, acc_12_7);
                acc_13_0 = fma(v13, w0, acc_13_0);
                acc_13_1 = fma(v13, w1, acc_13_1);
                acc_13_2 = fma(v13, w2, acc_13_2);
                acc_13_3 = fma(v13, w3, acc_13_3);
                acc_13_4 = fma(v13, w4, acc_13_4);
                acc_13_5 = fma(v13, w5, acc_13_5);
                acc_13_6 = fma(v13, w6, acc_13_6);
                acc_13_7 = fma(v13, w7, acc_13_7);
                acc_14_0 = fma(v14, w0, acc_14_0);
                acc_14_1 = fma(v14, w1, acc_14_1);
                acc_14_2 = fma(v14, w2, acc_14_2);
                acc_14_3 = fma(v14, w3, acc_14_3);
                acc_14_4 = fma(v14, w4, acc_14_4);
                acc_14_5 = fma(v14, w5, acc_14_5);
                acc_14_6 = fma(v14, w6, acc_14_6);
                acc_14_7 = fma(v14, w7, acc_14_7);
                acc_15_0 = fma(v15, w0, acc_15_0);
                acc_15_1 = fma(v15, w1, acc_15_1);
                acc_15_2 = fma(v15, w2, acc_15_2);
                acc_15_3 = fma(v15, w3, acc_15_3);
                acc_15_4 = fma(v15, w4, acc_15_4);
                acc_15_5 = fma(v15, w5, acc_15_5);
                acc_15_6 = fma(v15, w6, acc_15_6);
                acc_15_7 = fma(v15, w7, acc_15_7);
                k++;
            }
        }
    }
    let row = (img * p.ho + oy) * p.wo;
    let co0 = cb * 32u;
    store_block(row, ox0 + 0u, co0 + 0u, acc_0_0, acc_0_1);
    store_block(row, ox0 + 0u, co0 + 8u, acc_0_2, acc_0_3);
    store_block(row, ox0 + 0u, co0 + 16u, acc_0_4, acc_0_5);
    store_block(row, ox0 + 0u, co0 + 24u, acc_0_6, acc_0_7);
    store_block(row, ox0 + 1u, co0 + 0u, acc_1_0, acc_1_1);
    store_block(row, ox0 + 1u, co0 + 8u, acc_1_2, acc_1_3);
    store_block(row, ox0 + 1u, co0 + 16u, acc_1_4, acc_1_5);
    store_block(row, ox0 + 1u, co0 + 24u, acc_1_6, acc_1_7);
    store_block(row, ox0 + 2u, co0 + 0u, acc_2_0, acc_2_1);
    store_block(row, ox0 + 2u, co0 + 8u, acc_2_2, acc_2_3);
    store_block(row, ox0 + 2u, co0 + 16u, acc_2_4, acc_2_5);
    store_block(row, ox0 + 2u, co0 + 24u, acc_2_6, acc_2_7);
    store_block(row, ox0 + 3u, co0 + 0u, acc_3_0, acc_3_1);
    store_block(row, ox0 + 3u, co0 + 8u, acc_3_2, acc_3_3);
    store_block(row, ox0 + 3u, co0 + 16u, acc_3_4, acc_3_5);
    store_block(row, ox0 + 3u, co0 + 24u, acc_3_6, acc_3_7);
    store_block(row, ox0 + 4u, co0 + 0u, acc_4_0, acc_4_1);
    store_block(row, ox0 + 4u, co0 + 8u, acc_4_2, acc_4_3);
    store_block(row, ox0 + 4u, co0 + 16u, acc_4_4, acc_4_5);
    store_block(row, ox0 + 4u, co0 + 24u, acc_4_6, acc_4_7);
    store_block(row, ox0 + 5u, co0 + 0u, acc_5_0, acc_5_1);
    store_block(row, ox0 + 5u, co0 + 8u, acc_5_2, acc_5_3);
    store_block(row, ox0 + 5u, co0 + 16u, acc_5_4, acc_5_5);
    store_block(row, ox0 + 5u, co0 + 24u, acc_5_6, acc_5_7);
    store_block(row, ox0 + 6u, co0 + 0u, acc_6_0, acc_6_1);
    store_block(row, ox0 + 6u, co0 + 8u, acc_6_2, acc_6_3);
    store_block(row, ox0 + 6u, co0 + 16u, acc_6_4, acc_6_5);
    store_block(row, ox0 + 6u, co0 + 24u, acc_6_6, acc_6_7);
    store_block(row, ox0 + 7u, co0 + 0u, acc_7_0, acc_7_1);
    store_block(row, ox0 + 7u, co0 + 8u, acc_7_2, acc_7_3);
    store_block(row, ox0 + 7u, co0 + 16u, acc_7_4, acc_7_5);
    store_block(row, ox0 + 7u, co0 + 24u, acc_7_6, acc_7_7);
    store_block(row, ox0 + 8u, co0 + 0u, acc_8_0, acc_8_1);
    store_block(row, ox0 + 8u, co0 + 8u, acc_8_2, acc_8_3);
    store_block(row, ox0 + 8u, co0 + 16u, acc_8_4, acc_8_5);
    store_block(row, ox0 + 8u, co0 + 24u, acc_8_6, acc_8_7);
    store_block(row, ox0 + 9u, co0 + 0u, acc_9_0, acc_9_1);
    store_block(row, ox0 + 9u, co0 + 8u, acc_9_2, acc_9_3);
    store_block(row, ox0 + 9u, co0 + 16u, acc_9_4, acc_9_5);
    store_block(row, ox0 + 9u, co0 + 24u, acc_9_6, acc_9_7);
    store_block(row, ox0 + 10u, co0 + 0u, acc_10_0, acc_10_1);
    store_block(row, ox0 + 10u, co0 + 8u, acc_10_2, acc_10_3);
    store_block(row, ox0 + 10u, co0 + 16u, acc_10_4, acc_10_5);
    store_block(row, ox0 + 10u, co0 + 24u, acc_10_6, acc_10_7);
    store_block(row, ox0 + 11u, co0 + 0u, acc_11_0, acc_11_1);
    store_block(row, ox0 + 11u, co0 + 8u, acc_11_2, acc_11_3);
    store_block(row, ox0 + 11u, co0 + 16u, acc_11_4, acc_11_5);
    store_block(row, ox0 + 11u, co0 + 24u, acc_11_6, acc_11_7);
    store_block(row, ox0 + 12u, co0 + 0u, acc_12_0, acc_12_1);
    store_block(row, ox0 + 12u, co0 + 8u, acc_12_2, acc_12_3);
    store_block(row, ox0 + 12u, co0 + 16u, acc_12_4, acc_12_5);
    store_block(row, ox0 + 12u, co0 + 24u, acc_12_6, acc_12_7);
    store_block(row, ox0 + 13u, co0 + 0u, acc_13_0, acc_13_1);
    store_block(row, ox0 + 13u, co0 + 8u, acc_13_2, acc_13_3);
    store_block(row, ox0 + 13u, co0 + 16u, acc_13_4, acc_13_5);
    store_block(row, ox0 + 13u, co0 + 24u, acc_13_6, acc_13_7);
    store_block(row, ox0 + 14u, co0 + 0u, acc_14_0, acc_14_1);
    store_block(row, ox0 + 14u, co0 + 8u, acc_14_2, acc_14_3);
    store_block(row, ox0 + 14u, co0 + 16u, acc_14_4, acc_14_5);
    store_block(row, ox0 + 14u, co0 + 24u, acc_14_6, acc_14_7);
    store_block(row, ox0 + 15u, co0 + 0u, acc_15_0, acc_15_1);
    store_block(row, ox0 + 15u, co0 + 8u, acc_15_2, acc_15_3);
    store_block(row, ox0 + 15u, co0 + 16u, acc_15_4, acc_15_5);
    store_block(row, ox0 + 15u, co0 + 24u, acc_15_6, acc_15_7);
}
