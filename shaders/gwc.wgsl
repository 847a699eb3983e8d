// Group-wise correlation volume (ops::gwc): V[n,g,d,y,x] = sum_c ref[c,y,x]*tgt[c,y,x-d] / Cg
// over the Cg channels of group g, for x >= d; exactly 0 for x < d. Output [N,G,D,H,W].
// One invocation per (n, g, y, block of XB x's); it runs through the disparities DB at a time
// with XB x DB accumulators, so per channel XB reference and XB+DB-1 target loads feed
// XB*DB products. Loads are branch-free (clamped index; target columns left of the image are
// zeroed by a select). Sums run over the channels in order, like PyTorch's mean.
//!include common.wgsl

struct Params {
    c: u32, h: u32, w: u32,
    groups: u32, cg: u32, dmax: u32,
    nxb: u32,      // ceil(w / XB)
    per_img: u32,  // groups * h * nxb: invocations per image
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> Ref: array<f32>;
@group(0) @binding(2) var<storage, read> Tgt: array<f32>;
@group(0) @binding(3) var<storage, read_write> V: array<f32>;

const WG: u32 = 64u;
const XB: u32 = 4u;
const DB: u32 = 4u;
const TW: u32 = XB + DB - 1u;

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
    let xb = i % P.nxb;
    let t = i / P.nxb;
    let y = t % P.h;
    let g = t / P.h;
    let x0 = xb * XB;
    // Index of (n, first channel of group g, y, 0) and of (n, g, 0, y, 0).
    let f0 = (n * P.c + g * P.cg) * hw + y * P.w;
    let v0 = (n * P.groups + g) * P.dmax * hw + y * P.w;
    let inv = f32(P.cg);
    for (var d0 = 0u; d0 < P.dmax; d0 += DB) {
        var acc: array<f32, XB * DB>;
        for (var k = 0u; k < XB * DB; k++) {
            acc[k] = 0.0;
        }
        // Target columns x' = x0 - d0 - (DB-1) + m, m < TW, cover x - d for every
        // (x0 + a, d0 + j): m = a + DB - 1 - j.
        let t0 = i32(x0) - i32(d0) - i32(DB - 1u);
        for (var ci = 0u; ci < P.cg; ci++) {
            let fi = f0 + ci * hw;
            var r: array<f32, XB>;
            var tw: array<f32, TW>;
            for (var a = 0u; a < XB; a++) {
                r[a] = Ref[fi + min(x0 + a, P.w - 1u)];
            }
            for (var m = 0u; m < TW; m++) {
                let xt = t0 + i32(m);
                tw[m] = select(0.0, Tgt[fi + u32(clamp(xt, 0, i32(P.w) - 1))], xt >= 0);
            }
            for (var a = 0u; a < XB; a++) {
                for (var j = 0u; j < DB; j++) {
                    acc[a * DB + j] = acc[a * DB + j] + r[a] * tw[a + DB - 1u - j];
                }
            }
        }
        for (var j = 0u; j < DB; j++) {
            let d = d0 + j;
            if (d >= P.dmax) {
                break;
            }
            for (var a = 0u; a < XB; a++) {
                let x = x0 + a;
                if (x < P.w) {
                    V[v0 + d * hw + x] = select(0.0, acc[a * DB + j] / inv, x >= d);
                }
            }
        }
    }
}
