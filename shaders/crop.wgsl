// Flow crops for the DTP input (SPEC.md "Flow input"): each pedestrian's box
// is cut from the frame's flow, resized bilinearly (half-pixel centres, no
// antialiasing) to SIZE x SIZE, clipped to [-clip, clip] and scaled to 0..1,
// and written into that pedestrian's slot of a ring of the last flows kept
// on the device. `assemble_stacks` then gathers the ring, oldest flow first,
// into the ResNet-18 input batch.

struct CropParams {
    flow_h: u32,
    flow_w: u32,
    jobs: u32,
    size: u32,
    slots: u32,
    clip: f32,
    m: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: CropParams;
// Per job, 8 words: xa, ya, xb, yb (integer region, clamped, non-empty),
// ring row, ring slot, unused, unused.
@group(0) @binding(1) var<storage, read> jobs: array<u32>;
// crop_flow: src = the frame's flow [2, H, W], dst = the ring
// [rows, slots, 2, size, size]. assemble_stacks: src = the ring, dst = the
// batch [n, 2m, size, size].
@group(0) @binding(2) var<storage, read> src: array<f32>;
@group(0) @binding(3) var<storage, read_write> dst: array<f32>;

// PyTorch's source coordinate for align_corners=False, clamped at 0.
fn source(dst: u32, in_len: u32, out_len: u32) -> f32 {
    let scale = f32(in_len) / f32(out_len);
    return max((f32(dst) + 0.5) * scale - 0.5, 0.0);
}

@compute @workgroup_size(64)
fn crop_flow(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    let plane = p.size * p.size;
    if (i >= p.jobs * 2u * plane) {
        return;
    }
    let job = i / (2u * plane);
    let c = (i / plane) % 2u;
    let oy = (i % plane) / p.size;
    let ox = i % p.size;
    let xa = jobs[job * 8u];
    let ya = jobs[job * 8u + 1u];
    let in_w = jobs[job * 8u + 2u] - xa;
    let in_h = jobs[job * 8u + 3u] - ya;
    let row = jobs[job * 8u + 4u];
    let slot = jobs[job * 8u + 5u];

    let sy = source(oy, in_h, p.size);
    let sx = source(ox, in_w, p.size);
    let y0 = min(u32(floor(sy)), in_h - 1u);
    let x0 = min(u32(floor(sx)), in_w - 1u);
    let y1 = min(y0 + 1u, in_h - 1u);
    let x1 = min(x0 + 1u, in_w - 1u);
    let ly = sy - f32(y0);
    let lx = sx - f32(x0);
    let base = c * p.flow_h * p.flow_w;
    let r0 = base + (ya + y0) * p.flow_w + xa;
    let r1 = base + (ya + y1) * p.flow_w + xa;
    let top = src[r0 + x0] * (1.0 - lx) + src[r0 + x1] * lx;
    let bottom = src[r1 + x0] * (1.0 - lx) + src[r1 + x1] * lx;
    let d = top * (1.0 - ly) + bottom * ly;
    let v = (clamp(d, -p.clip, p.clip) + p.clip) / (2.0 * p.clip);
    dst[((row * p.slots + slot) * 2u + c) * plane + oy * p.size + ox] = v;
}

// Per output stack, 2 words of `jobs`: ring row, slot of the newest flow.
// Output [n, 2m, size, size]: channels u, v of the m flows, oldest first.
@compute @workgroup_size(64)
fn assemble_stacks(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    let plane = p.size * p.size;
    if (i >= p.jobs * 2u * p.m * plane) {
        return;
    }
    let n = i / (2u * p.m * plane);
    let ch = (i / plane) % (2u * p.m);
    let j = ch / 2u;
    let c = ch % 2u;
    let row = jobs[n * 2u];
    let newest = jobs[n * 2u + 1u];
    // Flow j of the stack (0 = oldest) sits m-1-j slots before the newest.
    let slot = (newest + p.slots * 2u - (p.m - 1u - j)) % p.slots;
    dst[i] = src[((row * p.slots + slot) * 2u + c) * plane + i % plane];
}
