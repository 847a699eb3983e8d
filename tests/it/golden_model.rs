//! The whole network against the official PyTorch code (case 2, 80x144, seeded weights):
//! every stored stage tensor and all 12 predictions, on the CPU backend and on the GPU
//! backend (lavapipe in CI). Case 3 (480x640) is `golden_case3.rs`.
//!
//! Reads the copy of case 2's reference tensors in tests/data/golden. Tolerances are the
//! reference tensors' README's (`../shared/reference/README.md`, outside this repository),
//! derived from the measured float32 vs
//! float64 drift of the official code (intermediates rel_l2 <= 4.3e-6, final disparity
//! 3.3e-7): intermediates rel_l2 <= 2e-5 and max_abs <= 5e-5 * max(1, max|ref|); iteration
//! predictions rel_l2 <= 1e-5 and max_abs <= 1e-3; final disparity rel_l2 <= 5e-6 and
//! max_abs <= 5e-4.

use bicmp::graph::Backend;
use bicmp::model::{Inputs, Model, ModelOptions, Runner};
use bicmp::tensor::{diff, read_safetensors, RawTensor};
use bicmp::weights::Weights;
use bicmp::Tensor;
use std::collections::BTreeMap;
use std::path::Path;

fn data(rel: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(rel)
}

/// (rel_l2 bound, max_abs bound) for a reference tensor.
fn bounds(name: &str, max_ref: f64) -> (f64, f64) {
    if name == "output.disparity" {
        (5e-6, 5e-4)
    } else if name.starts_with("iter.pred.") || name.ends_with(".up4") {
        (1e-5, 1e-3)
    } else {
        (2e-5, 5e-5 * max_ref.max(1.0))
    }
}

fn inputs_from(r: &BTreeMap<String, RawTensor>) -> Inputs {
    Inputs {
        image: r["input.image"].to_f32(),
        event_stack: r["input.event_stack"].to_f32(),
        event_voxel: r["input.event_voxel"].to_f32(),
    }
}

/// Reference tensors the graph users run does not hold, with where they are checked instead.
const NOT_OBSERVABLE: &[(&str, &str)] = &[
    (
        "vol4.hg1.conv5",
        "the hourglass fuses conv5 with its residual and relu; golden_vol3d checks the layer",
    ),
    (
        "vol4.hg2.conv5",
        "the hourglass fuses conv5 with its residual and relu; golden_vol3d checks the layer",
    ),
];

/// Compare every reference tensor with the dump under the golden bounds ([`bounds`]);
/// returns the failures.
fn compare(
    r: &BTreeMap<String, RawTensor>,
    got: &BTreeMap<String, Tensor>,
    backend: &str,
) -> Vec<String> {
    compare_with(r, got, |name, g, want| {
        let d = diff(g, want);
        let (rl, ma) = bounds(name, d.max_abs_ref);
        let ok = d.non_finite == 0 && d.rel_l2 <= rl && d.max_abs <= ma;
        eprintln!(
            "{backend:>4} {name:<34} {d} {}",
            if ok { "ok" } else { "FAIL" }
        );
        (!ok).then(|| format!("{name}: {d} (bounds rel_l2 {rl:.1e}, max_abs {ma:.1e})"))
    })
}

/// Every observable reference tensor against the dump `got` with `check(name, got, want)`,
/// which returns a failure message or `None`; a tensor not produced or of another shape
/// fails. At least 100 tensors must be compared.
fn compare_with(
    r: &BTreeMap<String, RawTensor>,
    got: &BTreeMap<String, Tensor>,
    check: impl Fn(&str, &[f32], &[f32]) -> Option<String>,
) -> Vec<String> {
    let mut failures = Vec::new();
    let mut checked = 0;
    for (name, want) in r {
        if name.starts_with("input.")
            || name == "stage.fnet_V.fmap16_unused"
            || NOT_OBSERVABLE.iter().any(|(n, _)| n == name)
        {
            continue;
        }
        let want = want.to_f32();
        let Some(g) = got.get(name) else {
            failures.push(format!("{name}: not produced"));
            continue;
        };
        if g.shape != want.shape {
            failures.push(format!(
                "{name}: shape {:?} vs reference {:?}",
                g.shape, want.shape
            ));
            continue;
        }
        failures.extend(check(name, &g.data, &want.data));
        checked += 1;
    }
    assert!(checked >= 100, "only {checked} reference tensors compared");
    failures
}

