// ConvTranspose3d, k=3, s=2, p=1, output_padding=1 (output = 2n exactly), in gather form
// (spec §3.1): output index t, tap a reads input (t + 1 - a)/2 when that is an integer in
// [0, n). Per axis an even output t = 2m takes one tap (a = 1, input m), an odd output
// t = 2m + 1 two taps (a = 0, input m + 1 if m + 1 < n; a = 2, input m). So the op splits into
// 8 parity sub-convolutions (pz, py, px), each over the n_in input positions m with 1..8 taps;
// no work is spent on taps that don't hit an integer input index, and no atomics are needed.
//
// The portable kernel (convt3d_sg.wgsl is used where the adapter has subgroups): each
// sub-convolution is an implicit GEMM with the tiling of conv3d.wgsl, C[co, m] = sum over
// (tap, ci) of W[ci, co, a, b, c] * X[ci, m + off(tap)], K tap-outer, channel-inner.
// Weights are laid out [Cin, Cout, 3, 3, 3] (PyTorch's ConvTranspose order).
// workgroup_id.z = image * 8 + parity. Epilogue: + bias, + residual, activation.
//!include common.wgsl

struct Params {
    cin: u32, d: u32, h: u32, w: u32,
    cout: u32,
    n_pix: u32, tiles_n: u32, tiles: u32,
    act: u32, alpha: f32, has_bias: u32, has_res: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> Wt: array<f32>;
@group(0) @binding(3) var<storage, read> Bias: array<f32>;
@group(0) @binding(4) var<storage, read> Res: array<f32>;
@group(0) @binding(5) var<storage, read_write> Y: array<f32>;

const TM: u32 = 4u;
const TN: u32 = 64u;
// Rows and columns per invocation: RM = 4 * RQ, RN = 4 * CQ.
const RQ: u32 = 2u;
const CQ: u32 = 1u;
const RM: u32 = 4u * RQ;
const RN: u32 = 4u * CQ;
const BK: u32 = 8u;
// B-tile columns each invocation loads: BN / NT when BN > NT, else 1 (set by the op).
const CPT: u32 = 1u;
const NT: u32 = TM * TN;
const BM: u32 = TM * RM;
const BN: u32 = TN * RN;
// Invocations per loaded B row (min(BN, NT)), row step between an invocation's loads, loads
// per column. The op checks NT % LW == 0 and BK % KSTEP == 0.
const LW: u32 = BN / CPT;
const KSTEP: u32 = NT / LW;
const RPC: u32 = BK / KSTEP;

// Tiles as vec4 rows: invocation (ty, tx) owns the RM rows ty*RM.. and RN columns tx*RN.., so
// its operands are RQ + CQ vec4 loads per k (lavapipe gathers workgroup loads lane by lane,
// so 4 floats per load quarter the gathers); accumulators are unrolled vec4 registers.
var<workgroup> As: array<vec4<f32>, BK * BM / 4>;
var<workgroup> Bs: array<vec4<f32>, BK * BN / 4>;

// Tap j (0 or 1) of an axis with output parity `par`: (kernel index, input offset).
fn axis_tap(par: u32, j: u32) -> vec2<u32> {
    if (par == 0u) {
        return vec2<u32>(1u, 0u);
    }
    if (j == 0u) {
        return vec2<u32>(0u, 1u);
    }
    return vec2<u32>(2u, 0u);
}

// Epilogue for output channel m, input positions p .. p+3 of parity (pz, py, px): + bias,
// + residual, activation at output voxel (2mz + pz, 2my + py, 2mx + px); channels past Cout
// and positions past the end are skipped.
fn store4(y_base: u32, par: vec3<u32>, m: u32, p: u32, v: vec4<f32>) {
    if (m >= P.cout) {
        return;
    }
    var bias = 0.0;
    if (P.has_bias != 0u) {
        bias = Bias[m];
    }
    let o_vox = 8u * P.d * P.h * P.w;
    for (var e = 0u; e < 4u; e++) {
        let pp = p + e;
        if (pp < P.n_pix) {
            let mx = pp % P.w;
            let my = (pp / P.w) % P.h;
            let mz = pp / P.w / P.h;
            let vox = ((2u * mz + par.x) * 2u * P.h + 2u * my + par.y) * 2u * P.w + 2u * mx + par.z;
            let o = y_base + m * o_vox + vox;
            var r = v[e] + bias;
            if (P.has_res != 0u) {
                r += Res[o];
            }
            Y[o] = activate(r, P.act, P.alpha);
        }
    }
}

@compute @workgroup_size(NT)
fn main(@builtin(local_invocation_index) lid: u32,
        @builtin(workgroup_id) wid: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>) {
    let tile = linear_wg(wid, nwg);
    if (tile >= P.tiles) {
        return;
    }
    let img = wid.z / 8u;
    let par = wid.z % 8u;
    let pz = par / 4u;
    let py = (par / 2u) % 2u;
    let px = par % 2u;
    // Taps per axis: 1 for even outputs, 2 for odd ones.
    let ny = 1u + py;
    let nx = 1u + px;
    let taps = (1u + pz) * ny * nx;

    let m0 = (tile / P.tiles_n) * BM;
    let p0 = (tile % P.tiles_n) * BN;
    let tx = lid % TN;
    let ty = lid / TN;
    let hw = P.h * P.w;
    let dhw = P.d * hw;
    let x_base = img * P.cin * dhw;
    let kk0 = lid / LW;

    // The input positions m of this invocation's B-tile columns.
//!for c in 0..CPT
    let pp{c} = p0 + lid % LW + {c}u * LW;
    let cok{c} = pp{c} < P.n_pix;
    let cx{c} = pp{c} % P.w;
    let cy{c} = (pp{c} / P.w) % P.h;
    let cz{c} = pp{c} / P.w / P.h;
//!end

    // acc_{i}_{c}_{j}: row ty*RM + 4i + c, columns tx*RN + 4j .. 4j+3.
//!for i in 0..RQ
//!for c in 0..4
//!for j in 0..CQ
    var acc_{i}_{c}_{j} = vec4<f32>(0.0);
//!end
//!end
//!end

    for (var tap = 0u; tap < taps; tap++) {
        let tz = axis_tap(pz, tap / (ny * nx));
        let tyy = axis_tap(py, (tap / nx) % ny);
        let txx = axis_tap(px, tap % nx);
        let widx = (tz.x * 3u + tyy.x) * 3u + txx.x;
//!for c in 0..CPT
        let iz{c} = cz{c} + tz.y;
        let iy{c} = cy{c} + tyy.y;
        let ix{c} = cx{c} + txx.y;
        let ok{c} = cok{c} && iz{c} < P.d && iy{c} < P.h && ix{c} < P.w;
        let off{c} = select(0u, x_base + iz{c} * hw + iy{c} * P.w + ix{c}, ok{c});
//!end
        for (var ci0 = 0u; ci0 < P.cin; ci0 += BK) {
            // Weights: As[kk][mm] = W[ci0 + kk, m0 + mm, tap].
            for (var i = lid; i < BK * BM; i += NT) {
                let kk = i % BK;
                let mm = i / BK;
                let m = m0 + mm;
                let ci = ci0 + kk;
                var v = 0.0;
                if (m < P.cout && ci < P.cin) {
                    v = Wt[(ci * P.cout + m) * 27u + widx];
                }
                As[(kk * BM + mm) / 4u][mm % 4u] = v;
            }
            // Input: Bs[kk][nn] = X[ci0 + kk, position of column nn shifted by the tap].
//!for c in 0..CPT
            for (var j = 0u; j < RPC; j++) {
                let kk = kk0 + j * KSTEP;
                let ci = ci0 + kk;
                var v = 0.0;
                if (ok{c} && ci < P.cin) {
                    v = X[off{c} + ci * dhw];
                }
                let nn = lid % LW + {c}u * LW;
                Bs[(kk * BN + nn) / 4u][nn % 4u] = v;
            }
//!end
            workgroupBarrier();
            for (var kk = 0u; kk < BK; kk++) {
//!for i in 0..RQ
                let a{i} = As[kk * (BM / 4u) + ty * RQ + {i}u];
//!end
//!for j in 0..CQ
                let b{j} = Bs[kk * (BN / 4u) + tx * CQ + {j}u];
//!end
//!for i in 0..RQ
//!for c in 0..4
//!for j in 0..CQ
                acc_{i}_{c}_{j} = fma(vec4<f32>(a{i}[{c}]), b{j}, acc_{i}_{c}_{j});
//!end
//!end
//!end
            }
            workgroupBarrier();
        }
    }

    let y_base = img * P.cout * 8u * dhw;
    let pv = vec3<u32>(pz, py, px);
//!for i in 0..RQ
//!for c in 0..4
//!for j in 0..CQ
    store4(y_base, pv, m0 + ty * RM + {i}u * 4u + {c}u, p0 + tx * RN + {j}u * 4u, acc_{i}_{c}_{j});
//!end
//!end
//!end
}
