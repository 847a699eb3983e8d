// Weight packing for the subgroup kernels (conv3d_sg.wgsl, convt3d_sg.wgsl): one invocation
// per packed element, zeros for the padding channels co >= cout.
//!include common.wgsl

struct Params {
    cin: u32, cout: u32, taps: u32, coutp: u32,
    n: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> W: array<f32>;
@group(0) @binding(2) var<storage, read_write> Wp: array<f32>;

// Conv3d weight [Cout, Cin, taps] -> Wp[k * coutp + co] with k = tap * cin + ci.
@compute @workgroup_size(256)
fn pack_conv(@builtin(local_invocation_index) lid: u32,
             @builtin(workgroup_id) wid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_wg(wid, nwg) * 256u + lid;
    if (i >= P.n) {
        return;
    }
    let k = i / P.coutp;
    let co = i - k * P.coutp;
    let tap = k / P.cin;
    let ci = k - tap * P.cin;
    var v = 0.0;
    if (co < P.cout) {
        v = W[(co * P.cin + ci) * P.taps + tap];
    }
    Wp[i] = v;
}

// ConvTranspose3d weight [Cin, Cout, 27] -> Wp[k * coutp + co] with k = tap * cin + ci.
@compute @workgroup_size(256)
fn pack_convt(@builtin(local_invocation_index) lid: u32,
              @builtin(workgroup_id) wid: vec3<u32>,
              @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_wg(wid, nwg) * 256u + lid;
    if (i >= P.n) {
        return;
    }
    let k = i / P.coutp;
    let co = i - k * P.coutp;
    let tap = k / P.cin;
    let ci = k - tap * P.cin;
    var v = 0.0;
    if (co < P.cout) {
        v = W[(ci * P.cout + co) * P.taps + tap];
    }
    Wp[i] = v;
}
