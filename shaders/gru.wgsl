// SepConvGRU gate math (ops::gru). zr = cat[z, r] (sigmoid already applied by the conv).
// Workgroups run along the pixels of one output row (n, c): wid.y = n * c_out + c.
//!include common.wgsl

const WG: u32 = 256u;

// ---- gru_rh: out = cat[r*h, x] -------------------------------------------------------------
struct RhParams {
    p: u32,       // pixels per channel
    ch: u32,      // hidden channels (zr has 2*ch)
    c_out: u32,   // ch + cx
    hc: u32,      // channels of the tensor holding h (hx: c_out, separate h: ch)
    xc: u32,      // channels of the tensor holding x (hx: c_out, separate x: cx)
    xoff: u32,    // first x channel in it (hx: ch, separate x: 0)
}

@group(0) @binding(0) var<uniform> RP: RhParams;
@group(0) @binding(1) var<storage, read> ZR: array<f32>;
@group(0) @binding(2) var<storage, read> Hs: array<f32>;
@group(0) @binding(3) var<storage, read> Xs: array<f32>;
@group(0) @binding(4) var<storage, read_write> Out: array<f32>;

@compute @workgroup_size(WG)
fn gru_rh(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let k = wid.x * WG + lid;
    if (k >= RP.p) {
        return;
    }
    let row = wid.y;
    let n = row / RP.c_out;
    let c = row - n * RP.c_out;
    var v: f32;
    if (c < RP.ch) {
        v = ZR[(n * 2u * RP.ch + RP.ch + c) * RP.p + k] * Hs[(n * RP.hc + c) * RP.p + k];
    } else {
        v = Xs[(n * RP.xc + RP.xoff + c - RP.ch) * RP.p + k];
    }
    Out[row * RP.p + k] = v;
}

// ---- gru_update: h' = (1-z)*h + z*q, optionally followed by x ------------------------------
struct UpdParams {
    p: u32,
    ch: u32,
    c_out: u32,   // ch (h' only) or chx (cat[h', x])
    chx: u32,     // channels of hx
}

@group(0) @binding(0) var<uniform> UP: UpdParams;
@group(0) @binding(1) var<storage, read> Z: array<f32>;
@group(0) @binding(2) var<storage, read> HX: array<f32>;
@group(0) @binding(3) var<storage, read> Q: array<f32>;
@group(0) @binding(4) var<storage, read_write> Hn: array<f32>;

@compute @workgroup_size(WG)
fn gru_update(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let k = wid.x * WG + lid;
    if (k >= UP.p) {
        return;
    }
    let row = wid.y;
    let n = row / UP.c_out;
    let c = row - n * UP.c_out;
    let hv = HX[(n * UP.chx + c) * UP.p + k];
    var v = hv;
    if (c < UP.ch) {
        let z = Z[(n * 2u * UP.ch + c) * UP.p + k];
        let q = Q[(n * UP.ch + c) * UP.p + k];
        v = (1.0 - z) * hv + z * q;
    }
    Hn[row * UP.p + k] = v;
}
