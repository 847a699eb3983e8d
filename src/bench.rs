//! Benchmarks behind `bicmp bench`: the op cases of the registry (`crate::ops::cases`) in perf
//! mode and the whole network, timed on a backend (GPU: timestamp queries where the adapter has them, else wall clock per
//! submission; CPU: wall clock), reported as median time, GFLOP/s and GB/s with the device.

use crate::backend::Backend;
use crate::error::Result;
use crate::graph::CompileOptions;
use crate::ops::harness::Case;
use crate::ops::Rng;
use crate::Tensor;
use std::time::Instant;

#[derive(Clone, Debug)]
pub struct BenchResult {
    pub name: String,
    pub backend: String,
    pub median_s: f64,
    pub min_s: f64,
    pub gflops: f64,
    pub gbps: f64,
    pub timer: &'static str,
}

/// Perf mode of a registry case (`crate::ops::cases`): compile its one-node graph on
/// `backend` as programs are compiled (memory reuse, no guard words), then `warmup` untimed
/// runs and `reps` timed ones; GFLOP/s and GB/s from the case's FLOP and byte counts.
pub fn run_case(
    backend: &Backend,
    case: Case,
    warmup: usize,
    reps: usize,
    opts: CompileOptions,
) -> Result<BenchResult> {
    let (name, flops, bytes) = (case.label(), case.flops(), case.bytes());
    let built = case.build(1)?;
    let mut prog = built.program(backend, opts)?;
    let mut times = Vec::new();
    let timer;
    match prog.gpu_program() {
        Some(gp) if gp.gpu().has_timestamps() => {
            timer = "gpu timestamps";
            for _ in 0..warmup {
                gp.run()?;
            }
            for _ in 0..reps {
                times.push(gp.profile()?.iter().sum::<f64>());
            }
        }
        _ => {
            timer = "wall clock";
            for _ in 0..warmup {
                prog.run()?;
            }
            for _ in 0..reps {
                let t = Instant::now();
                prog.run()?;
                times.push(t.elapsed().as_secs_f64());
            }
        }
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let median = times[times.len() / 2];
    Ok(BenchResult {
        name,
        backend: backend.describe(),
        median_s: median,
        min_s: times[0],
        gflops: flops as f64 / median / 1e9,
        gbps: bytes as f64 / median / 1e9,
        timer,
    })
}

/// The GEMM crate alone at the implicit-GEMM shape of a conv (M = Cout, K = Cin*kh*kw,
/// N = output pixels), both threads: the rate the CPU conv2d is measured against (issue 2
/// aims at least half of it).
pub fn gemm_reference(name: &str, m: usize, k: usize, n: usize, reps: usize) -> BenchResult {
    let mut rng = Rng::new(2);
    let a = rng.tensor(&[m, k], 0.1).data;
    let b = rng.tensor(&[k, n], 1.0).data;
    let mut c = vec![0f32; m * n];
    crate::ops::conv::gemm_into(&mut c, n, 0, m, n, k, &a, &b, n);
    let mut times = Vec::new();
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        crate::ops::conv::gemm_into(&mut c, n, 0, m, n, k, &a, &b, n);
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(|x, y| x.total_cmp(y));
    let med = times[times.len() / 2];
    BenchResult {
        name: name.to_string(),
        backend: "cpu".into(),
        median_s: med,
        min_s: times[0],
        gflops: 2.0 * (m * n * k) as f64 / med / 1e9,
        gbps: 4.0 * (m * k + k * n + m * n) as f64 / med / 1e9,
        timer: "wall clock (gemm crate only)",
    }
}

pub fn print_header() {
    println!(
        "{:<38} {:>11} {:>11} {:>9} {:>8}  timer",
        "case", "median", "min", "GFLOP/s", "GB/s"
    );
}

pub fn print_row(r: &BenchResult) {
    println!(
        "{:<38} {:>9.2}ms {:>9.2}ms {:>9.2} {:>8.2}  {}",
        r.name,
        r.median_s * 1e3,
        r.min_s * 1e3,
        r.gflops,
        r.gbps,
        r.timer
    );
}

/// A node's stage tag, "other" when it has none.
fn stage_name(n: &crate::graph::Node) -> &'static str {
    if n.stage.is_empty() {
        "other"
    } else {
        n.stage
    }
}

