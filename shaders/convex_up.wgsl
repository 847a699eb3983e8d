// Convex upsampling (ops::convex::ConvexUp): out[n, 0, r*y+i, r*x+j] =
//   sum_k softmax_k(mask[n, k*r*r + i*r + j, y, x]) * r * disp[n, 0, y+ky-1, x+kx-1],
// k = 3*ky + kx, disparity zero-padded; softmax with the max subtracted, products summed in k
// order. One invocation per output pixel: wid.x along an output row, wid.y = output row,
// wid.z = n. The rate is a define (a power of two becomes shifts: lavapipe scalarises vector
// integer divisions).
//!include common.wgsl

struct Params {
    h: u32, w: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> Disp: array<f32>;
@group(0) @binding(2) var<storage, read> Mask: array<f32>;
@group(0) @binding(3) var<storage, read_write> Out: array<f32>;

const RATE: u32 = 4u;
const WG: u32 = 64u;

@compute @workgroup_size(WG)
fn convex_up(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let wo = P.w * RATE;
    let ox = wid.x * WG + lid;
    if (ox >= wo) {
        return;
    }
    let oy = wid.y;
    let n = wid.z;
    let hw = P.h * P.w;
    let x = ox / RATE;
    let j = ox - x * RATE;
    let y = oy / RATE;
    let i = oy - y * RATE;
    let q = y * P.w + x;
    let m0 = (n * 9u * RATE * RATE + i * RATE + j) * hw + q;
    let ms = RATE * RATE * hw;  // stride between neighbours k
    var l: array<f32, 9>;
    var mx = Mask[m0];
    for (var k = 0u; k < 9u; k++) {
        l[k] = Mask[m0 + k * ms];
        mx = max(mx, l[k]);
    }
    var sum = 0.0;
    for (var k = 0u; k < 9u; k++) {
        l[k] = exp(l[k] - mx);
        sum += l[k];
    }
    let rf = f32(RATE);
    var acc = 0.0;
    for (var ky = 0u; ky < 3u; ky++) {
        let yy = i32(y + ky) - 1;
        for (var kx = 0u; kx < 3u; kx++) {
            let xx = i32(x + kx) - 1;
            // Branch-free: clamped load, zero padding by select.
            let inside = yy >= 0 && yy < i32(P.h) && xx >= 0 && xx < i32(P.w);
            let cy = u32(clamp(yy, 0, i32(P.h) - 1));
            let cx = u32(clamp(xx, 0, i32(P.w) - 1));
            let v = select(0.0, rf * Disp[n * hw + cy * P.w + cx], inside);
            acc += (l[3u * ky + kx] / sum) * v;
        }
    }
    Out[(n * P.h * RATE + oy) * wo + ox] = acc;
}
