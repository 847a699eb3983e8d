// Windowed 3-D self-attention (spec §3.9), after the qkv projection (done by conv3d.wgsl as a
// 1x1x1 conv with bias into a scratch [N, 3C, D, H0, W0]).
//
// One workgroup per (image, window, head); invocation t is token t = (z*win + y)*win + x of
// the window. Padded tokens (H or W beyond the input, zero-padded at the end) are not stored:
// a zero token's q/k/v is exactly the Linear bias, which they read instead. Keys and values of
// the window go to workgroup memory; each real query token computes its scores against all
// keys, `dot * scale`, the -1000 mask when enabled (exactly one of the pair padded), a softmax
// and the weighted sum of values, written to output channels [head*hd, head*hd + hd) at its
// (uncropped) voxel. Padded query tokens are cropped, so they write nothing.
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
const MAX_HD: u32 = 16u;

var<workgroup> Ks: array<f32, MAX_TOK * MAX_HD>;
var<workgroup> Vs: array<f32, MAX_TOK * MAX_HD>;
var<workgroup> Pad: array<u32, MAX_TOK>;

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
    let vox = (gd * P.h0 + gh) * P.w0 + gw;
    let base = img * 3u * P.c * dhw;
    let qc = head * P.hd;
    let kc = P.c + qc;
    let vc = 2u * P.c + qc;

    var q: array<f32, MAX_HD>;
    if (live) {
        for (var j = 0u; j < P.hd; j++) {
            var qv: f32;
            var kv: f32;
            var vv: f32;
            if (padded) {
                qv = Bias[qc + j];
                kv = Bias[kc + j];
                vv = Bias[vc + j];
            } else {
                qv = QKV[base + (qc + j) * dhw + vox];
                kv = QKV[base + (kc + j) * dhw + vox];
                vv = QKV[base + (vc + j) * dhw + vox];
            }
            q[j] = qv;
            Ks[lid * MAX_HD + j] = kv;
            Vs[lid * MAX_HD + j] = vv;
        }
        Pad[lid] = select(0u, 1u, padded);
    }
    workgroupBarrier();
    if (!live || padded) {
        return;
    }

    var s: array<f32, MAX_TOK>;
    var mx = -3.0e38;
    let me = select(0u, 1u, padded);
    for (var u = 0u; u < P.tok; u++) {
        var dot = 0.0;
        for (var j = 0u; j < P.hd; j++) {
            dot = fma(q[j], Ks[u * MAX_HD + j], dot);
        }
        var sc = dot * P.scale;
        if (P.masked != 0u && Pad[u] != me) {
            sc += -1000.0;
        }
        s[u] = sc;
        mx = max(mx, sc);
    }
    var sum = 0.0;
    for (var u = 0u; u < P.tok; u++) {
        let e = exp(s[u] - mx);
        s[u] = e;
        sum += e;
    }
    var o: array<f32, MAX_HD>;
    for (var j = 0u; j < P.hd; j++) {
        o[j] = 0.0;
    }
    for (var u = 0u; u < P.tok; u++) {
        let a = s[u] / sum;
        for (var j = 0u; j < P.hd; j++) {
            o[j] = fma(a, Vs[u * MAX_HD + j], o[j]);
        }
    }
    let y_base = img * P.c * dhw;
    for (var j = 0u; j < P.hd; j++) {
        Y[y_base + (qc + j) * dhw + vox] = o[j];
    }
}
