// FlowNet2's input normalisation. The frames arrive as [N, 3, 2, H, W]
// (RGB, frame index on axis 2), so for sample n and colour c both frames
// are one contiguous run of 2*H*W values: "plane" n * 3 + c.
//
// channel_mean: mean[plane] over its 2*H*W values. One workgroup per plane;
// each invocation sums a strided share in blocks of 256 values (a 1280x704
// pair is 1.8 M values per plane, too many for one running f32 sum to stay
// accurate), then a tree reduction in workgroup memory.
//
// normalize_frames: out[n, out_c_offset + f * 3 + c] = (x[n, c, f] - mean) / rgb_max,
// i.e. x0 in three channels then x1, inside a larger tensor.

struct NormalizeParams {
    n: u32, h: u32, w: u32, out_c_offset: u32,
    out_c_total: u32, rgb_max: f32, _pad0: u32, _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: NormalizeParams;
@group(0) @binding(1) var<storage, read> frames: array<f32>;
@group(0) @binding(2) var<storage, read_write> means: array<f32>;
@group(0) @binding(3) var<storage, read_write> output: array<f32>;

var<workgroup> partial: array<f32, 64>;

@compute @workgroup_size(64)
fn channel_mean(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let plane = wid.x + wid.y * nwg.x;
    // Uniform per workgroup, so the barriers stay in uniform control flow.
    let in_range = plane < p.n * 3u;
    let len = 2u * p.h * p.w;
    let base = min(plane, p.n * 3u - 1u) * len;
    var sum = 0.0;
    if (in_range) {
        for (var start = lid; start < len; start += 64u * 256u) {
            let end = min(start + 64u * 256u, len);
            var block = 0.0;
            for (var i = start; i < end; i += 64u) {
                block += frames[base + i];
            }
            sum += block;
        }
    }
    partial[lid] = sum;
    workgroupBarrier();
    for (var stride = 32u; stride > 0u; stride /= 2u) {
        if (lid < stride) {
            partial[lid] += partial[lid + stride];
        }
        workgroupBarrier();
    }
    if (in_range && lid == 0u) {
        means[plane] = partial[0] / f32(len);
    }
}

@compute @workgroup_size(64)
fn normalize_frames(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    let hw = p.h * p.w;
    if (i >= p.n * 6u * hw) {
        return;
    }
    // i walks the input [n][c][f][pix].
    let pix = i % hw;
    let f = (i / hw) % 2u;
    let c = (i / (2u * hw)) % 3u;
    let n = i / (6u * hw);
    let v = (frames[i] - means[n * 3u + c]) / p.rgb_max;
    output[(n * p.out_c_total + p.out_c_offset + f * 3u + c) * hw + pix] = v;
}
