// Voxel grid accumulation (spec §4.3), bit-exact with numpy's np.add.at: every cell receives
// f32(f64(acc) + v) for its contributions in event order, all left-bin contributions before
// the right-bin ones. Events are bucketed by pixel in event order (counts and offsets here,
// the stable radix sort of ev_sort.wgsl), and one invocation per pixel replays its events
// with the float64 arithmetic emulated exactly (softfloat.wgsl). The replay runs in chunks
// of CHUNK steps per dispatch (accumulators kept in GRID between chunks), because lavapipe
// stops any invocation after 65,535 loop iterations.
// Indices jv are relative to the voxel window (its first uploaded event is V0 of the range
// that PIX and PS cover).
//!include common.wgsl
//!include softfloat.wgsl

struct Params {
    nv: u32,
    v0: u32,
    npix: u32,
    // Replay: first step of this chunk.
    step0: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> PIX: array<u32>;
// Times of the voxel window as i64 (low word, high word).
@group(0) @binding(2) var<storage, read> TS: array<u32>;
@group(0) @binding(3) var<storage, read> PS: array<u32>;
// Per-pixel event counts.
@group(0) @binding(4) var<storage, read_write> CNT: array<atomic<u32>>;
// Event indices sorted by pixel, in event order within a pixel.
@group(0) @binding(5) var<storage, read> BUCKET: array<u32>;
// Per event: left bin ti, then f64 v_left = pol·(1 - dt), f64 v_right = pol·dt.
@group(0) @binding(6) var<storage, read_write> WT: array<u32>;
// STATUS[1]: first unsorted event; [2], [3]: first and last kept event of the window;
// [11]: the largest number of events at one pixel.
@group(0) @binding(7) var<storage, read_write> STATUS: array<atomic<u32>>;
// Bucket offsets (exclusive prefix sum of the counts, npix + 1 entries).
@group(0) @binding(8) var<storage, read> OFF: array<u32>;
// [5, H, W] float32 bit patterns.
@group(0) @binding(9) var<storage, read_write> GRID: array<u32>;

const WG: u32 = 256u;
const NONE: u32 = 0xffffffffu;
const BINS: u32 = 5u;
// Replay steps (one contribution each) per invocation and dispatch.
const CHUNK: u32 = 16384u;

fn t_at(jv: u32) -> vec2<u32> {
    return vec2<u32>(TS[2u * jv], TS[2u * jv + 1u]);
}

// Signed 64-bit a < b.
fn i64_lt(a: vec2<u32>, b: vec2<u32>) -> bool {
    let ah = bitcast<i32>(a.y);
    let bh = bitcast<i32>(b.y);
    return ah < bh || (ah == bh && a.x < b.x);
}

var<workgroup> w_first: atomic<u32>;
var<workgroup> w_last: atomic<u32>;
var<workgroup> w_most: atomic<u32>;
var<workgroup> w_unsorted: atomic<u32>;

// Per-pixel counts, plus the first/last kept event, the largest count and the first time
// decrease; those four are reduced in the workgroup first (one global atomic each per
// workgroup instead of per event: a single address hit by every event serialises).
@compute @workgroup_size(WG)
fn vox_count(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let jv = linear_wg(wid, nwg) * WG + lid;
    if (lid == 0u) {
        atomicStore(&w_first, NONE);
        atomicStore(&w_last, 0u);
        atomicStore(&w_most, 0u);
        atomicStore(&w_unsorted, NONE);
    }
    workgroupBarrier();
    if (jv < P.nv) {
        if (jv > 0u && i64_lt(t_at(jv), t_at(jv - 1u))) {
            atomicMin(&w_unsorted, jv);
        }
        let pix = PIX[P.v0 + jv];
        if (pix != NONE) {
            atomicMax(&w_most, atomicAdd(&CNT[pix], 1u) + 1u);
            atomicMin(&w_first, jv);
            atomicMax(&w_last, jv + 1u);
        }
    }
    workgroupBarrier();
    if (lid == 0u) {
        let f = atomicLoad(&w_first);
        if (f != NONE) {
            atomicMin(&STATUS[2], f);
            atomicMax(&STATUS[3], atomicLoad(&w_last) - 1u);
            atomicMax(&STATUS[11], atomicLoad(&w_most));
        }
        let u = atomicLoad(&w_unsorted);
        if (u != NONE) {
            atomicMin(&STATUS[1], u);
        }
    }
}

// ts = 4·(t - t0) / ΔT in float64 (ΔT = t1 - t0 of the kept events, 1 if 0), ti = trunc(ts),
// dt = ts - ti. Integer differences equal numpy's float64 ones while |t| < 2^53 µs.
@compute @workgroup_size(WG)
fn vox_weights(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let jv = linear_wg(wid, nwg) * WG + lid;
    if (jv >= P.nv) {
        return;
    }
    let j = P.v0 + jv;
    if (PIX[j] == NONE) {
        return;
    }
    let t0 = t_at(atomicLoad(&STATUS[2]));
    let t1 = t_at(atomicLoad(&STATUS[3]));
    let d = u64_sub(t_at(jv), t0);
    var span = u64_sub(t1, t0);
    if (u64_is0(span)) {
        span = vec2<u32>(1u, 0u);
    }
    let ts = f64_div(f64_from_u64(u64_shl(d, 2u)), f64_from_u64(span));
    let ti = f64_trunc_mag(ts).x;
    let dt = f64_sub(ts, f64_from_u32(ti));
    var vl = f64_sub(vec2<u32>(0u, 0x3ff00000u), dt);
    var vr = dt;
    if (((PS[j >> 2u] >> ((j & 3u) * 8u)) & 0xffu) == 0u) {
        vl = f64_neg(vl);
        vr = f64_neg(vr);
    }
    let o = jv * 5u;
    WT[o] = ti;
    WT[o + 1u] = vl.x;
    WT[o + 2u] = vl.y;
    WT[o + 3u] = vr.x;
    WT[o + 4u] = vr.y;
}

fn pick(b: u32, a0: u32, a1: u32, a2: u32, a3: u32, a4: u32) -> u32 {
    return select(select(select(select(a4, a3, b == 3u), a2, b == 2u), a1, b == 1u), a0, b == 0u);
}

// Steps 0 .. K-1 of a pixel with K events add the left contributions, K .. 2K-1 the right
// ones; this dispatch does steps [step0, step0 + CHUNK).
@compute @workgroup_size(WG)
fn vox_replay(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let p = linear_wg(wid, nwg) * WG + lid;
    if (p >= P.npix) {
        return;
    }
    let start = OFF[p];
    let k_ev = OFF[p + 1u] - start;
    let lo = P.step0;
    let hi = min(lo + CHUNK, 2u * k_ev);
    if (lo > 0u && lo >= hi) {
        return;
    }
    // Five float32 accumulators (bit patterns): +0, or the previous chunk's values.
    var a0 = 0u;
    var a1 = 0u;
    var a2 = 0u;
    var a3 = 0u;
    var a4 = 0u;
    if (lo > 0u) {
        a0 = GRID[p];
        a1 = GRID[P.npix + p];
        a2 = GRID[2u * P.npix + p];
        a3 = GRID[3u * P.npix + p];
        a4 = GRID[4u * P.npix + p];
    }
    for (var s = lo; s < hi; s++) {
        let right = select(0u, 1u, s >= k_ev);
        let o = BUCKET[start + s - right * k_ev] * 5u;
        let b = WT[o] + right;
        if (b < BINS) {
            let v = vec2<u32>(WT[o + 1u + 2u * right], WT[o + 2u + 2u * right]);
            let nv = f32_add_f64(pick(b, a0, a1, a2, a3, a4), v);
            a0 = select(a0, nv, b == 0u);
            a1 = select(a1, nv, b == 1u);
            a2 = select(a2, nv, b == 2u);
            a3 = select(a3, nv, b == 3u);
            a4 = select(a4, nv, b == 4u);
        }
    }
    GRID[p] = a0;
    GRID[P.npix + p] = a1;
    GRID[2u * P.npix + p] = a2;
    GRID[3u * P.npix + p] = a3;
    GRID[4u * P.npix + p] = a4;
}
