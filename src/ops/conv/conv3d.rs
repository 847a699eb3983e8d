//! 3-D convolution (cross-correlation, zero padding, groups 1, dilation 1, the same stride and
//! padding on D, H and W) with the fused epilogue `y = act(conv(x, w) + bias + residual)`
//! (spec §3.1, T7).
//!
//! Inputs: `x [N,Cin,D,H,W]`, `w [Cout,Cin,kd,kh,kw]`, then `bias [Cout]` if `bias`, then
//! `residual [N,Cout,Do,Ho,Wo]` if `residual`. Output `[N,Cout,Do,Ho,Wo]` with
//! `Do = floor((D + 2p - kd)/s) + 1` (likewise H, W).
//!
//! The network uses 3x3x3 with stride 1 or 2 and padding 1 (`convbn_3d`), and 1x1x1 (`redir*`,
//! `final1x1`); BatchNorm3d (eval) is folded into `w` and `bias` at model load. CPU and GPU
//! are the family's (see [`super`]): the column matrix of a whole 1/4-scale volume (2 GB) is
//! never built on the CPU, and the GPU gathers it on the fly. On the CPU backend the stride-1
//! 3x3x3 layers of 32+ channels run Winograd F(2x2,3x3) on their 2-D view with the depth taps
//! as input channels (`winograd::choose3`, prepared weights like the 2-D layers').

use super::{epilogue_builders, ConvOp, Epilogue, Geo, WeightLayout};
use crate::ops::Act;

#[derive(Clone, Debug)]
pub struct Conv3d {
    pub stride: usize,
    pub pad: usize,
    pub bias: bool,
    pub residual: bool,
    pub act: Act,
}

impl Conv3d {
    /// Stride `s`, padding `p` on all three axes, no bias, no residual, no activation.
    pub fn new(s: usize, p: usize) -> Conv3d {
        Conv3d {
            stride: s,
            pad: p,
            bias: false,
            residual: false,
            act: Act::None,
        }
    }
}

epilogue_builders!(Conv3d);

/// The geometry of `x [N,Cin,D,H,W]` convolved with `w [Cout,Cin,kd,kh,kw]` (also the
/// attention's projection).
pub(crate) fn geo3(
    x: &[usize],
    w: &[usize],
    s: usize,
    p: usize,
) -> std::result::Result<Geo, String> {
    super::conv_geo(x, w, 5, [s; 3], [p; 3])
}

