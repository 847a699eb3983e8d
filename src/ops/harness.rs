//! One harness for every op (after ggml's test-backend-ops). A [`Case`] is an op with its
//! inputs (shapes, how their values are drawn, which are graph constants like weights), a
//! name and a check bound; it runs in two modes:
//! - **check**: fresh random inputs (seed printed; `BICMP_TEST_SEED` replays one), the op run
//!   through a one-node graph on the CPU and on the GPU with every buffer separate, pre-filled
//!   with a NaN sentinel and followed by guard words, then every output compared with the CPU's
//!   within `tol * max|ref|` ([`check_op`] in tests, [`check_case`] without panicking);
//! - **perf**: the same graph compiled as programs are (memory reuse, no guards) and timed
//!   (`bicmp bench`, [`crate::bench::run_case`]), reported with the case's FLOP and byte counts.
//!
//! The op tests build their cases at odd sizes; the benchmark cases at the network's shapes
//! are the registry of [`super::cases`].
//!
//! GPU tests need an adapter (lavapipe in CI). Without one they fail, unless
//! `BICMP_SKIP_GPU_TESTS=1` is set, in which case they print a notice and pass.

use crate::backend::Backend;
use crate::error::Result;
use crate::gpu::KernelPolicy;
use crate::graph::{CompileOptions, Graph, Op, Program, TensorId};
use crate::ops::Rng;
use crate::tensor::{diff, shape_str, Diff, Tensor};
use crate::{bail, err};
use std::sync::Arc;

enum Gen {
    Uniform(f32),
    Given(Tensor),
    Fn(Box<dyn Fn(&mut Rng) -> f32 + Send + Sync>),
}

struct Input {
    shape: Vec<usize>,
    gen: Gen,
    /// A graph constant (like the model's weights, which ops may re-lay out for the GPU
    /// through `Op::gpu_constant_layout`) instead of a graph input.
    constant: bool,
}

/// An op with its inputs, for [`check_op`] / [`check_case`] (check mode) and `bicmp bench`
/// (perf mode).
pub struct Case {
    /// What `bicmp bench` prints; by default the op kind and the input shapes.
    pub name: String,
    /// The benchmark group (`bicmp bench <group>`); empty for test-only cases.
    pub group: &'static str,
    /// Check-mode bound on max|GPU - CPU|, relative to max|CPU| (or to [`Case::scale`]
    /// where that is larger).
    pub tol: f64,
    /// The magnitude the errors scale with where the output can be far smaller than the
    /// values it was computed from (a sum that cancels): the bound is `tol` times
    /// max(max|CPU|, scale). Default 0 (max|CPU| alone).
    pub scale: f64,
    op: Box<dyn Op>,
    inputs: Vec<Input>,
}

/// Default check bound: float32 sums in different orders land near 1e-6 of max|ref|.
const DEFAULT_TOL: f64 = 1e-5;

/// The bound of an f16 check ([`check_op_f16`]): the kernels load f16 values exactly, compute
/// in f32 and round the output once to f16, an error of at most half an f16 ulp, 2^-11 of the
/// value (<= 2^-11 max|ref|; subnormals are far below), on top of the f32 kernels' own
/// difference from the CPU (DEFAULT_TOL). Measured on lavapipe over the cases of
/// `ops::f16_tests`: 2.2e-4 to 4.1e-4 of max|ref| where the output is f16 (the rounding, as
/// expected), ~1e-7 where it stays f32; exact copies 0.
pub const F16_TOL: f64 = 1.0 / 2048.0 + DEFAULT_TOL;

impl Case {
    pub fn new(op: impl Op + 'static) -> Case {
        Case {
            name: String::new(),
            group: "",
            tol: DEFAULT_TOL,
            scale: 0.0,
            op: Box::new(op),
            inputs: Vec::new(),
        }
    }
    pub fn named(mut self, name: &str) -> Case {
        self.name = name.to_string();
        self
    }
    pub fn group(mut self, group: &'static str) -> Case {
        self.group = group;
        self
    }
    pub fn tol(mut self, tol: f64) -> Case {
        self.tol = tol;
        self
    }
    /// See [`Case::scale`].
    pub fn scale(mut self, scale: f64) -> Case {
        self.scale = scale;
        self
    }
    fn push(mut self, shape: &[usize], gen: Gen, constant: bool) -> Case {
        self.inputs.push(Input {
            shape: shape.to_vec(),
            gen,
            constant,
        });
        self
    }
    /// An input of this shape, uniform in [-a, a).
    pub fn input(self, shape: &[usize], a: f32) -> Case {
        self.push(shape, Gen::Uniform(a), false)
    }
    /// A constant input (a weight) of this shape, uniform in [-a, a).
    pub fn constant(self, shape: &[usize], a: f32) -> Case {
        self.push(shape, Gen::Uniform(a), true)
    }
    /// An input with given values.
    pub fn input_tensor(self, t: Tensor) -> Case {
        let shape = t.shape.clone();
        self.push(&shape, Gen::Given(t), false)
    }
    /// An input whose values come from `f`.
    pub fn input_fn(
        self,
        shape: &[usize],
        f: impl Fn(&mut Rng) -> f32 + Send + Sync + 'static,
    ) -> Case {
        self.push(shape, Gen::Fn(Box::new(f)), false)
    }

