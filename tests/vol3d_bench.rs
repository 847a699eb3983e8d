//! Benchmarks of the 3-D aggregation ops at their 480x640 shapes (ignored by default; timing
//! is not a test). Run with
//! `cargo test --release --test vol3d_bench -- --ignored --nocapture [cpu|gpu]`
//! (`BICMP_BENCH_REPS` sets the timed runs, default 3). Prints median wall-clock time per run
//! and GFLOP/s (2 x MAC) with the device.

use bicmp::graph::{Backend, CompileOptions, Program};
use bicmp::ops::conv3d::OpBench;
use bicmp::ops::{attention3d, conv3d, convt3d};
use std::sync::Arc;
use std::time::Instant;

fn cases() -> Vec<OpBench> {
    let mut v = conv3d::bench_cases();
    v.extend(convt3d::bench_cases());
    v.extend(attention3d::bench_cases());
    v
}

fn bench(backend: &Backend) {
    let reps: usize = std::env::var("BICMP_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let filter = std::env::var("BICMP_BENCH_FILTER").unwrap_or_default();
    println!("device: {}", backend.describe());
    for case in cases() {
        if !case.name.contains(&filter) {
            continue;
        }
        let (g, inputs) = (case.build)().unwrap();
        let macs = g.macs();
        let mut prog = Program::compile(backend, Arc::new(g), CompileOptions::default()).unwrap();
        for (id, t) in &inputs {
            prog.set_input(*id, t).unwrap();
        }
        prog.run().unwrap(); // warm-up (pipeline compile, first-touch)
        let mut times: Vec<f64> = (0..reps)
            .map(|_| {
                let t = Instant::now();
                prog.run().unwrap();
                t.elapsed().as_secs_f64()
            })
            .collect();
        times.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let med = times[times.len() / 2];
        println!(
            "{:<52} {:>7.2} GMAC {:>9.1} ms {:>8.2} GFLOP/s",
            case.name,
            macs as f64 / 1e9,
            med * 1e3,
            2.0 * macs as f64 / med / 1e9
        );
    }
}

#[test]
#[ignore]
fn bench_vol3d_cpu() {
    bench(&Backend::Cpu);
}

#[test]
#[ignore]
fn bench_vol3d_gpu() {
    bench(&Backend::Gpu(bicmp::gpu::Gpu::shared().unwrap()));
}
