// The CV-corrected head (SPEC.md "Trajectory maths"): from the last 10
// centroids and the ResNet-18's 30 corrections, the 15 forecast points
// Lhat[t+k] = L[t] + k * v + (C[k-1], C[15+k-1]), with v the mean of the
// last K centroid differences, i.e. (L[t] - L[t-K]) / K. With add_cv = 0
// the outputs are displacements instead: Lhat[t+k] = L[t] + (D[k-1], D[15+k-1]).

struct HeadParams {
    n: u32,
    cv_steps: u32,
    add_cv: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: HeadParams;
// [n, 10, 2]: centroids L[t-9..=t], x then y.
@group(0) @binding(1) var<storage, read> past: array<f32>;
// [n, 30]: corrections [x_1..x_15, y_1..y_15].
@group(0) @binding(2) var<storage, read> corrections: array<f32>;
// [n, 15, 2]: forecast points.
@group(0) @binding(3) var<storage, read_write> forecast: array<f32>;

@compute @workgroup_size(64)
fn cv_head(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.n * 15u) {
        return;
    }
    let s = i / 15u;
    let k = i % 15u;
    let last = vec2<f32>(past[s * 20u + 18u], past[s * 20u + 19u]);
    let j = 9u - p.cv_steps;
    let first = vec2<f32>(past[s * 20u + 2u * j], past[s * 20u + 2u * j + 1u]);
    let v = select(vec2<f32>(0.0), (last - first) / f32(p.cv_steps), p.add_cv != 0u);
    let c = vec2<f32>(corrections[s * 30u + k], corrections[s * 30u + 15u + k]);
    let l = last + f32(k + 1u) * v + c;
    forecast[i * 2u] = l.x;
    forecast[i * 2u + 1u] = l.y;
}
