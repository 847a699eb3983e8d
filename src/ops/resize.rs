//! 2-D resizing of NCHW tensors: `AvgPool2` (2x2, stride 2, floor size), `Upsample2Nearest`
//! (`y[i,j] = x[i/2, j/2]`) and `BilinearAC` (align_corners=True to any size, times a scale).
//!
//! Bilinear follows PyTorch's CPU `upsample_bilinear2d` (torch 2.0, x86-64 build) float
//! arithmetic step by step: the source scale `(n_in-1)/(n_out-1)` is one f32 division (0 when
//! `n_out == 1`), `src = scale * o` in f32, `i0 = trunc(src)`, `i1 = i0 + 1` unless `i0` is the
//! last row, `l1 = src - i0`, `l0 = 1 - l1` (equal sizes copy). PyTorch then uses one of two
//! kernels with different rounding, and its compiler contracted their multiply-adds into FMAs:
//! - generic: `t0 = fma(v00, w0, v01*w1)`, `t1 = fma(v10, w0, v11*w1)`, `y = fma(t0, h0, t1*h1)`;
//! - channels-last: `t = fma(h0*w0, v00, (h0*w1)*v01)`, `t = fma(h1*w0, v10, t)`,
//!   `y = fma(h1*w1, v11, t)`.
//!
//! It takes the channels-last one when the input is channels-last contiguous with C > 3 (for a
//! contiguous NCHW tensor: H*W == 1) or when `out_h + out_w <= 128` (this happens in the
//! network: the 80x144 case resizes 40x72 to 20x36); [`bilinear_order`] makes that choice the
//! same way. (PyTorch also takes it for C == 3 with one thread; no 3-channel tensor is resized
//! in this network.) This reproduces the official resizes of case 2 bit for bit, both kernels
//! (tests/it/bilinear_golden.rs). The GPU uses WGSL `fma`, which the driver may or may not fuse.

use super::want_rank;
use crate::error::Result;
use crate::gpu::{grid, Kernel, Params};
use crate::graph::{Encoder, GpuIo, Op};
use crate::Tensor;
use rayon::prelude::*;

/// avg_pool2d(kernel 2, stride 2), output `floor(H/2) x floor(W/2)`; each output is
/// `(((a + b) + c) + d) / 4` in f32, the order of PyTorch's CPU kernel.
#[derive(Clone, Debug)]
pub struct AvgPool2;

/// Nearest-neighbour x2 upsampling: `[N,C,H,W] -> [N,C,2H,2W]`, `y[i,j] = x[i/2, j/2]`.
#[derive(Clone, Debug)]
pub struct Upsample2Nearest;

/// Bilinear resize with align_corners=True to `out_h x out_w`, then multiplied by `scale`
/// (`scale * interpolate(x)`: the product is rounded separately, as in PyTorch).
#[derive(Clone, Debug)]
pub struct BilinearAC {
    pub out_h: usize,
    pub out_w: usize,
    pub scale: f32,
}

fn one_input(inputs: &[&[usize]]) -> std::result::Result<(), String> {
    if inputs.len() != 1 {
        return Err(format!("expected 1 input, got {}", inputs.len()));
    }
    want_rank("input", inputs[0], 4)
}

/// The bilinear-only parameters (scale_h, scale_w, order, out_scale) of the other kernels.
fn no_bilinear() -> Params {
    Params::new().f(0.0).f(0.0).u(0).f(0.0)
}

/// Dispatch one resize kernel over all output values.
fn dispatch(enc: &mut Encoder<'_>, io: &GpuIo, entry: &'static str, extra: Params) -> Result<()> {
    let x = &io.inputs[0].shape;
    let y = &io.outputs[0].shape;
    let total = io.outputs[0].numel();
    let mut p = Params::new().u(total).u(x[2]).u(x[3]).u(y[2]).u(y[3]);
    p.0.extend(extra.0);
    enc.dispatch(
        &Kernel::new("resize.wgsl", entry)
            .dtype("XT", io.inputs[0].dtype)
            .dtype("YT", io.outputs[0].dtype),
        p.words(),
        &[io.inputs[0].buf, io.outputs[0].buf],
        grid(total.div_ceil(256) as u64)?,
    )
}

