// Mixed-density event stack (spec §4.2): level k of a pixel is the polarity of the latest
// event at that pixel among compact indices [s_k, N), 0 if none. `stack_last` takes the
// latest event per pixel with an atomicMax on (event index + 1) — order-independent, so
// exact; `stack_write` compares its compact index (from the flag prefix sum) with s_k.
// Event indices are relative to the uploaded range; the stack window is [s0, n).
//!include common.wgsl

struct Params {
    n: u32,
    s0: u32,
    npix: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> PIX: array<u32>;
@group(0) @binding(2) var<storage, read_write> LAST: array<atomic<u32>>;
// Exclusive prefix sum of the validity flags (n + 1 entries).
@group(0) @binding(3) var<storage, read> PREFIX: array<u32>;
// Polarities, one byte per event (0 = OFF), packed 4 per word.
@group(0) @binding(4) var<storage, read> PS: array<u32>;
// [H, W, 10] float32.
@group(0) @binding(5) var<storage, read_write> OUT: array<f32>;

const WG: u32 = 256u;
const NONE: u32 = 0xffffffffu;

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
    let base = PREFIX[P.s0];
    let nev = PREFIX[P.n] - base;
    let ci = PREFIX[j] - base;
    let pol = select(-1.0, 1.0, ((PS[j >> 2u] >> ((j & 3u) * 8u)) & 0xffu) != 0u);
    // s_0 = 0, s_k = s_{k-1} + floor(N / 2^k).
    var s = 0u;
    OUT[o] = pol;
//!for k in 1..10
    s = s + (nev >> {k}u);
    OUT[o + {k}u] = select(0.0, pol, ci >= s);
//!end
}
