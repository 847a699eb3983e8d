//! Elementwise ops: `Unary(act)`, `Binary { op, act }` over equal shapes, `Affine`.

use super::Act;
use crate::error::Result;
use crate::gpu::{grid, Kernel, Params};
use crate::graph::{DType, Encoder, GpuIo, Op};
use crate::tensor::shape_str;
use crate::Tensor;
use rayon::prelude::*;

/// `y = act(x)`, any shape.
#[derive(Clone, Debug)]
pub struct Unary(pub Act);

impl Op for Unary {
    fn kind(&self) -> &'static str {
        "unary"
    }
    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        if inputs.len() != 1 {
            return Err(format!("expected 1 input, got {}", inputs.len()));
        }
        Ok(vec![inputs[0].to_vec()])
    }
    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let a = self.0;
        outputs[0]
            .data
            .par_iter_mut()
            .zip(&inputs[0].data)
            .for_each(|(y, &x)| *y = a.apply(x));
    }
    /// f16 programs: in the precision of its inputs (f16 only if all are).
    fn gpu_dtypes(&self, have: &[DType], n_out: usize) -> Option<(Vec<DType>, Vec<DType>)> {
        crate::graph::follow_f16(have, n_out)
    }
    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let n = io.inputs[0].numel();
        let p = Params::new()
            .u(n)
            .u(self.0.code() as usize)
            .f(self.0.alpha())
            .u(0) // op, scale, shift: binary's and affine's
            .f(0.0)
            .f(0.0);
        enc.dispatch(
            &Kernel::new("elementwise.wgsl", "unary")
                .dtype("XT", io.inputs[0].dtype)
                .dtype("YT", io.outputs[0].dtype),
            p.words(),
            &[io.inputs[0].buf, io.outputs[0].buf],
            grid(n.div_ceil(256) as u64)?,
        )
    }
}

/// The arithmetic of [`Binary`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BinOp {
    Add,
    Sub,
    Mul,
}

impl BinOp {
    /// The names of the op codes in shaders/elementwise.wgsl (`const BIN_*`), which the
    /// shader preprocessor sets to [`BinOp::code`]'s values.
    pub const WGSL_CONSTS: [(&'static str, BinOp); 3] = [
        ("BIN_ADD", BinOp::Add),
        ("BIN_SUB", BinOp::Sub),
        ("BIN_MUL", BinOp::Mul),
    ];

    /// The code `binary` in shaders/elementwise.wgsl switches on.
    pub fn code(self) -> usize {
        match self {
            BinOp::Add => 0,
            BinOp::Sub => 1,
            BinOp::Mul => 2,
        }
    }
    #[inline]
    pub fn apply(self, a: f32, b: f32) -> f32 {
        match self {
            BinOp::Add => a + b,
            BinOp::Sub => a - b,
            BinOp::Mul => a * b,
        }
    }
}

/// `y = act(a op b)` for two inputs of the same shape (no broadcasting).
#[derive(Clone, Debug)]
pub struct Binary {
    pub op: BinOp,
    pub act: Act,
}

impl Binary {
    pub fn new(op: BinOp) -> Binary {
        Binary { op, act: Act::None }
    }
    pub fn act(mut self, a: Act) -> Binary {
        self.act = a;
        self
    }
}

impl Op for Binary {
    fn kind(&self) -> &'static str {
        "binary"
    }
    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        if inputs.len() != 2 {
            return Err(format!("expected 2 inputs (a, b), got {}", inputs.len()));
        }
        if inputs[0] != inputs[1] {
            return Err(format!(
                "inputs must have the same shape (no broadcasting), got {} and {}",
                shape_str(inputs[0]),
                shape_str(inputs[1])
            ));
        }
        Ok(vec![inputs[0].to_vec()])
    }
    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let (op, act) = (self.op, self.act);
        outputs[0]
            .data
            .par_iter_mut()
            .zip(inputs[0].data.par_iter().zip(&inputs[1].data))
            .for_each(|(y, (&a, &b))| *y = act.apply(op.apply(a, b)));
    }
    /// f16 programs: in the precision of its inputs (f16 only if all are).
    fn gpu_dtypes(&self, have: &[DType], n_out: usize) -> Option<(Vec<DType>, Vec<DType>)> {
        crate::graph::follow_f16(have, n_out)
    }
    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let n = io.inputs[0].numel();
        let p = Params::new()
            .u(n)
            .u(self.act.code() as usize)
            .f(self.act.alpha())
            .u(self.op.code())
            .f(0.0) // scale, shift: affine's
            .f(0.0);
        enc.dispatch(
            &Kernel::new("elementwise.wgsl", "binary")
                .dtype("XT", io.inputs[0].dtype)
                .dtype("YT", io.outputs[0].dtype)
                .dtype("ZT", io.inputs[1].dtype),
            p.words(),
            &[io.inputs[0].buf, io.outputs[0].buf, io.inputs[1].buf],
            grid(n.div_ceil(256) as u64)?,
        )
    }
}

