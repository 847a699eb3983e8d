//! The network's memory plan: what `bench model --plan-only` reports is what a compiled
//! program allocates, it stays close to the live peak (the lower bound), and the CLI prints it
//! without running the network.

use bicmp::graph::record::plan_report;
use bicmp::graph::{Backend, CompileOptions, Program};
use bicmp::model::{Model, ModelOptions};
use bicmp::weights::Weights;
use std::process::Command;

#[test]
fn plan_only_report_matches_the_compiled_program() {
    let Some(b) = bicmp::ops::harness::test_gpu() else {
        return;
    };
    let Backend::Gpu(gpu) = &b else { return };
    let m = Model::build(&Weights::seeded(), 64, 96, &ModelOptions::default()).unwrap();
    let r = plan_report(gpu, &m.graph, &CompileOptions::default()).unwrap();
    let p = Program::compile(&b, m.graph.clone(), CompileOptions::default()).unwrap();
    let st = p.stats();
    assert_eq!(st.activation_bytes, r.plan_bytes);
    assert_eq!(st.live_peak_bytes, r.live_peak_bytes);
    assert_eq!(st.dispatches, r.dispatches);
    assert_eq!(st.constant_bytes, r.constant_bytes);
    assert_eq!(r.arenas.iter().sum::<u64>(), r.plan_bytes);
    assert!(r.plan_bytes >= r.live_peak_bytes);
    // Greedy by size lands within 1.07-1.09x of the live peak on this network at 80x144 to
    // 480x640 (benches/README.md); the slot planner it replaced needed 1.77x.
    let ratio = r.plan_bytes as f64 / r.live_peak_bytes as f64;
    assert!(ratio < 1.25, "plan / live peak {ratio:.3}");
    // The live peak is the largest sum of values live at one step.
    let live = r.live_by_step();
    assert_eq!(live.iter().copied().max(), Some(r.live_peak_bytes));
    let step = live.iter().position(|&b| b == r.live_peak_bytes).unwrap();
    let sum: u64 = r.live_at(step).iter().map(|&(_, b)| b).sum();
    assert_eq!(sum, r.live_peak_bytes);
    // Concatenation inputs written in place by their producers: each is one copy dispatch
    // fewer, and the plan is chosen so as to be no larger than with every input copied.
    let copied = CompileOptions {
        concat_in_place: false,
        ..Default::default()
    };
    let c = plan_report(gpu, &m.graph, &copied).unwrap();
    assert_eq!(c.in_place_values, 0);
    assert!(r.in_place_values >= 100, "{}", r.in_place_values);
    assert_eq!(c.dispatches - r.dispatches, r.in_place_values);
    assert!(r.traffic_bytes < c.traffic_bytes);
    assert!(r.plan_bytes <= c.plan_bytes);
    assert_eq!(st.in_place_values, r.in_place_values);
    assert_eq!(st.traffic_bytes, r.traffic_bytes);
}

#[test]
fn bench_plan_only_prints_the_plan_without_running() {
    let o = Command::new(env!("CARGO_BIN_EXE_bicmp"))
        .args([
            "bench",
            "model",
            "--plan-only",
            "--backend",
            "cpu",
            "--height",
            "64",
            "--width",
            "96",
        ])
        .env("XDG_RUNTIME_DIR", "/tmp")
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.contains("memory plan only, not run"), "{out}");
    assert!(out.contains("activations: live peak"), "{out}");
    assert!(!out.contains("forward:"), "{out}");
}
