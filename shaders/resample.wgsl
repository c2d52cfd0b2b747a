// Resizing NCHW tensors, one invocation per output element.
//
// resize_bilinear: PyTorch's F.interpolate(mode="bilinear",
// align_corners=False) without antialiasing: source coordinate
// scale * (dst + 0.5) - 0.5 clamped at 0, neighbours floor and floor + 1
// (the second clamped to the last row/column). scale is in/out, which is
// also what nn.Upsample(scale_factor=4) uses.
//
// upsample_nearest: PyTorch's mode="nearest": source floor(dst * scale),
// clamped to the last row/column.
//
// Channel 0 of the result is multiplied by u_scale and channel 1 by v_scale
// (1 for images), which turns FlowNet's flow/20 into pixels, or rescales a
// flow to a new image size. Input and output are channel ranges of larger
// tensors.

struct ResampleParams {
    n: u32, c: u32, h: u32, w: u32,
    ho: u32, wo: u32, in_c_offset: u32, in_c_total: u32,
    out_c_offset: u32, out_c_total: u32, scale_y: f32, scale_x: f32,
    u_scale: f32, v_scale: f32, _pad0: u32, _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: ResampleParams;
@group(0) @binding(1) var<storage, read> input: array<f32>;
@group(0) @binding(2) var<storage, read_write> output: array<f32>;

fn value_scale(c: u32) -> f32 {
    if (c == 0u) {
        return p.u_scale;
    }
    if (c == 1u) {
        return p.v_scale;
    }
    return 1.0;
}

fn store(n: u32, c: u32, oy: u32, ox: u32, v: f32) {
    output[((n * p.out_c_total + p.out_c_offset + c) * p.ho + oy) * p.wo + ox] = v * value_scale(c);
}

@compute @workgroup_size(64)
fn resize_bilinear(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.n * p.c * p.ho * p.wo) {
        return;
    }
    let ox = i % p.wo;
    let oy = (i / p.wo) % p.ho;
    let c = (i / (p.wo * p.ho)) % p.c;
    let n = i / (p.wo * p.ho * p.c);
    let sy = max(p.scale_y * (f32(oy) + 0.5) - 0.5, 0.0);
    let sx = max(p.scale_x * (f32(ox) + 0.5) - 0.5, 0.0);
    let y0 = min(u32(sy), p.h - 1u);
    let x0 = min(u32(sx), p.w - 1u);
    let y1 = min(y0 + 1u, p.h - 1u);
    let x1 = min(x0 + 1u, p.w - 1u);
    let ly = sy - f32(y0);
    let lx = sx - f32(x0);
    let base = (n * p.in_c_total + p.in_c_offset + c) * p.h * p.w;
    let top = (1.0 - lx) * input[base + y0 * p.w + x0] + lx * input[base + y0 * p.w + x1];
    let bottom = (1.0 - lx) * input[base + y1 * p.w + x0] + lx * input[base + y1 * p.w + x1];
    store(n, c, oy, ox, (1.0 - ly) * top + ly * bottom);
}

@compute @workgroup_size(64)
fn upsample_nearest(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.n * p.c * p.ho * p.wo) {
        return;
    }
    let ox = i % p.wo;
    let oy = (i / p.wo) % p.ho;
    let c = (i / (p.wo * p.ho)) % p.c;
    let n = i / (p.wo * p.ho * p.c);
    let y = min(u32(floor(f32(oy) * p.scale_y)), p.h - 1u);
    let x = min(u32(floor(f32(ox) * p.scale_x)), p.w - 1u);
    let base = (n * p.in_c_total + p.in_c_offset + c) * p.h * p.w;
    store(n, c, oy, ox, input[base + y * p.w + x]);
}
