//! The `bicmp` command line. Thin: parses arguments and calls the library.
//! Every failure prints one line `error: <message>` and exits with status 1.

use bicmp::graph::Backend;
use clap::{Args, Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "bicmp",
    version,
    about = "Bi-CMPStereo event-frame stereo on any GPU (WGSL) or the CPU"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
    /// CPU threads for everything that runs on the CPU (the CPU backend, event
    /// representations, frame warp; default: one per core).
    #[arg(long, global = true, value_name = "N", value_parser = parse_threads)]
    threads: Option<usize>,
}

fn parse_threads(s: &str) -> Result<usize, String> {
    let n: usize = s
        .trim()
        .parse()
        .map_err(|_| format!("'{s}' is not a thread count"))?;
    if n == 0 || n > bicmp::backend::MAX_THREADS {
        return Err(format!(
            "{n} is out of range (1..={})",
            bicmp::backend::MAX_THREADS
        ));
    }
    Ok(n)
}

#[derive(Subcommand)]
enum Cmd {
    /// Event files: info, convert, represent.
    #[command(subcommand)]
    Events(bicmp::events::cli::EventsCmd),
    /// Frames: warp a left frame into the left event camera.
    #[command(subcommand)]
    Frame(bicmp::io::frame_cli::FrameCmd),
    /// List the GPU adapters, the one bicmp would use, its limits and features, its class and
    /// default convolution configurations, and the tuning cache in use.
    Info(bicmp::cli::TuneCacheArg),
    /// Time every candidate configuration of the network's convolution shapes on this GPU and
    /// write the tuning cache that compilation then uses (see README "Tuning").
    Tune(TuneArgs),
    /// Benchmarks (GFLOP/s, GB/s) with the device named.
    Bench(BenchArgs),
    /// Metrics of predicted disparity PNGs against DSEC ground truth.
    Eval(bicmp::eval::cli::EvalArgs),
    Weights(bicmp::weights::cli::WeightsArgs),
    /// Run the network on tensors from a safetensors file (compare with a PyTorch dump).
    RunTensors(bicmp::cli::RunTensorsArgs),
    /// The whole pipeline from files: frame warp, event representations, network, export.
    Infer(bicmp::cli::InferArgs),
    /// Disparity for every sample of DSEC sequences, in the DSEC submission format.
    Sequence(bicmp::sequence::SequenceArgs),
    /// The whole pipeline on the bundled DSEC-style sample, outputs and metrics in a folder.
    Demo(bicmp::demo::DemoArgs),
}

#[derive(Args)]
struct TuneArgs {
    /// The input size (WxH) whose convolution shapes are tuned: 640x480 is the network's 480
    /// rows by 640 columns.
    #[arg(long, default_value = "640x480", value_name = "WxH")]
    size: String,
    /// Weights file the graph is built with (default: the seeded weights, as `bench model`;
    /// timings don't depend on values).
    #[arg(long)]
    weights: Option<std::path::PathBuf>,
    /// Kernel families to time: auto (both where the adapter serves the subgroup kernels),
    /// portable or subgroup.
    #[arg(long, default_value = "auto", value_parser = ["auto", "portable", "subgroup"])]
    kernels: String,
    /// Timed repetitions per candidate (the median is kept), after one warm-up.
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// Only the shapes whose key contains this (e.g. `convt`, `co64 `, `k1x7x7`).
    #[arg(long)]
    filter: Option<String>,
    /// At most this many shapes (the first in graph order).
    #[arg(long, value_name = "N")]
    max_shapes: Option<usize>,
    /// At most this many candidates per shape and family (the first; the default is always
    /// timed): a quick smoke run on a slow adapter.
    #[arg(long, value_name = "N")]
    max_candidates: Option<usize>,
    /// The cache file to write (default: as `--tune-cache` of the other commands: the adapter's
    /// file in the user's cache folder, or $BICMP_TUNE_CACHE). Entries of a valid cache
    /// already there are kept unless re-measured.
    #[arg(long, value_name = "FILE")]
    cache: Option<std::path::PathBuf>,
    /// Only list the shapes that would be tuned (after --filter and --max-shapes).
    #[arg(long)]
    list: bool,
}