impl Op for AvgPool2 {
    fn kind(&self) -> &'static str {
        "avgpool2"
    }
    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        one_input(inputs)?;
        let x = inputs[0];
        if x[2] < 2 || x[3] < 2 {
            return Err(format!(
                "2x2 average pooling needs H and W of at least 2, got {}x{}",
                x[2], x[3]
            ));
        }
        Ok(vec![vec![x[0], x[1], x[2] / 2, x[3] / 2]])
    }
    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let x = inputs[0];
        let (h, w) = (x.shape[2], x.shape[3]);
        let y = &mut outputs[0];
        let (ho, wo) = (y.shape[2], y.shape[3]);
        y.data
            .par_chunks_mut(ho * wo)
            .zip(x.data.par_chunks(h * w))
            .for_each(|(yp, xp)| {
                for oy in 0..ho {
                    let r0 = &xp[2 * oy * w..2 * oy * w + w];
                    let r1 = &xp[(2 * oy + 1) * w..(2 * oy + 2) * w];
                    for ox in 0..wo {
                        let s = ((r0[2 * ox] + r0[2 * ox + 1]) + r1[2 * ox]) + r1[2 * ox + 1];
                        yp[oy * wo + ox] = s / 4.0;
                    }
                }
            });
    }
    fn cpu_writes_all(&self) -> bool {
        true
    }
    /// f16 programs: in the precision of its inputs (f16 only if all are).
    fn gpu_dtypes(
        &self,
        have: &[crate::graph::DType],
        n_out: usize,
    ) -> Option<(Vec<crate::graph::DType>, Vec<crate::graph::DType>)> {
        crate::graph::follow_f16(have, n_out)
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        dispatch(enc, io, "avgpool2", no_bilinear())
    }
}

impl Op for Upsample2Nearest {
    fn kind(&self) -> &'static str {
        "upsample2_nearest"
    }
    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        one_input(inputs)?;
        let x = inputs[0];
        Ok(vec![vec![x[0], x[1], 2 * x[2], 2 * x[3]]])
    }
    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let x = inputs[0];
        let (h, w) = (x.shape[2], x.shape[3]);
        if h * w == 0 {
            return;
        }
        outputs[0]
            .data
            .par_chunks_mut(4 * h * w)
            .zip(x.data.par_chunks(h * w))
            .for_each(|(yp, xp)| {
                for (oy, row) in yp.chunks_mut(2 * w).enumerate() {
                    let src = &xp[(oy / 2) * w..(oy / 2 + 1) * w];
                    for (ox, v) in row.iter_mut().enumerate() {
                        *v = src[ox / 2];
                    }
                }
            });
    }
    fn cpu_writes_all(&self) -> bool {
        true
    }
    /// f16 programs: in the precision of its inputs (f16 only if all are).
    fn gpu_dtypes(
        &self,
        have: &[crate::graph::DType],
        n_out: usize,
    ) -> Option<(Vec<crate::graph::DType>, Vec<crate::graph::DType>)> {
        crate::graph::follow_f16(have, n_out)
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        dispatch(enc, io, "nearest2", no_bilinear())
    }
}

/// Which of PyTorch's two bilinear kernels (and so which rounding order) a resize of an NCHW
/// tensor with `c` channels from `h x w` to `ho x wo` uses: true = channels-last kernel.
pub fn bilinear_order(c: usize, h: usize, w: usize, ho: usize, wo: usize) -> bool {
    (c > 3 && h * w == 1) || ho + wo <= 128
}