    /// The name, or the op kind and input shapes.
    pub fn label(&self) -> String {
        if !self.name.is_empty() {
            return self.name.clone();
        }
        let shapes: Vec<String> = self.inputs.iter().map(|i| shape_str(&i.shape)).collect();
        format!("{} {}", self.op.kind(), shapes.join(" "))
    }

    fn shapes(&self) -> Vec<&[usize]> {
        self.inputs.iter().map(|i| i.shape.as_slice()).collect()
    }

    /// The op's output shapes, or what does not fit.
    pub fn infer(&self) -> std::result::Result<Vec<Vec<usize>>, String> {
        self.op.infer(&self.shapes())
    }

    /// Floating-point operations of one run (2 per multiply-accumulate).
    pub fn flops(&self) -> u64 {
        let ins = self.shapes();
        match self.op.infer(&ins) {
            Ok(outs) => {
                let outs: Vec<&[usize]> = outs.iter().map(|s| s.as_slice()).collect();
                2 * self.op.macs(&ins, &outs)
            }
            Err(_) => 0,
        }
    }

    /// Bytes of all inputs and outputs (f32).
    pub fn bytes(&self) -> u64 {
        let ins = self.shapes();
        let outs = self.op.infer(&ins).unwrap_or_default();
        let n: usize = ins
            .iter()
            .map(|s| s.iter().product::<usize>())
            .chain(outs.iter().map(|s| s.iter().product::<usize>()))
            .sum();
        n as u64 * 4
    }

    /// The one-node graph of this case with input values drawn from `seed`: the graph, the
    /// values of its graph inputs, and the op's outputs (marked as graph outputs).
    pub fn build(self, seed: u64) -> Result<Built> {
        self.build_as(seed, false)
    }

    /// [`Case::build`]; with `f16`, the graph of an f16 check: every graph input goes through
    /// a `Cast` to f16 before the op and every constant is rounded to f16, so that the CPU
    /// oracle computes in f32 on exactly the values the GPU stores (see [`F16_TOL`]).
    pub fn build_as(self, seed: u64, f16: bool) -> Result<Built> {
        let mut rng = Rng::new(seed);
        let mut g = Graph::new();
        let mut values = Vec::new();
        let mut shapes = Vec::new();
        let mut ids = Vec::new();
        for (k, input) in self.inputs.into_iter().enumerate() {
            let t = match input.gen {
                Gen::Uniform(a) => rng.tensor(&input.shape, a),
                Gen::Given(t) => t,
                Gen::Fn(f) => {
                    let n: usize = input.shape.iter().product();
                    Tensor {
                        shape: input.shape.clone(),
                        data: (0..n).map(|_| f(&mut rng)).collect(),
                    }
                }
            };
            shapes.push(shape_str(&t.shape));
            if input.constant {
                let t = if f16 {
                    Tensor {
                        data: t.data.iter().map(|&v| super::cast::round_f16(v)).collect(),
                        shape: t.shape,
                    }
                } else {
                    t
                };
                ids.push(g.constant(&format!("in{k}"), t));
            } else {
                let id = g.input(&format!("in{k}"), &input.shape);
                values.push((id, t));
                ids.push(if f16 {
                    let to_f16 = super::Cast {
                        to: crate::graph::DType::F16,
                    };
                    g.op1(&format!("in{k}.f16"), to_f16, &[id])?
                } else {
                    id
                });
            }
        }
        let outputs = g.op_boxed("op", self.op, &ids)?;
        for &o in &outputs {
            g.mark_output(o);
        }
        Ok(Built {
            graph: Arc::new(g),
            values,
            outputs,
            shapes: shapes.join(" "),
        })
    }
}

