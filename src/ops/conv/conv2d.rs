//! 2-D convolution (cross-correlation, zero padding, groups 1, dilation 1) with the fused
//! epilogue `y = act(conv(x, w) + bias + residual)`.
//!
//! Inputs: `x [N,Cin,H,W]`, `w [Cout,Cin,kh,kw]`, then `bias [Cout]` if `bias`, then
//! `residual [N,Cout,Ho,Wo]` if `residual`. Output `[N,Cout,Ho,Wo]` with
//! `Ho = (H + 2ph - kh)/sh + 1`.
//!
//! A 3-D convolution with D = 1 for the family's CPU core and GPU kernels (see
//! [`super`]).

use super::{epilogue_builders, ConvOp, Epilogue, Geo, WeightLayout};
use crate::ops::Act;

#[derive(Clone, Debug)]
pub struct Conv2d {
    pub stride: (usize, usize),
    pub pad: (usize, usize),
    pub bias: bool,
    pub residual: bool,
    pub act: Act,
    /// The CPU backend may run this layer with Winograd F(4x4,3x3) where it fits (stride-1
    /// 3x3, 64+ channels) instead of F(2x2,3x3): set by the model on the layers whose measured
    /// drift allows it ([`super::winograd::choose`]).
    pub f4x4: bool,
}

impl Conv2d {
    /// Stride `s`, symmetric padding `p`, no bias, no residual, no activation.
    pub fn new(s: usize, p: usize) -> Conv2d {
        Conv2d {
            stride: (s, s),
            pad: (p, p),
            bias: false,
            residual: false,
            act: Act::None,
            f4x4: false,
        }
    }
    pub fn pad2(mut self, ph: usize, pw: usize) -> Conv2d {
        self.pad = (ph, pw);
        self
    }
    /// Allow Winograd F(4x4,3x3) on the CPU backend ([`Conv2d::f4x4`]).
    pub fn allow_f4x4(mut self) -> Conv2d {
        self.f4x4 = true;
        self
    }
}

epilogue_builders!(Conv2d);