/// End-to-end forward timing of the network at `h x w` on `backend`, with a per-stage
/// breakdown from one profiled run and the memory plan's activation peak.
pub struct ModelBench {
    pub backend: String,
    /// The kernel policy as asked (`--kernels`, `--precision`) and the family it resolved to.
    pub policy: crate::gpu::KernelPolicy,
    pub family: &'static str,
    pub height: usize,
    pub width: usize,
    pub compile_s: f64,
    pub times_s: Vec<f64>,
    /// Seconds of the graph build alone (`compile_s` includes it).
    pub build_s: f64,
    pub stages: Vec<(String, f64, u64)>,
    pub activation_bytes: u64,
    pub live_peak_bytes: u64,
    pub constant_bytes: u64,
    pub gmac: f64,
    pub dispatches: usize,
    /// GPU: node activation traffic per forward pass and the concatenation inputs written in
    /// place (0 on the CPU).
    pub traffic_bytes: u64,
    pub in_place_values: usize,
    /// GPU: distinct convolution shapes, and how many a tuning cache's entry served.
    pub conv_shapes: (usize, usize),
    pub memory: MemoryReport,
}

/// Where the memory of a `bench model` process goes (bytes): what bicmp counts, and the
/// process's resident set at each step (`None` without `/proc/self/status`).
#[derive(Clone, Debug, Default)]
pub struct MemoryReport {
    /// The loaded weights the caller holds (all their values).
    pub weights_bytes: u64,
    /// Of the graph's constants, those that share their values with the loaded weights.
    pub constants_shared_bytes: u64,
    /// CPU: transformed weights prepared at compile time.
    pub prepared_bytes: u64,
    /// CPU: graph constants that only prepared nodes read (a CPU run does not touch them).
    pub prepared_raw_bytes: u64,
    /// CPU: the most the executor's buffer pool held.
    pub pool_peak_bytes: u64,
    /// CPU: heap trims in the last run.
    pub heap_trims: usize,
    /// Resident set when the benchmark started (the weights loaded), after the graph was
    /// built, after it was compiled, and the peak of the whole process so far at the end.
    pub rss_start: Option<u64>,
    pub rss_built: Option<u64>,
    pub rss_compiled: Option<u64>,
    pub rss_peak: Option<u64>,
}

/// The process's resident set size and its peak so far (`VmRSS`, `VmHWM` of
/// `/proc/self/status`), in bytes; `None` where that file is absent or unreadable.
pub fn process_rss() -> Option<(u64, u64)> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let field = |name: &str| -> Option<u64> {
        let line = s.lines().find(|l| l.starts_with(name))?;
        let kb: u64 = line[name.len()..]
            .trim()
            .trim_end_matches("kB")
            .trim()
            .parse()
            .ok()?;
        Some(kb * 1024)
    };
    Some((field("VmRSS:")?, field("VmHWM:")?))
}

/// Bytes of the graph's constants whose values are the loaded weights' own (shared, not
/// copied).
fn shared_constant_bytes(g: &crate::graph::Graph, weights: &crate::weights::Weights) -> u64 {
    let ptrs: std::collections::HashSet<usize> = weights
        .iter()
        .filter(|(_, t)| !t.data.is_empty())
        .map(|(_, t)| t.data.as_ptr() as usize)
        .collect();
    g.tensors
        .iter()
        .filter_map(|t| match &t.kind {
            crate::graph::TensorKind::Constant(c) => Some(c),
            _ => None,
        })
        .filter(|c| ptrs.contains(&(c.data.as_ptr() as usize)))
        .map(|c| c.data.len() as u64 * 4)
        .sum()
}

