// Linear-SVM scores of HOG windows (see src/ops/image/hog.rs), in two steps that
// keep per-invocation loads (gathers on CPU adapters such as lavapipe) few:
// first each block's histogram is dotted with all 105 block-weights of the
// SVM, the weights being the same for every invocation; then each window
// adds the 105 dots of its blocks. The sum is the same as the direct one,
// grouped by block as OpenCV groups it.

struct HogScoreParams {
    nbx: u32, nby: u32, nwx: u32, nwy: u32,
    out_offset: u32, _pad0: u32, _pad1: u32, _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: HogScoreParams;
// Block dots [105, blocks], or the scores.
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
// Block histograms [blocks, 36] (bin-major), or the block dots.
@group(0) @binding(2) var<storage, read> src: array<f32>;
// SVM weights by block (column-major), each 9 vec4s like a histogram, then
// the bias: 946 vec4.
@group(0) @binding(3) var<storage, read> svm: array<vec4<f32>>;

const WIN_BLOCKS: u32 = 105u;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}

@compute @workgroup_size(64)
fn hog_block_dots(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = index(gid, nwg);
    let n = p.nbx * p.nby;
    if (b >= n) {
        return;
    }
    // Nine named vectors, not an array: CPU adapters keep an indexed array
    // in memory and gather from it lane by lane.
    let o = b * 36u;
    let h0 = vec4<f32>(src[o], src[o + 1u], src[o + 2u], src[o + 3u]);
    let h1 = vec4<f32>(src[o + 4u], src[o + 5u], src[o + 6u], src[o + 7u]);
    let h2 = vec4<f32>(src[o + 8u], src[o + 9u], src[o + 10u], src[o + 11u]);
    let h3 = vec4<f32>(src[o + 12u], src[o + 13u], src[o + 14u], src[o + 15u]);
    let h4 = vec4<f32>(src[o + 16u], src[o + 17u], src[o + 18u], src[o + 19u]);
    let h5 = vec4<f32>(src[o + 20u], src[o + 21u], src[o + 22u], src[o + 23u]);
    let h6 = vec4<f32>(src[o + 24u], src[o + 25u], src[o + 26u], src[o + 27u]);
    let h7 = vec4<f32>(src[o + 28u], src[o + 29u], src[o + 30u], src[o + 31u]);
    let h8 = vec4<f32>(src[o + 32u], src[o + 33u], src[o + 34u], src[o + 35u]);
    for (var k = 0u; k < WIN_BLOCKS; k++) {
        let q = k * 9u;
        var part = h0 * svm[q];
        part = fma(h1, svm[q + 1u], part);
        part = fma(h2, svm[q + 2u], part);
        part = fma(h3, svm[q + 3u], part);
        part = fma(h4, svm[q + 4u], part);
        part = fma(h5, svm[q + 5u], part);
        part = fma(h6, svm[q + 6u], part);
        part = fma(h7, svm[q + 7u], part);
        part = fma(h8, svm[q + 8u], part);
        dst[k * n + b] = (part.x + part.y) + (part.z + part.w);
    }
}

// One window: bias + the dots of its 7x15 blocks with their weights.
@compute @workgroup_size(64)
fn hog_scores(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let win = index(gid, nwg);
    if (win >= p.nwx * p.nwy) {
        return;
    }
    let wx = win % p.nwx;
    let wy = win / p.nwx;
    let n = p.nbx * p.nby;
    var s = svm[945].x;
    for (var i = 0u; i < 7u; i++) {
        for (var j = 0u; j < 15u; j++) {
            s += src[(i * 15u + j) * n + (wy + j) * p.nbx + wx + i];
        }
    }
    dst[p.out_offset + win] = s;
}
