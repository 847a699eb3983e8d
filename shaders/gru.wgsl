// SepConvGRU gate math (ops::gru). zr = cat[z, r] (sigmoid already applied by the conv).
// One invocation per output element (or per 4 consecutive ones in the *4 entries, used when
// the plane size is a multiple of 4: one vec4 load per lane instead of four); wid.x along the
// pixels of one output channel plane, wid.y = channel, wid.z = n: no integer division (lavapipe
// scalarises vector divisions). P.p counts elements (vec4s in the *4 entries) per plane.
//!include common.wgsl

const WG: u32 = 256u;

// Storage types of bindings 1 to 4 (type defines set by the ops; in f16 programs the gates
// zr and q and gru_rh's output are f16, the hidden state f32): loads convert to f32.
alias AT = f32;
alias BT = f32;
alias CT = f32;
alias OT = f32;

// ---- gru_rh: out = cat[r*h, x] -------------------------------------------------------------
struct RhParams {
    p: u32,       // pixels (or vec4s) per channel
    ch: u32,      // hidden channels (zr has 2*ch)
    c_out: u32,   // ch + cx
    hc: u32,      // channels of the tensor holding h (hx: c_out, separate h: ch)
    xc: u32,      // channels of the tensor holding x (hx: c_out, separate x: cx)
    xoff: u32,    // first x channel in it (hx: ch, separate x: 0)
}

@group(0) @binding(0) var<uniform> RP: RhParams;
@group(0) @binding(1) var<storage, read> ZR: array<AT>;
@group(0) @binding(2) var<storage, read> Hs: array<BT>;
@group(0) @binding(3) var<storage, read> Xs: array<CT>;
@group(0) @binding(4) var<storage, read_write> Out: array<OT>;

@compute @workgroup_size(WG)
fn gru_rh(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let k = wid.x * WG + lid;
    if (k >= RP.p) {
        return;
    }
    let c = wid.y;
    let n = wid.z;
    var v: f32;
    if (c < RP.ch) {
        v = f32(ZR[(n * 2u * RP.ch + RP.ch + c) * RP.p + k]) * f32(Hs[(n * RP.hc + c) * RP.p + k]);
    } else {
        v = f32(Xs[(n * RP.xc + RP.xoff + c - RP.ch) * RP.p + k]);
    }
    Out[(n * RP.c_out + c) * RP.p + k] = OT(v);
}

@group(0) @binding(1) var<storage, read> ZR4: array<vec4<AT>>;
@group(0) @binding(2) var<storage, read> Hs4: array<vec4<BT>>;
@group(0) @binding(3) var<storage, read> Xs4: array<vec4<CT>>;
@group(0) @binding(4) var<storage, read_write> Out4: array<vec4<OT>>;

@compute @workgroup_size(WG)
fn gru_rh4(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let k = wid.x * WG + lid;
    if (k >= RP.p) {
        return;
    }
    let c = wid.y;
    let n = wid.z;
    var v: vec4<f32>;
    if (c < RP.ch) {
        v = vec4<f32>(ZR4[(n * 2u * RP.ch + RP.ch + c) * RP.p + k]) * vec4<f32>(Hs4[(n * RP.hc + c) * RP.p + k]);
    } else {
        v = vec4<f32>(Xs4[(n * RP.xc + RP.xoff + c - RP.ch) * RP.p + k]);
    }
    Out4[(n * RP.c_out + c) * RP.p + k] = vec4<OT>(v);
}

// ---- gru_update: h' = (1-z)*h + z*q, optionally followed by x ------------------------------
struct UpdParams {
    p: u32,
    ch: u32,
    c_out: u32,   // ch (h' only) or chx (cat[h', x])
    chx: u32,     // channels of hx
}

@group(0) @binding(0) var<uniform> UP: UpdParams;
@group(0) @binding(1) var<storage, read> Z: array<AT>;
@group(0) @binding(2) var<storage, read> HX: array<BT>;
@group(0) @binding(3) var<storage, read> Q: array<CT>;
@group(0) @binding(4) var<storage, read_write> Hn: array<OT>;

@compute @workgroup_size(WG)
fn gru_update(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let k = wid.x * WG + lid;
    if (k >= UP.p) {
        return;
    }
    let c = wid.y;
    let n = wid.z;
    let hv = f32(HX[(n * UP.chx + c) * UP.p + k]);
    var v = hv;
    if (c < UP.ch) {
        let z = f32(Z[(n * 2u * UP.ch + c) * UP.p + k]);
        let q = f32(Q[(n * UP.ch + c) * UP.p + k]);
        v = (1.0 - z) * hv + z * q;
    }
    Hn[(n * UP.c_out + c) * UP.p + k] = OT(v);
}

@group(0) @binding(1) var<storage, read> Z4: array<vec4<AT>>;
@group(0) @binding(2) var<storage, read> HX4: array<vec4<BT>>;
@group(0) @binding(3) var<storage, read> Q4: array<vec4<CT>>;
@group(0) @binding(4) var<storage, read_write> Hn4: array<vec4<OT>>;

@compute @workgroup_size(WG)
fn gru_update4(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let k = wid.x * WG + lid;
    if (k >= UP.p) {
        return;
    }
    let c = wid.y;
    let n = wid.z;
    let hv = vec4<f32>(HX4[(n * UP.chx + c) * UP.p + k]);
    var v = hv;
    if (c < UP.ch) {
        let z = vec4<f32>(Z4[(n * 2u * UP.ch + c) * UP.p + k]);
        let q = vec4<f32>(Q4[(n * UP.ch + c) * UP.p + k]);
        v = (1.0 - z) * hv + z * q;
    }
    Hn4[(n * UP.c_out + c) * UP.p + k] = vec4<OT>(v);
}