#[allow(clippy::too_many_arguments)]
pub fn run_model(
    backend: &Backend,
    weights: &crate::weights::Weights,
    h: usize,
    w: usize,
    reps: usize,
    opts: CompileOptions,
    profile_nodes: Option<&std::path::Path>,
) -> Result<ModelBench> {
    use crate::model::{Inputs, Model, ModelOptions, Runner};
    let family = match backend {
        Backend::Gpu(g) => g.kernels(&opts.kernels)?.family().name(),
        Backend::Cpu if opts.cpu_prepare => "cpu",
        Backend::Cpu => "cpu (direct)",
    };
    let rss_start = process_rss().map(|r| r.0);
    let t = Instant::now();
    let model = Model::build(weights, h, w, &ModelOptions::default())?;
    let rss_built = process_rss().map(|r| r.0);
    let build_s = t.elapsed().as_secs_f64();
    let gmac = model.graph.macs() as f64 / 1e9;
    let constants_shared_bytes = shared_constant_bytes(&model.graph, weights);
    let policy = opts.kernels;
    let mut runner = Runner::with_options(backend, model, opts)?;
    let compile_s = t.elapsed().as_secs_f64();
    let rss_compiled = process_rss().map(|r| r.0);
    let mut rng = Rng::new(3);
    let inputs = Inputs {
        image: rng.tensor(&[1, 3, h, w], 1.0),
        event_stack: Tensor {
            shape: vec![1, 1, h, w, 1, 10],
            data: (0..h * w * 10)
                .map(|_| (rng.below(3) as f32) - 1.0)
                .collect(),
        },
        event_voxel: rng.tensor(&[1, 5, h, w], 1.0),
    };
    // The inputs are set once and held only by the program (a forward pass on inputs already
    // in place, as the official benchmark times it). reps == 0: only the profiled run (its
    // total stands in for the timed median).
    runner.set_inputs_owned(inputs)?;
    let mut times_s = Vec::new();
    if reps > 0 {
        runner.program.run()?; // warm-up (pipelines, caches)
        for _ in 0..reps {
            let t = Instant::now();
            runner.program.run()?;
            times_s.push(t.elapsed().as_secs_f64());
        }
    }
    let per_node = runner.program.profile()?;
    if reps == 0 {
        times_s.push(per_node.iter().sum());
    }
    let g = runner.program.graph();
    // Per-node times as TSV (for kernel tuning; BICMP_PROFILE_NODES=FILE at the CLI).
    if let Some(path) = profile_nodes {
        let mut tsv = String::from("node\tkind\tinputs\tmacs\tseconds\n");
        for (n, &s) in g.nodes.iter().zip(&per_node) {
            let shapes: Vec<String> = n
                .inputs
                .iter()
                .map(|&i| crate::tensor::shape_str(g.shape(i)))
                .collect();
            tsv += &format!(
                "{}\t{}\t{}\t{}\t{s:.6}\n",
                n.name,
                n.op.kind(),
                shapes.join(" "),
                g.node_macs(n)
            );
        }
        crate::io::atomic_write(path, tsv.as_bytes())?;
    }
    let mut stages: Vec<(String, f64, u64)> = Vec::new();
    for (n, &s) in g.nodes.iter().zip(&per_node) {
        let st = stage_name(n).to_string();
        let macs = g.node_macs(n);
        match stages.iter_mut().find(|(name, _, _)| *name == st) {
            Some(e) => {
                e.1 += s;
                e.2 += macs;
            }
            None => stages.push((st, s, macs)),
        }
    }
    let st = runner.program.stats();
    Ok(ModelBench {
        backend: backend.describe(),
        policy,
        family,
        height: h,
        width: w,
        build_s,
        compile_s,
        times_s,
        stages,
        activation_bytes: st.activation_bytes,
        live_peak_bytes: st.live_peak_bytes,
        constant_bytes: st.constant_bytes,
        gmac,
        dispatches: st.dispatches,
        traffic_bytes: st.traffic_bytes,
        in_place_values: st.in_place_values,
        conv_shapes: (st.conv_shapes, st.conv_shapes_tuned),
        memory: MemoryReport {
            weights_bytes: weights.numel() as u64 * 4,
            constants_shared_bytes,
            prepared_bytes: st.prepared_bytes,
            prepared_raw_bytes: st.prepared_raw_bytes,
            pool_peak_bytes: st.pool_peak_bytes,
            heap_trims: st.heap_trims,
            rss_start,
            rss_built,
            rss_compiled,
            rss_peak: process_rss().map(|r| r.1),
        },
    })
}

