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
// Enough for every block length <= 8192 (checked in events::gpu tests).
const MAX_LEAVES: u32 = 256u;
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

var<workgroup> leaf_sum: array<u32, MAX_LEAVES>;
var<workgroup> wg_n: u32;

// Walk the pairwise recursion tree of VALS[a .. a + n) depth first, leaves left to right.
// combine == false: compute leaf number `mine` into leaf_sum (one leaf per invocation);
// combine == true: add the leaf sums up the tree exactly like the recursion does.
fn walk(a: u32, n: u32, combine: bool, mine: u32) -> u32 {
    var st_a: array<u32, DEPTH>;
    var st_n: array<u32, DEPTH>;
    var st_left: array<u32, DEPTH>;
    var st_done: array<u32, DEPTH>;
    var sp = 1u;
    st_a[0] = a;
    st_n[0] = n;
    st_done[0] = 0u;
    var leaf = 0u;
    var val = 0u;
    var have = false;
    loop {
        if (!have) {
            let top = sp - 1u;
            let tn = st_n[top];
            if (tn <= LEAF) {
                if (combine) {
                    val = leaf_sum[min(leaf, MAX_LEAVES - 1u)];
                } else if (leaf == mine) {
                    leaf_sum[min(leaf, MAX_LEAVES - 1u)] = pw_leaf(st_a[top], tn);
                }
                leaf += 1u;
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
            let n2 = split(st_n[p]);
            if (sp >= DEPTH) {
                break;
            }
            st_a[sp] = st_a[p] + n2;
            st_n[sp] = st_n[p] - n2;
            st_done[sp] = 0u;
            sp += 1u;
        } else {
            if (combine) {
                val = f32_add(st_left[p], val);
            }
            sp -= 1u;
        }
    }
    return val;
}

// One workgroup per 8192-block of VALS[0 .. STATUS[7]).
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
    for (var k = lid; k < MAX_LEAVES; k += WG) {
        walk(start, len, false, k);
    }
    workgroupBarrier();
    if (lid == 0u) {
        BSUM[blk] = walk(start, len, true, 0u);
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