/// A case's graph, ready to compile.
pub struct Built {
    pub graph: Arc<Graph>,
    /// Values of the graph inputs.
    pub values: Vec<(TensorId, Tensor)>,
    pub outputs: Vec<TensorId>,
    /// The input shapes, for messages.
    pub shapes: String,
}

impl Built {
    /// Compile for `backend` with `opts` and set the inputs.
    pub fn program(&self, backend: &Backend, opts: CompileOptions) -> Result<Program> {
        let mut p = Program::compile(backend, self.graph.clone(), opts)?;
        for (id, t) in &self.values {
            p.set_input(*id, t)?;
        }
        Ok(p)
    }
}

/// The CPU result (first output) of `op` on `ins` (for tests against naive references).
pub fn run_cpu(op: &dyn Op, ins: &[&Tensor]) -> Tensor {
    let shapes: Vec<&[usize]> = ins.iter().map(|t| t.shape.as_slice()).collect();
    let shape = op
        .infer(&shapes)
        .unwrap_or_else(|e| panic!("{e}"))
        .remove(0);
    let mut out = vec![Tensor::zeros(&shape)];
    op.cpu(ins, &mut out);
    out.remove(0)
}

/// Assert `max|got - want| <= tol * max(1, max|want|)` against an f64 reference.
pub fn assert_near_f64(got: &[f32], want: &[f64], tol: f64, what: impl std::fmt::Display) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let max_ref = want.iter().fold(0f64, |m, v| m.max(v.abs()));
    let err = got
        .iter()
        .zip(want)
        .fold(0f64, |m, (a, b)| m.max((*a as f64 - b).abs()));
    assert!(
        err <= tol * max_ref.max(1.0),
        "{what}: err {err:e} vs max|ref| {max_ref} (tol {tol:e})"
    );
}

/// Seed for this run: `BICMP_TEST_SEED` or fresh from the clock.
pub fn test_seed() -> u64 {
    if let Ok(s) = std::env::var("BICMP_TEST_SEED") {
        if let Ok(v) = s.trim().parse() {
            return v;
        }
    }
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(1);
    t ^ (std::process::id() as u64).rotate_left(32)
}

/// The shared GPU backend for tests, or None (with a notice) when skipping is allowed.
pub fn test_gpu() -> Option<Backend> {
    // The tests are a process edge: BICMP_ADAPTER etc. apply as in the CLI.
    crate::gpu::configure(crate::cli::device_options_from_env());
    match crate::gpu::Gpu::shared() {
        Ok(g) => Some(Backend::Gpu(g)),
        Err(e) => {
            if std::env::var("BICMP_SKIP_GPU_TESTS")
                .map(|v| v == "1")
                .unwrap_or(false)
            {
                eprintln!("SKIP GPU test: {e}");
                None
            } else {
                panic!("GPU tests need an adapter ({e}); set BICMP_SKIP_GPU_TESTS=1 to skip them");
            }
        }
    }
}

/// What a check found: per output, the GPU-vs-CPU difference and its bound.
#[derive(Clone, Debug)]
pub struct CheckReport {
    pub name: String,
    pub diffs: Vec<(Diff, f64)>,
    /// The GPU's outputs.
    pub outputs: Vec<Tensor>,
}

impl CheckReport {
    pub fn passed(&self) -> bool {
        self.diffs
            .iter()
            .all(|(d, bound)| d.non_finite == 0 && d.max_abs <= *bound)
    }
}

/// Check mode on `gpu`: run the case on the CPU and on the GPU (own buffers, NaN sentinels,
/// guard words) and compare every output. Errors: the case does not build or run, or a
/// kernel wrote past a buffer. Out-of-bound differences are in the report, not errors.
pub fn check_case(case: Case, gpu: &Backend, seed: u64) -> Result<CheckReport> {
    check_case_with(case, gpu, seed, KernelPolicy::default())
}

/// [`check_case`] with the GPU program compiled under `policy`.
pub fn check_case_with(
    case: Case,
    gpu: &Backend,
    seed: u64,
    policy: KernelPolicy,
) -> Result<CheckReport> {
    let opts = CompileOptions {
        kernels: policy,
        ..Default::default()
    };
    check_case_opts(case, gpu, seed, opts)
}

