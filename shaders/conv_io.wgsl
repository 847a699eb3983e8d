//!snippet
// The convolution family's interface, shared by conv.wgsl (the portable kernel) and
// conv_sg.wgsl (subgroups): the parameters (ops::conv::dispatch writes them in this order),
// the bindings, the geometry both kernels walk, and the epilogue. Each kernel declares the
// weight binding (2) as the view it reads of the packed weights Wp[(tap * Cin + ci) * Coutp
// + co] (Cout padded with zeros to Coutp; packed once when the program is compiled).
//
// A convolution runs over (D, H, W) (conv2d: D = 1) with a kd x kh x kw kernel, strides and
// padding per axis: output position p = (oz, oy, ox) reads the input window whose corner is
// p * s - pad (zero padding outside the input).
//
// TRANSPOSED (set by the op): the k3 s2 p1 output_padding 1 ConvTranspose3d in gather form
// (spec §3.1) as 8 parity sub-convolutions, workgroup_id.z = image * 8 + parity, each over
// the input positions m: per axis an even output 2m takes tap 1 at input m, an odd output
// 2m + 1 takes tap 0 at m + 1 (when inside) and tap 2 at m, so no work is spent on taps that
// miss an integer input index; the result of position m is output voxel 2m + parity.
//!include common.wgsl

struct Params {
    cin: u32, d: u32, h: u32, w: u32,
    cout: u32, od: u32, oh: u32, ow: u32,
    kd: u32, kh: u32, kw: u32, taps: u32,
    sd: u32, sh: u32, sw: u32, coutp: u32,
    pd: u32, ph: u32, pw: u32, n_pix: u32,
    tiles_n: u32, tiles: u32, act: u32, alpha: f32,
    has_bias: u32, has_res: u32,
}

// Storage types of the bindings (type defines set by the op: f16 in f16 programs); every
// load converts to f32 and the accumulation is f32.
alias XT = f32;
alias WT = f32;
alias BT = f32;
alias RT = f32;
alias YT = f32;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> X: array<XT>;
@group(0) @binding(3) var<storage, read> Bias: array<BT>;
@group(0) @binding(4) var<storage, read> Res: array<RT>;
@group(0) @binding(5) var<storage, read_write> Y: array<YT>;

const TRANSPOSED: bool = false;

// The image of a workgroup's z index, and its parity (0 for a convolution).
fn conv_image(z: u32) -> u32 {
    if (TRANSPOSED) {
        return z / 8u;
    }
    return z;
}

fn conv_parity(z: u32) -> u32 {
    if (TRANSPOSED) {
        return z % 8u;
    }
    return 0u;
}

// Taps of parity `par`: all of the kernel's for a convolution, 1 to 8 when transposed.
fn conv_taps(par: u32) -> u32 {
    if (TRANSPOSED) {
        return (1u + par / 4u) * (1u + (par / 2u) % 2u) * (1u + par % 2u);
    }
    return P.taps;
}

// The input corner (z, y, x) of position p: for a convolution output voxel p's window corner,
// transposed input position p itself.
fn conv_corner(p: u32) -> vec3<i32> {
    if (TRANSPOSED) {
        return vec3<i32>(i32(p / P.w / P.h), i32((p / P.w) % P.h), i32(p % P.w));
    }
    return vec3<i32>(
        i32((p / P.ow / P.oh) * P.sd) - i32(P.pd),
        i32(((p / P.ow) % P.oh) * P.sh) - i32(P.ph),
        i32((p % P.ow) * P.sw) - i32(P.pw));
}

// A tap: its shift from the corner and its index in the kernel (the packed weights' tap).
struct ConvTap {
    shift: vec3<i32>,
    widx: u32,
}

// Tap j (0 or 1) of a transposed axis with output parity `par`: (kernel index, input offset).
fn axis_tap(par: u32, j: u32) -> vec2<u32> {
    if (par == 0u) {
        return vec2<u32>(1u, 0u);
    }
    if (j == 0u) {
        return vec2<u32>(0u, 1u);
    }
    return vec2<u32>(2u, 0u);
}

// Tap t of parity `par`, taps ordered (z, y, x) row-major.
fn conv_tap(t: u32, par: u32) -> ConvTap {
    if (TRANSPOSED) {
        let ny = 1u + (par / 2u) % 2u;
        let nx = 1u + par % 2u;
        let tz = axis_tap(par / 4u, t / (ny * nx));
        let ty = axis_tap((par / 2u) % 2u, (t / nx) % ny);
        let tx = axis_tap(par % 2u, t % nx);
        return ConvTap(vec3<i32>(i32(tz.y), i32(ty.y), i32(tx.y)), (tz.x * 3u + ty.x) * 3u + tx.x);
    }
    let khw = P.kh * P.kw;
    let a = t / khw;
    let r = t - a * khw;
    let b = r / P.kw;
    return ConvTap(vec3<i32>(i32(a), i32(b), i32(r - b * P.kw)), t);
}

// Offset of input voxel c in a channel plane, or -1 outside the input (zero padding).
fn conv_offset(c: vec3<i32>) -> i32 {
    if (c.x < 0 || c.x >= i32(P.d) || c.y < 0 || c.y >= i32(P.h) || c.z < 0 || c.z >= i32(P.w)) {
        return -1;
    }
    return (c.x * i32(P.h) + c.y) * i32(P.w) + c.z;
}

// Index in an output channel plane of position p of parity `par`.
fn conv_out(p: u32, par: u32) -> u32 {
    if (TRANSPOSED) {
        let mx = p % P.w;
        let my = (p / P.w) % P.h;
        let mz = p / P.w / P.h;
        return ((2u * mz + par / 4u) * P.oh + 2u * my + (par / 2u) % 2u) * P.ow + 2u * mx + par % 2u;
    }
    return p;
}

// The epilogue of output channel m at index i of image img's channel plane: + bias,
// + residual, then the activation. Channels past Cout (tile padding) are skipped.
fn conv_store(img: u32, m: u32, i: u32, acc: f32) {
    if (m >= P.cout) {
        return;
    }
    var v = acc;
    if (P.has_bias != 0u) {
        v += f32(Bias[m]);
    }
    let o = (img * P.cout + m) * (P.od * P.oh * P.ow) + i;
    if (P.has_res != 0u) {
        v += f32(Res[o]);
    }
    Y[o] = YT(activate(v, P.act, P.alpha));
}
