// Axis permutation (up to 6 dims): one invocation per output element; the source offset is
// the output multi-index dotted with the permuted input strides.
//!include common.wgsl

struct Params {
    n: u32,
    rank: u32,
    // Output dims (the permuted input dims) and the input stride of each output axis.
    d0: u32, d1: u32, d2: u32, d3: u32, d4: u32, d5: u32,
    s0: u32, s1: u32, s2: u32, s3: u32, s4: u32, s5: u32,
}

// Storage types (type defines set by the op: f16 in f16 programs); loads convert to f32.
alias XT = f32;
alias YT = f32;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> X: array<XT>;
@group(0) @binding(2) var<storage, read_write> Y: array<YT>;

const WG: u32 = 256u;

@compute @workgroup_size(WG)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let o = linear_wg(wid, nwg) * WG + lid;
    if (o >= P.n) {
        return;
    }
    let dims = array<u32, 6>(P.d0, P.d1, P.d2, P.d3, P.d4, P.d5);
    let strides = array<u32, 6>(P.s0, P.s1, P.s2, P.s3, P.s4, P.s5);
    var rem = o;
    var src = 0u;
    for (var k = 0u; k < P.rank; k++) {
        let a = P.rank - 1u - k;
        let i = rem % dims[a];
        rem = rem / dims[a];
        src += i * strides[a];
    }
    Y[o] = YT(X[src]);
}
