//! Arguments and entry points of the network commands: `bicmp run-tensors` and `bicmp infer`,
//! and the `--backend` argument every computing command shares.

use crate::error::Result;
use crate::graph::Backend;
use crate::io::frames::load_frame;
use crate::model::{Inputs, ModelOptions};
use crate::pipeline::{
    self, Exports, FrameInput, Network, Pipeline, PipelineConfig, Sample, Source,
};
use crate::tensor::{read_safetensors, write_safetensors, RawTensor};
use crate::{bail, err};
use clap::Args;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

/// The device options from the environment (`BICMP_ADAPTER`, `BICMP_SHADER_DIR`,
/// `BICMP_PROFILE_BATCH`), for [`crate::gpu::configure`]. Only the process's edges call this
/// (main and the test harness), never device or op code.
pub fn device_options_from_env() -> crate::gpu::DeviceOptions {
    let var = |k: &str| std::env::var(k).ok().filter(|s| !s.trim().is_empty());
    crate::gpu::DeviceOptions {
        adapter: var(crate::gpu::ADAPTER_ENV),
        shader_dir: var("BICMP_SHADER_DIR").map(Into::into),
        profile_dispatches: std::env::var_os("BICMP_PROFILE_BATCH").is_some(),
    }
}

/// `--backend auto|gpu|cpu`, shared by every command that runs the network.
#[derive(Args, Clone, Debug)]
pub struct BackendArg {
    /// auto: a hardware GPU when there is one, else the cpu backend (several times faster than
    /// a software Vulkan device on the same cores); gpu: the WGSL kernels on a GPU, a real one
    /// if present, else lavapipe (BICMP_ADAPTER=<name> picks an adapter); cpu: the plain
    /// reference implementation.
    #[arg(long, default_value = "auto", value_parser = ["auto", "gpu", "cpu"])]
    pub backend: String,
    /// Kernel family of the gpu backend: auto (the subgroup kernels where the adapter's
    /// subgroups serve them, else portable; `bicmp info` says which and why), portable
    /// (workgroup-memory tiles, no optional feature) or subgroup (an error where the adapter
    /// has no usable subgroups).
    #[arg(long, default_value = "auto", value_parser = ["auto", "portable", "subgroup"])]
    pub kernels: String,
    /// Storage precision of the gpu backend: f32, or f16 (activations and weights stored as
    /// f16, f32 accumulation; needs SHADER_F16, `bicmp info` says whether the adapter has it;
    /// the cpu backend computes in f32 only).
    #[arg(long, default_value = "f32", value_parser = ["f32", "f16"])]
    pub precision: String,
    /// Convolutions of the cpu backend: winograd (stride-1 3x3, 1x5 and 5x1 layers through
    /// Winograd transforms of weights transformed once at compile time) or direct (every op's
    /// reference path: the outputs of earlier versions bit for bit). The gpu backend ignores
    /// it.
    #[arg(long, default_value = "winograd", value_parser = ["winograd", "direct"])]
    pub cpu_conv: String,
    #[command(flatten)]
    pub tune: TuneCacheArg,
}

/// The environment variable naming a `bicmp tune` cache file (read here, at the edge).
pub const TUNE_CACHE_ENV: &str = "BICMP_TUNE_CACHE";

/// Which `bicmp tune` cache the gpu backend compiles with, shared by every computing command.
#[derive(Args, Clone, Debug, Default)]
pub struct TuneCacheArg {
    /// The `bicmp tune` cache to compile with (default: $BICMP_TUNE_CACHE, else the adapter's
    /// file in $XDG_CACHE_HOME/bicmp/ or ~/.cache/bicmp/). A corrupt, stale or foreign cache
    /// is ignored with a notice.
    #[arg(long, value_name = "FILE")]
    pub tune_cache: Option<PathBuf>,
    /// Ignore any tuning cache: the adapter class's default configurations.
    #[arg(long, conflicts_with = "tune_cache")]
    pub no_tune_cache: bool,
}

/// The user's cache folder for bicmp: `$XDG_CACHE_HOME/bicmp` (an absolute path), else
/// `$HOME/.cache/bicmp`.
pub fn cache_dir() -> Option<PathBuf> {
    let var = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    match var("XDG_CACHE_HOME").filter(|p| p.is_absolute()) {
        Some(p) => Some(p.join("bicmp")),
        None => var("HOME").map(|h| h.join(".cache").join("bicmp")),
    }
}