/// Case 2's reference tensors, and the dump of the network compiled with `opts` on `backend`
/// (every stage tensor, the 12 predictions as `iter.pred.NN`, the final disparity), with
/// the program's statistics.
fn run_case2(
    backend: &Backend,
    opts: bicmp::graph::CompileOptions,
) -> (
    BTreeMap<String, RawTensor>,
    BTreeMap<String, Tensor>,
    bicmp::graph::ProgramStats,
) {
    let r = read_safetensors(&data("golden/case2.safetensors.zst")).unwrap();
    let w = Weights::seeded();
    let model = Model::build(
        &w,
        80,
        144,
        &ModelOptions {
            predictions: true,
            dump: true,
        },
    )
    .unwrap();
    let mut runner = Runner::with_options(backend, model, opts).unwrap();
    let out = runner.run(&inputs_from(&r)).unwrap();
    assert_eq!(out.predictions.len(), 12);
    let mut got = out.dump;
    for (k, p) in out.predictions.iter().enumerate() {
        got.insert(format!("iter.pred.{k:02}"), p.clone());
    }
    got.insert("output.disparity".into(), out.disparity.clone());
    (r, got, runner.program.stats())
}

/// Case 2 on `backend`; `cpu_prepare: false`: the CPU backend's reference paths (direct
/// convolutions, no Winograd).
fn case2(backend: Backend, cpu_prepare: bool) {
    // The kernel family from BICMP_TEST_KERNELS (auto by default; subgroup_widths runs this
    // test as a child with each family).
    let opts = bicmp::graph::CompileOptions {
        kernels: crate::subgroup_widths::test_policy(),
        cpu_prepare,
        ..Default::default()
    };
    case2_with(backend, opts);
}

/// Case 2 compiled with `opts`; returns the program's statistics.
fn case2_with(backend: Backend, opts: bicmp::graph::CompileOptions) -> bicmp::graph::ProgramStats {
    let cpu_prepare = opts.cpu_prepare;
    let (r, got, stats) = run_case2(&backend, opts);
    let label = match (backend.is_gpu(), cpu_prepare) {
        (true, _) => "gpu",
        (false, true) => "cpu",
        (false, false) => "cpud",
    };
    let failures = compare(&r, &got, label);
    assert!(
        failures.is_empty(),
        "{} tensors out of tolerance on {}:\n{}",
        failures.len(),
        backend.describe(),
        failures.join("\n")
    );
    stats
}