#[derive(Args)]
struct BenchArgs {
    /// What to benchmark: `pipeline` (frames/s end to end on a DSEC sequence, --seq), `model`
    /// (the whole forward pass, per stage), `ops` (the dominant convolutions), `ops2d` (the
    /// 2-D memory-bound ops), `stereo` (gwc volumes, disparity pyramids, lookups, convex
    /// upsampling, GRU gates), `vol3d` (3-D convs, transposed convs and the window attention
    /// of the 1/4-scale aggregation).
    #[arg(default_value = "ops")]
    what: String,
    /// gpu, cpu, both, or auto (a hardware GPU if there is one, else cpu).
    #[arg(long, default_value = "both", value_parser = ["gpu", "cpu", "both", "auto"])]
    backend: String,
    /// `pipeline`: a DSEC sequence folder (or a test/ folder or dataset root).
    #[arg(long, value_name = "DIR")]
    seq: Option<std::path::PathBuf>,
    /// `pipeline`: run the network on a centred WxH window (default: the whole sensor).
    #[arg(long, value_name = "WxH")]
    size: Option<String>,
    /// `pipeline`: run the sample list this many times.
    #[arg(long, default_value_t = 1)]
    repeat: usize,
    /// `pipeline`: also write the results as JSON (frames, seconds_per_frame,
    /// network_seconds_per_frame, overhead_fraction, host_device_bytes_per_frame, per stage).
    /// `model`: median_s, times_s, min_s, peak_memory_bytes, dispatches, device, precision,
    /// kernels, per stage (one object, or {"runs": [...]} for several backends).
    #[arg(long, value_name = "FILE")]
    json: Option<std::path::PathBuf>,
    /// Only cases whose name contains this.
    #[arg(long)]
    filter: Option<String>,
    /// GPU kernel family: auto, portable or subgroup (see `bicmp infer --help`).
    #[arg(long, default_value = "auto", value_parser = ["auto", "portable", "subgroup"])]
    kernels: String,
    /// GPU storage precision: f32 or f16 (f16 storage, f32 accumulation; needs SHADER_F16).
    #[arg(long, default_value = "f32", value_parser = ["f32", "f16"])]
    precision: String,
    /// Timed repetitions per case (the median is reported); `model` with 0: only one profiled
    /// run (its per-node total is reported; BICMP_PROFILE_NODES=FILE writes per-node times).
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// `model`: input height.
    #[arg(long, default_value_t = 480, value_parser = bicmp::limits::parse_side)]
    height: usize,
    /// `model`: input width.
    #[arg(long, default_value_t = 640, value_parser = bicmp::limits::parse_side)]
    width: usize,
    /// `model`: weights file (default: the seeded weights; timings don't depend on values).
    #[arg(long)]
    weights: Option<std::path::PathBuf>,
    /// `model`: only build the graph and print its memory plan for the adapter's limits (plan
    /// total, arenas, live peak, the largest values live at each block's peak); nothing runs.
    #[arg(long)]
    plan_only: bool,
    /// Op groups: check mode instead of timing (each case on the GPU against the CPU, with
    /// guard words; the error and its bound are printed, out-of-bound cases fail).
    #[arg(long)]
    check: bool,
    #[command(flatten)]
    tune: bicmp::cli::TuneCacheArg,
    /// The cpu backend's convolutions: winograd (the default policy, see
    /// `src/ops/conv/winograd.rs`), direct (every op's reference path), or both (`ops`: each
    /// case both ways, one after the other; `model`: a direct run, then a Winograd one).
    #[arg(long, default_value = "winograd", value_parser = ["winograd", "direct", "both"])]
    cpu_conv: String,
    /// The cpu backend's transformed (Winograd) weights: prepared in every run, each held
    /// only while the layers using it run (`run`, the default: ~300 MiB less memory, the
    /// transforms redone each run), or once at compile time and kept (`compile`); the
    /// results are bit-identical.
    #[arg(long, default_value = "run", value_parser = ["compile", "run"])]
    cpu_prepare: String,
}