impl TuneCacheArg {
    /// The cache file for `gpu`: `--tune-cache`, else `$BICMP_TUNE_CACHE`, else the adapter's
    /// file in [`cache_dir`]; `None` where no folder is known.
    pub fn path(&self, gpu: &crate::gpu::Gpu) -> Option<PathBuf> {
        if let Some(p) = &self.tune_cache {
            return Some(p.clone());
        }
        if let Some(p) = std::env::var_os(TUNE_CACHE_ENV).filter(|v| !v.is_empty()) {
            return Some(PathBuf::from(p));
        }
        cache_dir().map(|d| d.join(crate::tune::file_name(gpu)))
    }

    /// What the cache for `gpu` is (in use, absent, disabled or ignored and why).
    pub fn status(&self, gpu: &crate::gpu::Gpu) -> crate::tune::TuneStatus {
        if self.no_tune_cache {
            return crate::tune::TuneStatus::Disabled;
        }
        match self.path(gpu) {
            Some(p) => crate::tune::load_for(gpu, &p),
            None => crate::tune::TuneStatus::Ignored(
                "notice: no tuning cache folder (neither XDG_CACHE_HOME nor HOME is set)".into(),
            ),
        }
    }

    /// The table to compile with on `backend` (none on the cpu backend); an ignored cache's
    /// one-line notice goes to stderr.
    pub fn load(&self, backend: &Backend) -> Option<Arc<crate::tune::TuneTable>> {
        let Backend::Gpu(g) = backend else {
            return None;
        };
        let st = self.status(g);
        if let Some(n) = st.notice() {
            eprintln!("{n}");
        }
        st.table()
    }
}

impl BackendArg {
    /// The compile options of `--kernels`, `--precision`, `--cpu-conv` and the tuning cache on
    /// `backend`.
    pub fn compile_options(&self, backend: &Backend) -> Result<crate::graph::CompileOptions> {
        Ok(crate::graph::CompileOptions {
            kernels: self.policy()?,
            tuning: self.tune.load(backend),
            cpu_prepare: self.cpu_conv != "direct",
            ..Default::default()
        })
    }

    /// The backend, checked against the kernel policy (see [`check_policy`]).
    pub fn get(&self) -> Result<Backend> {
        Ok(self.get_with_reason()?.0)
    }

    /// The backend and, for `auto`, why it was chosen; checked against the kernel policy.
    pub fn get_with_reason(&self) -> Result<(Backend, Option<String>)> {
        let policy = self.policy()?;
        let (b, why) = choose_backend(&self.backend)?;
        check_policy(&b, &policy, why.as_deref())?;
        Ok((b, why))
    }

    /// `--kernels` and `--precision` as a policy (for `CompileOptions::kernels`).
    pub fn policy(&self) -> Result<crate::gpu::KernelPolicy> {
        parse_policy(&self.kernels, &self.precision)
    }
}

/// The policy of `--kernels K --precision P`.
pub fn parse_policy(kernels: &str, precision: &str) -> Result<crate::gpu::KernelPolicy> {
    Ok(crate::gpu::KernelPolicy {
        family: kernels.parse()?,
        precision: precision.parse()?,
    })
}

/// Whether `backend` can run `policy`: on a GPU, the adapter must serve it (one-line errors
/// naming the adapter, see [`crate::gpu::Gpu::kernels`]); the cpu backend has one family in
/// f32, so anything but the defaults is refused there rather than ignored.
pub fn check_policy(
    backend: &Backend,
    policy: &crate::gpu::KernelPolicy,
    why: Option<&str>,
) -> Result<()> {
    match backend {
        Backend::Gpu(g) => g.kernels(policy).map(|_| ()),
        Backend::Cpu if policy.is_default() => Ok(()),
        Backend::Cpu => {
            let flag = if policy.precision != crate::gpu::Precision::F32 {
                format!("--precision {}", policy.precision.name())
            } else {
                format!("--kernels {}", policy.family.name())
            };
            let why = why.map(|w| format!(" ({w})")).unwrap_or_default();
            bail!("{flag} applies to the gpu backend only, and the cpu backend was chosen{why}")
        }
    }
}

