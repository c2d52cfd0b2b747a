// BoxCoder.decode of torchvision's detection models, fused with
// clip_boxes_to_image. One invocation per decoded box: box i = id / classes
// is decoded with the deltas of class id % classes. Deltas are rows
// [N, 4 * classes], or (head_anchors > 0) an RPN head's bbox_pred
// [A * 4, H, W], read in the anchors' order (location-major, anchor-minor).

struct BoxDecodeParams {
    n: u32, classes: u32, head_anchors: u32, head_h: u32,
    head_w: u32, clip: u32, clip_h: f32, clip_w: f32,
    wx: f32, wy: f32, ww: f32, wh: f32,
    clamp: f32, _pad0: u32, _pad1: u32, _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: BoxDecodeParams;
@group(0) @binding(1) var<storage, read> deltas: array<f32>;
@group(0) @binding(2) var<storage, read> boxes: array<f32>;
@group(0) @binding(3) var<storage, read_write> decoded: array<f32>;

// Element index of delta coordinate k of decoded box id.
fn delta_index(id: u32, k: u32) -> u32 {
    if (p.head_anchors == 0u) {
        return id * 4u + k;
    }
    let a = id % p.head_anchors;
    let pix = id / p.head_anchors;
    return (a * 4u + k) * p.head_h * p.head_w + pix;
}

@compute @workgroup_size(64)
fn box_decode(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    if (id >= p.n * p.classes) {
        return;
    }
    let i = id / p.classes;
    let x1 = boxes[i * 4u];
    let y1 = boxes[i * 4u + 1u];
    let width = boxes[i * 4u + 2u] - x1;
    let height = boxes[i * 4u + 3u] - y1;
    let cx = x1 + 0.5 * width;
    let cy = y1 + 0.5 * height;
    let dx = deltas[delta_index(id, 0u)] / p.wx;
    let dy = deltas[delta_index(id, 1u)] / p.wy;
    let dw = min(deltas[delta_index(id, 2u)] / p.ww, p.clamp);
    let dh = min(deltas[delta_index(id, 3u)] / p.wh, p.clamp);
    let pcx = dx * width + cx;
    let pcy = dy * height + cy;
    let hw = 0.5 * exp(dw) * width;
    let hh = 0.5 * exp(dh) * height;
    var q = vec4<f32>(pcx - hw, pcy - hh, pcx + hw, pcy + hh);
    if (p.clip != 0u) {
        q = clamp(q, vec4<f32>(0.0), vec4<f32>(p.clip_w, p.clip_h, p.clip_w, p.clip_h));
    }
    decoded[id * 4u] = q.x;
    decoded[id * 4u + 1u] = q.y;
    decoded[id * 4u + 2u] = q.z;
    decoded[id * 4u + 3u] = q.w;
}
