// The suppression bitmask of non-maximum suppression, as torchvision's CUDA
// nms kernel builds it: boxes [N, 4] already sorted by decreasing score;
// word w of row i holds, at bit b, whether box j = 32 w + b (j > i) has an
// IoU with box i above the threshold. The CPU then sweeps the rows in
// order. IoU in f32 as torchvision: inter / (area_i + area_j - inter).
// One invocation per word; words wholly at or before the diagonal are 0.

struct NmsParams {
    n: u32, words: u32, iou_threshold: f32, _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: NmsParams;
@group(0) @binding(1) var<storage, read> boxes: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> mask: array<u32>;

@compute @workgroup_size(64)
fn nms_mask(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    if (id >= p.n * p.words) {
        return;
    }
    let i = id / p.words;
    let w = id % p.words;
    let a = boxes[i];
    let area_a = (a.z - a.x) * (a.w - a.y);
    var bits = 0u;
    let start = max(w * 32u, i + 1u);
    let end = min(w * 32u + 32u, p.n);
    for (var j = start; j < end; j++) {
        let b = boxes[j];
        let iw = max(min(a.z, b.z) - max(a.x, b.x), 0.0);
        let ih = max(min(a.w, b.w) - max(a.y, b.y), 0.0);
        let inter = iw * ih;
        let area_b = (b.z - b.x) * (b.w - b.y);
        if (inter / (area_a + area_b - inter) > p.iou_threshold) {
            bits |= 1u << (j - w * 32u);
        }
    }
    mask[id] = bits;
}