impl ConvOp for Conv3d {
    const KIND: &'static str = "conv3d";
    const RANK: usize = 5;
    const LAYOUT: WeightLayout = WeightLayout::Conv;
    fn epi(&self) -> Epilogue {
        self.epilogue()
    }
    fn geo(&self, x: &[usize], w: &[usize]) -> std::result::Result<Geo, String> {
        geo3(x, w, self.stride, self.pad)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::super::{conv_cpu_banded, conv_shifted_taps, Epi};
    use super::*;
    use crate::gpu::KernelPolicy;
    use crate::graph::Op;
    use crate::ops::harness::{assert_near_f64, check_op, check_op_with, run_cpu, Case};
    use crate::Tensor;

    /// Plain 9-loop convolution in f64: the oracle for the CPU path itself (and for the
    /// 3-D Winograd path, `winograd::exact`).
    pub(crate) fn naive(x: &Tensor, w: &Tensor, s: usize, p: usize) -> Vec<f64> {
        let [n, cin, d, h, wd] = x.shape[..] else {
            panic!()
        };
        let [cout, _, kd, kh, kw] = w.shape[..] else {
            panic!()
        };
        let o = |n: usize, k: usize| (n + 2 * p - k) / s + 1;
        let (od, oh, ow) = (o(d, kd), o(h, kh), o(wd, kw));
        let mut y = vec![0f64; n * cout * od * oh * ow];
        let inside = |i: isize, n: usize| i >= 0 && (i as usize) < n;
        for b in 0..n {
            for co in 0..cout {
                for z in 0..od {
                    for yy in 0..oh {
                        for xx in 0..ow {
                            let mut acc = 0f64;
                            for c in 0..cin {
                                for a in 0..kd {
                                    for u in 0..kh {
                                        for v in 0..kw {
                                            let iz = (z * s + a) as isize - p as isize;
                                            let iy = (yy * s + u) as isize - p as isize;
                                            let ix = (xx * s + v) as isize - p as isize;
                                            if inside(iz, d) && inside(iy, h) && inside(ix, wd) {
                                                let xi = (((b * cin + c) * d + iz as usize) * h
                                                    + iy as usize)
                                                    * wd
                                                    + ix as usize;
                                                let wi =
                                                    (((co * cin + c) * kd + a) * kh + u) * kw + v;
                                                acc += x.data[xi] as f64 * w.data[wi] as f64;
                                            }
                                        }
                                    }
                                }
                            }
                            y[(((b * cout + co) * od + z) * oh + yy) * ow + xx] = acc;
                        }
                    }
                }
            }
        }
        y
    }

    #[test]
    fn cpu_path_matches_naive_f64() {
        let mut rng = crate::ops::Rng::new(11);
        for &(n, cin, cout, d, h, w, k, s, p) in &[
            (1, 3, 5, 5, 7, 9, 3, 1, 1),
            (2, 4, 6, 7, 9, 6, 3, 2, 1),
            (1, 5, 3, 6, 5, 8, 3, 2, 1),
            (2, 6, 7, 4, 5, 3, 1, 1, 0),
            (1, 6, 7, 5, 5, 5, 1, 2, 0),
            (1, 2, 3, 4, 6, 5, 2, 1, 0),
        ] {
            let x = rng.tensor(&[n, cin, d, h, w], 1.0);
            let wt = rng.tensor(&[cout, cin, k, k, k], 1.0);
            let op = Conv3d::new(s, p);
            let got = run_cpu(&op, &[&x, &wt]);
            // f32 sums of <= 162 products of O(1) terms: ~1e-6 of max|ref|.
            let what = format_args!("k{k} s{s} p{p}");
            assert_near_f64(&got.data, &naive(&x, &wt, s, p), 1e-5, what);
        }
    }

    /// The banding: bands of one output row (a budget smaller than a row), many bands (45
    /// rows), uneven last bands and one band for everything all give the naive result.
    #[test]
    fn cpu_bands_cover_all_rows() {
        let mut rng = crate::ops::Rng::new(3);
        let x = rng.tensor(&[2, 2, 5, 9, 5], 1.0);
        let wt = rng.tensor(&[3, 2, 3, 3, 3], 1.0);
        let want = naive(&x, &wt, 1, 1);
        let g = geo3(&x.shape, &wt.shape, 1, 1).unwrap();
        for target in [1, 54 * 2, 54 * 7, 1 << 30] {
            let mut y = vec![0f32; 2 * 3 * g.out_vox()];
            conv_cpu_banded(&g, &x.data, &wt.data, Epi::NONE, &mut y, target);
            assert_near_f64(&y, &want, 1e-5, format_args!("band target {target}"));
        }
    }

    /// The shifted-tap path (every stride-1 kernel with kd > 1) at odd sizes: non-cubic
    /// kernels, no padding, padding wider than the kernel (output planes whose taps all read
    /// padding: all zero), one input channel, batches, and bands of one row to one band.
    #[test]
    fn shifted_taps_match_naive_f64() {
        let mut rng = crate::ops::Rng::new(5);
        for &(n, cin, cout, [d, h, w], k, p) in &[
            (2, 3, 5, [5, 7, 9], [3, 3, 3], 1),
            (1, 1, 4, [4, 5, 3], [3, 2, 3], 0),
            (1, 4, 3, [3, 6, 5], [2, 3, 1], 2),
            (1, 2, 2, [1, 3, 4], [2, 2, 2], 2),
            (2, 7, 9, [6, 4, 11], [3, 3, 3], 1),
            (1, 5, 1, [2, 9, 2], [2, 1, 3], 1),
            (1, 16, 17, [3, 4, 5], [3, 3, 3], 1),
        ] {
            let x = rng.tensor(&[n, cin, d, h, w], 1.0);
            let wt = rng.tensor(&[cout, cin, k[0], k[1], k[2]], 1.0);
            let want = naive(&x, &wt, 1, p);
            let g = geo3(&x.shape, &wt.shape, 1, p).unwrap();
            for target in [1, 300, 1 << 30] {
                let mut y = vec![f32::NAN; n * cout * g.out_vox()];
                conv_shifted_taps(&g, &x.data, &wt.data, Epi::NONE, &mut y, target);
                let what = format_args!("k{k:?} p{p} band target {target}");
                assert!(
                    y.iter().all(|v| v.is_finite()),
                    "{what}: output not written"
                );
                assert_near_f64(&y, &want, 1e-5, what);
            }
        }
    }

    /// Which layers take the shifted-tap path (the rest: banded im2col).
    #[test]
    fn shifted_taps_serve_the_wide_stride1_layers() {
        let on = |cin: usize, cout: usize, k: usize, s: usize| {
            let g = geo3(&[1, cin, 8, 9, 10], &[cout, cin, k, k, k], s, k / 2).unwrap();
            super::super::shifted_taps(&g)
        };
        assert!(on(32, 32, 3, 1) && on(16, 16, 3, 1) && on(128, 128, 3, 1));
        assert!(!on(8, 16, 3, 1) && !on(16, 8, 3, 1));
        assert!(!on(32, 64, 3, 2) && !on(32, 32, 1, 1));
        let g2 = crate::ops::conv::conv_geo(&[1, 64, 9, 10], &[64, 64, 3, 3], 4, [1; 3], [0, 1, 1]);
        assert!(!super::super::shifted_taps(&g2.unwrap()));
    }

    /// The weights are a graph constant, as in the model (packed when the program is
    /// compiled).
    fn case(x: &[usize], w: &[usize], op: Conv3d) -> Case {
        let mut c = Case::new(op.clone()).input(x, 1.0).constant(w, 0.2);
        if op.bias {
            c = c.input(&[w[0]], 0.5);
        }
        if op.residual {
            let g = geo3(x, w, op.stride, op.pad).unwrap();
            c = c.input(&[g.n, g.cout, g.o[0], g.o[1], g.o[2]], 1.0);
        }
        c
    }

    // Bound: f32 accumulations over K <= 3456 terms in different orders (tap-outer on the
    // GPU, channel-outer in the CPU im2col) land near 1e-6 of max|ref|; 1e-5 leaves room.
    const TOL: f64 = 1e-5;

    #[test]
    fn gpu_matches_cpu_shapes_strides_and_tiles() {
        for (x, w, op) in [
            // Every tile config: Cout 1, 7 (<=8), 13 (<=16), 20 (<=32), 33 (<=64), 65, 130.
            (vec![1, 5, 5, 7, 9], vec![1, 5, 3, 3, 3], Conv3d::new(1, 1)),
            (vec![1, 3, 7, 9, 11], vec![7, 3, 3, 3, 3], Conv3d::new(1, 1)),
            (vec![2, 9, 5, 6, 7], vec![13, 9, 3, 3, 3], Conv3d::new(2, 1)),
            (
                vec![1, 10, 6, 9, 13],
                vec![20, 10, 3, 3, 3],
                Conv3d::new(1, 1),
            ),
            (
                vec![2, 17, 7, 5, 11],
                vec![33, 17, 3, 3, 3],
                Conv3d::new(2, 1).with_bias(),
            ),
            (
                vec![1, 12, 5, 8, 7],
                vec![65, 12, 3, 3, 3],
                Conv3d::new(1, 1),
            ),
            (
                vec![1, 20, 4, 7, 9],
                vec![130, 20, 3, 3, 3],
                Conv3d::new(2, 1),
            ),
            // 1x1x1 (redir, final1x1, qkv), also strided and unpadded.
            (
                vec![2, 19, 3, 5, 7],
                vec![37, 19, 1, 1, 1],
                Conv3d::new(1, 0).with_bias(),
            ),
            (vec![1, 8, 5, 5, 6], vec![9, 8, 1, 1, 1], Conv3d::new(2, 0)),
            // A non-cubic kernel and a kernel as large as the padded input.
            (vec![1, 4, 5, 6, 7], vec![6, 4, 1, 3, 2], Conv3d::new(1, 0)),
            (vec![1, 3, 1, 1, 1], vec![5, 3, 3, 3, 3], Conv3d::new(1, 1)),
        ] {
            check_op(case(&x, &w, op), TOL);
        }
    }

    /// The portable kernel (conv.wgsl) on the same cases where the adapter would pick the
    /// subgroup kernel (lavapipe does).
    #[test]
    fn gpu_portable_kernel_matches_cpu() {
        for (x, w, op) in [
            (vec![1, 3, 7, 9, 11], vec![7, 3, 3, 3, 3], Conv3d::new(1, 1)),
            (vec![2, 9, 5, 6, 7], vec![13, 9, 3, 3, 3], Conv3d::new(2, 1)),
            (
                vec![1, 10, 6, 9, 13],
                vec![20, 10, 3, 3, 3],
                Conv3d::new(1, 1).with_bias().with_residual().act(Act::Relu),
            ),
            (
                vec![1, 17, 7, 5, 11],
                vec![33, 17, 3, 3, 3],
                Conv3d::new(2, 1),
            ),
            (
                vec![1, 20, 4, 7, 9],
                vec![130, 20, 3, 3, 3],
                Conv3d::new(1, 1),
            ),
            (
                vec![2, 19, 3, 5, 7],
                vec![37, 19, 1, 1, 1],
                Conv3d::new(1, 0),
            ),
        ] {
            check_op_with(case(&x, &w, op), TOL, KernelPolicy::portable());
        }
    }

    #[test]
    fn gpu_matches_cpu_fused_epilogues() {
        for act in [Act::None, Act::Relu, Act::LeakyRelu(0.1), Act::Mish] {
            let op = Conv3d::new(1, 1).with_bias().with_residual().act(act);
            check_op(case(&[1, 9, 5, 6, 7], &[17, 9, 3, 3, 3], op), TOL);
        }
        // dres1: conv(cost0) + cost0 without activation; redir with relu after the add.
        let op = Conv3d::new(1, 1).with_residual();
        check_op(case(&[2, 16, 4, 5, 6], &[16, 16, 3, 3, 3], op), TOL);
        let op = Conv3d::new(2, 1).with_residual().act(Act::Relu);
        check_op(case(&[1, 16, 7, 9, 11], &[70, 16, 3, 3, 3], op), TOL);
    }

    #[test]
    fn shape_errors_name_the_problem() {
        let op = Conv3d::new(1, 1);
        assert!(op
            .infer(&[&[1, 3, 4, 8, 8], &[4, 5, 3, 3, 3]])
            .unwrap_err()
            .contains("input channels"));
        assert!(op
            .infer(&[&[1, 3, 8, 8], &[4, 3, 3, 3, 3]])
            .unwrap_err()
            .contains("5 dimensions"));
        assert!(op
            .clone()
            .with_bias()
            .infer(&[&[1, 3, 4, 8, 8], &[4, 3, 3, 3, 3]])
            .unwrap_err()
            .contains("expected 3 inputs"));
        assert!(op
            .clone()
            .with_residual()
            .infer(&[&[1, 3, 4, 8, 8], &[4, 3, 3, 3, 3], &[1, 4, 4, 8, 7]])
            .unwrap_err()
            .contains("residual must be [1,4,4,8,8]"));
        assert!(Conv3d::new(1, 0)
            .infer(&[&[1, 3, 2, 8, 8], &[4, 3, 3, 3, 3]])
            .unwrap_err()
            .contains("does not fit"));
        let mut g = crate::graph::Graph::new();
        let x = g.input("x", &[1, 32, 8, 20, 36]);
        let w = g.constant("w", Tensor::zeros(&[64, 16, 3, 3, 3]));
        let e = g.op1("dres2.conv1", op, &[x, w]).unwrap_err().0;
        assert!(
            e.contains("dres2.conv1") && e.contains("conv3d") && e.contains("[64,16,3,3,3]"),
            "{e}"
        );
    }

    #[test]
    fn output_size_rule() {
        // floor((n + 2p - k)/s) + 1: the hourglass halvings of odd and even sizes.
        let op = Conv3d::new(2, 1);
        let o = op
            .infer(&[&[1, 1, 32, 15, 20], &[1, 1, 3, 3, 3]])
            .unwrap()
            .remove(0);
        assert_eq!(o, vec![1, 1, 16, 8, 10]);
        assert_eq!(
            Conv3d::new(1, 0)
                .infer(&[&[2, 4, 3, 5, 7], &[6, 4, 1, 1, 1]])
                .unwrap()[0],
            vec![2, 6, 3, 5, 7]
        );
    }
}