/// `y = scale * x + shift`, any shape (e.g. `0.5 * bilinear(..)`, `2 * pred`).
#[derive(Clone, Debug)]
pub struct Affine {
    pub scale: f32,
    pub shift: f32,
}

impl Op for Affine {
    fn kind(&self) -> &'static str {
        "affine"
    }
    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        if inputs.len() != 1 {
            return Err(format!("expected 1 input, got {}", inputs.len()));
        }
        Ok(vec![inputs[0].to_vec()])
    }
    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let (s, t) = (self.scale, self.shift);
        outputs[0]
            .data
            .par_iter_mut()
            .zip(&inputs[0].data)
            .for_each(|(y, &x)| *y = s * x + t);
    }
    /// f16 programs: in the precision of its inputs (f16 only if all are).
    fn gpu_dtypes(&self, have: &[DType], n_out: usize) -> Option<(Vec<DType>, Vec<DType>)> {
        crate::graph::follow_f16(have, n_out)
    }
    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let n = io.inputs[0].numel();
        let p = Params::new()
            .u(n)
            .u(0)
            .f(0.0)
            .u(0)
            .f(self.scale)
            .f(self.shift);
        enc.dispatch(
            &Kernel::new("elementwise.wgsl", "affine")
                .dtype("XT", io.inputs[0].dtype)
                .dtype("YT", io.outputs[0].dtype),
            p.words(),
            &[io.inputs[0].buf, io.outputs[0].buf],
            grid(n.div_ceil(256) as u64)?,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::harness::{check_op, Case};

    #[test]
    fn activations_match_cpu() {
        // Inputs up to +-30 cover Mish's softplus threshold and tanh/sigmoid saturation.
        for act in [
            Act::None,
            Act::Relu,
            Act::LeakyRelu(0.1),
            Act::Mish,
            Act::Tanh,
            Act::Sigmoid,
        ] {
            check_op(Case::new(Unary(act)).input(&[3, 7, 11, 13], 30.0), 2e-6);
            check_op(Case::new(Unary(act)).input(&[1001], 0.5), 2e-6);
        }
    }

    #[test]
    fn binary_matches_cpu() {
        // Bound: add/sub/mul are single correctly rounded f32 operations on both sides, so
        // results agree exactly before the activation; 2e-6 leaves room for the
        // transcendental activations, as in `activations_match_cpu`.
        for op in [BinOp::Add, BinOp::Sub, BinOp::Mul] {
            for act in [Act::None, Act::Relu, Act::LeakyRelu(0.1), Act::Sigmoid] {
                let b = Binary::new(op).act(act);
                check_op(
                    Case::new(b.clone())
                        .input(&[2, 7, 11, 13], 3.0)
                        .input(&[2, 7, 11, 13], 3.0),
                    2e-6,
                );
                check_op(Case::new(b).input(&[1001], 1.0).input(&[1001], 1.0), 2e-6);
            }
        }
    }

    #[test]
    fn binary_is_exact_without_activation() {
        // Independent check of the CPU path: each output is one f32 operation, which equals
        // the f64 result rounded to f32 (IEEE correctly rounded +, -, *).
        let mut rng = crate::ops::Rng::new(3);
        let a = rng.tensor(&[3, 5, 7], 2.0);
        let b = rng.tensor(&[3, 5, 7], 2.0);
        for (op, f) in [
            (BinOp::Add, (|x, y| x + y) as fn(f64, f64) -> f64),
            (BinOp::Sub, |x, y| x - y),
            (BinOp::Mul, |x, y| x * y),
        ] {
            let mut out = vec![Tensor::zeros(&a.shape)];
            Binary::new(op).cpu(&[&a, &b], &mut out);
            for i in 0..a.data.len() {
                let want = f(a.data[i] as f64, b.data[i] as f64) as f32;
                assert_eq!(out[0].data[i], want, "{op:?} at {i}");
            }
        }
    }

    #[test]
    fn affine_matches_cpu() {
        // Bound: the GPU may fuse scale*x + shift into one fma (one rounding instead of
        // two): at most 1 ulp of |scale*x| apart, far below 1e-6 of max|ref| here.
        for (s, t) in [(0.5, 0.0), (2.0, 0.0), (0.25, -1.5), (-3.0, 0.125)] {
            let op = Affine { scale: s, shift: t };
            check_op(Case::new(op.clone()).input(&[1, 3, 9, 13], 4.0), 1e-6);
            check_op(Case::new(op).input(&[257], 1.0), 1e-6);
        }
    }

    #[test]
    fn shape_errors_name_the_problem() {
        let b = Binary::new(BinOp::Add);
        let e = b.infer(&[&[1, 2, 3], &[1, 2, 4]]).unwrap_err();
        assert!(e.contains("same shape") && e.contains("[1,2,4]"), "{e}");
        assert!(b.infer(&[&[1, 2, 3]]).unwrap_err().contains("expected 2"));
        let a = Affine {
            scale: 1.0,
            shift: 0.0,
        };
        assert!(a.infer(&[&[1], &[1]]).unwrap_err().contains("expected 1"));
    }
}
