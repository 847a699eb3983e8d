// Exclusive prefix sum of u32 values, in place, in three steps (driven by gpu::scan):
// `scan_blocks` scans each block of BLOCK = 4·WG values and writes the block total to S;
// S is scanned the same way (recursively); `scan_add` adds S[block] to the block's values.
//!include common.wgsl

struct Params {
    n: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read_write> X: array<u32>;
@group(0) @binding(2) var<storage, read_write> S: array<u32>;

const WG: u32 = 256u;
const BLOCK: u32 = 1024u;

var<workgroup> part: array<u32, WG>;

fn load(i: u32) -> u32 {
    return select(0u, X[i], i < P.n);
}

@compute @workgroup_size(WG)
fn scan_blocks(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let blk = linear_wg(wid, nwg);
    let base = blk * BLOCK + lid * 4u;
    let a0 = load(base);
    let a1 = load(base + 1u);
    let a2 = load(base + 2u);
    let a3 = load(base + 3u);
    let tot = a0 + a1 + a2 + a3;
    // Hillis-Steele inclusive scan of the per-invocation totals.
    part[lid] = tot;
    workgroupBarrier();
    for (var off = 1u; off < WG; off = off * 2u) {
        let v = select(0u, part[select(0u, lid - off, lid >= off)], lid >= off);
        workgroupBarrier();
        part[lid] = part[lid] + v;
        workgroupBarrier();
    }
    let excl = part[lid] - tot;
    if (base < P.n) {
        X[base] = excl;
    }
    if (base + 1u < P.n) {
        X[base + 1u] = excl + a0;
    }
    if (base + 2u < P.n) {
        X[base + 2u] = excl + a0 + a1;
    }
    if (base + 3u < P.n) {
        X[base + 3u] = excl + a0 + a1 + a2;
    }
    if (lid == WG - 1u) {
        S[blk] = part[lid];
    }
}

@compute @workgroup_size(WG)
fn scan_add(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let blk = linear_wg(wid, nwg);
    let add = S[blk];
    let base = blk * BLOCK + lid * 4u;
    for (var k = 0u; k < 4u; k++) {
        if (base + k < P.n) {
            X[base + k] = X[base + k] + add;
        }
    }
}
