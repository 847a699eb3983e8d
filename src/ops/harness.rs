//! One harness for every op (after ggml's test-backend-ops): fresh random inputs per run
//! (seed printed; `BICMP_TEST_SEED` replays one), the op run through a one-node graph on the
//! CPU reference and on the GPU with every buffer separate, pre-filled with a NaN sentinel and
//! followed by guard words, then a comparison against a per-op bound relative to max|ref|.
//!
//! GPU tests need an adapter (lavapipe in CI). Without one they fail, unless
//! `BICMP_SKIP_GPU_TESTS=1` is set, in which case they print a notice and pass.

use crate::graph::{Backend, CompileOptions, Graph, Op, Program, TensorId};
use crate::ops::Rng;
use crate::tensor::{diff, shape_str, Diff, Tensor};
use std::sync::Arc;

enum Gen {
    Uniform(f32),
    Given(Tensor),
    Fn(Box<dyn Fn(&mut Rng) -> f32>),
}

/// An op with its inputs, for [`check_op`].
pub struct Case {
    op: Box<dyn Op>,
    inputs: Vec<(Vec<usize>, Gen)>,
    /// Inputs that are graph constants (like the model's weights, which ops may re-lay out
    /// for the GPU through `Op::gpu_constant_layout`) instead of graph inputs.
    constants: Vec<usize>,
}

impl Case {
    pub fn new(op: impl Op + 'static) -> Case {
        Case {
            op: Box::new(op),
            inputs: Vec::new(),
            constants: Vec::new(),
        }
    }
    /// An input of this shape, uniform in [-a, a).
    pub fn input(mut self, shape: &[usize], a: f32) -> Case {
        self.inputs.push((shape.to_vec(), Gen::Uniform(a)));
        self
    }
    /// A constant input (a weight) of this shape, uniform in [-a, a).
    pub fn constant(mut self, shape: &[usize], a: f32) -> Case {
        self.constants.push(self.inputs.len());
        self.inputs.push((shape.to_vec(), Gen::Uniform(a)));
        self
    }
    /// An input with given values.
    pub fn input_tensor(mut self, t: Tensor) -> Case {
        self.inputs.push((t.shape.clone(), Gen::Given(t)));
        self
    }
    /// An input whose values come from `f`.
    pub fn input_fn(mut self, shape: &[usize], f: impl Fn(&mut Rng) -> f32 + 'static) -> Case {
        self.inputs.push((shape.to_vec(), Gen::Fn(Box::new(f))));
        self
    }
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

/// Run `case` on both backends and assert every output agrees within `tol * max|ref|`.
/// Returns the per-output differences.
pub fn check_op(case: Case, tol: f64) -> Vec<Diff> {
    let seed = test_seed();
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        check_op_seeded(case, tol, seed)
    })) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("op test failed with seed {seed} (rerun with BICMP_TEST_SEED={seed})");
            std::panic::resume_unwind(e)
        }
    }
}

pub fn check_op_seeded(case: Case, tol: f64, seed: u64) -> Vec<Diff> {
    let mut rng = Rng::new(seed);
    let kind = case.op.kind();
    let mut g = Graph::new();
    let mut values: Vec<(TensorId, Tensor)> = Vec::new();
    let mut consts: Vec<(TensorId, Tensor)> = Vec::new();
    for (k, (shape, gen)) in case.inputs.into_iter().enumerate() {
        let t = match gen {
            Gen::Uniform(a) => rng.tensor(&shape, a),
            Gen::Given(t) => t,
            Gen::Fn(f) => {
                let n: usize = shape.iter().product();
                Tensor {
                    shape: shape.clone(),
                    data: (0..n).map(|_| f(&mut rng)).collect(),
                }
            }
        };
        if case.constants.contains(&k) {
            consts.push((g.constant(&format!("in{k}"), t.clone()), t));
            continue;
        }
        let id = g.input(&format!("in{k}"), &shape);
        values.push((id, t));
    }
    // The op's inputs in their declared order (graph inputs and constants interleaved).
    let (mut vi, mut ci) = (values.iter(), consts.iter());
    let ids: Vec<TensorId> = (0..values.len() + consts.len())
        .map(|k| {
            if case.constants.contains(&k) {
                ci.next().unwrap().0
            } else {
                vi.next().unwrap().0
            }
        })
        .collect();
    let outs = g
        .op_boxed("op", case.op, &ids)
        .unwrap_or_else(|e| panic!("{e}"));
    for &o in &outs {
        g.mark_output(o);
    }
    let g = Arc::new(g);
    let mut cpu = Program::compile(&Backend::Cpu, g.clone(), CompileOptions::default()).unwrap();
    for (id, t) in &values {
        cpu.set_input(*id, t).unwrap();
    }
    cpu.run().unwrap();
    let Some(backend) = test_gpu() else {
        return Vec::new();
    };
    let opts = CompileOptions {
        reuse: false,
        guard: true,
        ..Default::default()
    };
    let mut gp =
        Program::compile(&backend, g.clone(), opts).unwrap_or_else(|e| panic!("{kind}: {e}"));
    gp.gpu_program().unwrap().fill_sentinels().unwrap();
    for (id, t) in &values {
        gp.set_input(*id, t).unwrap();
    }
    gp.run().unwrap_or_else(|e| panic!("{kind}: {e}"));
    gp.gpu_program()
        .unwrap()
        .check_guards()
        .unwrap_or_else(|e| panic!("{kind}: {e}"));
    let mut diffs = Vec::new();
    for &o in &outs {
        let want = cpu.read(o).unwrap();
        let got = gp.read(o).unwrap();
        let d = diff(&got.data, &want.data);
        let bound = tol * d.max_abs_ref.max(1e-30);
        let inputs: Vec<String> = values
            .iter()
            .chain(&consts)
            .map(|(_, t)| shape_str(&t.shape))
            .collect();
        assert!(
            d.non_finite == 0 && d.max_abs <= bound,
            "{kind} {:?} inputs {}: GPU vs CPU {d} exceeds bound {bound:.3e} (tol {tol:e} x max|ref|)",
            g.nodes[0].op,
            inputs.join(" ")
        );
        diffs.push(d);
    }
    diffs
}
