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

fn bin(base: u32, i: f32, dm1: f32) -> f32 {
    if (i >= 0.0 && i <= dm1) {
        return Lvl[base + u32(i)];
    }
    return 0.0;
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
