//! Golden checks of the 3-D aggregation ops against the official reference tensors
//! (`/work/shared/reference/case2_small.safetensors`, 80x144, seeded weights): each stage is
//! built as a small graph from the stage's input tensor, run on the CPU reference and on the
//! GPU, and compared with the official output at the intermediate tolerances of
//! reference/README.md (rel_l2 <= 2e-5, max_abs <= 5e-5 * max(1, max|ref|)).
//! Skipped (with a message) when the reference file is absent.

use bicmp::graph::{Backend, CompileOptions, Graph, Program, TensorId};
use bicmp::ops::{fold_bn, Act, Conv3d, ConvTranspose3d, WindowAttention3d};
use bicmp::tensor::{diff, get_f32, read_safetensors, RawTensor};
use bicmp::weights::{expected_key, seeded::seeded_tensor};
use bicmp::Tensor;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// Case 2's reference tensors: the copy in tests/data (every stage tensor of
/// ../shared/reference/case2_small.safetensors, zstd-compressed), so the test runs everywhere.
fn reference() -> Option<BTreeMap<String, RawTensor>> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/golden/case2.safetensors.zst");
    Some(read_safetensors(&p).unwrap_or_else(|e| panic!("{e}")))
}

// ---- seeded weights -------------------------------------------------------------------------

/// A seeded reference weight (bicmp::weights generator) with its shape from the key manifest.
fn seeded(key: &str) -> Tensor {
    let ek = expected_key(key).unwrap_or_else(|| panic!("'{key}' is not a state-dict key"));
    seeded_tensor(key, &ek.shape)
}

/// A `convbn_3d` / ConvTranspose3d weight with its BatchNorm3d `bn` folded in (eps 1e-5).
/// `cout_axis` is 0 for Conv3d weights [Cout, Cin, ...] and 1 for ConvTranspose3d [Cin, Cout, ...].
fn folded(w: &str, bn: &str, cout_axis: usize) -> (Tensor, Tensor) {
    let p = |s: &str| seeded(&format!("{bn}.{s}"));
    fold_bn(
        &seeded(w),
        None,
        &p("weight"),
        &p("bias"),
        &p("running_mean"),
        &p("running_var"),
        1e-5,
        cout_axis,
    )
    .unwrap()
}

// ---- graph building ----------------------------------------------------------------------------

const S: &str = "stereo_matching_net";

/// `convbn_3d` (Conv3d without bias + BN3d) with the BN folded, then the epilogue.
#[allow(clippy::too_many_arguments)]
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
    let (w, b) = folded(&format!("{name}.0.weight"), &format!("{name}.1"), 0);
    assert_eq!(w.shape, [cout, g.shape(x)[1], k, k, k], "{name}");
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
    let (w, b) = folded(&format!("{name}.0.weight"), &format!("{name}.1"), 1);
    assert_eq!(w.shape, [g.shape(x)[1], cout, 3, 3, 3], "{name}");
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
    let qw = g.constant("qkv.w", seeded(&format!("{name}.qkv_3d.weight")));
    let qb = g.constant("qkv.b", seeded(&format!("{name}.qkv_3d.bias")));
    let a = g
        .op1(
            &format!("{name}.attn"),
            WindowAttention3d::new(16, 4),
            &[x, qw, qb],
        )
        .unwrap();
    let fw = g.constant("final.w", seeded(&format!("{name}.final1x1.weight")));
    let fb = g.constant("final.b", seeded(&format!("{name}.final1x1.bias")));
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