/// [`check_case`] with the GPU program compiled with `opts` (e.g. a tuning table that forces a
/// configuration), every value in its own buffer with guard words.
pub fn check_case_opts(
    case: Case,
    gpu: &Backend,
    seed: u64,
    opts: CompileOptions,
) -> Result<CheckReport> {
    let (name, tol, scale) = (case.label(), case.tol, case.scale);
    let kind = format!(
        "{name} ({}, kernels {})",
        case.op.kind(),
        opts.kernels.family.name()
    );
    let f16 = opts.kernels.precision == crate::gpu::Precision::F16;
    let b = case.build_as(seed, f16)?;
    // The oracle: every op's reference path (no Winograd convolutions).
    let oracle = CompileOptions {
        cpu_prepare: false,
        ..Default::default()
    };
    let mut cpu = b.program(&Backend::Cpu, oracle)?;
    cpu.run()?;
    let opts = CompileOptions {
        reuse: false,
        guard: true,
        ..opts
    };
    let mut gp = Program::compile(gpu, b.graph.clone(), opts).map_err(|e| e.context(&kind))?;
    let prog = gp
        .gpu_program()
        .ok_or_else(|| err!("{kind}: check mode needs a GPU backend"))?;
    prog.fill_sentinels()?;
    for (id, t) in &b.values {
        gp.set_input(*id, t)?;
    }
    gp.run().map_err(|e| e.context(&kind))?;
    if let Some(p) = gp.gpu_program() {
        p.check_guards().map_err(|e| e.context(&kind))?;
    }
    let mut diffs = Vec::new();
    let mut outputs = Vec::new();
    for &o in &b.outputs {
        let want = cpu.read(o)?;
        let got = gp.read(o)?;
        if got.shape != want.shape {
            bail!("{kind}: output shapes differ");
        }
        let d = diff(&got.data, &want.data);
        let bound = tol * d.max_abs_ref.max(scale).max(1e-30);
        diffs.push((d, bound));
        outputs.push(got);
    }
    Ok(CheckReport {
        name,
        diffs,
        outputs,
    })
}

/// Check mode in a test: run `case` on both backends and assert every output agrees within
/// `tol * max|ref|` (the seed is printed on failure). Returns the per-output differences.
pub fn check_op(case: Case, tol: f64) -> Vec<Diff> {
    check_op_with(case, tol, KernelPolicy::default())
}

/// [`check_op`] with the GPU program compiled under `policy` (e.g. the portable family on an
/// adapter where `auto` picks the subgroup kernels).
pub fn check_op_with(case: Case, tol: f64, policy: KernelPolicy) -> Vec<Diff> {
    let seed = test_seed();
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        check_op_seeded(case, tol, seed, policy)
    })) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("op test failed with seed {seed} (rerun with BICMP_TEST_SEED={seed})");
            std::panic::resume_unwind(e)
        }
    }
}

/// An f16 check: the op in an f16 GPU program (`--precision f16`) on f16 inputs and weights
/// against the CPU's f32 result on the same (rounded) values, within [`F16_TOL`]; whether
/// the op runs in f16 or the compiler casts around it (see [`crate::graph::precision`]).
pub fn check_op_f16(case: Case, family: crate::gpu::KernelFamily) -> Vec<Diff> {
    if let Some(Backend::Gpu(g)) = test_gpu() {
        if !g.has_f16() {
            eprintln!("SKIP f16 test: adapter {} has no SHADER_F16", g.info.name);
            return Vec::new();
        }
    }
    check_op_with(
        case,
        F16_TOL,
        KernelPolicy {
            family,
            precision: crate::gpu::Precision::F16,
        },
    )
}

pub fn check_op_seeded(case: Case, tol: f64, seed: u64, policy: KernelPolicy) -> Vec<Diff> {
    let case = case.tol(tol);
    let Some(gpu) = test_gpu() else {
        // Still check that the case builds and runs on the CPU.
        let b = case.build(seed).unwrap_or_else(|e| panic!("{e}"));
        b.program(&Backend::Cpu, CompileOptions::default())
            .and_then(|mut p| p.run())
            .unwrap_or_else(|e| panic!("{e}"));
        return Vec::new();
    };
    let op = format!("{:?}", case.op);
    let r = check_case_with(case, &gpu, seed, policy).unwrap_or_else(|e| panic!("{e}"));
    for (d, bound) in &r.diffs {
        assert!(
            d.non_finite == 0 && d.max_abs <= *bound,
            "{} {op}: GPU vs CPU {d} exceeds bound {bound:.3e} (tol {tol:e} x max(max|ref|, scale))",
            r.name
        );
    }
    r.diffs.into_iter().map(|(d, _)| d).collect()
}