fn info(t: &bicmp::cli::TuneCacheArg) -> bicmp::Result<()> {
    let all = bicmp::gpu::list_adapters();
    println!("adapters found: {}", all.len());
    for a in &all {
        println!("  - {}", bicmp::gpu::describe(a));
    }
    match bicmp::gpu::Gpu::shared() {
        Ok(g) => {
            print!("{}", g.report());
            println!("  tuning cache:               {}", t.status(&g).describe());
        }
        Err(e) => println!("no GPU backend: {e}"),
    }
    println!("cpu backend: {} threads", rayon::current_num_threads());
    Ok(())
}

fn bench_pipeline(a: &BenchArgs, backends: &[Backend]) -> bicmp::Result<()> {
    let policy = bicmp::cli::parse_policy(&a.kernels, &a.precision)?;
    let Some(seq) = &a.seq else {
        bicmp::bail!("bench pipeline needs --seq DIR (a DSEC sequence, e.g. tests/data/dsec-mini/test/synth_00_a)");
    };
    let size = match &a.size {
        None => bicmp::pipeline::Size::Full,
        Some(s) => {
            let (w, h) = s
                .split_once(['x', 'X'])
                .and_then(|(w, h)| Some((w.trim().parse().ok()?, h.trim().parse().ok()?)))
                .ok_or_else(|| bicmp::err!("--size {s}: expected WxH, e.g. 64x48"))?;
            bicmp::pipeline::Size::Centred {
                width: w,
                height: h,
            }
        }
    };
    if let Some(j) = &a.json {
        bicmp::io::staged::check_output_path(j)?;
    }
    let w = std::sync::Arc::new(match &a.weights {
        Some(p) => bicmp::pipeline::load_weights(p)?,
        None => bicmp::weights::Weights::seeded(),
    });
    let mut runs = Vec::new();
    for b in backends {
        let r =
            bicmp::pipeline::bench::run(b, w.clone(), seq, size, a.repeat, policy, a.tune.load(b))?;
        r.print();
        runs.push(r.to_json());
    }
    if let Some(j) = &a.json {
        write_json(j, runs)?;
    }
    Ok(())
}

/// One run as its object, several as `{"runs": [...]}`, written atomically.
fn write_json(j: &std::path::Path, mut runs: Vec<serde_json::Value>) -> bicmp::Result<()> {
    let v = if runs.len() == 1 {
        runs.remove(0)
    } else {
        serde_json::json!({ "runs": runs })
    };
    let text = serde_json::to_string_pretty(&v)
        .map_err(|e| bicmp::err!("{}: cannot serialise: {e}", j.display()))?;
    bicmp::io::atomic_write(j, format!("{text}\n").as_bytes())?;
    println!("wrote {}", j.display());
    Ok(())
}

