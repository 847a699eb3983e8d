// Convolution as a direct convolution with subgroup broadcasts, the family's kernel where the
// adapter has subgroups of at least 8 lanes (conv.wgsl is the portable one; both give the
// same bits). Every invocation computes BM output channels of RN positions: y[co, p] = sum
// over k = (tap, ci) of Wp[k, co] * X[ci, p's window corner + the tap's shift] (zero
// padding). No workgroup memory, no barriers.
//
// Per k, lane l of a subgroup loads one vec4 of packed weights (channels m0 + 4l .. 4l+3) and
// its RN input values; the BM weights then reach every lane through subgroupBroadcast, so an
// invocation issues 1 + RN loads for BM * RN multiply-adds. That is what lavapipe needs: it
// runs a subgroup as one 8-wide SIMD thread and executes loads lane by lane, so the load
// count, not the FMA count, sets the speed (it also keeps local arrays indexed in loops in
// memory, hence accumulators as unrolled vec4 registers; 32 of them is the sweet spot: BM =
// 32, RN = 1 for wide layers, BM = 16 x 2 positions and 8 x 4 for the narrow ones). On GPUs
// the loads are coalesced and the broadcasts are shuffles.
// Geometry, parameters, bindings and epilogue: conv_io.wgsl.
//!include conv_io.wgsl

@group(0) @binding(2) var<storage, read> Wp: array<vec4<WT>>;

// Output channels per invocation, BM = 4 * BQ (8, 16 or 32), positions per invocation
// (BM * RN = 32 accumulators), invocations per workgroup.
const BQ: u32 = 8u;
const BM: u32 = 4u * BQ;
const RN: u32 = 1u;
const NT: u32 = 64u;

@compute @workgroup_size(NT)
fn main(@builtin(local_invocation_index) lid: u32,
        @builtin(subgroup_invocation_id) sid: u32,
        @builtin(workgroup_id) wid: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>) {
    let tile = linear_wg(wid, nwg);
    if (tile >= P.tiles) {
        return;
    }
    let img = conv_image(wid.z);
    let par = conv_parity(wid.z);
    let m0 = (tile / P.tiles_n) * BM;
    let p0 = (tile % P.tiles_n) * NT * RN + lid;
    let dhw = P.d * P.h * P.w;
    let x_base = img * P.cin * dhw;
    // This lane's vec4 of each packed weight row, and the row length in vec4s.
    let wl = m0 / 4u + sid % BQ;
    let wrow = P.coutp / 4u;

    // Positions pp{j} = p0 + j*NT and the input corners of their windows.
//!for j in 0..RN
    let pp{j} = p0 + {j}u * NT;
    let live{j} = pp{j} < P.n_pix;
    let corner{j} = conv_corner(pp{j});
//!end

    // Channels m0 + 4q .. 4q+3 of position j in acc{q}_{j}: straight-line code with vector
    // registers (lavapipe keeps local arrays indexed in loops in memory).
//!for q in 0..BQ
//!for j in 0..RN
    var acc{q}_{j} = vec4<f32>(0.0);
//!end
//!end

    let taps = conv_taps(par);
    for (var t = 0u; t < taps; t++) {
        let tap = conv_tap(t, par);
//!for j in 0..RN
        let o{j} = conv_offset(corner{j} + tap.shift);
        let ok{j} = live{j} && o{j} >= 0;
        // Taps outside the input read element 0 (in bounds) and use 0.
        var xo{j} = select(0u, x_base + u32(o{j}), ok{j});
        let step{j} = select(0u, dhw, ok{j});
//!end
        var wk = tap.widx * P.cin * wrow + wl;
        for (var ci = 0u; ci < P.cin; ci++) {
//!for j in 0..RN
            let xx{j} = vec4<f32>(select(0.0, f32(X[xo{j}]), ok{j}));
            xo{j} += step{j};
//!end
            let wv = vec4<f32>(Wp[wk]);
            wk += wrow;
//!for q in 0..BQ
            let bq{q} = subgroupBroadcast(wv, {q}u);
//!for j in 0..RN
            acc{q}_{j} = fma(bq{q}, xx{j}, acc{q}_{j});
//!end
//!end
        }
    }

//!for j in 0..RN
    if (live{j}) {
        let i{j} = conv_out(pp{j}, par);
//!for q in 0..BQ
        conv_store(img, m0 + {q}u * 4u, i{j}, acc{q}_{j}.x);
        conv_store(img, m0 + {q}u * 4u + 1u, i{j}, acc{q}_{j}.y);
        conv_store(img, m0 + {q}u * 4u + 2u, i{j}, acc{q}_{j}.z);
        conv_store(img, m0 + {q}u * 4u + 3u, i{j}, acc{q}_{j}.w);
//!end
    }
//!end
}
