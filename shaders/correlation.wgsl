// FlowNet correlation (kernel 1, stride 1 on the first map, zero padding
// equal to the maximum displacement):
//   out[(dyi * grid + dxi), y, x] = act( sum_c a[c, y, x] * b[c, y + dy, x + dx] / C )
// with dy = (dyi - r) * stride2, dx = (dxi - r) * stride2, r = max_disp / stride2,
// grid = 2r + 1, so channels are ordered dy outer, dx inner. The output may be a
// channel slice of a larger tensor (FlowNetC writes it after conv_redir).
//
// A workgroup holds 64 pixels of one image, one dy and a group of 7 dx, all
// uniform across the workgroup; each invocation loads a[c] once per channel
// and reuses it for 7 products, with 7 accumulators in registers.
// Workgroups: n x pixel groups x grid x ceil(grid / 7), folded into 2-D.

struct CorrelationParams {
    n: u32, c: u32, h: u32, w: u32,
    grid: u32, stride2: u32, radius: u32, out_c_offset: u32,
    out_c_total: u32, activation: u32, alpha: f32, _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: CorrelationParams;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> output: array<f32>;

const DX_GROUP: u32 = 7u;
const ACT_LEAKY: u32 = 2u;

fn tap(row: u32, row_ok: bool, x2: i32) -> f32 {
    if (row_ok && x2 >= 0 && x2 < i32(p.w)) {
        return b[row + u32(x2)];
    }
    return 0.0;
}

fn finish(img: u32, dyi: u32, dxi: u32, pix: u32, acc: f32) {
    if (dxi >= p.grid) {
        return;
    }
    var v = acc / f32(p.c);
    if (p.activation == ACT_LEAKY) {
        v = select(v * p.alpha, v, v >= 0.0);
    }
    let ch = p.out_c_offset + dyi * p.grid + dxi;
    output[(img * p.out_c_total + ch) * p.h * p.w + pix] = v;
}

@compute @workgroup_size(64)
fn correlation(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let hw = p.h * p.w;
    let pixel_groups = (hw + 63u) / 64u;
    let dx_groups = (p.grid + DX_GROUP - 1u) / DX_GROUP;
    let group = wid.x + wid.y * nwg.x;
    if (group >= p.n * pixel_groups * p.grid * dx_groups) {
        return;
    }
    let pix = (group % pixel_groups) * 64u + lid;
    let rest = group / pixel_groups;
    let dxg = rest % dx_groups;
    let dyi = (rest / dx_groups) % p.grid;
    let img = rest / (dx_groups * p.grid);
    let q = min(pix, hw - 1u);
    let y = i32(q / p.w);
    let x = i32(q % p.w);
    let s = i32(p.stride2);
    let r = i32(p.radius);
    let y2 = y + (i32(dyi) - r) * s;
    let row_ok = y2 >= 0 && y2 < i32(p.h);
    let dx0 = i32(dxg * DX_GROUP) - r;
    let x2 = x + dx0 * s;
    var acc0 = 0.0;
    var acc1 = 0.0;
    var acc2 = 0.0;
    var acc3 = 0.0;
    var acc4 = 0.0;
    var acc5 = 0.0;
    var acc6 = 0.0;
    let abase = img * p.c * hw + q;
    let bbase = img * p.c * hw + u32(max(y2, 0)) * p.w;
    for (var c = 0u; c < p.c; c++) {
        let av = a[abase + c * hw];
        let row = bbase + c * hw;
        acc0 = fma(av, tap(row, row_ok, x2), acc0);
        acc1 = fma(av, tap(row, row_ok, x2 + s), acc1);
        acc2 = fma(av, tap(row, row_ok, x2 + 2 * s), acc2);
        acc3 = fma(av, tap(row, row_ok, x2 + 3 * s), acc3);
        acc4 = fma(av, tap(row, row_ok, x2 + 4 * s), acc4);
        acc5 = fma(av, tap(row, row_ok, x2 + 5 * s), acc5);
        acc6 = fma(av, tap(row, row_ok, x2 + 6 * s), acc6);
    }
    if (pix >= hw) {
        return;
    }
    let d = dxg * DX_GROUP;
    finish(img, dyi, d, pix, acc0);
    finish(img, dyi, d + 1u, pix, acc1);
    finish(img, dyi, d + 2u, pix, acc2);
    finish(img, dyi, d + 3u, pix, acc3);
    finish(img, dyi, d + 4u, pix, acc4);
    finish(img, dyi, d + 5u, pix, acc5);
    finish(img, dyi, d + 6u, pix, acc6);
}