/// Case 2 on the GPU with a tuning cache that forces a configuration other than the
/// adapter's default on every convolution shape (the last candidate of its list; where the
/// adapter has subgroups, every sixth shape in the tiled family and the others in the
/// subgroup family, which is several times faster on lavapipe), written to a file and read
/// back as the CLI does: the program reports every shape tuned and every stage tensor holds
/// its golden bound.
fn case2_gpu_with_a_cache_of_non_default_configurations(b: Backend) {
    use bicmp::gpu::{KernelFamily, KernelPolicy};
    use bicmp::ops::conv::config::{candidates, ConvConfig, ConvShape};
    let Backend::Gpu(g) = &b else { unreachable!() };
    let model = Model::build(&Weights::seeded(), 80, 144, &ModelOptions::default()).unwrap();
    let shapes = bicmp::graph::record::conv_shapes(g, &model.graph, &Default::default()).unwrap();
    let mut t = bicmp::tune::TuneTable::new(bicmp::tune::TuneKey::of(g), "144x80".into());
    for (i, (key, _)) in shapes.iter().enumerate() {
        let cout = ConvShape::parse(key).unwrap().cout;
        let (fam, lanes) = match g.subgroup_support() {
            Ok(l) if i % 6 != 0 => (KernelFamily::Subgroup, Some(l)),
            _ => (KernelFamily::Portable, None),
        };
        let k = g
            .kernels(&KernelPolicy {
                family: fam,
                ..Default::default()
            })
            .unwrap();
        let default = ConvConfig::default_for(g.class(), k, cout);
        let c = candidates(fam, cout, lanes, &g.limits)
            .into_iter()
            .rev()
            .find(|c| *c != default)
            .unwrap();
        let e = bicmp::tune::TuneEntry {
            config: c,
            seconds: 1.0,
            default_seconds: 1.0,
        };
        t.entries.insert((key.clone(), fam), e);
    }
    let path = crate::common::tmpdir("golden-tune").join("tune.json");
    t.save(&path).unwrap();
    let st = bicmp::tune::load_for(g, &path);
    let table = st.table().unwrap_or_else(|| panic!("{}", st.describe()));
    let opts = bicmp::graph::CompileOptions {
        tuning: Some(table),
        ..Default::default()
    };
    let stats = case2_with(b.clone(), opts);
    assert_eq!(stats.conv_shapes, shapes.len());
    assert_eq!(stats.conv_shapes_tuned, shapes.len());
}

#[test]
fn case2_every_stage_tensor_cpu() {
    case2(Backend::Cpu, true);
}

/// The CPU backend without its prepared fast paths (the direct convolutions everywhere).
#[test]
fn case2_every_stage_tensor_cpu_direct() {
    case2(Backend::Cpu, false);
}

/// Case 2 on the GPU. Run plainly (CI): with the tuning cache of non-default configurations
/// above, so that one lavapipe run of the network checks both the cache and the golden bounds
/// (the defaults run the whole network in case 3, the demo and the sequence tests, and every
/// candidate is bit-identical to the default op by op in
/// `every_candidate_matches_cpu_with_guard_words`). As a child of `subgroup_widths`
/// (`BICMP_TEST_KERNELS` set): the defaults of that kernel family.
#[test]
fn case2_every_stage_tensor_gpu() {
    let Some(b) = bicmp::ops::harness::test_gpu() else {
        return;
    };
    if std::env::var_os("BICMP_TEST_KERNELS").is_some() {
        case2(b, true);
    } else {
        case2_gpu_with_a_cache_of_non_default_configurations(b);
    }
}

/// Without predictions or a dump, the mask head runs only on the last iteration of each stage:
/// the final disparity must be the same (bit for bit on the CPU: the same ops in the same
/// order), and the graph smaller.
#[test]
fn lean_graph_gives_the_same_disparity() {
    let r = read_safetensors(&data("golden/case2.safetensors.zst")).unwrap();
    let w = Weights::seeded();
    let lean = Model::build(&w, 80, 144, &ModelOptions::default()).unwrap();
    let full = Model::build(
        &w,
        80,
        144,
        &ModelOptions {
            predictions: true,
            dump: false,
        },
    )
    .unwrap();
    assert!(lean.graph.macs() < full.graph.macs());
    let mut a = Runner::new(&Backend::Cpu, lean).unwrap();
    let mut b = Runner::new(&Backend::Cpu, full).unwrap();
    let da = a.run(&inputs_from(&r)).unwrap().disparity;
    let db = b.run(&inputs_from(&r)).unwrap().disparity;
    assert_eq!(da.data, db.data);
    let d = diff(&da.data, &r["output.disparity"].to_f32().data);
    assert!(d.rel_l2 <= 5e-6 && d.max_abs <= 5e-4, "{d}");
}

