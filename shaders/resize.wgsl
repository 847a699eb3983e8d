// 2-D resizing over NCHW planes, one invocation per output value (consecutive invocations
// write consecutive addresses). `planes` = N*C; input planes are h x w, output planes ho x wo.
//!include common.wgsl

struct Params {
    total: u32,   // planes * ho * wo
    h: u32,
    w: u32,
    ho: u32,
    wo: u32,
    // bilinear only:
    scale_h: f32, // (h-1)/(ho-1) rounded to f32 on the host (0 when ho == 1)
    scale_w: f32,
    order: u32,   // 0: PyTorch's generic kernel, 1: its channels-last kernel
    out_scale: f32,
}

// Storage types (type defines set by the op: f16 in f16 programs); loads convert to f32.
alias XT = f32;
alias YT = f32;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> X: array<XT>;
@group(0) @binding(2) var<storage, read_write> Y: array<YT>;

const WG: u32 = 256u;

fn out_index(lid: u32, wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return linear_wg(wid, nwg) * WG + lid;
}

// (plane, oy, ox) of output index i.
fn out_pos(i: u32) -> vec3<u32> {
    let hw = P.ho * P.wo;
    let plane = i / hw;
    let r = i - plane * hw;
    let oy = r / P.wo;
    return vec3<u32>(plane, oy, r - oy * P.wo);
}

// avg_pool2d(2x2, stride 2), floor size: ((a + b) + c) + d, then * 0.25 (exact, like /4).
@compute @workgroup_size(WG)
fn avgpool2(@builtin(local_invocation_index) lid: u32,
            @builtin(workgroup_id) wid: vec3<u32>,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = out_index(lid, wid, nwg);
    if (i >= P.total) {
        return;
    }
    let pos = out_pos(i);
    let plane = pos.x;
    let oy = pos.y;
    let ox = pos.z;
    let b = plane * P.h * P.w + 2u * oy * P.w + 2u * ox;
    let s = ((f32(X[b]) + f32(X[b + 1u])) + f32(X[b + P.w])) + f32(X[b + P.w + 1u]);
    Y[i] = YT(s * 0.25);
}

// Nearest x2: y[oy, ox] = x[oy / 2, ox / 2].
@compute @workgroup_size(WG)
fn nearest2(@builtin(local_invocation_index) lid: u32,
            @builtin(workgroup_id) wid: vec3<u32>,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = out_index(lid, wid, nwg);
    if (i >= P.total) {
        return;
    }
    let pos = out_pos(i);
    let plane = pos.x;
    let oy = pos.y;
    let ox = pos.z;
    Y[i] = YT(X[plane * P.h * P.w + (oy / 2u) * P.w + ox / 2u]);
}

struct Lin {
    i0: u32,
    i1: u32,
    l0: f32,
    l1: f32,
}

// Source indices and weights of output index o (align_corners=True), as PyTorch's CPU
// kernels compute them in float: src = scale * o, i0 = trunc(src), i1 = i0 + (i0 < n-1),
// l1 = src - i0, l0 = 1 - l1; equal sizes copy.
fn lin(scale: f32, o: u32, n_in: u32, n_out: u32) -> Lin {
    if (n_in == n_out) {
        return Lin(o, o, 1.0, 0.0);
    }
    let src = scale * f32(o);
    let i0 = min(u32(src), n_in - 1u);
    let i1 = select(i0, i0 + 1u, i0 < n_in - 1u);
    let l1 = clamp(src - f32(i0), 0.0, 1.0);
    return Lin(i0, i1, 1.0 - l1, l1);
}

// Bilinear, align_corners=True, to any size, times out_scale.
@compute @workgroup_size(WG)
fn bilinear(@builtin(local_invocation_index) lid: u32,
            @builtin(workgroup_id) wid: vec3<u32>,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = out_index(lid, wid, nwg);
    if (i >= P.total) {
        return;
    }
    let pos = out_pos(i);
    let plane = pos.x;
    let oy = pos.y;
    let ox = pos.z;
    let ly = lin(P.scale_h, oy, P.h, P.ho);
    let lx = lin(P.scale_w, ox, P.w, P.wo);
    let b = plane * P.h * P.w;
    let v00 = f32(X[b + ly.i0 * P.w + lx.i0]);
    let v01 = f32(X[b + ly.i0 * P.w + lx.i1]);
    let v10 = f32(X[b + ly.i1 * P.w + lx.i0]);
    let v11 = f32(X[b + ly.i1 * P.w + lx.i1]);
    // PyTorch's two CPU kernels with their compiler's FMA contractions (see ops/resize.rs).
    var v: f32;
    if (P.order == 1u) {
        var t = fma(ly.l0 * lx.l0, v00, (ly.l0 * lx.l1) * v01);
        t = fma(ly.l1 * lx.l0, v10, t);
        v = fma(ly.l1 * lx.l1, v11, t);
    } else {
        let t0 = fma(v00, lx.l0, v01 * lx.l1);
        let t1 = fma(v10, lx.l0, v11 * lx.l1);
        v = fma(t0, ly.l0, t1 * ly.l1);
    }
    Y[i] = YT(v * P.out_scale);
}
