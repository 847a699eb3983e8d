// Exclusive prefix sum of u32 values, in place, in three steps (driven by gpu::scan_exclusive):
// `scan_blocks` scans each block of BLOCK = PER·WG values and writes the block total to S;
// S is scanned the same way (recursively); `scan_add` adds S[block] to the block's values.
// Loads and stores are coalesced through workgroup memory; each invocation scans PER
// consecutive values of the tile in registers.
//!include common.wgsl

struct Params {
    n: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read_write> X: array<u32>;
@group(0) @binding(2) var<storage, read_write> S: array<u32>;

const WG: u32 = 256u;
const PER: u32 = 8u;
const BLOCK: u32 = 2048u;

var<workgroup> tile: array<u32, BLOCK>;
var<workgroup> part: array<u32, WG>;
var<workgroup> group: array<u32, 16>;

@compute @workgroup_size(WG)
fn scan_blocks(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let blk = linear_wg(wid, nwg);
    let base = blk * BLOCK;
//!for k in 0..PER
    tile[{k}u * WG + lid] = select(0u, X[min(base + {k}u * WG + lid, P.n - 1u)], base + {k}u * WG + lid < P.n);
//!end
    workgroupBarrier();
    let o = lid * PER;
//!for k in 0..PER
    let a{k} = tile[o + {k}u];
//!end
    let tot = a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7;
    // Exclusive prefix of the per-invocation totals in two levels of 16 (four barriers in
    // all: barriers dominate on CPU implementations such as lavapipe).
    part[lid] = tot;
    workgroupBarrier();
    if (lid < 16u) {
        var g = 0u;
//!for k in 0..16
        g += part[lid * 16u + {k}u];
//!end
        group[lid] = g;
    }
    workgroupBarrier();
    var acc = 0u;
    let gi = lid >> 4u;
    for (var k = 0u; k < gi; k++) {
        acc += group[k];
    }
    for (var k = gi << 4u; k < lid; k++) {
        acc += part[k];
    }
//!for k in 0..PER
    tile[o + {k}u] = acc;
    acc += a{k};
//!end
    workgroupBarrier();
//!for k in 0..PER
    if (base + {k}u * WG + lid < P.n) {
        X[base + {k}u * WG + lid] = tile[{k}u * WG + lid];
    }
//!end
    if (lid == WG - 1u) {
        // acc is now this invocation's inclusive prefix: the block total.
        S[blk] = acc;
    }
}

@compute @workgroup_size(WG)
fn scan_add(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let blk = linear_wg(wid, nwg);
    let add = S[blk];
    let base = blk * BLOCK;
//!for k in 0..PER
    if (base + {k}u * WG + lid < P.n) {
        X[base + {k}u * WG + lid] += add;
    }
//!end
}
