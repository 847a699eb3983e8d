// Mixed-density event stack (spec §4.2): level k of a pixel is the polarity of the latest
// event at that pixel among compact indices [s_k, N), 0 if none. `stack_last` takes the
// latest event per pixel with an atomicMax on (event index + 1) — order-independent, so
// exact. `thresholds` turns s_k into raw event indices (the raw index of compact index s_k
// of the stack window, found from the tile counts of ev_rectify.wgsl), so that
// `stack_write` compares raw indices: level k is set when the latest event is at or after
// that raw index. Event indices are relative to the uploaded range; the stack window is
// [s0, n), the voxel window [v0, n).
//!include common.wgsl

struct Params {
    n: u32,
    s0: u32,
    npix: u32,
    v0: u32,
    ntiles: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> PIX: array<u32>;
@group(0) @binding(2) var<storage, read_write> LAST: array<atomic<u32>>;
// Exclusive prefix sum of the kept events per tile of TILE events (ntiles + 1 entries).
@group(0) @binding(3) var<storage, read> TILEPFX: array<u32>;
// Polarities, one byte per event (0 = OFF), packed 4 per word.
@group(0) @binding(4) var<storage, read> PS: array<u32>;
// [H, W, 10] float32.
@group(0) @binding(5) var<storage, read_write> OUT: array<f32>;
// STATUS[4] kept events before the stack window, [5] before the voxel window, [6] in all;
// [16 + k] the raw index where stack level k starts.
@group(0) @binding(6) var<storage, read_write> STATUS: array<u32>;

const WG: u32 = 256u;
const NONE: u32 = 0xffffffffu;
// Events per tile count of ev_rectify.wgsl.
const TILE: u32 = 1024u;

// Kept events among raw indices [0, j).
fn kept_before(j: u32) -> u32 {
    let t = j / TILE;
    var c = TILEPFX[t];
    for (var i = t * TILE; i < j; i++) {
        c += select(0u, 1u, PIX[i] != NONE);
    }
    return c;
}

// Raw index of the kept event with compact index c (c < number of kept events).
fn raw_of(c: u32) -> u32 {
    // Last tile whose exclusive prefix is <= c.
    var lo = 0u;
    var hi = P.ntiles;
    while (hi - lo > 1u) {
        let mid = (lo + hi) / 2u;
        if (TILEPFX[mid] <= c) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    var left = c - TILEPFX[lo];
    var i = lo * TILE;
    let end = min(i + TILE, P.n);
    for (; i < end; i++) {
        if (PIX[i] != NONE) {
            if (left == 0u) {
                return i;
            }
            left -= 1u;
        }
    }
    return NONE;
}

@compute @workgroup_size(16)
fn thresholds(@builtin(local_invocation_index) lid: u32) {
    let base = kept_before(P.s0);
    let total = TILEPFX[P.ntiles];
    let nev = total - base;
    if (lid < 10u) {
        // s_k = s_{k-1} + floor(N / 2^k).
        var s = 0u;
        for (var k = 1u; k <= lid; k++) {
            s += nev >> k;
        }
        STATUS[16u + lid] = select(NONE, raw_of(base + s), nev > 0u);
    } else if (lid == 10u) {
        STATUS[5] = kept_before(P.v0);
    } else if (lid == 11u) {
        STATUS[4] = base;
        STATUS[6] = total;
    }
}

@compute @workgroup_size(WG)
fn stack_last(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = P.s0 + linear_wg(wid, nwg) * WG + lid;
    if (j >= P.n) {
        return;
    }
    let pix = PIX[j];
    if (pix != NONE) {
        atomicMax(&LAST[pix], j + 1u);
    }
}

@compute @workgroup_size(WG)
fn stack_write(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let p = linear_wg(wid, nwg) * WG + lid;
    if (p >= P.npix) {
        return;
    }
    let li = atomicLoad(&LAST[p]);
    let o = p * 10u;
    if (li == 0u) {
//!for k in 0..10
        OUT[o + {k}u] = 0.0;
//!end
        return;
    }
    let j = li - 1u;
    let pol = select(-1.0, 1.0, ((PS[j >> 2u] >> ((j & 3u) * 8u)) & 0xffu) != 0u);
//!for k in 0..10
    OUT[o + {k}u] = select(0.0, pol, j >= STATUS[16u + {k}u]);
//!end
}