impl ConvOp for Conv2d {
    const KIND: &'static str = "conv2d";
    const RANK: usize = 4;
    const LAYOUT: WeightLayout = WeightLayout::Conv;
    fn epi(&self) -> Epilogue {
        self.epilogue()
    }
    fn f4x4(&self) -> bool {
        self.f4x4
    }
    fn geo(&self, x: &[usize], w: &[usize]) -> std::result::Result<Geo, String> {
        let (s, p) = (self.stride, self.pad);
        super::conv_geo(x, w, 4, [1, s.0, s.1], [0, p.0, p.1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::KernelPolicy;
    use crate::graph::Op;
    use crate::ops::harness::{assert_near_f64, check_op_with, run_cpu, Case};
    use crate::Tensor;

    /// Plain 7-loop convolution in f64: the oracle for the CPU path itself.
    fn naive(x: &Tensor, w: &Tensor, s: (usize, usize), p: (usize, usize)) -> Vec<f64> {
        let (n, cin, h, wd) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
        let (cout, _, kh, kw) = (w.shape[0], w.shape[1], w.shape[2], w.shape[3]);
        let ho = (h + 2 * p.0 - kh) / s.0 + 1;
        let wo = (wd + 2 * p.1 - kw) / s.1 + 1;
        let mut y = vec![0f64; n * cout * ho * wo];
        for b in 0..n {
            for o in 0..cout {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let mut acc = 0f64;
                        for c in 0..cin {
                            for u in 0..kh {
                                for v in 0..kw {
                                    let iy = (oy * s.0 + u) as isize - p.0 as isize;
                                    let ix = (ox * s.1 + v) as isize - p.1 as isize;
                                    if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < wd
                                    {
                                        acc += x.data
                                            [((b * cin + c) * h + iy as usize) * wd + ix as usize]
                                            as f64
                                            * w.data[((o * cin + c) * kh + u) * kw + v] as f64;
                                    }
                                }
                            }
                        }
                        y[((b * cout + o) * ho + oy) * wo + ox] = acc;
                    }
                }
            }
        }
        y
    }

    #[test]
    fn cpu_path_matches_naive_f64() {
        let mut rng = crate::ops::Rng::new(7);
        for &(cin, cout, h, w, kh, kw, s, ph, pw) in &[
            (3, 5, 9, 11, 3, 3, 1, 1, 1),
            (4, 6, 13, 7, 3, 3, 2, 1, 1),
            (2, 3, 10, 12, 7, 7, 1, 3, 3),
            (5, 4, 6, 9, 1, 5, 1, 0, 2),
            (5, 4, 9, 6, 5, 1, 1, 2, 0),
            (6, 7, 8, 8, 1, 1, 2, 0, 0),
            (6, 7, 5, 5, 1, 1, 1, 0, 0),
        ] {
            let x = rng.tensor(&[2, cin, h, w], 1.0);
            let wt = rng.tensor(&[cout, cin, kh, kw], 1.0);
            let op = Conv2d::new(s, 0).pad2(ph, pw);
            let got = run_cpu(&op, &[&x, &wt]);
            let want = naive(&x, &wt, (s, s), (ph, pw));
            assert_near_f64(&got.data, &want, 1e-5, format_args!("k{kh}x{kw} s{s}"));
        }
    }

    /// The weights are a graph constant, as in the model: with subgroups the GPU runs
    /// conv_sg.wgsl on weights packed at compile time, else (or forced) conv.wgsl.
    fn case(x: &[usize], w: &[usize], op: Conv2d) -> Case {
        let mut c = Case::new(op.clone()).input(x, 1.0).constant(w, 0.3);
        if op.bias {
            c = c.input(&[w[0]], 0.5);
        }
        if op.residual {
            let plain = Conv2d {
                bias: false,
                residual: false,
                ..op.clone()
            };
            let shape = plain.infer(&[x, w]).unwrap().remove(0);
            c = c.input(&shape, 1.0);
        }
        c
    }

    // Bound: f32 accumulations over K <= 1152 terms in different orders land near 1e-6 of
    // max|ref|; 1e-5 leaves room for the transcendental activations (~1e-7 relative).
    const TOL: f64 = 1e-5;

    #[test]
    fn gpu_matches_cpu_kernels_and_strides() {
        kernels_and_strides(KernelPolicy::default());
    }

    #[test]
    fn portable_kernel_matches_cpu_kernels_and_strides() {
        kernels_and_strides(KernelPolicy::portable());
    }

    #[test]
    fn portable_kernel_matches_cpu_fused_epilogues() {
        fused_epilogues(KernelPolicy::portable());
    }

    fn kernels_and_strides(policy: KernelPolicy) {
        for (x, w, op) in [
            (vec![1, 5, 13, 17], vec![7, 5, 3, 3], Conv2d::new(1, 1)),
            (vec![1, 6, 15, 11], vec![9, 6, 3, 3], Conv2d::new(2, 1)),
            (
                vec![1, 3, 19, 23],
                vec![37, 3, 7, 7],
                Conv2d::new(1, 3).with_bias(),
            ),
            (
                vec![1, 20, 9, 14],
                vec![33, 20, 1, 5],
                Conv2d::new(1, 0).pad2(0, 2).with_bias(),
            ),
            (
                vec![1, 20, 14, 9],
                vec![65, 20, 5, 1],
                Conv2d::new(1, 0).pad2(2, 0).with_bias(),
            ),
            (vec![2, 7, 11, 13], vec![130, 7, 1, 1], Conv2d::new(2, 0)),
            (
                vec![1, 70, 7, 9],
                vec![131, 70, 1, 1],
                Conv2d::new(1, 0).with_bias(),
            ),
            (
                vec![1, 3, 5, 5],
                vec![1, 3, 3, 3],
                Conv2d::new(1, 1).with_bias(),
            ),
        ] {
            check_op_with(case(&x, &w, op), TOL, policy);
        }
    }

    #[test]
    fn gpu_matches_cpu_fused_epilogues() {
        fused_epilogues(KernelPolicy::default());
    }

    fn fused_epilogues(policy: KernelPolicy) {
        for act in [
            Act::Relu,
            Act::LeakyRelu(0.1),
            Act::Mish,
            Act::Tanh,
            Act::Sigmoid,
        ] {
            let op = Conv2d::new(1, 1).with_bias().with_residual().act(act);
            check_op_with(case(&[1, 9, 10, 15], &[17, 9, 3, 3], op), TOL, policy);
        }
        let op = Conv2d::new(2, 1).with_residual().act(Act::Relu);
        check_op_with(case(&[1, 16, 17, 19], &[70, 16, 3, 3], op), TOL, policy);
    }

    #[test]
    fn shape_errors_name_the_problem() {
        let op = Conv2d::new(1, 1);
        assert!(op
            .infer(&[&[1, 3, 8, 8], &[4, 5, 3, 3]])
            .unwrap_err()
            .contains("input channels"));
        assert!(op
            .infer(&[&[1, 3, 8], &[4, 3, 3, 3]])
            .unwrap_err()
            .contains("4 dimensions"));
        assert!(op
            .clone()
            .with_bias()
            .infer(&[&[1, 3, 8, 8], &[4, 3, 3, 3]])
            .unwrap_err()
            .contains("expected 3 inputs"));
        let mut g = crate::graph::Graph::new();
        let x = g.input("x", &[1, 3, 8, 8]);
        let w = g.constant("w", Tensor::zeros(&[4, 2, 3, 3]));
        let e = g.op1("enc.conv1", op, &[x, w]).unwrap_err().0;
        assert!(
            e.contains("enc.conv1")
                && e.contains("conv2d")
                && e.contains("[1,3,8,8]")
                && e.contains("[4,2,3,3]"),
            "{e}"
        );
    }
}
