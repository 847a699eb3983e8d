// Conv2d as an implicit GEMM: C[co, p] = sum_k W[co, k] * X_col[k, p], with k = (ci, u, v) and
// p = (oy, ox); the im2col column is gathered on the fly (zero padding), never materialised.
// A workgroup computes a BM x BN tile (BM output channels x BN output pixels); each invocation
// holds RM x RN accumulators (register blocking: what counts on lavapipe is how many
// multiply-adds each loaded value feeds). K advances in steps of BK through workgroup memory.
// Epilogue: + bias[co], + residual, then the activation.
//!include common.wgsl

struct Params {
    cin: u32, h: u32, w: u32,
    cout: u32, ho: u32, wo: u32,
    ph: u32, pw: u32,
    n_pix: u32, k_total: u32, tiles_n: u32, tiles: u32,
    act: u32, alpha: f32, has_bias: u32, has_res: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> Wt: array<f32>;
@group(0) @binding(3) var<storage, read> Bias: array<f32>;
@group(0) @binding(4) var<storage, read> Res: array<f32>;
@group(0) @binding(5) var<storage, read_write> Y: array<f32>;

// Kernel geometry is compile-time (one pipeline per kernel shape, not per tensor shape), so
// the im2col index arithmetic divides by constants.
const KH: u32 = 3u;
const KW: u32 = 3u;
const SH: u32 = 1u;
const SW: u32 = 1u;
const KHW: u32 = KH * KW;
// Tile: TM x TN invocations, each RM x RN outputs; NT must be a multiple of BN so that each
// invocation always gathers the same output pixel (its coordinates are computed once).
const TM: u32 = 16u;
const TN: u32 = 16u;
const RM: u32 = 8u;
const RN: u32 = 8u;
const BK: u32 = 8u;
const NT: u32 = TM * TN;
const BM: u32 = TM * RM;
const BN: u32 = TN * RN;
const KSTEP: u32 = NT / BN;

var<workgroup> As: array<f32, BK * BM>;
var<workgroup> Bs: array<f32, BK * BN>;

// Epilogue for one output: + residual, activation, store (skipped past the last pixel).
fn store(row: u32, p: u32, v0: f32) {
    if (p >= P.n_pix) {
        return;
    }
    var v = v0;
    if (P.has_res != 0u) {
        v += Res[row + p];
    }
    Y[row + p] = activate(v, P.act, P.alpha);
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
    let x_base = img * P.cin * P.h * P.w;
    let nn = lid % BN;
    let kk0 = lid / BN;
    let p_own = p0 + nn;
    let p_ok = p_own < P.n_pix;
    let oy = p_own / P.wo;
    let iy0 = i32(oy * SH) - i32(P.ph);
    let ix0 = i32((p_own - oy * P.wo) * SW) - i32(P.pw);

//!for i in 0..RM
//!for j in 0..RN
    var acc_{i}_{j} = 0.0;
//!end
//!end

    for (var k0 = 0u; k0 < P.k_total; k0 += BK) {
        // Weights: As[kk][mm] = W[m0 + mm, k0 + kk] (consecutive invocations read along k).
        for (var i = lid; i < BK * BM; i += NT) {
            let kk = i % BK;
            let mm = i / BK;
            let m = m0 + mm;
            let k = k0 + kk;
            var v = 0.0;
            if (m < P.cout && k < P.k_total) {
                v = Wt[m * P.k_total + k];
            }
            As[kk * BM + mm] = v;
        }
        // Input patches: Bs[kk][nn] = X_col[k0 + kk, p0 + nn]; this invocation's column nn is
        // fixed, so consecutive invocations read consecutive pixels.
        for (var r = 0u; r < BK / KSTEP; r++) {
            let kk = kk0 + r * KSTEP;
            let k = k0 + kk;
            var v = 0.0;
            if (p_ok && k < P.k_total) {
                let ci = k / KHW;
                let rr = k - ci * KHW;
                let u = rr / KW;
                let iy = iy0 + i32(u);
                let ix = ix0 + i32(rr - u * KW);
                if (iy >= 0 && iy < i32(P.h) && ix >= 0 && ix < i32(P.w)) {
                    v = X[x_base + (ci * P.h + u32(iy)) * P.w + u32(ix)];
                }
            }
            Bs[kk * BN + nn] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
//!for i in 0..RM
            let a{i} = As[kk * BM + ty + {i}u * TM];
//!end
//!for j in 0..RN
            let b{j} = Bs[kk * BN + tx + {j}u * TN];
//!end
//!for i in 0..RM
//!for j in 0..RN
            acc_{i}_{j} = fma(a{i}, b{j}, acc_{i}_{j});
//!end
//!end
        }
        workgroupBarrier();
    }

    let y_base = img * P.cout * P.n_pix;
//!for i in 0..RM
    {
        let m = m0 + ty + {i}u * TM;
        if (m < P.cout) {
            var bias = 0.0;
            if (P.has_bias != 0u) {
                bias = Bias[m];
            }
//!for j in 0..RN
            store(y_base + m * P.n_pix, p0 + tx + {j}u * TN, acc_{i}_{j} + bias);
//!end
        }
    }
//!end
}