fn tune(a: TuneArgs) -> bicmp::Result<()> {
    let (w, h) = a
        .size
        .split_once(['x', 'X'])
        .and_then(|(w, h)| {
            Some((
                w.trim().parse::<usize>().ok()?,
                h.trim().parse::<usize>().ok()?,
            ))
        })
        .ok_or_else(|| bicmp::err!("--size {}: expected WxH, e.g. 64x48", a.size))?;
    for (side, v) in [("width", w), ("height", h)] {
        bicmp::limits::parse_side(&v.to_string())
            .map_err(|e| bicmp::err!("--size {}: {side} {e}", a.size))?;
    }
    let family: bicmp::gpu::KernelFamily = a.kernels.parse()?;
    let gpu = bicmp::gpu::Gpu::shared()?;
    let cache_arg = bicmp::cli::TuneCacheArg {
        tune_cache: a.cache.clone(),
        no_tune_cache: false,
    };
    let path = cache_arg.path(&gpu).ok_or_else(|| {
        bicmp::err!("no cache folder (neither XDG_CACHE_HOME nor HOME is set): pass --cache FILE")
    })?;
    bicmp::io::staged::check_output_path(&path)?;
    let weights = match &a.weights {
        Some(p) => bicmp::weights::Weights::load(p)?,
        None => bicmp::weights::Weights::seeded(),
    };
    let opts = bicmp::tune::TuneOptions {
        height: h,
        width: w,
        family,
        reps: a.reps,
        filter: a.filter.clone(),
        max_shapes: a.max_shapes,
        max_candidates: a.max_candidates,
    };
    if a.list {
        for k in bicmp::tune::network_shapes(&gpu, &weights, &opts)? {
            println!("{k}");
        }
        return Ok(());
    }
    let mut table = bicmp::tune::tune(&gpu, &weights, &opts, &mut |l| println!("{l}"))?;
    let measured = table.len();
    // Keep what a valid cache already holds for other shapes (other sizes, other filters).
    let old = bicmp::tune::load_for(&gpu, &path);
    if let Some(n) = old.notice() {
        eprintln!("{n}");
    }
    let mut kept = 0;
    if let Some(old) = old.table() {
        for (k, e) in &old.entries {
            if !table.entries.contains_key(k) {
                table.entries.insert(k.clone(), *e);
                kept += 1;
            }
        }
    }
    table.save(&path)?;
    println!(
        "wrote {} ({measured} entries measured now{})",
        path.display(),
        if kept > 0 {
            format!(", {kept} kept from the cache there")
        } else {
            String::new()
        }
    );
    Ok(())
}

fn bench(a: BenchArgs) -> bicmp::Result<()> {
    let policy = bicmp::cli::parse_policy(&a.kernels, &a.precision)?;
    // The compile options of each run on backend `b` (`--cpu-conv both`: direct, then
    // Winograd, on the cpu backend).
    let compile_options = |b: &Backend| -> Vec<bicmp::graph::CompileOptions> {
        let base = bicmp::graph::CompileOptions {
            kernels: policy,
            tuning: a.tune.load(b),
            ..Default::default()
        };
        let prepare: &[bool] = match (b.is_gpu(), a.cpu_conv.as_str()) {
            (true, _) | (false, "winograd") => &[true],
            (false, "direct") => &[false],
            _ => &[false, true],
        };
        prepare
            .iter()
            .map(|&cpu_prepare| bicmp::graph::CompileOptions {
                cpu_prepare,
                cpu_prepare_per_run: a.cpu_prepare == "run",
                ..base.clone()
            })
            .collect()
    };
    let mut backends = Vec::new();
    if a.backend == "auto" {
        let (b, why) = bicmp::cli::choose_backend("auto")?;
        bicmp::cli::check_policy(&b, &policy, why.as_deref())?;
        backends.push(b);
    }
    if a.backend == "gpu" || a.backend == "both" {
        let b = Backend::from_name("gpu")?;
        bicmp::cli::check_policy(&b, &policy, None)?;
        backends.push(b);
    }
    if a.backend == "cpu" || (a.backend == "both" && policy.is_default()) {
        // `both` with a non-default policy: the policy is a GPU one, the cpu run is left out.
        bicmp::cli::check_policy(&Backend::Cpu, &policy, None)?;
        backends.push(Backend::Cpu);
    }
    if a.what == "pipeline" {
        return bench_pipeline(&a, &backends);
    }
    if a.what == "model" {
        if let Some(j) = &a.json {
            bicmp::io::staged::check_output_path(j)?;
        }
        let mut runs = Vec::new();
        let w = match &a.weights {
            Some(p) => bicmp::weights::Weights::load(p)?,
            None => bicmp::weights::Weights::seeded(),
        };
        for b in &backends {
            if a.plan_only {
                bicmp::bench::plan_model(b, &w, a.height, a.width, 4, policy, a.tune.load(b))?;
            } else {
                let nodes = std::env::var_os("BICMP_PROFILE_NODES").map(std::path::PathBuf::from);
                for opts in compile_options(b) {
                    let r = bicmp::bench::run_model(
                        b,
                        &w,
                        a.height,
                        a.width,
                        a.reps,
                        opts,
                        nodes.as_deref(),
                    )?;
                    r.print();
                    runs.push(r.to_json());
                }
            }
        }
        if let (Some(j), false) = (&a.json, runs.is_empty()) {
            write_json(j, runs)?;
        }
        return Ok(());
    }
    let selected = || -> bicmp::Result<Vec<bicmp::ops::harness::Case>> {
        Ok(bicmp::ops::cases::group(&a.what)?
            .into_iter()
            .filter(|c| {
                a.filter
                    .as_ref()
                    .is_none_or(|f| c.label().contains(f.as_str()))
            })
            .collect())
    };
    if a.check {
        // Check mode: every selected case on the GPU against the CPU, guard words on.
        let gpu = Backend::from_name("gpu")?;
        println!("check mode on {} (bound: tol x max|cpu|)", gpu.describe());
        let mut failed = 0;
        for c in selected()? {
            let r = bicmp::ops::harness::check_case_with(c, &gpu, 1, policy)?;
            for (d, bound) in &r.diffs {
                println!("{:<38} {d} bound {bound:.2e}", r.name);
            }
            if !r.passed() {
                failed += 1;
                println!("{:<38} FAILED", r.name);
            }
        }
        if failed > 0 {
            bicmp::bail!("{failed} case(s) out of their bound");
        }
        return Ok(());
    }
    for b in &backends {
        println!("backend: {}", b.describe());
        bicmp::bench::print_header();
        // One case list per compile option, run case by case (both ways in turn).
        let opts = compile_options(b);
        let mut lists = Vec::new();
        for _ in &opts {
            lists.push(selected()?.into_iter());
        }
        'cases: loop {
            for (o, list) in opts.iter().zip(&mut lists) {
                let Some(c) = list.next() else {
                    break 'cases;
                };
                let mut r = bicmp::bench::run_case(b, c, 1, a.reps.max(1), o.clone())?;
                if opts.len() > 1 && !o.cpu_prepare {
                    r.name = format!("{} (direct)", r.name);
                }
                bicmp::bench::print_row(&r);
            }
        }
        if a.what == "ops" && !b.is_gpu() && a.filter.is_none() {
            bicmp::bench::print_row(&bicmp::bench::gemm_reference(
                "gemm crate 128x1152 @ 1152x19200",
                128,
                1152,
                19200,
                a.reps,
            ));
        }
    }
    Ok(())
}

