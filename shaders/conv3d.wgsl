// Conv3d as an implicit GEMM: C[co, p] = sum_k W[co, k] * X_col[k, p] with p = (od, oy, ox)
// and k = (tap, ci), tap = (a, b, c) of the kd x kh x kw kernel. The im2col column is gathered
// on the fly (zero padding) and never materialised. Same tiling as conv2d.wgsl: a workgroup
// computes a BM x BN tile (BM output channels x BN output voxels), each invocation RM x RN
// accumulators (register blocking), K advancing by BK through workgroup memory.
//
// Difference from conv2d.wgsl: K runs tap-outer, channel-inner, so inside one BK step every
// loaded column shares one tap. Each invocation decodes its B-tile columns (od, oy, ox) once,
// and per tap only a bounds check and one offset: the inner gather is `X[base + ci * DHW]`,
// with no divisions. Channels are padded to whole BK chunks per tap (zeros).
// Epilogue: + bias[co], + residual, then the activation.
//!include common.wgsl

struct Params {
    cin: u32, d: u32, h: u32, w: u32,
    cout: u32, od: u32, oh: u32, ow: u32,
    kd: u32, kh: u32, kw: u32,
    s: u32, p: u32,
    n_pix: u32, taps: u32, tiles_n: u32, tiles: u32,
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

// Epilogue for output channel m, voxels p .. p+3: + bias, + residual, activation; channels
// past Cout and voxels past the end are skipped.
fn store4(y_base: u32, m: u32, p: u32, v: vec4<f32>) {
    if (m >= P.cout) {
        return;
    }
    var bias = 0.0;
    if (P.has_bias != 0u) {
        bias = Bias[m];
    }
    for (var e = 0u; e < 4u; e++) {
        if (p + e < P.n_pix) {
            let o = y_base + m * P.n_pix + p + e;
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
    let img = wid.z;
    let m0 = (tile / P.tiles_n) * BM;
    let p0 = (tile % P.tiles_n) * BN;
    let tx = lid % TN;
    let ty = lid / TN;
    let hw = P.h * P.w;
    let dhw = P.d * hw;
    let x_base = img * P.cin * dhw;
    let kk0 = lid / LW;

    // The output voxels of this invocation's B-tile columns, as the input corner of their window.
//!for c in 0..CPT
    let pp{c} = p0 + lid % LW + {c}u * LW;
    let cok{c} = pp{c} < P.n_pix;
    let cx{c} = i32((pp{c} % P.ow) * P.s) - i32(P.p);
    let cy{c} = i32(((pp{c} / P.ow) % P.oh) * P.s) - i32(P.p);
    let cz{c} = i32((pp{c} / P.ow / P.oh) * P.s) - i32(P.p);
//!end

    // acc_{i}_{c}_{j}: row ty*RM + 4i + c, columns tx*RN + 4j .. 4j+3.
//!for i in 0..RQ
//!for c in 0..4
//!for j in 0..CQ
    var acc_{i}_{c}_{j} = vec4<f32>(0.0);
//!end
//!end
//!end

    let khw = P.kh * P.kw;
    for (var tap = 0u; tap < P.taps; tap++) {
        let a = tap / khw;
        let r = tap - a * khw;
        let b = r / P.kw;
        let cc = r - b * P.kw;
//!for c in 0..CPT
        let iz{c} = cz{c} + i32(a);
        let iy{c} = cy{c} + i32(b);
        let ix{c} = cx{c} + i32(cc);
        let ok{c} = cok{c} && iz{c} >= 0 && iz{c} < i32(P.d) && iy{c} >= 0 && iy{c} < i32(P.h) && ix{c} >= 0 && ix{c} < i32(P.w);
        let off{c} = select(0u, x_base + u32(iz{c}) * hw + u32(iy{c}) * P.w + u32(ix{c}), ok{c});
//!end
        for (var ci0 = 0u; ci0 < P.cin; ci0 += BK) {
            // Weights: As[kk][mm] = W[m0 + mm, ci0 + kk, tap].
            for (var i = lid; i < BK * BM; i += NT) {
                let kk = i % BK;
                let mm = i / BK;
                let m = m0 + mm;
                let ci = ci0 + kk;
                var v = 0.0;
                if (m < P.cout && ci < P.cin) {
                    v = Wt[(m * P.cin + ci) * P.taps + tap];
                }
                As[(kk * BM + mm) / 4u][mm % 4u] = v;
            }
            // Input: Bs[kk][nn] = X[ci0 + kk, voxel of column nn shifted by the tap].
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

    let y_base = img * P.cout * P.n_pix;
//!for i in 0..RQ
//!for c in 0..4
//!for j in 0..CQ
    store4(y_base, m0 + ty * RM + {i}u * 4u + {c}u, p0 + tx * RN + {j}u * 4u, acc_{i}_{c}_{j});
//!end
//!end
//!end
}
