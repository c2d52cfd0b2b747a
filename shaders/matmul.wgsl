// Dense matmul C[M, N] = A[M, K] * B[K, N], with A stored transposed
// (at[K][M]) so that it loads as vec4. M and N are multiples of 4.
// Each invocation computes an 8 x 8 block in 16 named vec4 accumulators:
// written out rather than as an array, because CPU adapters (lavapipe)
// spill dynamically indexed private arrays to memory. The engine uses this
// kernel to measure the attainable arithmetic rate of an adapter.

struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: MatmulParams;
@group(0) @binding(1) var<storage, read> at: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> bs: array<f32>;
@group(0) @binding(3) var<storage, read_write> c: array<f32>;

// Store columns n0.. of one row: 4 from `lo`, then 4 from `hi` if `wide`.
fn store_row(row: u32, n0: u32, lo: vec4<f32>, hi: vec4<f32>, wide: bool) {
    if (row >= p.m) {
        return;
    }
    for (var j = 0u; j < 4u; j++) {
        if (n0 + j < p.n) {
            c[row * p.n + n0 + j] = lo[j];
        }
        if (wide && n0 + 4u + j < p.n) {
            c[row * p.n + n0 + 4u + j] = hi[j];
        }
    }
}

@compute @workgroup_size(64)
fn matmul_register_tiled(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    let n_tiles = (p.n + 7u) / 8u;
    let m_tiles = (p.m + 7u) / 8u;
    if (id >= n_tiles * m_tiles) {
        return;
    }
    let n0 = (id % n_tiles) * 8u;
    let m0 = (id / n_tiles) * 8u;
    let m4 = p.m / 4u;
    let n4 = p.n / 4u;
    // Clamp vec4 columns so the last partial tile reads valid memory; the
    // extra results are never stored.
    let ma = m0 / 4u;
    let mb = min(m0 / 4u + 1u, m4 - 1u);
    let na = n0 / 4u;
    let nb = min(n0 / 4u + 1u, n4 - 1u);
    var c0a = vec4<f32>(0.0);
    var c0b = vec4<f32>(0.0);
    var c1a = vec4<f32>(0.0);
    var c1b = vec4<f32>(0.0);
    var c2a = vec4<f32>(0.0);
    var c2b = vec4<f32>(0.0);
    var c3a = vec4<f32>(0.0);
    var c3b = vec4<f32>(0.0);
    var c4a = vec4<f32>(0.0);
    var c4b = vec4<f32>(0.0);
    var c5a = vec4<f32>(0.0);
    var c5b = vec4<f32>(0.0);
    var c6a = vec4<f32>(0.0);
    var c6b = vec4<f32>(0.0);
    var c7a = vec4<f32>(0.0);
    var c7b = vec4<f32>(0.0);
    for (var k = 0u; k < p.k; k++) {
        let a0 = at[k * m4 + ma];
        let a1 = at[k * m4 + mb];
        let b0 = vec4<f32>(bs[k * p.n + na * 4u], bs[k * p.n + na * 4u + 1u], bs[k * p.n + na * 4u + 2u], bs[k * p.n + na * 4u + 3u]);
        let b1 = vec4<f32>(bs[k * p.n + nb * 4u], bs[k * p.n + nb * 4u + 1u], bs[k * p.n + nb * 4u + 2u], bs[k * p.n + nb * 4u + 3u]);
        c0a = fma(vec4<f32>(a0.x), b0, c0a);
        c0b = fma(vec4<f32>(a0.x), b1, c0b);
        c1a = fma(vec4<f32>(a0.y), b0, c1a);
        c1b = fma(vec4<f32>(a0.y), b1, c1b);
        c2a = fma(vec4<f32>(a0.z), b0, c2a);
        c2b = fma(vec4<f32>(a0.z), b1, c2b);
        c3a = fma(vec4<f32>(a0.w), b0, c3a);
        c3b = fma(vec4<f32>(a0.w), b1, c3b);
        c4a = fma(vec4<f32>(a1.x), b0, c4a);
        c4b = fma(vec4<f32>(a1.x), b1, c4b);
        c5a = fma(vec4<f32>(a1.y), b0, c5a);
        c5b = fma(vec4<f32>(a1.y), b1, c5b);
        c6a = fma(vec4<f32>(a1.z), b0, c6a);
        c6b = fma(vec4<f32>(a1.z), b1, c6b);
        c7a = fma(vec4<f32>(a1.w), b0, c7a);
        c7b = fma(vec4<f32>(a1.w), b1, c7b);
    }
    store_row(m0 + 0u, n0, c0a, c0b, true);
    store_row(m0 + 1u, n0, c1a, c1b, true);
    store_row(m0 + 2u, n0, c2a, c2b, true);
    store_row(m0 + 3u, n0, c3a, c3b, true);
    store_row(m0 + 4u, n0, c4a, c4b, true);
    store_row(m0 + 5u, n0, c5a, c5b, true);
    store_row(m0 + 6u, n0, c6a, c6b, true);
    store_row(m0 + 7u, n0, c7a, c7b, true);
}

// For CPU adapters (lavapipe): one column per invocation and 16 rows per
// workgroup. The rows depend only on the workgroup, so the loads of A are
// uniform (one broadcast load, not a per-lane gather) and every gathered
// element of B feeds 16 FMAs; four vec4 accumulators fit the vector
// registers of an x86 CPU, where each invocation is one SIMD lane.
// Workgroups: (n / 64) x (m / 16), folded into 2-D.
@compute @workgroup_size(64)
fn matmul_small_tile(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let m4 = p.m / 4u;
    let col_groups = (p.n + 63u) / 64u;
    let group = wid.x + wid.y * nwg.x;
    let col = (group % col_groups) * 64u + lid;
    let row4 = (group / col_groups) * 4u;
    let valid = col < p.n;
    let cc = min(col, p.n - 1u);
    let r1 = min(row4 + 1u, m4 - 1u);
    let r2 = min(row4 + 2u, m4 - 1u);
    let r3 = min(row4 + 3u, m4 - 1u);
    var c0 = vec4<f32>(0.0);
    var c1 = vec4<f32>(0.0);
    var c2 = vec4<f32>(0.0);
    var c3 = vec4<f32>(0.0);
    for (var k = 0u; k < p.k; k++) {
        let bv = vec4<f32>(bs[k * p.n + cc]);
        c0 = fma(at[k * m4 + row4], bv, c0);
        c1 = fma(at[k * m4 + r1], bv, c1);
        c2 = fma(at[k * m4 + r2], bv, c2);
        c3 = fma(at[k * m4 + r3], bv, c3);
    }
    if (!valid) {
        return;
    }
    let m0 = row4 * 4u;
    for (var i = 0u; i < 4u; i++) {
        if (m0 + i < p.m) {
            c[(m0 + i) * p.n + col] = c0[i];
        }
        if (m0 + 4u + i < p.m) {
            c[(m0 + 4u + i) * p.n + col] = c1[i];
        }
        if (m0 + 8u + i < p.m) {
            c[(m0 + 8u + i) * p.n + col] = c2[i];
        }
        if (m0 + 12u + i < p.m) {
            c[(m0 + 12u + i) * p.n + col] = c3[i];
        }
    }
}
