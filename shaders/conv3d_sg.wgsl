// Conv3d as a direct convolution with subgroup broadcasts (used where the adapter has
// subgroups of at least 8 lanes; conv3d.wgsl is the portable kernel). Every invocation
// computes BM output channels of one output voxel: y[co, p] = sum over k = (tap, ci) of
// Wp[k, co] * X[ci, p shifted by the tap] (zero padding). No workgroup memory, no barriers.
//
// Per k, lane l of a subgroup loads one vec4 of packed weights (channels m0 + 4l .. 4l+3) and
// its input value; the BM weights then reach every lane through subgroupBroadcast, so an
// invocation issues 2 loads for BM multiply-adds. That is what lavapipe needs: it runs a
// subgroup as one 8-wide SIMD thread and executes loads lane by lane, so the load count, not
// the FMA count, sets the speed (it also keeps local arrays indexed in loops in memory, hence
// one voxel per invocation and accumulators as unrolled vec4 registers; BM = 32 is the sweet
// spot). On GPUs the loads are coalesced and the broadcasts are shuffles.
//
// conv3d_pack.wgsl `pack_conv` (run first, into a scratch buffer) lays the weight
// [Cout, Cin, taps] out as Wp[k = tap * Cin + ci][co], Cout padded with zeros to a multiple of
// BM. Epilogue: + bias[co], + residual, then the activation.
//!include common.wgsl

struct Params {
    cin: u32, d: u32, h: u32, w: u32,
    cout: u32, od: u32, oh: u32, ow: u32,
    kd: u32, kh: u32, kw: u32,
    s: u32, p: u32,
    n_pix: u32, taps: u32, tiles_n: u32, tiles: u32,
    act: u32, alpha: f32, has_bias: u32, has_res: u32,
    coutp: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> Wp: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> Bias: array<f32>;
@group(0) @binding(4) var<storage, read> Res: array<f32>;
@group(0) @binding(5) var<storage, read_write> Y: array<f32>;

// Output channels per invocation, BM = 4 * BQ (8, 16 or 32), and invocations per workgroup.
const BQ: u32 = 8u;
const BM: u32 = 4u * BQ;
const NT: u32 = 64u;

// Epilogue for output channel m at output index o (row stride n): + bias, + residual,
// activation; channels past Cout are skipped.
fn store(m: u32, o: u32, n: u32, v0: f32) {
    if (m >= P.cout) {
        return;
    }
    var v = v0;
    if (P.has_bias != 0u) {
        v += Bias[m];
    }
    let i = o + m * n;
    if (P.has_res != 0u) {
        v += Res[i];
    }
    Y[i] = activate(v, P.act, P.alpha);
}

@compute @workgroup_size(NT)
fn main(@builtin(local_invocation_index) lid: u32,
        @builtin(subgroup_invocation_id) sid: u32,
        @builtin(workgroup_id) wid: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>) {
    let tile = linear_wg(wid, nwg);
    if (tile >= P.tiles) {
        return;
    }
    let img = wid.z;
    let m0 = (tile / P.tiles_n) * BM;
    let pp = (tile % P.tiles_n) * NT + lid;
    let hw = P.h * P.w;
    let dhw = P.d * hw;
    let x_base = img * P.cin * dhw;
    // This lane's vec4 of each packed weight row, and the row length in vec4s.
    let wl = m0 / 4u + sid % BQ;
    let wrow = P.coutp / 4u;

    // The input corner of this invocation's output voxel's window.
    let live = pp < P.n_pix;
    let ox = pp % P.ow;
    let t = pp / P.ow;
    let oy = t % P.oh;
    let oz = t / P.oh;
    let cz = i32(oz * P.s) - i32(P.p);
    let cy = i32(oy * P.s) - i32(P.p);
    let cx = i32(ox * P.s) - i32(P.p);

    // Channels m0 + 4q .. 4q+3 in acc{q}: straight-line code with vector registers (lavapipe
    // keeps local arrays indexed in loops in memory).
//!for q in 0..BQ
    var acc{q} = vec4<f32>(0.0);
//!end

    let khw = P.kh * P.kw;
    for (var tap = 0u; tap < P.taps; tap++) {
        let a = tap / khw;
        let r = tap - a * khw;
        let b = r / P.kw;
        let iz = cz + i32(a);
        let iy = cy + i32(b);
        let ix = cx + i32(r - b * P.kw);
        let ok = live && iz >= 0 && iz < i32(P.d) && iy >= 0 && iy < i32(P.h) && ix >= 0 && ix < i32(P.w);
        // Taps outside the input read element 0 (in bounds) and use 0.
        var xo = select(0u, x_base + u32(iz) * hw + u32(iy) * P.w + u32(ix), ok);
        let step = select(0u, dhw, ok);
        var wk = tap * P.cin * wrow + wl;
        for (var ci = 0u; ci < P.cin; ci++) {
            let xv = select(0.0, X[xo], ok);
            xo += step;
            let wv = Wp[wk];
            wk += wrow;
            let xx = vec4<f32>(xv);
//!for q in 0..BQ
            acc{q} = fma(subgroupBroadcast(wv, {q}u), xx, acc{q});
//!end
        }
    }

    if (!live) {
        return;
    }
    let y_base = img * P.cout * P.n_pix + pp;
//!for q in 0..BQ
    store(m0 + {q}u * 4u, y_base, P.n_pix, acc{q}.x);
    store(m0 + {q}u * 4u + 1u, y_base, P.n_pix, acc{q}.y);
    store(m0 + {q}u * 4u + 2u, y_base, P.n_pix, acc{q}.z);
    store(m0 + {q}u * 4u + 3u, y_base, P.n_pix, acc{q}.w);
//!end
}
