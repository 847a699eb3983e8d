// Conv3d as a direct convolution with subgroup broadcasts (used where the adapter has
// subgroups of at least 8 lanes; conv3d.wgsl is the portable kernel). Every invocation
// computes BM output channels of one output voxel: y[co, p] = sum over k = (tap, ci) of
// Wp[k, co] * X[ci, p shifted by the tap] (zero padding). No workgroup memory, no barriers.
//
// Per k, lane l of a subgroup loads one vec4 of packed weights (channels m0 + 4l .. 4l+3) and
// its input value; the BM weights then reach every lane through subgroupBroadcast. So an
// invocation issues 2 loads for BM multiply-adds (BM = 32: more accumulators spill on
// lavapipe and run slower). This is what lavapipe needs (it
// runs a subgroup as one 8-wide SIMD thread and executes every load lane by lane, so the load
// count, not the FMA count, sets the speed; it also keeps per-invocation arrays with dynamic
// indices in memory, hence one voxel per invocation and fully unrolled channel rows), and on
// GPUs the loads are coalesced and the broadcasts are shuffles.
//
// conv3d_pack.wgsl `pack_conv` (run first, into a scratch buffer) lays the weight [Cout, Cin, taps] out as
// Wp[k = tap * Cin + ci][co], Cout padded with zeros to a multiple of BM.
// Epilogue: + bias[co], + residual, then the activation.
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

// Output channels per invocation (8, 16 or 32) and invocations per workgroup.
const BM: u32 = 32u;
const NT: u32 = 64u;
// Lanes holding one vec4 of weights each (rows 4l .. 4l+3).
const WL: u32 = BM / 4u;

// acc[4q + c] += b[c] * xv.
fn rows4(q: u32, b: vec4<f32>, xv: f32, acc: ptr<function, array<f32, BM>>) {
    (*acc)[4u * q] = fma(b.x, xv, (*acc)[4u * q]);
    (*acc)[4u * q + 1u] = fma(b.y, xv, (*acc)[4u * q + 1u]);
    (*acc)[4u * q + 2u] = fma(b.z, xv, (*acc)[4u * q + 2u]);
    (*acc)[4u * q + 3u] = fma(b.w, xv, (*acc)[4u * q + 3u]);
}

// acc += (the BM weights held by lanes 0 .. WL-1 as vec4s) * xv.
fn rows(wv: vec4<f32>, xv: f32, acc: ptr<function, array<f32, BM>>) {
    rows4(0u, subgroupBroadcast(wv, 0u), xv, acc);
    rows4(1u, subgroupBroadcast(wv, 1u), xv, acc);
    if (BM > 8u) {
        rows4(2u, subgroupBroadcast(wv, 2u), xv, acc);
        rows4(3u, subgroupBroadcast(wv, 3u), xv, acc);
    }
    if (BM > 16u) {
        rows4(4u, subgroupBroadcast(wv, 4u), xv, acc);
        rows4(5u, subgroupBroadcast(wv, 5u), xv, acc);
        rows4(6u, subgroupBroadcast(wv, 6u), xv, acc);
        rows4(7u, subgroupBroadcast(wv, 7u), xv, acc);
    }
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
    let wl = m0 / 4u + sid % WL;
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

    var acc: array<f32, BM>;
    for (var i = 0u; i < BM; i++) {
        acc[i] = 0.0;
    }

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
            rows(Wp[wk], xv, &acc);
            wk += wrow;
        }
    }

    if (!live) {
        return;
    }
    let y_base = img * P.cout * P.n_pix + pp;
    for (var i = 0u; i < BM; i++) {
        let m = m0 + i;
        if (m >= P.cout) {
            break;
        }
        var bias = 0.0;
        if (P.has_bias != 0u) {
            bias = Bias[m];
        }
        let o = y_base + m * P.n_pix;
        var v = acc[i] + bias;
        if (P.has_res != 0u) {
            v += Res[o];
        }
        Y[o] = activate(v, P.act, P.alpha);
    }
}
