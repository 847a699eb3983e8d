//! Benchmarks of the 3-D aggregation ops at their 480x640 shapes (ignored by default; timing
//! is not a test; `bicmp bench vol3d` runs the same cases). Run with
//! `cargo test --release --test vol3d_bench -- --ignored --nocapture [cpu|gpu]`
//! (`BICMP_BENCH_REPS` sets the timed runs, default 3; `BICMP_BENCH_FILTER` a substring of the
//! case names). Prints the device and load average, median wall-clock time per run, GFLOP/s
//! (2 x MAC), and the process CPU seconds per run (lavapipe runs in-process too), which on
//! this shared 2-core machine is steadier than wall time.

use bicmp::bench::BenchCase;
use bicmp::graph::{Backend, CompileOptions, Program};
use bicmp::ops::{attention3d, conv3d, convt3d};
use std::sync::Arc;
use std::time::Instant;

fn cases() -> Vec<BenchCase> {
    let mut v = conv3d::bench_cases();
    v.extend(convt3d::bench_cases());
    v.extend(attention3d::bench_cases());
    v
}

/// User + system CPU seconds of this process so far (Linux /proc; 0 elsewhere). On a shared
/// machine wall time depends on the load; CPU time much less so.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

fn bench(backend: &Backend) {
    let reps: usize = std::env::var("BICMP_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let filter = std::env::var("BICMP_BENCH_FILTER").unwrap_or_default();
    println!(
        "device: {} (load average {})",
        backend.describe(),
        load_average()
    );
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
        let c0 = cpu_seconds();
        let mut times: Vec<f64> = (0..reps)
            .map(|_| {
                let t = Instant::now();
                prog.run().unwrap();
                t.elapsed().as_secs_f64()
            })
            .collect();
        let cpu = (cpu_seconds() - c0) / reps as f64;
        times.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let med = times[times.len() / 2];
        let gflop = 2.0 * macs as f64 / 1e9;
        println!(
            "{:<52} {:>6.2} GMAC {:>9.1} ms {:>7.2} GFLOP/s | {:>6.2} cpu-s/run {:>6.2} GFLOP/cpu-s",
            case.name,
            macs as f64 / 1e9,
            med * 1e3,
            gflop / med,
            cpu,
            if cpu > 0.0 { gflop / cpu } else { 0.0 }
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
