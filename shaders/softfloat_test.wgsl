// Test entry point for softfloat.wgsl: case i reads A = (X[4i], X[4i+1]), B = (X[4i+2],
// X[4i+3]) and writes two result words to Y[2i..2i+2] for the operation P.op.
//!include common.wgsl
//!include softfloat.wgsl

struct Params {
    n: u32,
    op: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> X: array<u32>;
@group(0) @binding(2) var<storage, read_write> Y: array<u32>;

@compute @workgroup_size(64)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_wg(wid, nwg) * 64u + lid;
    if (i >= P.n) {
        return;
    }
    let a = vec2<u32>(X[4u * i], X[4u * i + 1u]);
    let b = vec2<u32>(X[4u * i + 2u], X[4u * i + 3u]);
    var r = vec2<u32>(0u, 0u);
    switch P.op {
        case 0u: { r = f64_add(a, b); }
        case 1u: { r = f64_sub(a, b); }
        case 2u: { r = f64_mul(a, b); }
        case 3u: { r = f64_div(a, b); }
        case 4u: { r.x = f32_add(a.x, b.x); }
        case 5u: { r.x = f32_sub(a.x, b.x); }
        case 6u: { r.x = f32_mul(a.x, b.x); }
        case 7u: { r.x = f32_div(a.x, b.x); }
        case 8u: { r.x = f32_sqrt(a.x); }
        case 9u: { r.x = f32_from_f64(a); }
        case 10u: { r = f64_from_f32(a.x); }
        case 11u: { r = f64_from_u64(a); }
        case 12u: { r.x = u32(f64_round_even_sat(a, -32768, 32767)); }
        case 13u: { r.x = f32_add_f64(a.x, b); }
        case 14u: { r = f64_trunc_mag(a); }
        case 15u: { r.x = f32_from_u32(a.x); }
        default: {}
    }
    Y[2u * i] = r.x;
    Y[2u * i + 1u] = r.y;
}
