// Normalisation kernels.
//
// InstanceNorm over planes of `hw` values (one plane per (n, c)), in three dispatches so that
// even 32 planes of 307,200 values keep a big GPU busy:
//   in_stats   one workgroup per CHUNK-value piece of a plane (planes * chunks workgroups):
//              the piece's values stay in registers; pass 1 sums them (tree reduction) to a
//              provisional mean m, pass 2 reduces d = x - m to sum(d) and sum(d*d); the piece's
//              mean is m + sum(d)/n and its M2 = sum(d*d) - sum(d)^2/n (corrected two-pass).
//   in_finish  one workgroup per plane: combines the pieces' (count, mean, M2) with Chan's
//              pairwise formula (each invocation sequentially, then a tree), writes
//              (mean, 1/sqrt(M2/hw + eps)).
//   in_apply   one invocation per value: y = act((x - mean) * rstd + residual).
// BatchNorm (eval): one invocation per value, y = act(x * a + b) with
//   a = weight / sqrt(var + eps), b = bias - mean * a, for channel (i / inner) % c.
//!include common.wgsl

struct Params {
    planes: u32,
    hw: u32,
    chunks: u32,   // pieces per plane = ceil(hw / CHUNK)
    groups: u32,   // planes * chunks
    total: u32,    // planes * hw
    act: u32,
    alpha: f32,
    has_res: u32,
    eps: f32,
    // BatchNorm: channels and values per (n, c).
    c: u32,
    inner: u32,
}

@group(0) @binding(0) var<uniform> P: Params;

const WG: u32 = 256u;
// Values per invocation in in_stats, and per in_stats workgroup (ops::norm::IN_CHUNK).
const VPT: u32 = 16u;
const CHUNK: u32 = WG * VPT;

var<workgroup> red: array<vec2<f32>, WG>;
var<workgroup> red_n: array<f32, WG>;

// Sum of red[0..WG) into red[0] (all invocations must call it).
fn reduce_red(lid: u32) -> vec2<f32> {
    for (var s = WG / 2u; s > 0u; s = s / 2u) {
        workgroupBarrier();
        if (lid < s) {
            red[lid] = red[lid] + red[lid + s];
        }
    }
    workgroupBarrier();
    let r = red[0];
    workgroupBarrier();
    return r;
}

// Storage types of the values (type defines set by the ops: f16 in f16 programs); the
// statistics (Part, Stats), the batch-norm parameters and all arithmetic stay f32.
alias XT = f32;
alias RT = f32;
alias YT = f32;

// ---- in_stats: X -> Part[2 * group + {0, 1}] = (mean, M2) of one piece ----
@group(0) @binding(1) var<storage, read> SX: array<XT>;
@group(0) @binding(2) var<storage, read_write> SPart: array<f32>;

@compute @workgroup_size(WG)
fn in_stats(@builtin(local_invocation_index) lid: u32,
            @builtin(workgroup_id) wid: vec3<u32>,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let g = linear_wg(wid, nwg);
    if (g >= P.groups) {
        return;
    }
    let plane = g / P.chunks;
    let piece = g - plane * P.chunks;
    let base = plane * P.hw + piece * CHUNK;
    let n = min(CHUNK, P.hw - piece * CHUNK);
    // The piece's values stay in registers (straight-line code, scalar variables).
    var s = 0.0;
//!for k in 0..VPT
    var v{k} = 0.0;
    if ({k}u * WG + lid < n) {
        v{k} = f32(SX[base + {k}u * WG + lid]);
    }
    s += v{k};
//!end
    red[lid] = vec2<f32>(s, 0.0);
    let fn_ = f32(n);
    let m = reduce_red(lid).x / fn_;
    var d1 = 0.0;
    var d2 = 0.0;
//!for k in 0..VPT
    if ({k}u * WG + lid < n) {
        let d = v{k} - m;
        d1 += d;
        d2 += d * d;
    }
//!end
    red[lid] = vec2<f32>(d1, d2);
    let r = reduce_red(lid);
    if (lid == 0u) {
        SPart[2u * g] = m + r.x / fn_;
        SPart[2u * g + 1u] = max(r.y - r.x * r.x / fn_, 0.0);
    }
}

