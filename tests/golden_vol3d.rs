//! Golden checks of the 3-D aggregation ops against the official reference tensors
//! (`/work/shared/reference/case2_small.safetensors`, 80x144, seeded weights): each stage is
//! built as a small graph from the stage's input tensor, run on the CPU reference and on the
//! GPU, and compared with the official output at the intermediate tolerances of
//! reference/README.md (rel_l2 <= 2e-5, max_abs <= 5e-5 * max(1, max|ref|)).
//! Skipped (with a message) when the reference file is absent.

use bicmp::graph::{Backend, CompileOptions, Graph, Program, TensorId};
use bicmp::ops::{Act, Conv3d, ConvTranspose3d, WindowAttention3d};
use bicmp::tensor::{diff, get_f32, read_safetensors, RawTensor};
use bicmp::Tensor;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

const REFERENCE: &str = "/work/shared/reference/case2_small.safetensors";

fn reference() -> Option<BTreeMap<String, RawTensor>> {
    let p = Path::new(REFERENCE);
    if !p.exists() {
        eprintln!("SKIP golden 3-D test: {REFERENCE} is absent");
        return None;
    }
    Some(read_safetensors(p).unwrap())
}

// ---- seeded weights -------------------------------------------------------------------------
// The generator of reference/manifest.json ("weight_generator"), for the keys used here.

fn fnv1a64(s: &str) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

fn seeded(key: &str, shape: &[usize]) -> Tensor {
    let seed = fnv1a64(key);
    let n: usize = shape.iter().product();
    let fan_in = n / shape[0];
    let data = (0..n as u64)
        .map(|i| {
            let mut z = seed ^ i.wrapping_mul(0x9E3779B97F4A7C15);
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
            z ^= z >> 31;
            let u = (z >> 40) as f64 / (1u64 << 24) as f64;
            let s = 2.0 * u - 1.0;
            let v = if key.ends_with("running_mean") {
                0.1 * s
            } else if key.ends_with("running_var") {
                1.0 + 0.5 * u
            } else if shape.len() >= 2 {
                s * (3.0 / fan_in as f64).sqrt()
            } else if key.ends_with("weight") {
                1.0 + 0.1 * s
            } else {
                0.1 * s
            };
            v as f32
        })
        .collect();
    Tensor {
        shape: shape.to_vec(),
        data,
    }
}

#[test]
fn seeded_generator_matches_manifest_self_check() {
    // reference/manifest.json weight_generator.self_check: first values, bit-exact.
    let t = seeded("stereo_matching_net.dres0.0.0.weight", &[32, 32, 3, 3, 3]);
    let bits: Vec<u32> = t.data[..4].iter().map(|v| v.to_bits()).collect();
    assert_eq!(bits, [0xbc89a90a, 0x3d507b9e, 0xbcdf6588, 0xbd208e23]);
    let sum: f64 = t.data.iter().map(|&v| v as f64).sum();
    assert!((sum - 4.490543573072188).abs() < 1e-9, "{sum}");
    let t = seeded("stereo_matching_net.dres0.0.1.running_var", &[32]);
    assert_eq!(t.data[0].to_bits(), 0x3fb12a12);
    let t = seeded("stereo_matching_net.dres0.0.1.weight", &[32]);
    assert_eq!(t.data[0].to_bits(), 0x3f6830d2);
}

/// BatchNorm3d (eval, eps 1e-5) folded into the preceding conv: per output channel
/// `scale = gamma / sqrt(var + eps)`, `w' = w * scale`, `b' = beta - mean * scale`.
/// `cout_axis` is 0 for Conv3d weights [Cout, Cin, ...] and 1 for ConvTranspose3d [Cin, Cout, ...].
fn fold_bn(w: &Tensor, bn: &str, cout_axis: usize) -> (Tensor, Tensor) {
    let cout = w.shape[cout_axis];
    let g = seeded(&format!("{bn}.weight"), &[cout]);
    let beta = seeded(&format!("{bn}.bias"), &[cout]);
    let mean = seeded(&format!("{bn}.running_mean"), &[cout]);
    let var = seeded(&format!("{bn}.running_var"), &[cout]);
    let scale: Vec<f64> = (0..cout)
        .map(|c| g.data[c] as f64 / (var.data[c] as f64 + 1e-5).sqrt())
        .collect();
    let inner: usize = w.shape[cout_axis + 1..].iter().product();
    let mut wf = w.clone();
    for (i, v) in wf.data.iter_mut().enumerate() {
        let c = (i / inner) % cout;
        *v = (*v as f64 * scale[c]) as f32;
    }
    let b = (0..cout)
        .map(|c| (beta.data[c] as f64 - mean.data[c] as f64 * scale[c]) as f32)
        .collect();
    (
        wf,
        Tensor {
            shape: vec![cout],
            data: b,
        },
    )
}

