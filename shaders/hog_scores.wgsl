// Linear-SVM scores of HOG windows (see src/ops/hog.rs). Its own file because
// it reads the block histograms and the SVM as vec4s: on CPU adapters such
// as lavapipe each per-invocation load is a gather, so four values per load
// quarter the cost of the frame's largest kernel.

struct HogScoreParams {
    nbx: u32, nby: u32, nwx: u32, nwy: u32,
    out_offset: u32, _pad0: u32, _pad1: u32, _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: HogScoreParams;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
// [nby, nbx, 36] block histograms: 9 vec4 per block.
@group(0) @binding(2) var<storage, read> hist: array<vec4<f32>>;
// 3780 weights by block (column-major), the bias, 3 zeros: 946 vec4.
@group(0) @binding(3) var<storage, read> svm: array<vec4<f32>>;

// One window: bias + sum over its 7x15 blocks of the block histogram dotted
// with its 36 SVM weights, a partial sum per block (OpenCV adds per-block
// float sums in double).
@compute @workgroup_size(64)
fn hog_scores(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let win = gid.x + gid.y * nwg.x * 64u;
    if (win >= p.nwx * p.nwy) {
        return;
    }
    let wx = win % p.nwx;
    let wy = win / p.nwx;
    var s = svm[945].x;
    for (var i = 0u; i < 7u; i++) {
        for (var j = 0u; j < 15u; j++) {
            let o = ((wy + j) * p.nbx + wx + i) * 9u;
            let wo = (i * 15u + j) * 9u;
            var part = vec4<f32>(0.0);
            for (var k = 0u; k < 9u; k++) {
                part = fma(hist[o + k], svm[wo + k], part);
            }
            s += (part.x + part.y) + (part.z + part.w);
        }
    }
    dst[p.out_offset + win] = s;
}
