// ConvTranspose3d (k=3, s=2, p=1, output_padding=1) with subgroup broadcasts, used where the
// adapter has subgroups of at least 8 lanes (convt3d.wgsl is the portable kernel). Same
// gather form as convt3d.wgsl: 8 parity sub-convolutions (workgroup_id.z = image * 8 +
// parity), each over the input positions m with 1..8 taps (per axis: even output 2m takes
// tap 1 at input m; odd output 2m+1 takes tap 0 at m+1 if m+1 < n, and tap 2 at m).
//
// Same scheme as conv3d_sg.wgsl: an invocation computes BM output channels of one output
// voxel; per k = (tap, ci) lane l loads a vec4 of packed weights (conv3d_pack.wgsl
// `pack_convt`: Wp[(tap * Cin + ci) * coutp + co]) and its input value, and the weights reach
// every lane by subgroupBroadcast.
// Epilogue: + bias, + residual, activation.
//!include common.wgsl

struct Params {
    cin: u32, d: u32, h: u32, w: u32,
    cout: u32,
    n_pix: u32, tiles_n: u32, tiles: u32,
    act: u32, alpha: f32, has_bias: u32, has_res: u32,
    coutp: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> Wp: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> Bias: array<f32>;
@group(0) @binding(4) var<storage, read> Res: array<f32>;
@group(0) @binding(5) var<storage, read_write> Y: array<f32>;

// Output channels per invocation, BM = 4 * BQ (8, 16 or 32), and invocations per workgroup.
const BQ: u32 = 8u;
const BM: u32 = 4u * BQ;
const NT: u32 = 64u;

// Epilogue for output channel m at output index o (row stride n): + bias, + residual,
// activation; channels past Cout are skipped.
fn store(m: u32, o: u32, n: u32, v0: f32) {
    if (m >= P.cout) {
        return;
    }
    var v = v0;
    if (P.has_bias != 0u) {
        v += Bias[m];
    }
    let i = o + m * n;
    if (P.has_res != 0u) {
        v += Res[i];
    }
    Y[i] = activate(v, P.act, P.alpha);
}

// Tap j (0 or 1) of an axis with output parity `par`: (kernel index, input offset).
fn axis_tap(par: u32, j: u32) -> vec2<u32> {
    if (par == 0u) {
        return vec2<u32>(1u, 0u);
    }
    if (j == 0u) {
        return vec2<u32>(0u, 1u);
    }
    return vec2<u32>(2u, 0u);
}

@compute @workgroup_size(NT)
fn main(@builtin(local_invocation_index) lid: u32,
        @builtin(subgroup_invocation_id) sid: u32,
        @builtin(workgroup_id) wid: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>) {
    let tile = linear_wg(wid, nwg);
    if (tile >= P.tiles) {
        return;
    }
    let img = wid.z / 8u;
    let par = wid.z % 8u;
    let pz = par / 4u;
    let py = (par / 2u) % 2u;
    let px = par % 2u;
    let ny = 1u + py;
    let nx = 1u + px;
    let taps = (1u + pz) * ny * nx;

    let m0 = (tile / P.tiles_n) * BM;
    let pp = (tile % P.tiles_n) * NT + lid;
    let hw = P.h * P.w;
    let dhw = P.d * hw;
    let x_base = img * P.cin * dhw;
    let wl = m0 / 4u + sid % BQ;
    let wrow = P.coutp / 4u;

    let live = pp < P.n_pix;
    let mx = pp % P.w;
    let t = pp / P.w;
    let my = t % P.h;
    let mz = t / P.h;

    // Channels m0 + 4q .. 4q+3 in acc{q}: straight-line code with vector registers (lavapipe
    // keeps local arrays indexed in loops in memory).
//!for q in 0..BQ
    var acc{q} = vec4<f32>(0.0);
//!end

    for (var tap = 0u; tap < taps; tap++) {
        let tz = axis_tap(pz, tap / (ny * nx));
        let ty = axis_tap(py, (tap / nx) % ny);
        let tx = axis_tap(px, tap % nx);
        let widx = (tz.x * 3u + ty.x) * 3u + tx.x;
        let iz = mz + tz.y;
        let iy = my + ty.y;
        let ix = mx + tx.y;
        let ok = live && iz < P.d && iy < P.h && ix < P.w;
        // Taps outside the input read element 0 (in bounds) and use 0.
        var xo = select(0u, x_base + iz * hw + iy * P.w + ix, ok);
        let step = select(0u, dhw, ok);
        var wk = widx * P.cin * wrow + wl;
        for (var ci = 0u; ci < P.cin; ci++) {
            let xv = select(0.0, X[xo], ok);
            xo += step;
            let wv = Wp[wk];
            wk += wrow;
            let xx = vec4<f32>(xv);
//!for q in 0..BQ
            acc{q} = fma(subgroupBroadcast(wv, {q}u), xx, acc{q});
//!end
        }
    }

    if (!live) {
        return;
    }
    // Output voxel of input position m for this parity: (2mz + pz, 2my + py, 2mx + px).
    let o_vox = 8u * dhw;
    let vox = ((2u * mz + pz) * 2u * P.h + 2u * my + py) * 2u * P.w + 2u * mx + px;
    let y_base = img * P.cout * o_vox + vox;
//!for q in 0..BQ
    store(m0 + {q}u * 4u, y_base, o_vox, acc{q}.x);
    store(m0 + {q}u * 4u + 1u, y_base, o_vox, acc{q}.y);
    store(m0 + {q}u * 4u + 2u, y_base, o_vox, acc{q}.z);
    store(m0 + {q}u * 4u + 3u, y_base, o_vox, acc{q}.w);
//!end
}
