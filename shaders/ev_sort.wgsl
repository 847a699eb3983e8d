// Stable LSD radix sort of the voxel window's events by pixel (8 bits per pass), so that
// every pixel's events end up contiguous and in event order (dropped events, key = npix,
// go last). Per pass: `rs_hist` counts the digits of each 256-event tile, the
// [digit][tile] counts are prefix-summed (gpu::scan_exclusive), and `rs_scatter` moves each
// event to its digit's offset plus its rank among the same digits earlier in its tile.
// The payload is the event index jv of the voxel window (pass 0 starts from jv itself).
// Every invocation's loops are bounded by the tile size (lavapipe stops any invocation after
// 65,535 loop iterations, so no kernel may loop over a data-dependent number of events).
//!include common.wgsl

struct Params {
    n: u32,
    v0: u32,
    npix: u32,
    ntiles: u32,
    shift: u32,
    first: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> PIX: array<u32>;
@group(0) @binding(2) var<storage, read> SRC: array<u32>;
@group(0) @binding(3) var<storage, read_write> DST: array<u32>;
// Digit counts [256][ntiles], scanned into offsets between the two kernels.
@group(0) @binding(4) var<storage, read_write> H: array<u32>;

const TILE: u32 = 256u;
const NONE: u32 = 0xffffffffu;

var<workgroup> hist: array<atomic<u32>, TILE>;
// Digit counts of the tile's 8 groups of 32 events, then their exclusive prefix over groups.
var<workgroup> sub_hist: array<atomic<u32>, 2048>;
var<workgroup> dig: array<u32, TILE>;
// The tile's digits packed four per word (byte k of word w = digit of invocation 4w + k).
var<workgroup> packed: array<u32, 64>;

// Number of zero bytes of x.
fn zero_bytes(x: u32) -> u32 {
    return countOneBits(~(((x & 0x7f7f7f7fu) + 0x7f7f7f7fu) | x | 0x7f7f7f7fu));
}

fn payload(i: u32) -> u32 {
    return select(SRC[i], i, P.first == 1u);
}

fn digit(jv: u32) -> u32 {
    let p = PIX[P.v0 + jv];
    return (select(p, P.npix, p == NONE) >> P.shift) & 255u;
}

@compute @workgroup_size(TILE)
fn rs_hist(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_wg(wid, nwg);
    if (t >= P.ntiles) {
        return;
    }
    atomicStore(&hist[lid], 0u);
    workgroupBarrier();
    let i = t * TILE + lid;
    if (i < P.n) {
        atomicAdd(&hist[digit(payload(i))], 1u);
    }
    workgroupBarrier();
    H[lid * P.ntiles + t] = atomicLoad(&hist[lid]);
}

@compute @workgroup_size(TILE)
fn rs_scatter(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_wg(wid, nwg);
    if (t >= P.ntiles) {
        return;
    }
    let i = t * TILE + lid;
    var jv = 0u;
    var d = 0u;
    if (i < P.n) {
        jv = payload(i);
        d = digit(jv);
    }
    dig[lid] = d;
//!for k in 0..8
    atomicStore(&sub_hist[lid * 8u + {k}u], 0u);
//!end
    workgroupBarrier();
    let grp = lid >> 5u;
    if (i < P.n) {
        atomicAdd(&sub_hist[grp * 256u + d], 1u);
    }
    if ((lid & 3u) == 0u) {
        packed[lid >> 2u] = dig[lid] | (dig[lid + 1u] << 8u) | (dig[lid + 2u] << 16u) | (dig[lid + 3u] << 24u);
    }
    workgroupBarrier();
    // Invocation lid = digit: counts of that digit in the earlier groups.
    var acc = 0u;
//!for g in 0..8
    let c{g} = atomicLoad(&sub_hist[{g}u * 256u + lid]);
    atomicStore(&sub_hist[{g}u * 256u + lid], acc);
    acc += c{g};
//!end
    workgroupBarrier();
    if (i < P.n) {
        // Rank among the same digits of the earlier events of the tile (all valid when this
        // one is): earlier groups from the table, the own group four digits per step.
        let dd = d * 0x01010101u;
        var r = atomicLoad(&sub_hist[grp * 256u + d]);
        let full = lid >> 2u;
        for (var k = grp * 8u; k < full; k++) {
            r += zero_bytes(packed[k] ^ dd);
        }
        let part_ = lid & 3u;
        if (part_ != 0u) {
            r += zero_bytes((packed[full] ^ dd) | (0xffffffffu << (8u * part_)));
        }
        DST[H[d * P.ntiles + t] + r] = jv;
    }
}