/// PyTorch's align_corners=True source scale in f32: `(n_in - 1) / (n_out - 1)`, 0 if n_out == 1.
pub fn ac_scale(n_in: usize, n_out: usize) -> f32 {
    if n_out > 1 {
        (n_in - 1) as f32 / (n_out - 1) as f32
    } else {
        0.0
    }
}

/// (i0, i1, l0, l1) of output index `o`, in PyTorch's float arithmetic.
#[inline]
fn lin(scale: f32, o: usize, n_in: usize, n_out: usize) -> (usize, usize, f32, f32) {
    if n_in == n_out {
        return (o, o, 1.0, 0.0);
    }
    let src = scale * o as f32;
    let i0 = (src as usize).min(n_in - 1);
    let i1 = if i0 < n_in - 1 { i0 + 1 } else { i0 };
    let l1 = (src - i0 as f32).clamp(0.0, 1.0);
    (i0, i1, 1.0 - l1, l1)
}

impl Op for BilinearAC {
    fn kind(&self) -> &'static str {
        "bilinear_ac"
    }
    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        one_input(inputs)?;
        let x = inputs[0];
        if x[2] == 0 || x[3] == 0 {
            return Err(format!("input plane {}x{} is empty", x[2], x[3]));
        }
        if self.out_h == 0 || self.out_w == 0 {
            return Err(format!(
                "output size {}x{} must be at least 1x1",
                self.out_h, self.out_w
            ));
        }
        if !self.scale.is_finite() {
            return Err(format!("scale {} is not finite", self.scale));
        }
        Ok(vec![vec![x[0], x[1], self.out_h, self.out_w]])
    }
    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let x = inputs[0];
        let (c, h, w) = (x.shape[1], x.shape[2], x.shape[3]);
        let (ho, wo) = (self.out_h, self.out_w);
        let cl = bilinear_order(c, h, w, ho, wo);
        let (sh, sw) = (ac_scale(h, ho), ac_scale(w, wo));
        let lx: Vec<_> = (0..wo).map(|o| lin(sw, o, w, wo)).collect();
        let scale = self.scale;
        outputs[0]
            .data
            .par_chunks_mut(ho * wo)
            .zip(x.data.par_chunks(h * w))
            .for_each(|(yp, xp)| {
                for oy in 0..ho {
                    let (y0, y1, h0, h1) = lin(sh, oy, h, ho);
                    let (r0, r1) = (&xp[y0 * w..(y0 + 1) * w], &xp[y1 * w..(y1 + 1) * w]);
                    for (ox, &(x0, x1, w0, w1)) in lx.iter().enumerate() {
                        let (v00, v01, v10, v11) = (r0[x0], r0[x1], r1[x0], r1[x1]);
                        let v = if cl {
                            let t = (h0 * w0).mul_add(v00, (h0 * w1) * v01);
                            let t = (h1 * w0).mul_add(v10, t);
                            (h1 * w1).mul_add(v11, t)
                        } else {
                            let t0 = v00.mul_add(w0, v01 * w1);
                            let t1 = v10.mul_add(w0, v11 * w1);
                            t0.mul_add(h0, t1 * h1)
                        };
                        yp[oy * wo + ox] = v * scale;
                    }
                }
            });
    }
    /// f16 programs: in the precision of its inputs (f16 only if all are).
    fn gpu_dtypes(
        &self,
        have: &[crate::graph::DType],
        n_out: usize,
    ) -> Option<(Vec<crate::graph::DType>, Vec<crate::graph::DType>)> {
        crate::graph::follow_f16(have, n_out)
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let x = &io.inputs[0].shape;
        let cl = bilinear_order(x[1], x[2], x[3], self.out_h, self.out_w);
        let p = Params::new()
            .f(ac_scale(x[2], self.out_h))
            .f(ac_scale(x[3], self.out_w))
            .u(cl as usize)
            .f(self.scale);
        dispatch(enc, io, "bilinear", p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::harness::{check_op, Case};
    use crate::ops::Rng;

    fn run_cpu(op: &dyn Op, x: &Tensor) -> Tensor {
        crate::ops::harness::run_cpu(op, &[x])
    }

    fn at(x: &Tensor, n: usize, c: usize, i: usize, j: usize) -> f64 {
        let s = &x.shape;
        x.data[((n * s[1] + c) * s[2] + i) * s[3] + j] as f64
    }

    #[test]
    fn pool_and_nearest_cpu_match_naive() {
        let mut rng = Rng::new(5);
        for shape in [[2, 3, 7, 9], [1, 5, 8, 6], [1, 1, 2, 3]] {
            let x = rng.tensor(&shape, 1.0);
            let p = run_cpu(&AvgPool2, &x);
            let u = run_cpu(&Upsample2Nearest, &x);
            let s = &p.shape;
            for n in 0..s[0] {
                for c in 0..s[1] {
                    for i in 0..s[2] {
                        for j in 0..s[3] {
                            let sum = at(&x, n, c, 2 * i, 2 * j)
                                + at(&x, n, c, 2 * i, 2 * j + 1)
                                + at(&x, n, c, 2 * i + 1, 2 * j)
                                + at(&x, n, c, 2 * i + 1, 2 * j + 1);
                            // Three f32 additions: within 2 ulp of the exact mean.
                            let got = at(&p, n, c, i, j);
                            assert!((got - sum / 4.0).abs() <= 2.0 * 1.2e-7 * 4.0, "{got} {sum}");
                        }
                    }
                }
            }
            let s = &u.shape;
            for n in 0..s[0] {
                for c in 0..s[1] {
                    for i in 0..s[2] {
                        for j in 0..s[3] {
                            assert_eq!(at(&u, n, c, i, j), at(&x, n, c, i / 2, j / 2));
                        }
                    }
                }
            }
        }
    }

    /// The spec's formula (§3.4) in f64 with the exact ratio.
    fn naive_bilinear(x: &Tensor, ho: usize, wo: usize, scale: f64) -> Vec<f64> {
        let s = &x.shape;
        let (h, w) = (s[2], s[3]);
        let src = |o: usize, n_in: usize, n_out: usize| -> (usize, usize, f64) {
            let r = if n_out > 1 {
                (n_in - 1) as f64 / (n_out - 1) as f64
            } else {
                0.0
            };
            let p = r * o as f64;
            let i0 = p.floor() as usize;
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, p - i0 as f64)
        };
        let mut y = Vec::new();
        for n in 0..s[0] {
            for c in 0..s[1] {
                for i in 0..ho {
                    let (y0, y1, ly) = src(i, h, ho);
                    for j in 0..wo {
                        let (x0, x1, lx) = src(j, w, wo);
                        let v = (1.0 - ly)
                            * ((1.0 - lx) * at(x, n, c, y0, x0) + lx * at(x, n, c, y0, x1))
                            + ly * ((1.0 - lx) * at(x, n, c, y1, x0) + lx * at(x, n, c, y1, x1));
                        y.push(v * scale);
                    }
                }
            }
        }
        y
    }

    #[test]
    fn bilinear_cpu_matches_naive_f64() {
        let mut rng = Rng::new(9);
        for (shape, ho, wo, scale) in [
            ([1, 1, 24, 40], 12, 20, 0.5), // the C12 shape family, channels-last order
            ([1, 1, 40, 72], 80, 144, 2.0), // predictions' 1/2 -> full, generic order
            ([2, 3, 7, 9], 13, 5, 1.0),    // up in H, down in W
            ([1, 4, 1, 1], 3, 4, 1.0),     // 1x1 input (channels-last contiguous, C > 3)
            ([1, 2, 5, 6], 1, 1, 1.0),     // n_out == 1: scale 0, corner pixel
            ([1, 2, 5, 6], 5, 6, 3.0),     // equal size: copy
            ([1, 5, 9, 11], 100, 70, -1.5), // large output, generic order
        ] {
            let x = rng.tensor(&shape, 1.0);
            let op = BilinearAC {
                out_h: ho,
                out_w: wo,
                scale,
            };
            let got = run_cpu(&op, &x);
            let want = naive_bilinear(&x, ho, wo, scale as f64);
            // Bound: f32 source positions are off the exact ones by up to ~2 ulp of n_in
            // (scale rounding, then the product), times the slope (<= 2 max|x| per pixel),
            // in both dimensions; plus ~6 roundings of the interpolation itself.
            let n_in = shape[2].max(shape[3]) as f64;
            let bound = scale.abs() as f64 * (2.0 * 2.0 * 2.0 * n_in * 6e-8 + 6.0 * 6e-8);
            for (k, (&g, &w)) in got.data.iter().zip(&want).enumerate() {
                assert!(
                    (g as f64 - w).abs() <= bound,
                    "{shape:?}->{ho}x{wo} at {k}: {g} vs {w}"
                );
            }
        }
    }

    #[test]
    fn bilinear_order_follows_pytorch_dispatch() {
        assert!(bilinear_order(1, 40, 72, 20, 36)); // 20 + 36 <= 128
        assert!(!bilinear_order(1, 40, 72, 80, 144));
        assert!(!bilinear_order(1, 240, 320, 120, 160)); // 480x640 stage-2 init
        assert!(bilinear_order(8, 1, 1, 100, 100));
        assert!(!bilinear_order(3, 1, 1, 100, 100));
    }

    #[test]
    fn pool_and_nearest_gpu_match_cpu_exactly() {
        // Exact: the same f32 additions in the same order (and * 0.25 == / 4), or copies.
        for shape in [[1, 3, 7, 9], [2, 5, 12, 10], [1, 1, 2, 2], [2, 33, 17, 31]] {
            check_op(Case::new(AvgPool2).input(&shape, 1.0), 0.0);
            check_op(Case::new(Upsample2Nearest).input(&shape, 1.0), 0.0);
        }
    }

    #[test]
    fn bilinear_gpu_matches_cpu() {
        // Bound: the same f32 operations, the host computes the scales; a GPU may split an fma
        // into a multiply and an add (1 ulp of the larger term) -> a few ulp of max|ref|.
        for (shape, ho, wo, scale) in [
            ([1, 1, 24, 40], 12, 20, 0.5),
            ([1, 1, 40, 72], 80, 144, 2.0),
            ([2, 3, 7, 9], 13, 5, 1.0),
            ([2, 5, 1, 1], 3, 4, 1.0),
            ([1, 2, 5, 6], 1, 1, 1.0),
            ([1, 2, 5, 6], 5, 6, 3.0),
            ([1, 7, 19, 23], 70, 90, -1.5),
            ([2, 1, 60, 80], 30, 40, 0.5),
        ] {
            let op = BilinearAC {
                out_h: ho,
                out_w: wo,
                scale,
            };
            check_op(Case::new(op).input(&shape, 1.0), 1e-6);
        }
    }

    #[test]
    fn shape_errors_name_the_problem() {
        assert!(AvgPool2
            .infer(&[&[1, 2, 1, 5]])
            .unwrap_err()
            .contains("at least 2"));
        assert!(AvgPool2
            .infer(&[&[1, 2, 5]])
            .unwrap_err()
            .contains("4 dimensions"));
        assert_eq!(
            AvgPool2.infer(&[&[2, 3, 7, 9]]).unwrap(),
            vec![vec![2, 3, 3, 4]]
        );
        assert!(Upsample2Nearest
            .infer(&[&[1, 2, 3, 4], &[1]])
            .unwrap_err()
            .contains("expected 1"));
        let b = BilinearAC {
            out_h: 0,
            out_w: 3,
            scale: 1.0,
        };
        assert!(b
            .infer(&[&[1, 1, 4, 4]])
            .unwrap_err()
            .contains("at least 1x1"));
    }
}
