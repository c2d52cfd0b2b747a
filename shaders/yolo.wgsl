// Decoding of a YOLO head, as Darknet's [yolo] layer and get_yolo_box do it.
// The head is [N, A * (5 + C), H, W], anchor-major: per anchor tx, ty, tw,
// th, objectness, then C class scores. The result has the same layout:
// box centre x, y in network-input pixels ((cell + sigmoid(t)) * stride),
// width and height in pixels (exp(t) * anchor), then sigmoid(objectness)
// and sigmoid of each class score. One invocation per element.

struct YoloParams {
    n: u32, anchors: u32, classes: u32, h: u32,
    w: u32, stride_x: f32, stride_y: f32, _pad0: u32,
    // Anchor k is (anchor_wh[k / 2][2 * (k % 2)], anchor_wh[k / 2][2 * (k % 2) + 1]).
    anchor_wh: array<vec4<f32>, 4>,
}

@group(0) @binding(0) var<uniform> p: YoloParams;
@group(0) @binding(1) var<storage, read> head: array<f32>;
@group(0) @binding(2) var<storage, read_write> decoded: array<f32>;

fn sigmoid(t: f32) -> f32 {
    return 1.0 / (1.0 + exp(-t));
}

@compute @workgroup_size(64)
fn yolo_decode(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    let per_anchor = 5u + p.classes;
    if (i >= p.n * p.anchors * per_anchor * p.h * p.w) {
        return;
    }
    let x = i % p.w;
    let y = (i / p.w) % p.h;
    let ch = (i / (p.w * p.h)) % (p.anchors * per_anchor);
    let k = ch % per_anchor;
    let a = ch / per_anchor;
    let t = head[i];
    let pair = p.anchor_wh[a / 2u];
    let aw = select(pair.x, pair.z, a % 2u == 1u);
    let ah = select(pair.y, pair.w, a % 2u == 1u);
    var v: f32;
    switch k {
        case 0u: { v = (f32(x) + sigmoid(t)) * p.stride_x; }
        case 1u: { v = (f32(y) + sigmoid(t)) * p.stride_y; }
        case 2u: { v = exp(t) * aw; }
        case 3u: { v = exp(t) * ah; }
        default: { v = sigmoid(t); }
    }
    decoded[i] = v;
}