impl ModelBench {
    /// The result as JSON (`bicmp bench model --json FILE`): generic fields a comparison
    /// script reads without knowing bicmp (`what`, `device`, `precision`, `kernels`,
    /// `median_s`, `times_s`, `peak_memory_bytes`), then bicmp's own detail.
    pub fn to_json(&self) -> serde_json::Value {
        let min = self.times_s.iter().cloned().fold(f64::INFINITY, f64::min);
        serde_json::json!({
            "what": "model",
            "tool": "bicmp",
            "version": env!("CARGO_PKG_VERSION"),
            "device": self.backend,
            "size": format!("{}x{}", self.height, self.width),
            "height": self.height,
            "width": self.width,
            "precision": self.policy.precision.name(),
            "kernels": self.family,
            "kernels_requested": self.policy.family.name(),
            "median_s": self.median(),
            "min_s": min,
            "times_s": self.times_s,
            "reps": self.times_s.len(),
            "peak_memory_bytes": self.activation_bytes + self.constant_bytes,
            "activation_bytes": self.activation_bytes,
            "live_peak_bytes": self.live_peak_bytes,
            "constant_bytes": self.constant_bytes,
            "dispatches": self.dispatches,
            "traffic_bytes": self.traffic_bytes,
            "concat_inputs_in_place": self.in_place_values,
            "conv_shapes": self.conv_shapes.0,
            "conv_shapes_tuned": self.conv_shapes.1,
            "gmac": self.gmac,
            "gflops": 2.0 * self.gmac / self.median(),
            "compile_s": self.compile_s,
            "build_s": self.build_s,
            "memory": {
                "weights_bytes": self.memory.weights_bytes,
                "constants_shared_bytes": self.memory.constants_shared_bytes,
                "prepared_bytes": self.memory.prepared_bytes,
                "prepared_raw_bytes": self.memory.prepared_raw_bytes,
                "pool_peak_bytes": self.memory.pool_peak_bytes,
                "heap_trims": self.memory.heap_trims,
                "rss_start_bytes": self.memory.rss_start,
                "rss_built_bytes": self.memory.rss_built,
                "rss_compiled_bytes": self.memory.rss_compiled,
                "rss_peak_bytes": self.memory.rss_peak,
            },
            "stages": self.stages.iter().map(|(name, s, macs)| serde_json::json!({
                "name": name, "seconds": s, "gmac": *macs as f64 / 1e9,
            })).collect::<Vec<_>>(),
        })
    }

