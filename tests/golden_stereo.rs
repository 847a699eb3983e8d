//! Golden checks of the stereo-matching ops (gwc volumes, disparity pyramid, lookups, convex
//! upsampling, the SepConvGRU built from Conv2d + GruRh + GruUpdate with the seeded weights)
//! against the official reference tensors of case 2 (80x144), on the CPU reference and on the
//! GPU. Tolerances from reference/README.md (intermediates): relative L2 <= 2e-5
//! and max abs <= 5e-5 * max(1, max|ref|).
//!
//! Reads /work/shared/reference/case2_small.safetensors (or $BICMP_REFERENCE_DIR); skips with a
//! message when it is absent.

use bicmp::graph::{Backend, CompileOptions, Graph, Program, TensorId};
use bicmp::ops::{Act, Conv2d, ConvexUp, DispPyramid, GruRh, GruUpdate, Gwc, Lookup};
use bicmp::tensor::{diff, get_f32, read_safetensors, RawTensor};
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

fn check(what: &str, got: &Tensor, want: &Tensor) {
    assert_eq!(got.shape, want.shape, "{what}: shape");
    let d = diff(&got.data, &want.data);
    let bound = 5e-5 * d.max_abs_ref.max(1.0);
    eprintln!("{what}: {d}");
    assert!(
        d.non_finite == 0 && d.rel_l2 <= 2e-5 && d.max_abs <= bound,
        "{what}: {d} (bounds rel_l2 2e-5, max_abs {bound:.2e})"
    );
}

struct Golden {
    graph: Arc<Graph>,
    inputs: Vec<(TensorId, Tensor)>,
    /// (output, reference name, reference tensor)
    checks: Vec<(TensorId, String, Tensor)>,
}

fn build(r: &BTreeMap<String, RawTensor>) -> Golden {
    let t = |name: &str| get_f32(r, name).unwrap_or_else(|e| panic!("{e}"));
    let mut g = Graph::new();
    let mut inputs = Vec::new();
    let mut checks = Vec::new();
    let mut input = |g: &mut Graph, name: &str| {
        let v = t(name);
        let id = g.input(name, &v.shape);
        inputs.push((id, v));
        id
    };
    // Volumes: 0 = image branch, 1 = event branch; reference = image features.
    for (k, br) in ["img_branch", "ev_branch"].iter().enumerate() {
        let im8 = input(&mut g, &format!("stage.{br}.image8"));
        let ev8 = input(&mut g, &format!("stage.{br}.event8"));
        let v = g
            .op1(&format!("vol8.gwc.{k}"), Gwc::new(8, 16), &[im8, ev8])
            .unwrap();
        checks.push((v, format!("vol8.gwc.{k}"), t(&format!("vol8.gwc.{k}"))));
        let im4 = input(&mut g, &format!("stage.{br}.image4"));
        let ev4 = input(&mut g, &format!("stage.{br}.event4"));
        let v = g
            .op1(&format!("vol4.gwc.{k}"), Gwc::new(8, 32), &[im4, ev4])
            .unwrap();
        checks.push((v, format!("vol4.gwc.{k}"), t(&format!("vol4.gwc.{k}"))));
    }
    // Stage-1 pyramid and lookup at disp = 0 (iteration 0), from the reference volumes (each
    // op is checked on reference inputs, so differences don't compound).
    let vol8 = [input(&mut g, "vol8.gwc.0"), input(&mut g, "vol8.gwc.1")];
    let p0 = g.op("geo8.pyr0", DispPyramid::new(2), &[vol8[0]]).unwrap();
    let p1 = g.op("geo8.pyr1", DispPyramid::new(2), &[vol8[1]]).unwrap();
    checks.push((p0[1], "geo8.pyr0.l1".into(), t("geo8.pyr0.l1")));
    let d8 = input(&mut g, "iter.s8.0.disp_in");
    let geo8 = g
        .op1(
            "geo8.iter0",
            Lookup::new(4, &[1.0, 1.0, 0.5, 0.5]),
            &[d8, p0[0], p1[0], p0[1], p1[1]],
        )
        .unwrap();
    checks.push((geo8, "geo8.iter0".into(), t("geo8.iter0")));
    // Stage-2 pyramid of the classif output and lookup at the stage's initial disparity.
    let att = input(&mut g, "vol4.att_weights");
    let p4 = g.op("geo4.pyr", DispPyramid::new(3), &[att]).unwrap();
    let d4 = input(&mut g, "iter.s4.0.disp_in");
    let geo4 = g
        .op1(
            "geo4.iter0",
            Lookup::new(4, &[1.0, 0.5, 0.25]),
            &[d4, p4[0], p4[1], p4[2]],
        )
        .unwrap();
    checks.push((geo4, "geo4.iter0".into(), t("geo4.iter0")));
    // Convex upsampling of the first stage-1 update.
    let disp = input(&mut g, "iter.s8.0.disp_out");
    let mask = input(&mut g, "iter.s8.0.mask");
    let up = g
        .op1("iter.s8.0.up4", ConvexUp::new(4), &[disp, mask])
        .unwrap();
    checks.push((up, "iter.s8.0.up4".into(), t("iter.s8.0.up4")));
    for (id, _, _) in &checks {
        g.mark_output(*id);
    }
    Golden {
        graph: Arc::new(g),
        inputs,
        checks,
    }
}

