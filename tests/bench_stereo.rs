//! Benchmark of the stereo-matching ops at the 480x640 shapes, on the CPU reference and on the
//! GPU adapter (`bicmp bench` will list the same cases). Not a test: run with
//! `cargo test --release --test bench_stereo -- --ignored --nocapture`.

use bicmp::bench::{print_header, print_row, run_case, BenchCase};
use bicmp::graph::Backend;

fn cases() -> Vec<BenchCase> {
    let mut v = bicmp::ops::gwc::bench_cases();
    v.extend(bicmp::ops::lookup::bench_cases());
    v.extend(bicmp::ops::convex::bench_cases());
    v.extend(bicmp::ops::gru::bench_cases());
    v
}

#[test]
#[ignore]
fn bench_stereo_ops() {
    let mut backends = vec![Backend::Cpu];
    if let Ok(g) = bicmp::gpu::Gpu::shared() {
        backends.push(Backend::Gpu(g));
    }
    for b in &backends {
        println!("backend: {}", b.describe());
        print_header();
        for c in cases() {
            let r = run_case(b, &c, 2, 7).unwrap_or_else(|e| panic!("{}: {e}", c.name));
            print_row(&r);
        }
    }
}
