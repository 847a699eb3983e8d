// Strided row copy for concat / slice along one axis: with a tensor viewed as
// [outer, rows], copies `outer` rows of `row` values:
//   Y[dst_off + o * dst_row + j] = X[src_off + o * src_row + j],  o < outer, j < row.
// One invocation per copied value; consecutive invocations touch consecutive addresses.
//!include common.wgsl

struct Params {
    total: u32,    // outer * row
    row: u32,
    src_row: u32,
    src_off: u32,
    dst_row: u32,
    dst_off: u32,
}

// Storage types (type defines set by the op: f16 in f16 programs); loads convert to f32.
alias XT = f32;
alias YT = f32;

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> X: array<XT>;
@group(0) @binding(2) var<storage, read_write> Y: array<YT>;

const WG: u32 = 256u;

@compute @workgroup_size(WG)
fn copy_rows(@builtin(local_invocation_index) lid: u32,
             @builtin(workgroup_id) wid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_wg(wid, nwg) * WG + lid;
    if (i >= P.total) {
        return;
    }
    let o = i / P.row;
    let j = i - o * P.row;
    Y[P.dst_off + o * P.dst_row + j] = YT(X[P.src_off + o * P.src_row + j]);
}
