// Conv2d as a direct convolution with subgroup broadcasts (adapters with subgroups of at
// least 8 lanes; conv2d.wgsl is the portable tiled kernel). Every invocation computes BM = 4*BQ
// output channels of RN output pixels: y[co, p] = sum over k = (tap, ci) of Wp[k, co] *
// X[ci, p shifted by the tap] (zero padding). No workgroup memory, no barriers.
//
// Per k, lane l of a subgroup loads one vec4 of packed weights (channels m0 + 4(l % BQ) ..)
// and its RN input values; the BM weights reach every lane through subgroupBroadcast, so an
// invocation issues 1 + RN loads for BM * RN multiply-adds. lavapipe runs a subgroup as one
// 8-wide SIMD thread and executes loads lane by lane, so the load count sets its speed; on GPUs
// the loads are coalesced and the broadcasts are register shuffles. (The same scheme as
// conv3d_sg.wgsl.)
//
// The weights are packed on the host when the program is compiled (Op::gpu_constant_layout):
// Wp[k = tap * Cin + ci][co], Cout padded with zeros to a multiple of BM.
// Epilogue: + bias[co], + residual, then the activation.
//!include common.wgsl

struct Params {
    cin: u32, h: u32, w: u32,
    cout: u32, ho: u32, wo: u32,
    ph: u32, pw: u32,
    n_pix: u32, coutp: u32, tiles_n: u32, tiles: u32,
    act: u32, alpha: f32, has_bias: u32, has_res: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> Wp: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> Bias: array<f32>;
@group(0) @binding(4) var<storage, read> Res: array<f32>;
@group(0) @binding(5) var<storage, read_write> Y: array<f32>;

const KH: u32 = 3u;
const KW: u32 = 3u;
const SH: u32 = 1u;
const SW: u32 = 1u;
const KHW: u32 = KH * KW;
// BQ vec4s of output channels per invocation (BM = 4 BQ), RN output pixels per invocation
// (BM * RN = 32 accumulators), NT invocations per workgroup.
const BQ: u32 = 8u;
const BM: u32 = 4u * BQ;
const RN: u32 = 1u;
const NT: u32 = 64u;

// Epilogue for output channel m at pixel row offset o (channel stride n).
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
    let p0 = (tile % P.tiles_n) * NT * RN + lid;
    let hw = P.h * P.w;
    let x_base = img * P.cin * hw;
    let wl = m0 / 4u + sid % BQ;
    let wrow = P.coutp / 4u;

//!for j in 0..RN
    let pp{j} = p0 + {j}u * NT;
    let live{j} = pp{j} < P.n_pix;
    let oy{j} = pp{j} / P.wo;
    let cy{j} = i32(oy{j} * SH) - i32(P.ph);
    let cx{j} = i32((pp{j} - oy{j} * P.wo) * SW) - i32(P.pw);
//!end

//!for q in 0..BQ
//!for j in 0..RN
    var acc{q}_{j} = vec4<f32>(0.0);
//!end
//!end

    for (var tap = 0u; tap < KHW; tap++) {
        let tu = i32(tap / KW);
        let tv = i32(tap % KW);
//!for j in 0..RN
        let iy{j} = cy{j} + tu;
        let ix{j} = cx{j} + tv;
        let ok{j} = live{j} && iy{j} >= 0 && iy{j} < i32(P.h) && ix{j} >= 0 && ix{j} < i32(P.w);
        // Taps outside the input read element 0 (in bounds) and use 0.
        var xo{j} = select(0u, x_base + u32(iy{j}) * P.w + u32(ix{j}), ok{j});
        let step{j} = select(0u, hw, ok{j});
//!end
        var wk = tap * P.cin * wrow + wl;
        for (var ci = 0u; ci < P.cin; ci++) {
//!for j in 0..RN
            let xx{j} = vec4<f32>(select(0.0, X[xo{j}], ok{j}));
            xo{j} += step{j};
//!end
            let wv = Wp[wk];
            wk += wrow;
//!for q in 0..BQ
            let bq{q} = subgroupBroadcast(wv, {q}u);
//!for j in 0..RN
            acc{q}_{j} = fma(bq{q}, xx{j}, acc{q}_{j});
//!end
//!end
        }
    }

//!for j in 0..RN
    if (live{j}) {
        let y_base = img * P.cout * P.n_pix + pp{j};
//!for q in 0..BQ
        store(m0 + {q}u * 4u, y_base, P.n_pix, acc{q}_{j}.x);
        store(m0 + {q}u * 4u + 1u, y_base, P.n_pix, acc{q}_{j}.y);
        store(m0 + {q}u * 4u + 2u, y_base, P.n_pix, acc{q}_{j}.z);
        store(m0 + {q}u * 4u + 3u, y_base, P.n_pix, acc{q}_{j}.w);
//!end
    }
//!end
}
