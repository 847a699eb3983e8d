// Nearest-neighbour perspective warp with WARP_INVERSE_MAP semantics (spec §4.4), exactly as
// OpenCV's warpPerspective computes it in float64 (see io::frames::warp_source): per
// destination pixel (x, y), with xb the start of its block of BW columns and x1 = x - xb,
//   X0 = m0·xb + m1·y + m2 (likewise Y0, W0), w = W0 + m6·x1, w = 1/w (0 if w == 0),
//   X = (X0 + m0·x1)·w, Y = (Y0 + m3·x1)·w, source = (cvRound(X), cvRound(Y)) saturated to
// i16, 0 outside the source. The float64 arithmetic is emulated exactly (softfloat.wgsl).
// The terms that depend only on (row, block) or on x1 are computed once by `warp_prep` into
// TAB (same operations, same order, so the same bits). Outputs: the network's image tensor
// [3, H, W] in BGR order through a lookup table of f32(2·u/max − 1) (made on the CPU in
// float64), and optionally the warped pixels.
//!include common.wgsl
//!include softfloat.wgsl

struct Params {
    // The homography, row-major, as f64 bit patterns (low word, high word).
    h0: vec2<u32>, h1: vec2<u32>, h2: vec2<u32>,
    h3: vec2<u32>, h4: vec2<u32>, h5: vec2<u32>,
    h6: vec2<u32>, h7: vec2<u32>, h8: vec2<u32>,
    bw: u32,
    out_w: u32,
    out_h: u32,
    src_w: u32,
    src_h: u32,
    // 8 or 16 bits per sample.
    depth: u32,
    want_image: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
// RGB samples, row-major, packed 4 bytes or 2 u16 per word.
@group(0) @binding(1) var<storage, read> SRC: array<u32>;
@group(0) @binding(2) var<storage, read> LUT: array<f32>;
@group(0) @binding(3) var<storage, read_write> OUT: array<f32>;
// Warped pixels: 8-bit: r | g << 8 | b << 16 per pixel; 16-bit: r | g << 16, then b.
@group(0) @binding(4) var<storage, read_write> IMG: array<u32>;
// f64 words: (X0, Y0, W0) per (row, block), then (m0·x1, m3·x1, m6·x1) per x1 < BW.
@group(0) @binding(5) var<storage, read_write> TAB: array<u32>;

const WG: u32 = 256u;

fn sample(i: u32) -> u32 {
    if (P.depth == 8u) {
        return (SRC[i >> 2u] >> ((i & 3u) * 8u)) & 0xffu;
    }
    return (SRC[i >> 1u] >> ((i & 1u) * 16u)) & 0xffffu;
}

fn lin(a: vec2<u32>, x: vec2<u32>, b: vec2<u32>, y: vec2<u32>, c: vec2<u32>) -> vec2<u32> {
    return f64_add(f64_add(f64_mul(a, x), f64_mul(b, y)), c);
}

fn nblocks() -> u32 {
    return (P.out_w + P.bw - 1u) / P.bw;
}

fn tab_put(i: u32, v: vec2<u32>) {
    TAB[2u * i] = v.x;
    TAB[2u * i + 1u] = v.y;
}

fn tab_get(i: u32) -> vec2<u32> {
    return vec2<u32>(TAB[2u * i], TAB[2u * i + 1u]);
}

@compute @workgroup_size(WG)
fn warp_prep(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_wg(wid, nwg) * WG + lid;
    let nb = nblocks();
    let nbase = P.out_h * nb;
    if (i < nbase) {
        let y = i / nb;
        let fxb = f64_from_u32((i - y * nb) * P.bw);
        let fy = f64_from_u32(y);
        tab_put(3u * i, lin(P.h0, fxb, P.h1, fy, P.h2));
        tab_put(3u * i + 1u, lin(P.h3, fxb, P.h4, fy, P.h5));
        tab_put(3u * i + 2u, lin(P.h6, fxb, P.h7, fy, P.h8));
    } else if (i < nbase + P.bw) {
        let fx1 = f64_from_u32(i - nbase);
        tab_put(3u * i, f64_mul(P.h0, fx1));
        tab_put(3u * i + 1u, f64_mul(P.h3, fx1));
        tab_put(3u * i + 2u, f64_mul(P.h6, fx1));
    }
}

@compute @workgroup_size(WG)
fn warp(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let pix = linear_wg(wid, nwg) * WG + lid;
    let plane = P.out_w * P.out_h;
    if (pix >= plane) {
        return;
    }
    let y = pix / P.out_w;
    let x = pix - y * P.out_w;
    let blk = x / P.bw;
    let x1 = x - blk * P.bw;
    let base = 3u * (y * nblocks() + blk);
    let prod = 3u * (P.out_h * nblocks() + x1);
    var w = f64_add(tab_get(base + 2u), tab_get(prod + 2u));
    if (f64_is0(w)) {
        w = vec2<u32>(0u, 0u);
    } else {
        w = f64_div(vec2<u32>(0u, 0x3ff00000u), w);
    }
    let sx = f64_round_even_sat(f64_mul(f64_add(tab_get(base), tab_get(prod)), w), -32768, 32767);
    let sy = f64_round_even_sat(f64_mul(f64_add(tab_get(base + 1u), tab_get(prod + 1u)), w), -32768, 32767);
    var r = 0u;
    var g = 0u;
    var b = 0u;
    if (sx >= 0 && sy >= 0 && u32(sx) < P.src_w && u32(sy) < P.src_h) {
        let s = (u32(sy) * P.src_w + u32(sx)) * 3u;
        r = sample(s);
        g = sample(s + 1u);
        b = sample(s + 2u);
    }
    OUT[pix] = LUT[b];
    OUT[plane + pix] = LUT[g];
    OUT[2u * plane + pix] = LUT[r];
    if (P.want_image != 0u) {
        if (P.depth == 8u) {
            IMG[pix] = r | (g << 8u) | (b << 16u);
        } else {
            IMG[2u * pix] = r | (g << 16u);
            IMG[2u * pix + 1u] = b;
        }
    }
}
