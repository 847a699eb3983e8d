// Voxel grid normalisation (spec §4.3), bit-exact with numpy 1.26 float32:
// nz = grid != 0; mean = f32(f64(sum) / n); inside std numpy divides the sum by n in float32,
// squares (v - that)^2 in float32, sums them the same way, var = f32(f64(ssq) / n) and
// std = sqrt(var); then grid[nz] = (grid[nz] - mean) / std (float32; 0 when std == 0).
// np.sum of a contiguous float32 array = sequential float32 sum of the pairwise sums of its
// 8192-element blocks (pairwise_sum: < 8 values in order, <= 128 with 8 accumulators, longer
// runs split at n/2 rounded down to a multiple of 8). All float arithmetic is softfloat.wgsl.
//!include common.wgsl
//!include softfloat.wgsl

struct Params {
    ncell: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
// Float32 bit patterns of the grid, normalised in place at the end.
@group(0) @binding(1) var<storage, read_write> GRID: array<u32>;
// Non-zero flags, scanned into compact indices (ncell + 1 entries).
@group(0) @binding(2) var<storage, read_write> FLAGS: array<u32>;
// The non-zero values in order, later their squared deviations.
@group(0) @binding(3) var<storage, read_write> VALS: array<u32>;
// Pairwise sums of the 8192-blocks.
@group(0) @binding(4) var<storage, read_write> BSUM: array<u32>;
// STATUS[7] = number of non-zero cells, [8] mean, [9] std, [10] the float32 mean of _var.
@group(0) @binding(5) var<storage, read_write> STATUS: array<u32>;

const WG: u32 = 256u;
const NP_BLOCK: u32 = 8192u;
const LEAF: u32 = 128u;
// Leaf slots (8192 / 64) and the recursion depth bound (checked in events::gpu tests).
const MAX_SLOTS: u32 = 128u;
const DEPTH: u32 = 16u;

@compute @workgroup_size(WG)
fn nz_flags(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let c = linear_wg(wid, nwg) * WG + lid;
    if (c >= P.ncell) {
        return;
    }
    FLAGS[c] = select(0u, 1u, !f32_is0(GRID[c]));
}

@compute @workgroup_size(WG)
fn compact(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let c = linear_wg(wid, nwg) * WG + lid;
    if (c >= P.ncell) {
        return;
    }
    let g = GRID[c];
    if (!f32_is0(g)) {
        VALS[FLAGS[c]] = g;
    }
}

// numpy's pairwise_sum of VALS[a .. a + n) for n <= 128.
fn pw_leaf(a: u32, n: u32) -> u32 {
    if (n < 8u) {
        var r = 0u;
        for (var i = 0u; i < n; i++) {
            r = f32_add(r, VALS[a + i]);
        }
        return r;
    }
//!for q in 0..8
    var r{q} = VALS[a + {q}u];
//!end
    var i = 8u;
    let lim = n - n % 8u;
    while (i < lim) {
//!for q in 0..8
        r{q} = f32_add(r{q}, VALS[a + i + {q}u]);
//!end
        i += 8u;
    }
    var res = f32_add(f32_add(f32_add(r0, r1), f32_add(r2, r3)), f32_add(f32_add(r4, r5), f32_add(r6, r7)));
    while (i < n) {
        res = f32_add(res, VALS[a + i]);
        i += 1u;
    }
    return res;
}

fn split(n: u32) -> u32 {
    let h = n / 2u;
    return h - h % 8u;
}

// Slot k holds the sum of the leaf that contains position 64k of the block (every leaf of a
// split block has 64 to 128 values, so each leaf has exactly one such slot: the first
// multiple of 64 at or after its start).
var<workgroup> leaf_sum: array<u32, MAX_SLOTS>;
var<workgroup> wg_n: u32;

// The leaf (start, length) of the pairwise tree of a block of n values that holds position q.
fn leaf_of(n: u32, q: u32) -> vec2<u32> {
    var a = 0u;
    var len = n;
    loop {
        if (len <= LEAF) {
            break;
        }
        let n2 = split(len);
        if (q < a + n2) {
            len = n2;
        } else {
            a += n2;
            len -= n2;
        }
    }
    return vec2<u32>(a, len);
}

// Add the leaf sums up the pairwise tree of a block of n values, exactly like the recursion
// (depth first, left + right), with an explicit stack.
fn combine(n: u32) -> u32 {
    var st_a: array<u32, DEPTH>;
    var st_n: array<u32, DEPTH>;
    var st_left: array<u32, DEPTH>;
    var st_done: array<u32, DEPTH>;
    var sp = 1u;
    st_a[0] = 0u;
    st_n[0] = n;
    st_done[0] = 0u;
    var val = 0u;
    var have = false;
    loop {
        if (!have) {
            let top = sp - 1u;
            let tn = st_n[top];
            if (tn <= LEAF) {
                val = leaf_sum[min((st_a[top] + 63u) / 64u, MAX_SLOTS - 1u)];
                have = true;
                sp -= 1u;
            } else {
                if (sp >= DEPTH) {
                    break;
                }
                st_a[sp] = st_a[top];
                st_n[sp] = split(tn);
                st_done[sp] = 0u;
                sp += 1u;
                continue;
            }
        }
        // Hand val (a finished subtree) to its parent.
        if (sp == 0u) {
            break;
        }
        let p = sp - 1u;
        if (st_done[p] == 0u) {
            st_done[p] = 1u;
            st_left[p] = val;
            have = false;
            if (sp >= DEPTH) {
                break;
            }
            let n2 = split(st_n[p]);
            st_a[sp] = st_a[p] + n2;
            st_n[sp] = st_n[p] - n2;
            st_done[sp] = 0u;
            sp += 1u;
        } else {
            val = f32_add(st_left[p], val);
            sp -= 1u;
        }
    }
    return val;
}

// One workgroup per 8192-block of VALS[0 .. STATUS[7]): the leaves in parallel, then one
// invocation combines them.
@compute @workgroup_size(WG)
fn block_sums(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    // Every entry point reads P so that binding 0 is part of its layout.
    _ = P.ncell;
    if (lid == 0u) {
        wg_n = STATUS[7];
    }
    let n = workgroupUniformLoad(&wg_n);
    let blk = linear_wg(wid, nwg);
    let start = blk * NP_BLOCK;
    if (start >= n) {
        return;
    }
    let len = min(NP_BLOCK, n - start);
    let q = lid * 64u;
    if (q < len && lid < MAX_SLOTS) {
        let lf = leaf_of(len, q);
        if (lf.x + 64u > q) {
            leaf_sum[lid] = pw_leaf(start + lf.x, lf.y);
        }
    }
    workgroupBarrier();
    if (lid == 0u) {
        BSUM[blk] = combine(len);
    }
}

// Sequential float32 sum of the block sums.
fn total() -> u32 {
    let n = STATUS[7];
    let nb = (n + NP_BLOCK - 1u) / NP_BLOCK;
    var s = 0u;
    for (var b = 0u; b < nb; b++) {
        s = f32_add(s, BSUM[b]);
    }
    return s;
}

@compute @workgroup_size(1)
fn stats_mean() {
    _ = P.ncell;
    let n = STATUS[7];
    if (n == 0u) {
        STATUS[8] = 0u;
        STATUS[10] = 0u;
        return;
    }
    let s = total();
    STATUS[8] = f32_from_f64(f64_div(f64_from_f32(s), f64_from_u32(n)));
    STATUS[10] = f32_div(s, f32_from_u32(n));
}

@compute @workgroup_size(WG)
fn squares(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_wg(wid, nwg) * WG + lid;
    if (i >= min(STATUS[7], P.ncell)) {
        return;
    }
    let d = f32_sub(VALS[i], STATUS[10]);
    VALS[i] = f32_mul(d, d);
}

@compute @workgroup_size(1)
fn stats_std() {
    _ = P.ncell;
    let n = STATUS[7];
    if (n == 0u) {
        STATUS[9] = 0u;
        return;
    }
    let var_ = f32_from_f64(f64_div(f64_from_f32(total()), f64_from_u32(n)));
    STATUS[9] = f32_sqrt(var_);
}

@compute @workgroup_size(WG)
fn normalize(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let c = linear_wg(wid, nwg) * WG + lid;
    if (c >= P.ncell) {
        return;
    }
    let g = GRID[c];
    if (f32_is0(g)) {
        return;
    }
    let sd = STATUS[9];
    if (f32_is0(sd)) {
        GRID[c] = 0u;
    } else {
        GRID[c] = f32_div(f32_sub(g, STATUS[8]), sd);
    }
}
