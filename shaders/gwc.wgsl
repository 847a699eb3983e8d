// Group-wise correlation volume (ops::gwc): V[n,g,d,y,x] = sum_c ref[c,y,x]*tgt[c,y,x-d] / Cg
// over the Cg channels of group g, for x >= d; exactly 0 for x < d. Output [N,G,D,H,W].
// One invocation per (n, g, y, x), invocations along x (coalesced loads and stores); the
// disparities are computed DB at a time so each reference value feeds DB products.
// Sums run over the channels in order, like PyTorch's mean.
//!include common.wgsl

struct Params {
    c: u32, h: u32, w: u32,
    groups: u32, cg: u32, dmax: u32,
    per_img: u32,  // groups * h * w: invocations per image
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> Ref: array<f32>;
@group(0) @binding(2) var<storage, read> Tgt: array<f32>;
@group(0) @binding(3) var<storage, read_write> V: array<f32>;

const WG: u32 = 64u;
const DB: u32 = 4u;

@compute @workgroup_size(WG)
fn gwc(@builtin(local_invocation_index) lid: u32,
       @builtin(workgroup_id) wid: vec3<u32>,
       @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_wg(wid, nwg) * WG + lid;
    if (i >= P.per_img) {
        return;
    }
    let n = wid.z;
    let hw = P.h * P.w;
    let g = i / hw;
    let yx = i - g * hw;
    let y = yx / P.w;
    let x = yx - y * P.w;
    // Feature index of (n, first channel of group g, y, x).
    let f0 = (n * P.c + g * P.cg) * hw + yx;
    let v0 = ((n * P.groups + g) * P.dmax) * hw + yx;
    for (var d0 = 0u; d0 < P.dmax; d0 += DB) {
        var acc: array<f32, DB>;
        for (var j = 0u; j < DB; j++) {
            acc[j] = 0.0;
        }
        // Disparities d0 .. d0+DB-1 that exist and have x >= d.
        let nd = min(DB, P.dmax - d0);
        let nv = select(0u, min(nd, x + 1u - d0), x >= d0);
        for (var k = 0u; k < P.cg; k++) {
            let fi = f0 + k * hw;
            let r = Ref[fi];
            for (var j = 0u; j < nv; j++) {
                acc[j] = acc[j] + r * Tgt[fi - d0 - j];
            }
        }
        for (var j = 0u; j < nd; j++) {
            var v = 0.0;
            if (j < nv) {
                v = acc[j] / f32(P.cg);
            }
            V[v0 + (d0 + j) * hw] = v;
        }
    }
}
