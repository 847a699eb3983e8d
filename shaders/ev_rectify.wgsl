// Event rectification (spec §4.1 step 3): (x_r, y_r) = rectify_map[y, x], keep events with
// 0 <= x_r < W and 0 <= y_r < H, pixel = (trunc x_r, trunc y_r). One invocation per event of
// the window; the event order is kept by writing a validity flag (scanned into compact
// indices by gpu::scan_exclusive) instead of compacting.
// The float comparisons and the truncation are done on the bit patterns (exact on every
// device, NaN-proof: WGSL implementations may assume floats are never NaN).
//!include common.wgsl

struct Params {
    n: u32,
    map_w: u32,
    map_h: u32,
    w: u32,
    h: u32,
    // Bit patterns of f32(w) and f32(h).
    wbits: u32,
    hbits: u32,
    has_map: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
// x and y as packed u16 pairs, the map as [map_h, map_w, 2] f32 bit patterns.
@group(0) @binding(1) var<storage, read> XS: array<u32>;
@group(0) @binding(2) var<storage, read> YS: array<u32>;
@group(0) @binding(3) var<storage, read> MAP: array<u32>;
// Per event: pixel index y*w + x, or NONE when dropped. Per tile of TILE events: kept ones.
@group(0) @binding(4) var<storage, read_write> PIX: array<u32>;
@group(0) @binding(5) var<storage, read_write> TILECNT: array<u32>;
// STATUS[0]: smallest event index with raw coordinates outside the map.
@group(0) @binding(6) var<storage, read_write> STATUS: array<atomic<u32>>;

const WG: u32 = 256u;
const PER: u32 = 4u;
// Events per tile count; the same TILE in ev_stack.wgsl and EV_TILE in events::gpu.
const TILE: u32 = 1024u;
const NONE: u32 = 0xffffffffu;

var<workgroup> kept: atomic<u32>;

// v >= 0 && v < bound for an f32 bit pattern v and a positive finite bound: non-negative
// finite floats order like their bit patterns; -0.0 counts as 0; NaN and negatives fail.
fn inside(v: u32, bound: u32) -> bool {
    return v == 0x80000000u || v < bound;
}

// Truncation of a finite f32 in [0, 2^24) given by its bits.
fn trunc_bits(v: u32) -> u32 {
    let be = (v >> 23u) & 0xffu;
    if (be < 127u) {
        return 0u;
    }
    return ((v & 0x7fffffu) | 0x800000u) >> (150u - min(be, 150u));
}

fn rectify_one(j: u32) -> u32 {
    let sh = (j & 1u) * 16u;
    let x = (XS[j >> 1u] >> sh) & 0xffffu;
    let y = (YS[j >> 1u] >> sh) & 0xffffu;
    var pix = NONE;
    if (P.has_map != 0u) {
        if (x >= P.map_w || y >= P.map_h) {
            atomicMin(&STATUS[0], j);
        } else {
            let k = (y * P.map_w + x) * 2u;
            let xr = MAP[k];
            let yr = MAP[k + 1u];
            if (inside(xr, P.wbits) && inside(yr, P.hbits)) {
                pix = trunc_bits(yr) * P.w + trunc_bits(xr);
            }
        }
    } else if (x < P.w && y < P.h) {
        pix = y * P.w + x;
    }
    PIX[j] = pix;
    return select(0u, 1u, pix != NONE);
}

// One workgroup per tile of TILE = PER·WG events (coalesced: event k·WG + lid of the tile).
@compute @workgroup_size(WG)
fn rectify(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let tile = linear_wg(wid, nwg);
    let j0 = tile * TILE;
    if (lid == 0u) {
        atomicStore(&kept, 0u);
    }
    workgroupBarrier();
    var c = 0u;
//!for k in 0..PER
    if (j0 + {k}u * WG + lid < P.n) {
        c += rectify_one(j0 + {k}u * WG + lid);
    }
//!end
    atomicAdd(&kept, c);
    workgroupBarrier();
    if (lid == 0u && j0 < P.n) {
        TILECNT[tile] = atomicLoad(&kept);
    }
}