fn run(cli: Cli) -> bicmp::Result<()> {
    match cli.cmd {
        Cmd::Events(c) => bicmp::events::cli::run(c),
        Cmd::Frame(c) => bicmp::io::frame_cli::run(c),
        Cmd::Info(t) => info(&t),
        Cmd::Tune(a) => tune(a),
        Cmd::Bench(a) => bench(a),
        Cmd::Eval(args) => bicmp::eval::cli::run(&args),
        Cmd::Weights(a) => bicmp::weights::cli::run(a),
        Cmd::RunTensors(a) => bicmp::cli::run_tensors(&a),
        Cmd::Infer(a) => bicmp::cli::infer(&a),
        Cmd::Sequence(a) => bicmp::sequence::run(&a),
        Cmd::Demo(a) => bicmp::demo::run(&a),
    }
}

fn main() {
    // Before any thread or Vulkan instance exists (see the function's docs).
    bicmp::gpu::ensure_runtime_dir();
    // The edge: the environment's device options (BICMP_ADAPTER, ...) go to the library here.
    bicmp::gpu::configure(bicmp::cli::device_options_from_env());
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        // A flag value that fails its check (a size over the limits, a bad WxH) is one line
        // like every other error; clap's other messages (usage, help) are kept whole.
        Err(e) if e.kind() == clap::error::ErrorKind::ValueValidation => {
            let text = e.to_string();
            eprintln!("{}", text.lines().next().unwrap_or("error: invalid value"));
            std::process::exit(2);
        }
        Err(e) => e.exit(),
    };
    // The edge: the thread count goes to the global pool once, before anything runs.
    if let Some(n) = cli.threads {
        if let Err(e) = bicmp::backend::set_threads(n) {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
    if let Err(e) = run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
