// Disparity pyramid (ops::lookup::DispPyramid) and correlation lookup (ops::lookup::Lookup).
// Pyramid levels are pixel-major [N*H*W, G, 1, D_l] (the official (b*h*w, c, 1, D) layout).
//!include common.wgsl

// ---- pyramid level 0: [N,G,D,H,W] -> [N*H*W, G, D] ----------------------------------------
struct PermuteParams {
    g: u32, d: u32, hw: u32,
}

@group(0) @binding(0) var<uniform> PP: PermuteParams;
@group(0) @binding(1) var<storage, read> Vol: array<f32>;
@group(0) @binding(2) var<storage, read_write> L0: array<f32>;

// Workgroups along the pixels of one input plane: wid.y = g * D + d, wid.z = n (no per-element
// integer division: lavapipe scalarises vector divisions).
@compute @workgroup_size(256)
fn pyr_permute(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let q = wid.x * 256u + lid;
    if (q >= PP.hw) {
        return;
    }
    let row = wid.y;
    let n = wid.z;
    let g = row / PP.d;
    let d = row - g * PP.d;
    L0[((n * PP.hw + q) * PP.g + g) * PP.d + d] = Vol[(n * PP.g * PP.d + row) * PP.hw + q];
}

// 4x4 tiles when H*W and D are multiples of 4 (every network size): 4 pixels x 4 disparities
// per invocation, read as 4 vec4 along the pixels and written as 4 vec4 along D (a quarter of
// the memory operations). PP.hw and PP.d count vec4s here; wid.y = g * D/4 + d/4.
@group(0) @binding(1) var<storage, read> Vol4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> L04: array<vec4<f32>>;

@compute @workgroup_size(64)
fn pyr_permute4(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let q4 = wid.x * 64u + lid;
    if (q4 >= PP.hw) {
        return;
    }
    let row4 = wid.y;
    let n = wid.z;
    let g = row4 / PP.d;
    let d4 = row4 - g * PP.d;
    // Input rows (n, g, 4*d4 + r), r < 4, as vec4 planes of PP.hw.
    let src = (n * PP.g * PP.d + row4) * 4u * PP.hw + q4;
    let a = Vol4[src];
    let b = Vol4[src + PP.hw];
    let c = Vol4[src + 2u * PP.hw];
    let e = Vol4[src + 3u * PP.hw];
    // Output rows (pixel 4*q4 + k, g): D/4 vec4s each, vec4 d4.
    let dst = ((n * PP.hw + q4) * 4u * PP.g + g) * PP.d + d4;
    let ps = PP.g * PP.d;  // vec4s per pixel
    L04[dst] = vec4<f32>(a.x, b.x, c.x, e.x);
    L04[dst + ps] = vec4<f32>(a.y, b.y, c.y, e.y);
    L04[dst + 2u * ps] = vec4<f32>(a.z, b.z, c.z, e.z);
    L04[dst + 3u * ps] = vec4<f32>(a.w, b.w, c.w, e.w);
}

// ---- pyramid level l+1 from level l: avg_pool [1,2] along D --------------------------------
struct HalveParams {
    n_out: u32,
}

@group(0) @binding(0) var<uniform> HP: HalveParams;
@group(0) @binding(1) var<storage, read> Src: array<f32>;
@group(0) @binding(2) var<storage, read_write> Dst: array<f32>;

// Level rows are contiguous per (pixel, group), so out[i] pools in[2i], in[2i+1].
@compute @workgroup_size(256)
fn pyr_halve(@builtin(local_invocation_index) lid: u32,
             @builtin(workgroup_id) wid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_wg(wid, nwg) * 256u + lid;
    if (i >= HP.n_out) {
        return;
    }
    Dst[i] = (Src[2u * i] + Src[2u * i + 1u]) / 2.0;
}

// Four outputs per invocation when the level size is a multiple of 4 (HP.n_out counts vec4s).
@group(0) @binding(1) var<storage, read> Src4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> Dst4: array<vec4<f32>>;

@compute @workgroup_size(256)
fn pyr_halve4(@builtin(local_invocation_index) lid: u32,
              @builtin(workgroup_id) wid: vec3<u32>,
              @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_wg(wid, nwg) * 256u + lid;
    if (i >= HP.n_out) {
        return;
    }
    let a = Src4[2u * i];
    let b = Src4[2u * i + 1u];
    Dst4[i] = (vec4<f32>(a.x, a.z, b.x, b.z) + vec4<f32>(a.y, a.w, b.y, b.w)) / 2.0;
}

// ---- lookup of one volume ------------------------------------------------------------------
struct LookupParams {
    hw: u32,
    g: u32,        // groups of this volume
    d: u32,        // disparities of this level (>= 2)
    radius: u32,
    c_total: u32,  // output channels
    c_off: u32,    // first output channel of this volume
    scale: f32,    // disparity scale of this level (1 / 2^lvl)
}

@group(0) @binding(0) var<uniform> LP: LookupParams;
@group(0) @binding(1) var<storage, read> Disp: array<f32>;
@group(0) @binding(2) var<storage, read> Lvl: array<f32>;
@group(0) @binding(3) var<storage, read_write> Out: array<f32>;

// Bin i of the row at `base`, 0 outside [0, D-1]; branch-free (clamped load + select), which
// lavapipe runs faster than a guarded load.
fn bin(base: u32, i: f32, dm1: f32) -> f32 {
    let v = Lvl[base + u32(clamp(i, 0.0, dm1))];
    return select(0.0, v, i >= 0.0 && i <= dm1);
}

// One invocation per (n, group, pixel): wid.x along the pixels, wid.y = group, wid.z = n;
// 2r+1 taps each, stored along the pixels of consecutive output channels.
@compute @workgroup_size(64)
fn lookup(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let q = wid.x * 64u + lid;
    if (q >= LP.hw) {
        return;
    }
    let g = wid.y;
    let n = wid.z;
    let p = n * LP.hw + q;
    let base = (p * LP.g + g) * LP.d;
    let dm1 = f32(LP.d - 1u);
    let x0 = Disp[p] * LP.scale;
    let taps = 2u * LP.radius + 1u;
    var o = (n * LP.c_total + LP.c_off + g * taps) * LP.hw + q;
    for (var k = 0u; k < taps; k++) {
        let x = f32(k) - f32(LP.radius) + x0;
        // grid_sample(align_corners=True) round trip, as the official code does it in f32.
        let xn = 2.0 * x / dm1 - 1.0;
        let ix = (xn + 1.0) / 2.0 * dm1;
        let i0 = floor(ix);
        let w = ix - i0;
        let e = 1.0 - w;
        // fma(v1, w, v0*e): the official binary's rounding (see ops::lookup::sample_1d).
        Out[o] = fma(bin(base, i0 + 1.0, dm1), w, bin(base, i0, dm1) * e);
        o += LP.hw;
    }
}