// ---- graph building ----------------------------------------------------------------------------

const S: &str = "stereo_matching_net";

/// `convbn_3d` (Conv3d without bias + BN3d) with the BN folded, then the epilogue.
fn convbn(
    g: &mut Graph,
    name: &str,
    x: TensorId,
    cout: usize,
    k: usize,
    s: usize,
    res: Option<TensorId>,
    act: Act,
) -> TensorId {
    let cin = g.shape(x)[1];
    let w = seeded(&format!("{name}.0.weight"), &[cout, cin, k, k, k]);
    let (w, b) = fold_bn(&w, &format!("{name}.1"), 0);
    let wid = g.constant(&format!("{name}.w"), w);
    let bid = g.constant(&format!("{name}.b"), b);
    let mut op = Conv3d::new(s, k / 2).with_bias().act(act);
    let mut ins = vec![x, wid, bid];
    if let Some(r) = res {
        op = op.with_residual();
        ins.push(r);
    }
    g.op1(name, op, &ins).unwrap()
}

/// ConvTranspose3d + BN (folded), then the epilogue.
fn convtbn(
    g: &mut Graph,
    name: &str,
    x: TensorId,
    cout: usize,
    res: Option<TensorId>,
    act: Act,
) -> TensorId {
    let cin = g.shape(x)[1];
    let w = seeded(&format!("{name}.0.weight"), &[cin, cout, 3, 3, 3]);
    let (w, b) = fold_bn(&w, &format!("{name}.1"), 1);
    let wid = g.constant(&format!("{name}.w"), w);
    let bid = g.constant(&format!("{name}.b"), b);
    let mut op = ConvTranspose3d::new().with_bias().act(act);
    let mut ins = vec![x, wid, bid];
    if let Some(r) = res {
        op = op.with_residual();
        ins.push(r);
    }
    g.op1(name, op, &ins).unwrap()
}

/// attention_block: the window attention, then final1x1 (Conv3d 1x1x1 with bias).
fn attention(g: &mut Graph, name: &str, x: TensorId) -> TensorId {
    let c = g.shape(x)[1];
    let qw = g.constant(
        "qkv.w",
        seeded(&format!("{name}.qkv_3d.weight"), &[3 * c, c]),
    );
    let qb = g.constant("qkv.b", seeded(&format!("{name}.qkv_3d.bias"), &[3 * c]));
    let a = g
        .op1(
            &format!("{name}.attn"),
            WindowAttention3d::new(16, 4),
            &[x, qw, qb],
        )
        .unwrap();
    let fw = g.constant(
        "final.w",
        seeded(&format!("{name}.final1x1.weight"), &[c, c, 1, 1, 1]),
    );
    let fb = g.constant("final.b", seeded(&format!("{name}.final1x1.bias"), &[c]));
    g.op1(name, Conv3d::new(1, 0).with_bias(), &[a, fw, fb])
        .unwrap()
}

/// Hourglass (spec T7): c1..c4, attention replaces c4, c5 = relu(conv5(c4) + redir2(c2)),
/// c6 = relu(conv6(c5) + redir1(x)).
fn hourglass(g: &mut Graph, p: &str, x: TensorId) -> TensorId {
    let c = g.shape(x)[1];
    let c1 = convbn(g, &format!("{p}.conv1.0"), x, 2 * c, 3, 2, None, Act::Relu);
    let c2 = convbn(g, &format!("{p}.conv2.0"), c1, 2 * c, 3, 1, None, Act::Relu);
    let c3 = convbn(g, &format!("{p}.conv3.0"), c2, 4 * c, 3, 2, None, Act::Relu);
    let c4 = convbn(g, &format!("{p}.conv4.0"), c3, 4 * c, 3, 1, None, Act::Relu);
    let c4 = attention(g, &format!("{p}.attention_block"), c4);
    let r2 = convbn(g, &format!("{p}.redir2"), c2, 2 * c, 1, 1, None, Act::None);
    let c5 = convtbn(g, &format!("{p}.conv5"), c4, 2 * c, Some(r2), Act::Relu);
    let r1 = convbn(g, &format!("{p}.redir1"), x, c, 1, 1, None, Act::None);
    convtbn(g, &format!("{p}.conv6"), c5, c, Some(r1), Act::Relu)
}