/// A dump observes the graph users run: building with `dump` records taps, never nodes (the
/// same nodes, ops, inputs and outputs in the same order), and every node carries its stage.
#[test]
fn dump_observes_the_same_graph() {
    let w = Weights::seeded();
    let nodes = |m: &Model| -> Vec<String> {
        m.graph
            .nodes
            .iter()
            .map(|n| {
                format!(
                    "{} [{}] {:?} {:?} {:?}",
                    n.name, n.stage, n.op, n.inputs, n.outputs
                )
            })
            .collect()
    };
    for predictions in [false, true] {
        let opts = |dump| ModelOptions { predictions, dump };
        let plain = Model::build(&w, 64, 96, &opts(false)).unwrap();
        let dump = Model::build(&w, 64, 96, &opts(true)).unwrap();
        assert_eq!(nodes(&plain), nodes(&dump));
        // Every reference tensor but the 2 unobservable ones (12 predictions or 2 x4 maps).
        let want = if predictions { 110 } else { 90 };
        assert!(plain.dump.is_empty(), "{}", plain.dump.len());
        assert!(dump.dump.len() >= want, "{} taps", dump.dump.len());
        assert!(plain.graph.nodes.iter().all(|n| !n.stage.is_empty()));
    }
}

/// Mean and max |got - want| (pixels for a disparity).
fn abs_err(got: &[f32], want: &[f32]) -> (f64, f64) {
    let (mut sum, mut max) = (0f64, 0f64);
    for (g, w) in got.iter().zip(want) {
        let d = (*g as f64 - *w as f64).abs();
        sum += d;
        max = max.max(d);
    }
    (sum / got.len().max(1) as f64, max)
}

/// Case 2 on the GPU in f16 (`--precision f16`: f16 storage, f32 accumulation; see
/// `bicmp::graph::precision`) against the official f32 output. Every stage tensor's drift is
/// printed (`--nocapture`: the table of benches/README.md "f16 on lavapipe"). Bounds from the
/// drift measured on lavapipe (benches/README.md): the final disparity and the iteration
/// predictions within mean |Δ| F16_MEAN_PX and max |Δ| F16_MAX_PX, and every intermediate within rel_l2 F16_STAGE_REL_L2 (a loose check that no stage has gone
/// wrong: an f16 value that overflowed or a cast in the wrong place gives rel_l2 near 1).
#[test]
fn case2_f16_gpu_holds_the_measured_drift() {
    let Some(b) = bicmp::ops::harness::test_gpu() else {
        return;
    };
    let bicmp::graph::Backend::Gpu(g) = &b else {
        return;
    };
    if !g.has_f16() {
        eprintln!("SKIP: adapter {} has no SHADER_F16", g.info.name);
        return;
    }
    // Measured on lavapipe (benches/README.md "f16 on lavapipe"): final disparity mean |Δ|
    // 0.0092 px, max |Δ| 0.039 px; predictions up to 0.011 / 0.046 px; intermediates rel_l2
    // up to 8.2e-3. Bounds: about 2.5x those (other adapters round and order the f32 sums
    // differently).
    const F16_MEAN_PX: f64 = 0.025;
    const F16_MAX_PX: f64 = 0.1;
    const F16_STAGE_REL_L2: f64 = 2e-2;
    let opts = bicmp::graph::CompileOptions {
        kernels: bicmp::gpu::KernelPolicy {
            precision: bicmp::gpu::Precision::F16,
            ..Default::default()
        },
        ..Default::default()
    };
    let (r, got, _) = run_case2(&b, opts);
    let failures = compare_with(&r, &got, |name, t, want| {
        let d = diff(t, want);
        let (mean, max) = abs_err(t, want);
        let ok = if name == "output.disparity" || name.starts_with("iter.pred.") {
            d.non_finite == 0 && mean <= F16_MEAN_PX && max <= F16_MAX_PX
        } else {
            d.non_finite == 0 && d.rel_l2 <= F16_STAGE_REL_L2
        };
        eprintln!(
            "f16 | {name:<34} | {:.2e} | {:.2e} | {:.2e} | {mean:.2e} | {}",
            d.rel_l2,
            d.max_abs,
            d.max_abs_ref,
            if ok { "ok" } else { "FAIL" }
        );
        (!ok).then(|| format!("{name}: {d}, mean |d| {mean:.3e}, max |d| {max:.3e}"))
    });
    assert!(
        failures.is_empty(),
        "f16 drift over the measured bounds:\n{}",
        failures.join("\n")
    );
}