// ---- in_finish: Part -> Stats[2 * plane + {0, 1}] = (mean, rstd) ----
@group(0) @binding(1) var<storage, read> FPart: array<f32>;
@group(0) @binding(2) var<storage, read_write> FStats: array<f32>;

struct Acc {
    n: f32,
    mean: f32,
    m2: f32,
}

// Chan et al.'s pairwise combination of (count, mean, M2).
fn combine(a: Acc, b: Acc) -> Acc {
    if (b.n == 0.0) {
        return a;
    }
    if (a.n == 0.0) {
        return b;
    }
    let n = a.n + b.n;
    let d = b.mean - a.mean;
    let f = b.n / n;
    return Acc(n, a.mean + d * f, a.m2 + b.m2 + d * d * a.n * f);
}

@compute @workgroup_size(WG)
fn in_finish(@builtin(local_invocation_index) lid: u32,
             @builtin(workgroup_id) wid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>) {
    let plane = linear_wg(wid, nwg);
    if (plane >= P.planes) {
        return;
    }
    var a = Acc(0.0, 0.0, 0.0);
    for (var c = lid; c < P.chunks; c += WG) {
        let g = plane * P.chunks + c;
        let n = f32(min(CHUNK, P.hw - c * CHUNK));
        a = combine(a, Acc(n, FPart[2u * g], FPart[2u * g + 1u]));
    }
    red[lid] = vec2<f32>(a.mean, a.m2);
    red_n[lid] = a.n;
    for (var s = WG / 2u; s > 0u; s = s / 2u) {
        workgroupBarrier();
        if (lid < s) {
            let r = combine(Acc(red_n[lid], red[lid].x, red[lid].y),
                            Acc(red_n[lid + s], red[lid + s].x, red[lid + s].y));
            red[lid] = vec2<f32>(r.mean, r.m2);
            red_n[lid] = r.n;
        }
    }
    if (lid == 0u) {
        let var_ = red[0].y / f32(P.hw);
        FStats[2u * plane] = red[0].x;
        FStats[2u * plane + 1u] = 1.0 / sqrt(var_ + P.eps);
    }
}

// ---- in_apply: y = act((x - mean) * rstd + residual) ----
@group(0) @binding(1) var<storage, read> AX: array<XT>;
@group(0) @binding(2) var<storage, read> AStats: array<f32>;
@group(0) @binding(3) var<storage, read> ARes: array<RT>;
@group(0) @binding(4) var<storage, read_write> AY: array<YT>;

@compute @workgroup_size(WG)
fn in_apply(@builtin(local_invocation_index) lid: u32,
            @builtin(workgroup_id) wid: vec3<u32>,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_wg(wid, nwg) * WG + lid;
    if (i >= P.total) {
        return;
    }
    let plane = i / P.hw;
    var v = (f32(AX[i]) - AStats[2u * plane]) * AStats[2u * plane + 1u];
    if (P.has_res != 0u) {
        v += f32(ARes[i]);
    }
    AY[i] = YT(activate(v, P.act, P.alpha));
}

// ---- bn: eval BatchNorm over [n, c, inner] ----
@group(0) @binding(1) var<storage, read> BX: array<XT>;
@group(0) @binding(2) var<storage, read> BW: array<f32>;
@group(0) @binding(3) var<storage, read> BB: array<f32>;
@group(0) @binding(4) var<storage, read> BM: array<f32>;
@group(0) @binding(5) var<storage, read> BV: array<f32>;
@group(0) @binding(6) var<storage, read_write> BY: array<YT>;

@compute @workgroup_size(WG)
fn bn(@builtin(local_invocation_index) lid: u32,
      @builtin(workgroup_id) wid: vec3<u32>,
      @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_wg(wid, nwg) * WG + lid;
    if (i >= P.total) {
        return;
    }
    let c = (i / P.inner) % P.c;
    let a = BW[c] / sqrt(BV[c] + P.eps);
    let b = BB[c] - BM[c] * a;
    BY[i] = YT(activate(f32(BX[i]) * a + b, P.act, P.alpha));
}
