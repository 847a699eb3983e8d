// ConvTranspose3d, k=3, s=2, p=1, output_padding=1 (output = 2n exactly), in gather form
// (spec §3.1): output index t, tap a reads input (t + 1 - a)/2 when that is an integer in
// [0, n). Per axis an even output t = 2m takes one tap (a = 1, input m), an odd output
// t = 2m + 1 two taps (a = 0, input m + 1 if m + 1 < n; a = 2, input m). So the op splits into
// 8 parity sub-convolutions (pz, py, px), each over the n_in input positions m with 1..8 taps;
// no work is spent on taps that don't hit an integer input index, and no atomics are needed.
//
// Each sub-convolution is an implicit GEMM with the tiling of conv3d.wgsl: C[co, m] =
// sum over (tap, ci) of W[ci, co, a, b, c] * X[ci, m + off(tap)], K tap-outer, channel-inner.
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
const RM: u32 = 8u;
const RN: u32 = 4u;
const BK: u32 = 8u;
const CPT: u32 = 1u;
const NT: u32 = TM * TN;
const BM: u32 = TM * RM;
const BN: u32 = TN * RN;
const LW: u32 = BN / CPT;
const KSTEP: u32 = NT / LW;
const RPC: u32 = BK / KSTEP;

var<workgroup> As: array<f32, BK * BM>;
var<workgroup> Bs: array<f32, BK * BN>;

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
    let nz = 1u + pz;
    let ny = 1u + py;
    let nx = 1u + px;
    let taps = nz * ny * nx;

    let m0 = (tile / P.tiles_n) * BM;
    let p0 = (tile % P.tiles_n) * BN;
    let tx = lid % TN;
    let ty = lid / TN;
    let hw = P.h * P.w;
    let dhw = P.d * hw;
    let x_base = img * P.cin * dhw;
    let kk0 = lid / LW;

    var cz: array<u32, CPT>;
    var cy: array<u32, CPT>;
    var cx: array<u32, CPT>;
    var cok: array<bool, CPT>;
    for (var c = 0u; c < CPT; c++) {
        let pp = p0 + lid % LW + c * LW;
        cok[c] = pp < P.n_pix;
        cx[c] = pp % P.w;
        let t = pp / P.w;
        cy[c] = t % P.h;
        cz[c] = t / P.h;
    }

    var acc: array<f32, RM * RN>;
    for (var i = 0u; i < RM * RN; i++) {
        acc[i] = 0.0;
    }

    var off: array<u32, CPT>;
    var ok: array<bool, CPT>;
    for (var tap = 0u; tap < taps; tap++) {
        let tz = axis_tap(pz, tap / (ny * nx));
        let tyy = axis_tap(py, (tap / nx) % ny);
        let txx = axis_tap(px, tap % nx);
        let widx = (tz.x * 3u + tyy.x) * 3u + txx.x;
        for (var c = 0u; c < CPT; c++) {
            let iz = cz[c] + tz.y;
            let iy = cy[c] + tyy.y;
            let ix = cx[c] + txx.y;
            ok[c] = cok[c] && iz < P.d && iy < P.h && ix < P.w;
            off[c] = 0u;
            if (ok[c]) {
                off[c] = x_base + iz * hw + iy * P.w + ix;
            }
        }
        for (var ci0 = 0u; ci0 < P.cin; ci0 += BK) {
            // Weights: As[kk][mm] = W[ci0 + kk, m0 + mm, tap].
            for (var i = lid; i < BK * BM; i += NT) {
                let mm = i % BM;
                let kk = i / BM;
                let m = m0 + mm;
                let ci = ci0 + kk;
                var v = 0.0;
                if (m < P.cout && ci < P.cin) {
                    v = Wt[(ci * P.cout + m) * 27u + widx];
                }
                As[kk * BM + mm] = v;
            }
            for (var c = 0u; c < CPT; c++) {
                let nn = lid % LW + c * LW;
                for (var j = 0u; j < RPC; j++) {
                    let kk = kk0 + j * KSTEP;
                    let ci = ci0 + kk;
                    var v = 0.0;
                    if (ok[c] && ci < P.cin) {
                        v = X[off[c] + ci * dhw];
                    }
                    Bs[kk * BN + nn] = v;
                }
            }
            workgroupBarrier();
            for (var kk = 0u; kk < BK; kk++) {
                var av: array<f32, RM>;
                var bv: array<f32, RN>;
                for (var i = 0u; i < RM; i++) {
                    av[i] = As[kk * BM + ty + i * TM];
                }
                for (var j = 0u; j < RN; j++) {
                    bv[j] = Bs[kk * BN + tx + j * TN];
                }
                for (var i = 0u; i < RM; i++) {
                    for (var j = 0u; j < RN; j++) {
                        acc[i * RN + j] = fma(av[i], bv[j], acc[i * RN + j]);
                    }
                }
            }
            workgroupBarrier();
        }
    }

    // Output voxel of input position m for this parity: (2mz + pz, 2my + py, 2mx + px).
    let oh = 2u * P.h;
    let ow = 2u * P.w;
    let o_vox = 8u * dhw;
    let y_base = img * P.cout * o_vox;
    for (var j = 0u; j < RN; j++) {
        let pp = p0 + tx + j * TN;
        if (pp >= P.n_pix) {
            continue;
        }
        let mx = pp % P.w;
        let t = pp / P.w;
        let my = t % P.h;
        let mz = t / P.h;
        let vox = ((2u * mz + pz) * oh + 2u * my + py) * ow + 2u * mx + px;
        for (var i = 0u; i < RM; i++) {
            let m = m0 + ty + i * TM;
            if (m >= P.cout) {
                continue;
            }
            var v = acc[i * RN + j];
            if (P.has_bias != 0u) {
                v += Bias[m];
            }
            let o = y_base + m * o_vox + vox;
            if (P.has_res != 0u) {
                v += Res[o];
            }
            Y[o] = activate(v, P.act, P.alpha);
        }
    }
}