    pub fn median(&self) -> f64 {
        let mut t = self.times_s.clone();
        t.sort_by(|a, b| a.partial_cmp(b).unwrap());
        t[t.len() / 2]
    }
    pub fn print(&self) {
        use crate::gpu::fmt_bytes;
        let med = self.median();
        println!(
            "model {}x{} on {} (kernels {}, {})",
            self.height,
            self.width,
            self.backend,
            self.family,
            self.policy.precision.name()
        );
        println!(
            "  forward: median {:.3} s over {} runs (min {:.3} s), {:.1} GMAC -> {:.1} GFLOP/s; build+compile {:.2} s (build {:.2} s)",
            med,
            self.times_s.len(),
            self.times_s.iter().cloned().fold(f64::INFINITY, f64::min),
            self.gmac,
            2.0 * self.gmac / med,
            self.compile_s,
            self.build_s
        );
        println!(
            "  memory: activations {} (memory plan; live peak {}), weights {}, {} dispatches",
            fmt_bytes(self.activation_bytes),
            fmt_bytes(self.live_peak_bytes),
            fmt_bytes(self.constant_bytes),
            self.dispatches
        );
        if self.traffic_bytes > 0 {
            println!(
                "  activation traffic {} per forward pass (each node's inputs and outputs once); {} concatenation inputs written in place by their producers",
                fmt_bytes(self.traffic_bytes),
                self.in_place_values
            );
        }
        let m = &self.memory;
        if self.backend.starts_with("cpu") {
            println!(
                "  cpu memory: loaded weights {} ({} of the graph's weights shared with them), prepared {} (raw weights only prepared nodes read: {}), pool peak {}, heap trims {}",
                fmt_bytes(m.weights_bytes),
                fmt_bytes(m.constants_shared_bytes),
                fmt_bytes(m.prepared_bytes),
                fmt_bytes(m.prepared_raw_bytes),
                fmt_bytes(m.pool_peak_bytes),
                m.heap_trims
            );
        }
        let rss = |r: Option<u64>| r.map_or("?".to_string(), fmt_bytes);
        println!(
            "  process resident set: {} at start, {} built, {} compiled, peak {}",
            rss(m.rss_start),
            rss(m.rss_built),
            rss(m.rss_compiled),
            rss(m.rss_peak)
        );
        if self.conv_shapes.0 > 0 {
            println!(
                "  convolutions: {} distinct shapes, {} tuned (from the tuning cache)",
                self.conv_shapes.0, self.conv_shapes.1
            );
        }
        let total: f64 = self.stages.iter().map(|s| s.1).sum();
        println!("  per stage (one profiled run, {:.3} s in total):", total);
        for (name, s, macs) in &self.stages {
            println!(
                "    {:<34} {:>9.1} ms {:>5.1}% {:>8.1} GMAC {:>7.1} GFLOP/s",
                name,
                s * 1e3,
                100.0 * s / total.max(1e-12),
                *macs as f64 / 1e9,
                2.0 * *macs as f64 / 1e9 / s.max(1e-12)
            );
        }
    }
}

