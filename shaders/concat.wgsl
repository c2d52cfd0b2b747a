// Channel concatenation and slicing on the device: a channel range of one
// NCHW tensor copied into a channel range of another with the same N, H, W.
// Concatenation copies each part into its range of the whole; slicing (the
// concatenation's backward) copies a range out into a tensor of its own.

struct CopyChannelsParams {
    // Elements copied: n * count * hw.
    len: u32,
    // Channels copied, and the plane size h * w.
    count: u32,
    hw: u32,
    // Channels of the source and where the range starts in it.
    src_channels: u32,
    src_offset: u32,
    // Channels of the destination and where the range starts in it.
    dst_channels: u32,
    dst_offset: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: CopyChannelsParams;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(64)
fn copy_channels(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.len) {
        return;
    }
    let per_image = p.count * p.hw;
    let b = i / per_image;
    let r = i % per_image;
    dst[(b * p.dst_channels + p.dst_offset) * p.hw + r] = src[(b * p.src_channels + p.src_offset) * p.hw + r];
}