fn run(backend: &Backend, gold: &Golden) {
    let mut p = Program::compile(backend, gold.graph.clone(), CompileOptions::default())
        .unwrap_or_else(|e| panic!("{e}"));
    for (id, v) in &gold.inputs {
        p.set_input(*id, v).unwrap();
    }
    p.run().unwrap_or_else(|e| panic!("{e}"));
    for (id, name, want) in &gold.checks {
        let got = p.read(*id).unwrap();
        check(&format!("{} {name}", backend.describe()), &got, want);
    }
}

#[test]
fn stereo_ops_match_reference_cpu() {
    let Some(r) = reference() else { return };
    run(&Backend::Cpu, &build(&r));
}

#[test]
fn stereo_ops_match_reference_gpu() {
    let Some(r) = reference() else { return };
    let Some(gpu) = bicmp::ops::harness::test_gpu() else {
        return;
    };
    run(&gpu, &build(&r));
}

// ---- SepConvGRU (stage 1 and stage 2, iteration 0) -------------------------------------------

fn seeded(key: &str) -> Tensor {
    let k = bicmp::weights::expected_key(key).unwrap_or_else(|| panic!("no key {key}"));
    bicmp::weights::seeded::seeded_tensor(key, &k.shape)
}

/// Stack two [Cout,...] tensors along dim 0.
fn stack0(a: &Tensor, b: &Tensor) -> Tensor {
    let mut shape = a.shape.clone();
    shape[0] += b.shape[0];
    let mut data = a.data.clone();
    data.extend_from_slice(&b.data);
    Tensor { shape, data }
}

/// Channels [c0, c1) of a [1,C,H,W] tensor, through `act` (host-side test helper standing in
/// for the split + tanh/relu of the model).
fn channels(t: &Tensor, c0: usize, c1: usize, act: Act) -> Tensor {
    let p = t.shape[2] * t.shape[3];
    Tensor {
        shape: vec![1, c1 - c0, t.shape[2], t.shape[3]],
        data: t.data[c0 * p..c1 * p]
            .iter()
            .map(|&v| act.apply(v))
            .collect(),
    }
}

/// Concatenate [1,C,H,W] tensors along channels (host-side test helper).
fn cat(parts: &[&Tensor]) -> Tensor {
    let mut shape = parts[0].shape.clone();
    shape[1] = parts.iter().map(|t| t.shape[1]).sum();
    let data = parts.iter().flat_map(|t| t.data.iter().copied()).collect();
    Tensor { shape, data }
}

