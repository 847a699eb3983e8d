// Convex upsampling (ops::convex::ConvexUp): out[n, 0, r*y+i, r*x+j] =
//   sum_k softmax_k(mask[n, k*r*r + i*r + j, y, x]) * r * disp[n, 0, y+ky-1, x+kx-1],
// k = 3*ky + kx, disparity zero-padded; softmax with the max subtracted, products summed in k
// order. One invocation per output pixel, along output rows.
//!include common.wgsl

struct Params {
    h: u32, w: u32, rate: u32,
    total: u32,  // N * (r*h) * (r*w)
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> Disp: array<f32>;
@group(0) @binding(2) var<storage, read> Mask: array<f32>;
@group(0) @binding(3) var<storage, read_write> Out: array<f32>;

@compute @workgroup_size(256)
fn convex_up(@builtin(local_invocation_index) lid: u32,
             @builtin(workgroup_id) wid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>) {
    let o = linear_wg(wid, nwg) * 256u + lid;
    if (o >= P.total) {
        return;
    }
    let r = P.rate;
    let wo = P.w * r;
    let ho = P.h * r;
    let hw = P.h * P.w;
    let ox = o % wo;
    let t = o / wo;
    let oy = t % ho;
    let n = t / ho;
    let x = ox / r;
    let j = ox - x * r;
    let y = oy / r;
    let i = oy - y * r;
    let q = y * P.w + x;
    let m0 = (n * 9u * r * r + i * r + j) * hw + q;
    let ms = r * r * hw;  // stride between neighbours k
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
    let rf = f32(r);
    var acc = 0.0;
    for (var k = 0u; k < 9u; k++) {
        let yy = i32(y) + i32(k / 3u) - 1;
        let xx = i32(x) + i32(k % 3u) - 1;
        var v = 0.0;
        if (yy >= 0 && yy < i32(P.h) && xx >= 0 && xx < i32(P.w)) {
            v = rf * Disp[n * hw + u32(yy) * P.w + u32(xx)];
        }
        acc += (l[k] / sum) * v;
    }
    Out[o] = acc;
}