/// Build with `build(graph, input)`, run on the CPU and (when there is one) the GPU, and
/// compare with the reference tensor `want`.
fn check_stage(
    refs: &BTreeMap<String, RawTensor>,
    input: &str,
    want: &str,
    build: impl Fn(&mut Graph, TensorId) -> TensorId,
) {
    let x = get_f32(refs, input).unwrap();
    let want_t = get_f32(refs, want).unwrap();
    let mut g = Graph::new();
    let xid = g.input(input, &x.shape);
    let y = build(&mut g, xid);
    g.mark_output(y);
    assert_eq!(g.shape(y), want_t.shape.as_slice(), "{want}: shape");
    let g = Arc::new(g);
    let mut backends = vec![Backend::Cpu];
    if let Some(b) = bicmp::ops::harness::test_gpu() {
        backends.push(b);
    }
    for backend in backends {
        let mut prog = Program::compile(&backend, g.clone(), CompileOptions::default()).unwrap();
        prog.set_input(xid, &x).unwrap();
        prog.run().unwrap();
        let got = prog.read(y).unwrap();
        let d = diff(&got.data, &want_t.data);
        eprintln!("{want} from {input} on {}: {d}", backend.describe());
        let bound = 5e-5 * d.max_abs_ref.max(1.0);
        assert!(
            d.non_finite == 0 && d.rel_l2 <= 2e-5 && d.max_abs <= bound,
            "{want} from {input} on {}: {d} (bounds rel_l2 2e-5, max_abs {bound:.2e})",
            backend.describe()
        );
    }
}

#[test]
fn golden_hg1_conv4_from_conv3() {
    let Some(r) = reference() else { return };
    check_stage(&r, "vol4.hg1.conv3", "vol4.hg1.conv4", |g, x| {
        convbn(
            g,
            &format!("{S}.dres2.conv4.0"),
            x,
            128,
            3,
            1,
            None,
            Act::Relu,
        )
    });
}

/// 80x144 gives a 5x9 grid at 1/16: pad_b = 3, pad_r = 3, so the -1000 mask is active.
#[test]
fn golden_hg1_attention_block_from_conv4() {
    let Some(r) = reference() else { return };
    check_stage(&r, "vol4.hg1.conv4", "vol4.hg1.attention_block", |g, x| {
        attention(g, &format!("{S}.dres2.attention_block"), x)
    });
}

/// conv5 as the reference records it: ConvTranspose3d + BN, before the add and the relu.
#[test]
fn golden_hg1_conv5_from_attention_block() {
    let Some(r) = reference() else { return };
    check_stage(&r, "vol4.hg1.attention_block", "vol4.hg1.conv5", |g, x| {
        convtbn(g, &format!("{S}.dres2.conv5"), x, 64, None, Act::None)
    });
}

#[test]
fn golden_hourglass1_from_cost0() {
    let Some(r) = reference() else { return };
    check_stage(&r, "vol4.cost0", "vol4.hourglass1", |g, x| {
        hourglass(g, &format!("{S}.dres2"), x)
    });
}

#[test]
fn golden_hourglass2_from_hourglass1() {
    let Some(r) = reference() else { return };
    check_stage(&r, "vol4.hourglass1", "vol4.hourglass2", |g, x| {
        hourglass(g, &format!("{S}.dres3"), x)
    });
}

/// dres1_att_[0]: convbn(8->16) + relu, convbn(16->16) without a final relu.
#[test]
fn golden_dres1_att0_from_gwc0() {
    let Some(r) = reference() else { return };
    check_stage(&r, "vol4.gwc.0", "vol4.dres1_att.0", |g, x| {
        let p = format!("{S}.dres1_att_.0");
        let a = convbn(g, &format!("{p}.0"), x, 16, 3, 1, None, Act::Relu);
        convbn(g, &format!("{p}.2"), a, 16, 3, 1, None, Act::None)
    });
}