/// The network's memory plan at `h x w` without running it (`bicmp bench model --plan-only`):
/// the graph is built, its dispatches recorded (bindings only) and planned for the adapter's
/// limits; no buffer or pipeline is created.
/// On the CPU backend (which frees every tensor after its last reader) the live peak of the
/// tensors is its activation peak.
pub fn plan_model(
    backend: &Backend,
    weights: &crate::weights::Weights,
    h: usize,
    w: usize,
    top: usize,
    policy: crate::gpu::KernelPolicy,
    tuning: Option<std::sync::Arc<crate::tune::TuneTable>>,
) -> Result<()> {
    use crate::gpu::fmt_bytes;
    use crate::graph::plan::{lifetimes, live_peak, Owner};
    use crate::graph::record::plan_report;
    use crate::model::{Model, ModelOptions};
    let model = Model::build(weights, h, w, &ModelOptions::default())?;
    let g = &model.graph;
    println!(
        "model {h}x{w} on {} (memory plan only, not run)",
        backend.describe()
    );
    match backend {
        Backend::Gpu(gpu) => {
            let opts = CompileOptions {
                kernels: policy,
                tuning,
                ..Default::default()
            };
            // In f16 the plan is that of the lowered graph (its nodes are the steps).
            let lowered = crate::graph::precision::lowered_for(gpu, g, &opts)?;
            if let Some(l) = &lowered {
                println!("  precision f16: {}", l.summary());
            }
            let g: &crate::graph::Graph = lowered.as_ref().map_or(g, |l| &l.graph);
            let r = plan_report(gpu, g, &opts)?;
            let convs = crate::graph::record::conv_shapes(gpu, g, &opts)?;
            println!(
                "  convolutions: {} distinct shapes, {} tuned (from the tuning cache)",
                convs.len(),
                convs.iter().filter(|c| c.1).count()
            );
            println!(
                "  activations: plan {} (live peak {}: plan / live peak {:.2}x), {} values",
                fmt_bytes(r.plan_bytes),
                fmt_bytes(r.live_peak_bytes),
                r.plan_bytes as f64 / r.live_peak_bytes.max(1) as f64,
                r.values.len()
            );
            let sizes: Vec<String> = r.arenas.iter().map(|&b| fmt_bytes(b)).collect();
            println!(
                "  arenas: {} ({}), offsets aligned to {} B, cap {}",
                r.arenas.len(),
                sizes.join(", "),
                r.limits.align,
                fmt_bytes(r.limits.max_arena),
            );
            println!(
                "  {} value pairs bound read-only and read-write by one dispatch kept in different arenas (WebGPU rule; without it the plan would be {})",
                r.conflicts,
                fmt_bytes(r.plan_without_conflicts_bytes)
            );
            println!(
                "  {} dispatches per forward pass; weights {} on the device ({} as stored)",
                r.dispatches,
                fmt_bytes(r.constant_bytes),
                fmt_bytes(model.graph.constant_bytes())
            );
            // The same plan with every concatenation input copied (before/after).
            let copied = plan_report(
                gpu,
                g,
                &CompileOptions {
                    concat_in_place: false,
                    ..opts.clone()
                },
            )?;
            println!(
                "  concatenations: {} inputs written in place by their producers: {} dispatches, activation traffic {} (every input copied: {} dispatches, {}); plan {} against {} (live peak {} against {}; {} conflicting pairs against {}, plan without them {} against {})",
                r.in_place_values,
                r.dispatches,
                fmt_bytes(r.traffic_bytes),
                copied.dispatches,
                fmt_bytes(copied.traffic_bytes),
                fmt_bytes(r.plan_bytes),
                fmt_bytes(copied.plan_bytes),
                fmt_bytes(r.live_peak_bytes),
                fmt_bytes(copied.live_peak_bytes),
                r.conflicts,
                copied.conflicts,
                fmt_bytes(r.plan_without_conflicts_bytes),
                fmt_bytes(copied.plan_without_conflicts_bytes)
            );
            let (xd, xb) = g.unfused_passes();
            println!(
                "  fusion: {} dispatches, activation traffic {} per forward pass; without the concatenations in place {}, {}; and without the fused epilogues, norm activations and GRU gate arithmetic too (each elementwise step its own pass, as the official code runs them) {}, {}",
                r.dispatches,
                fmt_bytes(r.traffic_bytes),
                copied.dispatches,
                fmt_bytes(copied.traffic_bytes),
                copied.dispatches + xd,
                fmt_bytes(copied.traffic_bytes + xb)
            );
            // The largest values live at the peak of each block of the network.
            let live = r.live_by_step();
            let mut blocks: Vec<(&str, usize)> = Vec::new(); // (block, step of its peak)
            for (i, n) in g.nodes.iter().enumerate() {
                let (st, step) = (stage_name(n), i + 1);
                match blocks.iter_mut().find(|(s, _)| *s == st) {
                    Some(e) if live[step] > live[e.1] => e.1 = step,
                    Some(_) => {}
                    None => blocks.push((st, step)),
                }
            }
            println!("  live peak per block (node running then; the {top} largest values live):");
            for (st, step) in blocks {
                println!(
                    "    {st}: {} at node '{}'",
                    fmt_bytes(live[step]),
                    g.nodes[step - 1].name
                );
                for (name, b) in r.live_at(step).into_iter().take(top) {
                    println!("      {:<64} {:>10}", name, fmt_bytes(b));
                }
            }
        }
        Backend::Cpu => {
            let lt = lifetimes(g, &[], u64::MAX)?;
            let iv: Vec<_> = lt
                .intervals
                .iter()
                .zip(&lt.owner)
                .filter(|(_, o)| matches!(o, Owner::Tensor(_)))
                .map(|(v, _)| *v)
                .collect();
            println!(
                "  activations: live peak {} (tensors freed after their last reader), weights {}",
                fmt_bytes(live_peak(&iv)),
                fmt_bytes(g.constant_bytes())
            );
        }
    }
    Ok(())
}