/// One update block's GRU: `hx1 = cat[h, inp, motion]` in, the new hidden state out, as the
/// model runs it: stacked z|r conv with sigmoid, GruRh, q conv with tanh, GruUpdate (pass 1
/// writes cat[h', x] for pass 2).
fn gru_graph(g: &mut Graph, prefix: &str, hx1: TensorId) -> TensorId {
    let w = |g: &mut Graph, name: &str, t: Tensor| g.constant(name, t);
    let mut hx = hx1;
    let mut h = hx1;
    for (pass, (kh, kw)) in [(1usize, (1usize, 5usize)), (2, (5, 1))] {
        let key = |c: &str, what: &str| format!("{prefix}.gru.conv{c}{pass}.{what}");
        let conv = Conv2d::new(1, 0).pad2(kh / 2, kw / 2).with_bias();
        let wzr = stack0(&seeded(&key("z", "weight")), &seeded(&key("r", "weight")));
        let bzr = stack0(&seeded(&key("z", "bias")), &seeded(&key("r", "bias")));
        let wzr = w(g, &format!("{prefix}.wzr{pass}"), wzr);
        let bzr = w(g, &format!("{prefix}.bzr{pass}"), bzr);
        let wq = w(g, &key("q", "weight"), seeded(&key("q", "weight")));
        let bq = w(g, &key("q", "bias"), seeded(&key("q", "bias")));
        let zr = g
            .op1(
                &format!("gru{pass}.zr"),
                conv.clone().act(Act::Sigmoid),
                &[hx, wzr, bzr],
            )
            .unwrap();
        let rhx = g.op1(&format!("gru{pass}.rhx"), GruRh, &[zr, hx]).unwrap();
        let q = g
            .op1(&format!("gru{pass}.q"), conv.act(Act::Tanh), &[rhx, wq, bq])
            .unwrap();
        let upd = GruUpdate { carry_x: pass == 1 };
        let out = g.op1(&format!("gru{pass}.h"), upd, &[zr, hx, q]).unwrap();
        hx = out;
        h = out;
    }
    h
}

fn gru_golden(backend: &Backend, r: &BTreeMap<String, RawTensor>) {
    let t = |name: &str| get_f32(r, name).unwrap_or_else(|e| panic!("{e}"));
    for (stage, fmap, block) in [
        (
            "s8",
            "stage.fnet_V.fmap8",
            "stereo_matching_net.update_block_stair1",
        ),
        (
            "s4",
            "stage.fnet_V.fmap4",
            "stereo_matching_net.update_block_stair2",
        ),
    ] {
        let fmap = t(fmap);
        let net = channels(&fmap, 0, 128, Act::Tanh);
        let inp = channels(&fmap, 128, 256, Act::Relu);
        let motion = t(&format!("iter.{stage}.0.motion"));
        let hx1 = cat(&[&net, &inp, &motion]);
        let mut g = Graph::new();
        let x = g.input("hx1", &hx1.shape);
        let h = gru_graph(&mut g, block, x);
        g.mark_output(h);
        let mut p = Program::compile(backend, Arc::new(g), CompileOptions::default())
            .unwrap_or_else(|e| panic!("{e}"));
        p.set_input(x, &hx1).unwrap();
        p.run().unwrap_or_else(|e| panic!("{e}"));
        let got = p.read(h).unwrap();
        let name = format!("iter.{stage}.0.net_out");
        check(&format!("{} {name}", backend.describe()), &got, &t(&name));
    }
}

#[test]
fn gru_matches_reference_cpu() {
    let Some(r) = reference() else { return };
    gru_golden(&Backend::Cpu, &r);
}

#[test]
fn gru_matches_reference_gpu() {
    let Some(r) = reference() else { return };
    let Some(gpu) = bicmp::ops::harness::test_gpu() else {
        return;
    };
    gru_golden(&gpu, &r);
}
