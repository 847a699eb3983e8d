// Elementwise ops over flat arrays. Bindings: 1 = X (first input), 2 = Y (output),
// 3 = Z (second input of `binary`).
//!include common.wgsl

struct Params {
    n: u32,
    act: u32,
    alpha: f32,
    // binary: 0 add, 1 sub, 2 mul; affine: scale and shift.
    op: u32,
    scale: f32,
    shift: f32,
}

// Storage types (type defines set by the op; f16 in f16 programs, and the two sides of
// ops::Cast): loads convert to f32, the arithmetic is f32, stores round once.
alias XT = f32;
alias YT = f32;
alias ZT = f32;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> X: array<XT>;
@group(0) @binding(2) var<storage, read_write> Y: array<YT>;
@group(0) @binding(3) var<storage, read> Z: array<ZT>;

const WG: u32 = 256u;

// y = act(x)
@compute @workgroup_size(WG)
fn unary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= P.n) {
        return;
    }
    Y[i] = YT(activate(f32(X[i]), P.act, P.alpha));
}

// Binary op codes: replaced by the preprocessor with ops::BinOp's (placeholders here).
const BIN_ADD: u32 = 0u;
const BIN_SUB: u32 = 0u;
const BIN_MUL: u32 = 0u;

// y = act(x op z)
@compute @workgroup_size(WG)
fn binary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= P.n) {
        return;
    }
    let a = f32(X[i]);
    let b = f32(Z[i]);
    var v: f32;
    switch P.op {
        case BIN_SUB: { v = a - b; }
        case BIN_MUL: { v = a * b; }
        case BIN_ADD, default: { v = a + b; }
    }
    Y[i] = YT(activate(v, P.act, P.alpha));
}

// y = scale * x + shift
@compute @workgroup_size(WG)
fn affine(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= P.n) {
        return;
    }
    Y[i] = YT(P.scale * f32(X[i]) + P.shift);
}