/// `auto`, `gpu` or `cpu` (see [`BackendArg`]). `auto` takes the GPU when `BICMP_ADAPTER`
/// names one or a hardware adapter (not `DeviceType::Cpu`) is found and opens, else the cpu
/// backend; the reason is returned for `auto`.
pub fn choose_backend(name: &str) -> Result<(Backend, Option<String>)> {
    if name != "auto" {
        return Ok((Backend::from_name(name)?, None));
    }
    let named = crate::gpu::options().adapter.is_some();
    if named {
        let b = Backend::from_name("gpu")?;
        return Ok((b, Some(format!("{} is set", crate::gpu::ADAPTER_ENV))));
    }
    let hardware: Vec<String> = crate::gpu::list_adapters()
        .into_iter()
        .filter(|a| a.device_type != wgpu::DeviceType::Cpu)
        .map(|a| a.name)
        .collect();
    if hardware.is_empty() {
        return Ok((
            Backend::Cpu,
            Some(
                "auto: no hardware GPU found (--backend gpu runs the WGSL kernels on a software Vulkan device)"
                    .into(),
            ),
        ));
    }
    match Backend::from_name("gpu") {
        Ok(b) if !b.is_software_gpu() => Ok((b, Some("auto: a hardware GPU".into()))),
        Ok(_) => Ok((
            Backend::Cpu,
            Some(format!(
                "auto: the GPU chosen is a software device although {} was listed",
                hardware.join(", ")
            )),
        )),
        Err(e) => Ok((
            Backend::Cpu,
            Some(format!("auto: the hardware GPU did not open ({e})")),
        )),
    }
}

#[derive(Args, Debug)]
#[command(
    after_help = "The input file may be a reference dump as it is (other tensors are ignored); \
.safetensors.zst is read too. Sizes that are not multiples of 16 are padded and cropped back. \
Compare the output with a PyTorch dump tensor by tensor: --dump writes every stage under the \
names of the official code's per-stage dump (the reference tensors' manifest)."
)]
pub struct RunTensorsArgs {
    /// Weights (safetensors; `bicmp weights convert` makes one from the official final.pth).
    #[arg(long)]
    pub weights: PathBuf,
    /// Input safetensors with input.image [1,3,H,W], input.event_stack [1,1,H,W,1,10] and
    /// input.event_voxel [1,5,H,W].
    #[arg(long)]
    pub input: PathBuf,
    /// Output safetensors: output.disparity [1,1,H,W] and iter.pred.00 .. iter.pred.11.
    #[arg(long)]
    pub output: PathBuf,
    #[command(flatten)]
    pub backend: BackendArg,
    /// Also write every stage tensor under the reference names (runs step by step).
    #[arg(long)]
    pub dump: bool,
    /// Compare the outputs (and with --dump every stage tensor) with the reference tensors of
    /// the same names stored in --input (a golden case of tests/data/golden), within the
    /// golden tests' bounds ([`golden_bounds`]; with `--precision f16` the measured f16 ones,
    /// [`golden_bounds_f16`]); out-of-bound tensors fail the command. A fidelity check on any
    /// device from the binary alone.
    #[arg(long)]
    pub check: bool,
}

/// The golden tests' bounds `(rel_l2, max_abs)` for a reference tensor (README
/// "Exactness", from the official code's measured float32-vs-float64 drift): the final
/// disparity 5e-6 / 5e-4; the iteration predictions and x4 maps 1e-5 / 1e-3; intermediates
/// 2e-5 / 5e-5 x max(1, max|ref|).
pub fn golden_bounds(name: &str, max_ref: f64) -> (f64, f64) {
    if name == "output.disparity" {
        (5e-6, 5e-4)
    } else if name.starts_with("iter.pred.") || name.ends_with(".up4") {
        (1e-5, 1e-3)
    } else {
        (2e-5, 5e-5 * max_ref.max(1.0))
    }
}

/// The bounds `(rel_l2, max_abs)` of an f16 program (`--precision f16`) against the
/// official f32 outputs, from the drift measured on golden case 2 on lavapipe (benches/README.md
/// "f16 on lavapipe": disparity and predictions rel_l2 <= 1.3e-3 and max |Δ| <= 0.046 px,
/// intermediates rel_l2 <= 8.2e-3 and max_abs <= 7.6e-3 x max(1, max|ref|)), about 2.5x
/// those: the disparity, predictions and x4 maps 3e-3 / 0.1 px; intermediates 2e-2 / 2e-2 x
/// max(1, max|ref|).
pub fn golden_bounds_f16(name: &str, max_ref: f64) -> (f64, f64) {
    if name == "output.disparity" || name.starts_with("iter.pred.") || name.ends_with(".up4") {
        (3e-3, 0.1)
    } else {
        (2e-2, 2e-2 * max_ref.max(1.0))
    }
}

