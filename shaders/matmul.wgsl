// Dense matmul C[M, N] = A[M, K] * B[K, N], with A stored transposed
// (at[K][M]) so that both operands load as vec4. M and N are multiples of 4.
// Each invocation computes an 8 x 8 block in registers. The engine uses it
// to measure the attainable arithmetic rate of an adapter.

struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: MatmulParams;
@group(0) @binding(1) var<storage, read> at: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> c: array<f32>;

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
    var acc: array<vec4<f32>, 16>;
    for (var i = 0u; i < 16u; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    for (var k = 0u; k < p.k; k++) {
        let a0 = at[k * m4 + ma];
        let a1 = at[k * m4 + mb];
        let b0 = b[k * n4 + na];
        let b1 = b[k * n4 + nb];
        for (var i = 0u; i < 4u; i++) {
            acc[2u * i] = fma(vec4<f32>(a0[i]), b0, acc[2u * i]);
            acc[2u * i + 1u] = fma(vec4<f32>(a0[i]), b1, acc[2u * i + 1u]);
            acc[2u * i + 8u] = fma(vec4<f32>(a1[i]), b0, acc[2u * i + 8u]);
            acc[2u * i + 9u] = fma(vec4<f32>(a1[i]), b1, acc[2u * i + 9u]);
        }
    }
    for (var i = 0u; i < 8u; i++) {
        let row = m0 + i;
        if (row >= p.m) {
            break;
        }
        for (var j = 0u; j < 8u; j++) {
            let col = n0 + j;
            if (col < p.n) {
                c[row * p.n + col] = acc[2u * i + j / 4u][j % 4u];
            }
        }
    }
}
