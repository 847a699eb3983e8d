// Windowed 3-D self-attention (spec §3.9), after the qkv projection (done by the conv3d
// kernels as a 1x1x1 conv with bias into a scratch [N, 3C, D, H0, W0]).
//
// One workgroup per (image, window, head); invocation t is token t = (z*win + y)*win + x of
// the window. Padded tokens (H or W beyond the input, zero-padded at the end) are not stored:
// a zero token's q/k/v is exactly the Linear bias, which they read instead. Keys and values of
// the window go to workgroup memory; each real query token computes its scores against all
// keys, `dot * scale`, the -1000 mask when enabled (exactly one of the pair padded), a softmax
// and the weighted sum of values, written to output channels [head*hd, head*hd + hd) at its
// (uncropped) voxel. Padded query tokens are cropped, so they write nothing. Per-token vectors
// are unrolled vec4 registers (HQ of them) and the scores are recomputed in the second pass:
// lavapipe keeps local arrays indexed in loops in memory.
//!include common.wgsl

struct Params {
    c: u32, d: u32, h0: u32, w0: u32,
    heads: u32, hd: u32, win: u32, tok: u32,
    nwh: u32, nww: u32, nwin: u32, total: u32,
    masked: u32, scale: f32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> QKV: array<f32>;
@group(0) @binding(2) var<storage, read> Bias: array<f32>;
@group(0) @binding(3) var<storage, read_write> Y: array<f32>;

const MAX_TOK: u32 = 64u;
// Head dim in vec4s, ceil(hd / 4) (set by the op; channels past hd read as 0).
const HQ: u32 = 2u;

var<workgroup> Ks: array<vec4<f32>, MAX_TOK * HQ>;
var<workgroup> Vs: array<vec4<f32>, MAX_TOK * HQ>;
var<workgroup> Pad: array<u32, MAX_TOK>;

// Channel c0 + j of a token: the projection at `vox`, the bias for a padded token, 0 past hd.
fn feat(base: u32, c0: u32, j: u32, padded: bool, vox: u32, dhw: u32) -> f32 {
    if (j >= P.hd) {
        return 0.0;
    }
    if (padded) {
        return Bias[c0 + j];
    }
    return QKV[base + (c0 + j) * dhw + vox];
}

fn feat4(base: u32, c0: u32, q: u32, padded: bool, vox: u32, dhw: u32) -> vec4<f32> {
    return vec4<f32>(feat(base, c0, 4u * q, padded, vox, dhw), feat(base, c0, 4u * q + 1u, padded, vox, dhw),
                     feat(base, c0, 4u * q + 2u, padded, vox, dhw), feat(base, c0, 4u * q + 3u, padded, vox, dhw));
}

@compute @workgroup_size(MAX_TOK)
fn main(@builtin(local_invocation_index) lid: u32,
        @builtin(workgroup_id) wid: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>) {
    let g = linear_wg(wid, nwg);
    if (g >= P.total) {
        return;
    }
    let head = g % P.heads;
    let wi = (g / P.heads) % P.nwin;
    let img = g / (P.heads * P.nwin);
    let wz = wi / (P.nwh * P.nww);
    let wy = (wi / P.nww) % P.nwh;
    let wx = wi % P.nww;

    let live = lid < P.tok;
    let ww = P.win * P.win;
    let gd = wz * P.win + lid / ww;
    let gh = wy * P.win + (lid / P.win) % P.win;
    let gw = wx * P.win + lid % P.win;
    let padded = gh >= P.h0 || gw >= P.w0;
    let dhw = P.d * P.h0 * P.w0;
    let vox = select((gd * P.h0 + gh) * P.w0 + gw, 0u, padded);
    let base = img * 3u * P.c * dhw;
    let qc = head * P.hd;

    // q, k, v of this token as HQ vec4s (straight-line registers).
//!for q in 0..HQ
    var q{q} = vec4<f32>(0.0);
//!end
    if (live) {
//!for q in 0..HQ
        q{q} = feat4(base, qc, {q}u, padded, vox, dhw);
        Ks[lid * HQ + {q}u] = feat4(base, P.c + qc, {q}u, padded, vox, dhw);
        Vs[lid * HQ + {q}u] = feat4(base, 2u * P.c + qc, {q}u, padded, vox, dhw);
//!end
        Pad[lid] = select(0u, 1u, padded);
    }
    workgroupBarrier();
    if (!live || padded) {
        return;
    }

    // softmax(q k^T * scale + M) v in two passes over the keys (max, then exp-weighted sums),
    // recomputing the scores instead of keeping them in a local array.
    let me = select(0u, 1u, padded);
    var mx = -3.0e38;
    for (var u = 0u; u < P.tok; u++) {
        var dot_ = 0.0;
//!for q in 0..HQ
        dot_ += dot(q{q}, Ks[u * HQ + {q}u]);
//!end
        var sc = dot_ * P.scale;
        if (P.masked != 0u && Pad[u] != me) {
            sc += -1000.0;
        }
        mx = max(mx, sc);
    }
    var sum = 0.0;
//!for q in 0..HQ
    var o{q} = vec4<f32>(0.0);
//!end
    for (var u = 0u; u < P.tok; u++) {
        var dot_ = 0.0;
//!for q in 0..HQ
        dot_ += dot(q{q}, Ks[u * HQ + {q}u]);
//!end
        var sc = dot_ * P.scale;
        if (P.masked != 0u && Pad[u] != me) {
            sc += -1000.0;
        }
        let e = exp(sc - mx);
        sum += e;
//!for q in 0..HQ
        o{q} = fma(vec4<f32>(e), Vs[u * HQ + {q}u], o{q});
//!end
    }
    let y_base = img * P.c * dhw + vox;
//!for q in 0..HQ
    for (var e = 0u; e < 4u; e++) {
        let j = {q}u * 4u + e;
        if (j < P.hd) {
            Y[y_base + (qc + j) * dhw] = o{q}[e] / sum;
        }
    }
//!end
}