/// `--check`: every produced tensor that `reference` also holds, against it.
fn check_against(
    reference: &BTreeMap<String, RawTensor>,
    got: &BTreeMap<String, RawTensor>,
    file: &std::path::Path,
    f16: bool,
) -> Result<()> {
    let bounds = if f16 {
        golden_bounds_f16
    } else {
        golden_bounds
    };
    let which = if f16 { "f16 golden" } else { "golden" };
    let (mut n, mut shape_bad, mut bad) = (0, 0, Vec::new());
    let mut worst: Option<(f64, String)> = None;
    for (name, g) in got {
        let Some(want) = reference.get(name) else {
            continue;
        };
        if name.starts_with("input.") {
            continue;
        }
        let (g, want) = (g.to_f32(), want.to_f32());
        if g.shape != want.shape {
            bad.push(format!("{name} (shape {:?} vs {:?})", g.shape, want.shape));
            shape_bad += 1;
            continue;
        }
        let d = crate::tensor::diff(&g.data, &want.data);
        let (rl, ma) = bounds(name, d.max_abs_ref);
        n += 1;
        let use_of_bound = (d.rel_l2 / rl).max(d.max_abs / ma);
        if worst.as_ref().is_none_or(|w| use_of_bound > w.0) {
            worst = Some((use_of_bound, format!("{name}: {d}")));
        }
        if d.non_finite > 0 || d.rel_l2 > rl || d.max_abs > ma {
            bad.push(format!(
                "{name} ({d}; bounds rel_l2 {rl:.0e}, max_abs {ma:.1e})"
            ));
        }
    }
    if n == 0 && bad.is_empty() {
        bail!(
            "--check: {} holds none of the output tensors (output.disparity, iter.pred.NN)",
            file.display()
        );
    }
    if !bad.is_empty() {
        bail!(
            "--check against {}: {} of {} tensors out of the {which} bounds: {}",
            file.display(),
            bad.len(),
            n + shape_bad,
            bad.join("; ")
        );
    }
    let (u, w) = worst.unwrap_or((0.0, String::new()));
    println!(
        "check: {n} tensors within the {which} bounds of {} (closest to its bound, at {:.0}% of it: {w})",
        file.display(),
        100.0 * u
    );
    Ok(())
}

fn input_tensor(
    map: &BTreeMap<String, RawTensor>,
    name: &str,
    file: &std::path::Path,
) -> Result<crate::Tensor> {
    map.get(name).map(|t| t.to_f32()).ok_or_else(|| {
        err!(
            "{}: no tensor '{name}' (need input.image, input.event_stack, input.event_voxel)",
            file.display()
        )
    })
}

