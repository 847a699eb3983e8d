// Convolution, the family's portable kernel (conv_sg.wgsl is used where the adapter has
// subgroups; both give the same bits): an implicit GEMM C[co, p] = sum over k = (tap, ci) of
// Wp[k, co] * X_col[k, p] with the im2col column gathered on the fly and never materialised.
// A workgroup computes a BM x BN tile (BM output channels x BN positions), each invocation
// RM x RN accumulators (register blocking: what counts on lavapipe is how many
// multiply-adds each loaded value feeds). K runs tap-outer, channel-inner through workgroup
// memory in steps of BK channels of one tap, so each invocation decodes its B-tile columns
// once, and per tap only a bounds check and an offset: the inner gather is
// `X[base + ci * DHW]`, with no divisions. Channels are padded to whole BK chunks (zeros).
// Geometry, parameters, bindings and epilogue: conv_io.wgsl.
//!include conv_io.wgsl

// W4 = 1 (set by the op, with W1 = 1 - W4): the weight tile is loaded as whole vec4s of 4
// consecutive output channels (16-byte loads; the packed rows are padded with zeros to Coutp,
// a multiple of 8), else as scalars. Exactly one binding and one load loop is generated.
const W4: u32 = 0u;
const W1: u32 = 1u;
//!for u in 0..W4
@group(0) @binding(2) var<storage, read> Wp: array<vec4<WT>>;
//!end
//!for u in 0..W1
@group(0) @binding(2) var<storage, read> Wp: array<WT>;
//!end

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
// per column. A test of ops::conv checks NT % LW == 0 and BK % KSTEP == 0 for every tile.
const LW: u32 = BN / CPT;
const KSTEP: u32 = NT / LW;
const RPC: u32 = BK / KSTEP;

// Tiles as vec4 rows: invocation (ty, tx) owns the RM rows ty*RM.. and RN columns tx*RN.., so
// its operands are RQ + CQ vec4 loads per k (lavapipe gathers workgroup loads lane by lane,
// so 4 floats per load quarter the gathers); accumulators are unrolled vec4 registers.
var<workgroup> As: array<vec4<f32>, BK * BM / 4>;
var<workgroup> Bs: array<vec4<f32>, BK * BN / 4>;

// The epilogue of output channel m at positions p .. p+3 (those past the end skipped).
fn store4(img: u32, par: u32, m: u32, p: u32, v: vec4<f32>) {
    for (var e = 0u; e < 4u; e++) {
        if (p + e < P.n_pix) {
            conv_store(img, m, conv_out(p + e, par), v[e]);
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
    let img = conv_image(wid.z);
    let par = conv_parity(wid.z);
    let m0 = (tile / P.tiles_n) * BM;
    let p0 = (tile % P.tiles_n) * BN;
    let tx = lid % TN;
    let ty = lid / TN;
    let dhw = P.d * P.h * P.w;
    let x_base = img * P.cin * dhw;
    let kk0 = lid / LW;

    // The positions of this invocation's B-tile columns and the input corners of their windows.
//!for c in 0..CPT
    let pp{c} = p0 + lid % LW + {c}u * LW;
    let cok{c} = pp{c} < P.n_pix;
    let corner{c} = conv_corner(pp{c});
//!end

    // acc_{i}_{c}_{j}: row ty*RM + 4i + c, columns tx*RN + 4j .. 4j+3.
//!for i in 0..RQ
//!for c in 0..4
//!for j in 0..CQ
    var acc_{i}_{c}_{j} = vec4<f32>(0.0);
//!end
//!end
//!end

    let taps = conv_taps(par);
    for (var t = 0u; t < taps; t++) {
        let tap = conv_tap(t, par);
//!for c in 0..CPT
        let o{c} = conv_offset(corner{c} + tap.shift);
        let ok{c} = cok{c} && o{c} >= 0;
        let off{c} = select(0u, x_base + u32(o{c}), ok{c});
//!end
        let wk = tap.widx * P.cin;
        for (var ci0 = 0u; ci0 < P.cin; ci0 += BK) {
            // Weights: As[kk][mm] = Wp[(tap, ci0 + kk), m0 + mm] (consecutive invocations
            // read consecutive output channels).
//!for u in 0..W1
            for (var i = lid; i < BK * BM; i += NT) {
                let mm = i % BM;
                let kk = i / BM;
                let m = m0 + mm;
                let ci = ci0 + kk;
                var v = 0.0;
                if (m < P.cout && ci < P.cin) {
                    v = f32(Wp[(wk + ci) * P.coutp + m]);
                }
                As[(kk * BM + mm) / 4u][mm % 4u] = v;
            }
//!end
//!for u in 0..W4
            for (var i = lid; i < BK * BM / 4u; i += NT) {
                let mq = i % (BM / 4u);
                let kk = i / (BM / 4u);
                let m = m0 + 4u * mq;
                let ci = ci0 + kk;
                var v = vec4<f32>(0.0);
                if (m < P.coutp && ci < P.cin) {
                    v = vec4<f32>(Wp[((wk + ci) * P.coutp + m) / 4u]);
                }
                As[kk * (BM / 4u) + mq] = v;
            }
//!end
            // Input: Bs[kk][nn] = X[ci0 + kk, voxel of column nn shifted by the tap].
//!for c in 0..CPT
            for (var j = 0u; j < RPC; j++) {
                let kk = kk0 + j * KSTEP;
                let ci = ci0 + kk;
                var v = 0.0;
                if (ok{c} && ci < P.cin) {
                    v = f32(X[off{c} + ci * dhw]);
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

//!for i in 0..RQ
//!for c in 0..4
//!for j in 0..CQ
    store4(img, par, m0 + ty * RM + {i}u * 4u + {c}u, p0 + tx * RN + {j}u * 4u, acc_{i}_{c}_{j});
//!end
//!end
//!end
}