pub fn run_tensors(a: &RunTensorsArgs) -> Result<()> {
    let weights = pipeline::load_weights(&a.weights)?;
    let map = read_safetensors(&a.input)?;
    let inputs = Inputs {
        image: input_tensor(&map, "input.image", &a.input)?,
        event_stack: input_tensor(&map, "input.event_stack", &a.input)?,
        event_voxel: input_tensor(&map, "input.event_voxel", &a.input)?,
    };
    let (h, w) = pipeline::input_size(&inputs).map_err(|e| e.context(a.input.display()))?;
    pipeline::padded_size(h, w).map_err(|e| e.context(a.input.display()))?;
    crate::io::staged::check_output_path(&a.output)?;
    let backend = a.backend.get()?;
    if let Some(n) = backend.software_notice() {
        eprintln!("{n}");
    }
    let compile = a.backend.compile_options(&backend)?;
    let mut net = Network::new(
        backend,
        Arc::new(weights),
        ModelOptions {
            predictions: true,
            dump: a.dump,
        },
        compile,
    );
    let t = std::time::Instant::now();
    let (out, notice) = net.run_any_size(&inputs)?;
    if let Some(n) = notice {
        eprintln!("{n}");
    }
    let mut tensors: BTreeMap<String, RawTensor> = BTreeMap::new();
    if a.dump {
        for (k, v) in &out.dump {
            tensors.insert(k.clone(), RawTensor::from_f32(v));
        }
    }
    if out.predictions.len() != 12 {
        bail!(
            "internal: {} predictions instead of 12",
            out.predictions.len()
        );
    }
    for (k, p) in out.predictions.iter().enumerate() {
        tensors.insert(format!("iter.pred.{k:02}"), RawTensor::from_f32(p));
    }
    tensors.insert(
        "output.disparity".into(),
        RawTensor::from_f32(&out.disparity),
    );
    write_safetensors(&a.output, &tensors)?;
    println!(
        "wrote {} ({} tensors) in {:.2} s on {} (kernels {})",
        a.output.display(),
        tensors.len(),
        t.elapsed().as_secs_f64(),
        net.backend().describe(),
        match net.backend() {
            Backend::Gpu(g) => g.kernels(&a.backend.policy()?)?.family().name(),
            Backend::Cpu => "cpu",
        }
    );
    if a.check {
        let f16 = a.backend.policy()?.precision == crate::gpu::Precision::F16;
        check_against(&map, &tensors, &a.input, f16)?;
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct InferArgs {
    /// Weights (safetensors; `bicmp weights convert` makes one from the official final.pth).
    #[arg(long)]
    pub weights: PathBuf,
    /// Left frame PNG (DSEC images/left/rectified/*.png, 8 or 16 bit), warped into the left
    /// event camera with the calibration unless --frame-warped.
    #[arg(long)]
    pub frame: PathBuf,
    /// DSEC calibration/cam_to_cam.yaml.
    #[arg(long)]
    pub calib: PathBuf,
    /// Right event camera recording (DSEC events.h5, Prophesee .raw/.dat, .txt, .npy, .npz).
    #[arg(long)]
    pub events: PathBuf,
    /// DSEC rectify_map.h5 of the event camera (omit when the events are rectified already).
    #[arg(long)]
    pub rectify_map: Option<PathBuf>,
    /// Timestamp in microseconds, in the event file's time base (DSEC: absolute, as in the
    /// sequence csv).
    #[arg(long = "t-us", allow_hyphen_values = true)]
    pub t_us: i64,
    /// Disparity as single-channel float32 EXR.
    #[arg(long)]
    pub out: PathBuf,
    /// Also a DSEC-format 16-bit PNG (floor(max(d,0)*256)).
    #[arg(long)]
    pub png16: Option<PathBuf>,
    /// Also a magma colour map PNG.
    #[arg(long)]
    pub color: Option<PathBuf>,
    /// Colour-map range in px, `lo:hi` or `auto` (default 0:100, the official visualisation).
    #[arg(long)]
    pub color_range: Option<String>,
    /// Also metric depth (EXR, metres) from the calibration's disparity_to_depth Q.
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// The frame is already in the left event camera's view (e.g. DSEC images/warp_left).
    #[arg(long)]
    pub frame_warped: bool,
    #[command(flatten)]
    pub backend: BackendArg,
    /// Print per-stage times.
    #[arg(long)]
    pub timings: bool,
}

/// `bicmp infer`: everything is checked (weights, calibration, events and the timestamp,
/// frame decode and size, every output path, Q for depth) before the network is built; the
/// outputs are written together, all or none.
pub fn infer(a: &InferArgs) -> Result<()> {
    let weights = pipeline::load_weights(&a.weights)?;
    let calib_name = a.calib.display().to_string();
    let color_range = match &a.color_range {
        Some(text) => crate::io::export::parse_color_range(text)?,
        None => Some(crate::io::export::OFFICIAL_COLOR_RANGE),
    };
    let ex = Exports {
        exr: Some(a.out.clone()),
        png16: a.png16.clone(),
        color: a.color.clone(),
        color_range,
        depth: a.depth.clone(),
        ..Default::default()
    };
    let source = Source::open(&a.calib, &a.events, a.rectify_map.as_deref())?;
    ex.check(Some(&source.calibration.q_03()), &calib_name, &[])?;
    pipeline::check_time(source.events.info(), a.t_us)?;
    let frame = Arc::new(load_frame(&a.frame)?);
    let sample = Sample {
        t_us: a.t_us,
        frame: FrameInput::Decoded {
            frame,
            warped: a.frame_warped,
            name: a.frame.display().to_string(),
        },
        label: String::new(),
    };
    pipeline::check_frame(&source, &sample.frame)?;
    let backend = a.backend.get()?;
    if let Some(n) = backend.software_notice() {
        eprintln!("{n}");
    }
    let mut cfg = PipelineConfig::new(backend, Arc::new(weights));
    cfg.compile = a.backend.compile_options(&cfg.backend)?;
    let mut pipe = Pipeline::new(cfg, source)?;
    if let Some(n) = pipe.region().padding_notice() {
        eprintln!("{n}");
    }
    let p = pipe.run(&sample)?;
    for n in &p.report.warnings {
        eprintln!("{n}");
    }
    let t = std::time::Instant::now();
    let q = pipe.calibration().q_03();
    let mut st = crate::io::staged::Staging::new();
    let written = ex.stage(&mut st, &p.disparity, &p.region, Some(&q), None, None)?;
    st.commit()?;
    let mut times = p.times;
    times.export = t.elapsed();
    for l in written.lines() {
        println!("{l}");
    }
    if a.timings {
        println!("timings on {}:", pipe.backend().describe());
        for (name, d) in times.stages() {
            println!("  {name:<20} {:>9.1} ms", d.as_secs_f64() * 1e3);
        }
        println!(
            "  (network build and compile: {:.1} ms, not included)",
            pipe.build_time().as_secs_f64() * 1e3
        );
    }
    Ok(())
}
