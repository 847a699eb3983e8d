//! 3-D transposed convolution as used by the hourglass upsamplers `conv5` / `conv6` (spec §3.1,
//! T7): kernel 3x3x3, stride 2, padding 1, output_padding 1, so the output is exactly twice the
//! input on D, H and W. Fused epilogue `y = act(convT(x, w) + bias + residual)` (the network:
//! `relu(conv5(c4) + redir2(c2))`, `relu(conv6(c5) + redir1(x))`, BN folded into w and bias).
//!
//! Inputs: `x [N,Cin,D,H,W]`, `w [Cin,Cout,3,3,3]` (PyTorch's ConvTranspose layout: Cin
//! first), then `bias [Cout]` if `bias`, then `residual [N,Cout,2D,2H,2W]` if `residual`.
//!
//! Both backends use the gather form of spec §3.1 as 8 parity sub-convolutions (an output
//! voxel 2m + par takes 1, 2, 4 or 8 taps, each reading one input voxel): on the CPU each is
//! the family's band gemm over the input positions followed by a scatter into the parity's
//! voxels; on the GPU the family's kernels with `TRANSPOSED` (one dispatch, z = image * 8 +
//! parity). The tests check the CPU path against the scatter form
//! `y[o, 2z-1+a, 2y-1+b, 2x-1+c] += W[i,o,a,b,c] x[i,z,y,x]` (outputs outside [0, 2n) dropped)
//! and against a naive f64 gather.

use super::{band_gemm, epilogue_builders, ConvOp, Epilogue, Geo, WeightLayout, BAND_VALUES};
use crate::ops::{want_rank, Act};
use crate::tensor::shape_str;
use rayon::prelude::*;

#[derive(Clone, Debug)]
pub struct ConvTranspose3d {
    pub bias: bool,
    pub residual: bool,
    pub act: Act,
}

impl Default for ConvTranspose3d {
    fn default() -> Self {
        Self::new()
    }
}

impl ConvTranspose3d {
    /// k=3, s=2, p=1, output_padding=1; no bias, no residual, no activation.
    pub fn new() -> ConvTranspose3d {
        ConvTranspose3d {
            bias: false,
            residual: false,
            act: Act::None,
        }
    }
}

epilogue_builders!(ConvTranspose3d);

/// The geometry: `i` the input, `o = 2 i` the output, kernel 3, stride 2, padding 1.
fn geo(x: &[usize], w: &[usize]) -> std::result::Result<Geo, String> {
    want_rank("input", x, 5)?;
    want_rank("weight", w, 5)?;
    if w[2..] != [3, 3, 3] {
        return Err(format!(
            "weight must be [Cin,Cout,3,3,3] (only k=3, s=2, p=1, output_padding=1 is supported), got {}",
            shape_str(w)
        ));
    }
    if w[0] != x[1] {
        return Err(format!(
            "weight [Cin,Cout,3,3,3] expects {} input channels, input has {}",
            w[0], x[1]
        ));
    }
    if w[1] == 0 {
        return Err(format!("empty weight {}", shape_str(w)));
    }
    let i = [x[2], x[3], x[4]];
    Ok(Geo {
        n: x[0],
        cin: x[1],
        cout: w[1],
        i,
        k: [3; 3],
        s: [2; 3],
        p: [1; 3],
        o: i.map(|v| 2 * v),
    })
}

impl ConvOp for ConvTranspose3d {
    const KIND: &'static str = "convt3d";
    const RANK: usize = 5;
    const LAYOUT: WeightLayout = WeightLayout::Transposed;
    fn epi(&self) -> Epilogue {
        self.epilogue()
    }
    fn geo(&self, x: &[usize], w: &[usize]) -> std::result::Result<Geo, String> {
        geo(x, w)
    }
}

/// Per axis, the taps of an output parity as (kernel index, input offset): an even output 2m
/// takes tap 1 at input m; an odd output 2m+1 takes tap 0 at m+1 and tap 2 at m.
fn axis_taps(par: usize) -> &'static [(usize, usize)] {
    if par == 0 {
        &[(1, 0)]
    } else {
        &[(0, 1), (2, 0)]
    }
}

/// Gather form as 8 parity sub-convolutions (like the GPU), no epilogue: for output parity
/// (pz, py, px) and input position m, y[o, 2m + par] = sum over the parity's taps and ci of
/// W[ci, o, tap] * x[ci, m + offset(tap)] (inputs past the end are 0). Each sub-convolution is
/// the family's band gemm of the parity's weight matrix [Cout, taps * Cin] over the input
/// rows (mz, my), into a plane of input positions that is then scattered to the parity's
/// output voxels; every output voxel is written by exactly one parity.
pub(super) fn convt3d_cpu(g: &Geo, x: &[f32], w: &[f32], y: &mut [f32]) {
    let [d, h, wd] = g.i;
    let [_, oh, ow] = g.o;
    let (hw, vin, vout) = (h * wd, g.in_vox(), g.out_vox());
    let mut plane = vec![0f32; g.cout * vin];
    for par in 0..8 {
        let (pz, py, px) = (par / 4, (par / 2) % 2, par % 2);
        // (kernel tap index, input offsets) of this parity.
        let mut taps: Vec<(usize, [usize; 3])> = Vec::new();
        for &(a, oz) in axis_taps(pz) {
            for &(b, oy) in axis_taps(py) {
                for &(c, ox) in axis_taps(px) {
                    taps.push(((a * 3 + b) * 3 + c, [oz, oy, ox]));
                }
            }
        }
        let k = g.cin * taps.len();
        // wp[o, (t, ci)] = W[ci, o, tap t].
        let mut wp = vec![0f32; g.cout * k];
        for o in 0..g.cout {
            for (t, &(widx, _)) in taps.iter().enumerate() {
                for ci in 0..g.cin {
                    wp[o * k + t * g.cin + ci] = w[(ci * g.cout + o) * 27 + widx];
                }
            }
        }
        for b in 0..g.n {
            let xb = &x[b * g.cin * vin..(b + 1) * g.cin * vin];
            let fill = |r0: usize, r1: usize, col: &mut [f32]| {
                let cols = (r1 - r0) * wd;
                for (t, &(_, [oz, oy, ox])) in taps.iter().enumerate() {
                    for ci in 0..g.cin {
                        let row = &mut col[(t * g.cin + ci) * cols..][..cols];
                        for r in r0..r1 {
                            let (iz, iy) = (r / h + oz, r % h + oy);
                            let out = &mut row[(r - r0) * wd..][..wd];
                            if iz >= d || iy >= h {
                                out.fill(0.0);
                                continue;
                            }
                            let src = &xb[ci * vin + iz * hw + iy * wd..][..wd];
                            // Input x + ox, zero past the end.
                            out[..wd - ox].copy_from_slice(&src[ox..]);
                            out[wd - ox..].fill(0.0);
                        }
                    }
                }
            };
            band_gemm(
                &mut plane,
                &wp,
                g.cout,
                k,
                d * h,
                wd,
                BAND_VALUES,
                None,
                super::Epi::NONE,
                fill,
            );
            let yb = &mut y[b * g.cout * vout..(b + 1) * g.cout * vout];
            yb.par_chunks_mut(vout).enumerate().for_each(|(o, yo)| {
                let src = &plane[o * vin..(o + 1) * vin];
                for r in 0..d * h {
                    let (mz, my) = (r / h, r % h);
                    let dst = &mut yo[((2 * mz + pz) * oh + 2 * my + py) * ow..][..ow];
                    for (mx, &v) in src[r * wd..(r + 1) * wd].iter().enumerate() {
                        dst[2 * mx + px] = v;
                    }
                }
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::gemm_into;
    use super::*;
    use crate::gpu::KernelPolicy;
    use crate::graph::Op;
    use crate::ops::harness::{assert_near_f64, check_op, check_op_with, run_cpu, Case};
    use crate::Tensor;

    /// The gather form of spec §3.1 in f64, written out per output voxel: tap a of output t
    /// reads input (t + 1 - a)/2 when that is an integer in [0, n).
    fn naive_gather(x: &Tensor, w: &Tensor) -> Vec<f64> {
        let [n, cin, d, h, wd] = x.shape[..] else {
            panic!()
        };
        let cout = w.shape[1];
        let (od, oh, ow) = (2 * d, 2 * h, 2 * wd);
        let src = |t: usize, a: usize, n: usize| -> Option<usize> {
            let v = t as isize + 1 - a as isize;
            (v >= 0 && v % 2 == 0 && ((v / 2) as usize) < n).then_some((v / 2) as usize)
        };
        let mut y = vec![0f64; n * cout * od * oh * ow];
        for b in 0..n {
            for o in 0..cout {
                for tz in 0..od {
                    for ty in 0..oh {
                        for tx in 0..ow {
                            let mut acc = 0f64;
                            for i in 0..cin {
                                for a in 0..3 {
                                    let Some(iz) = src(tz, a, d) else { continue };
                                    for bb in 0..3 {
                                        let Some(iy) = src(ty, bb, h) else { continue };
                                        for c in 0..3 {
                                            let Some(ix) = src(tx, c, wd) else { continue };
                                            acc += x.data
                                                [(((b * cin + i) * d + iz) * h + iy) * wd + ix]
                                                as f64
                                                * w.data[((i * cout + o) * 3 + a) * 9 + bb * 3 + c]
                                                    as f64;
                                        }
                                    }
                                }
                            }
                            y[(((b * cout + o) * od + tz) * oh + ty) * ow + tx] = acc;
                        }
                    }
                }
            }
        }
        y
    }

    /// Most f32 values the per-band contribution matrix may hold (64 MiB).
    const COL_BUDGET: usize = 16 << 20;

    /// The scatter form of spec §3.1 with a gemm and a col2im, no epilogue: an f32 oracle
    /// independent of the parity decomposition.
    fn convt3d_scatter(g: &Geo, x: &[f32], w: &[f32], y: &mut [f32]) {
        let [gd, gh, gw] = g.i;
        let rows = g.cout * 27;
        // A[(o, tap), i] = W[i, o, tap]: the weight transposed to [Cout*27, Cin].
        let mut a = vec![0f32; rows * g.cin];
        for i in 0..g.cin {
            for r in 0..rows {
                a[r * g.cin + i] = w[i * rows + r];
            }
        }
        let (hw, vin, vout) = (gh * gw, g.in_vox(), g.out_vox());
        let slices = (COL_BUDGET / (rows * hw).max(1)).clamp(1, gd.max(1));
        let mut col = vec![0f32; rows * slices * hw];
        let (od, oh, ow) = (2 * gd, 2 * gh, 2 * gw);
        for b in 0..g.n {
            let xb = &x[b * g.cin * vin..(b + 1) * g.cin * vin];
            let yb = &mut y[b * g.cout * vout..(b + 1) * g.cout * vout];
            let mut z0 = 0;
            while z0 < gd {
                let z1 = (z0 + slices).min(gd);
                let cols = (z1 - z0) * hw;
                let col = &mut col[..rows * cols];
                // col[(o, tap), j] = sum_i W[i, o, tap] x[i, z0 * hw + j]
                gemm_into(col, cols, 0, rows, cols, g.cin, &a, &xb[z0 * hw..], vin);
                yb.par_chunks_mut(vout).enumerate().for_each(|(o, yo)| {
                    for tap in 0..27 {
                        let (ka, kb, kc) = (tap / 9, (tap / 3) % 3, tap % 3);
                        let src = &col[(o * 27 + tap) * cols..(o * 27 + tap + 1) * cols];
                        for z in z0..z1 {
                            // Output index 2z - 1 + a must lie in [0, 2n).
                            let Some(tz) = (2 * z + ka).checked_sub(1).filter(|&t| t < od) else {
                                continue;
                            };
                            for yy in 0..gh {
                                let Some(ty) = (2 * yy + kb).checked_sub(1).filter(|&t| t < oh)
                                else {
                                    continue;
                                };
                                let line = &src[((z - z0) * gh + yy) * gw..][..gw];
                                let dst = &mut yo[(tz * oh + ty) * ow..][..ow];
                                for (xx, &v) in line.iter().enumerate() {
                                    if let Some(tx) =
                                        (2 * xx + kc).checked_sub(1).filter(|&t| t < ow)
                                    {
                                        dst[tx] += v;
                                    }
                                }
                            }
                        }
                    }
                });
                z0 = z1;
            }
        }
    }

    /// The parity-gather CPU path against the scatter form (both f32, different sums) on
    /// shapes where bands split rows unevenly.
    #[test]
    fn cpu_gather_matches_scatter() {
        let mut rng = crate::ops::Rng::new(9);
        for &(n, cin, cout, d, h, w) in
            &[(2, 5, 7, 3, 4, 5), (1, 16, 9, 4, 7, 3), (1, 3, 2, 1, 1, 1)]
        {
            let x = rng.tensor(&[n, cin, d, h, w], 1.0);
            let wt = rng.tensor(&[cin, cout, 3, 3, 3], 1.0);
            let g = geo(&x.shape, &wt.shape).unwrap();
            let mut a = vec![0f32; n * g.cout * g.out_vox()];
            let mut b = a.clone();
            convt3d_cpu(&g, &x.data, &wt.data, &mut a);
            convt3d_scatter(&g, &x.data, &wt.data, &mut b);
            let d = crate::tensor::diff(&a, &b);
            assert!(
                d.max_abs <= 1e-5 * d.max_abs_ref.max(1.0),
                "{:?}: {d}",
                x.shape
            );
        }
    }

    #[test]
    fn cpu_scatter_matches_naive_gather_f64() {
        let mut rng = crate::ops::Rng::new(5);
        for &(n, cin, cout, d, h, w) in &[
            (1, 3, 5, 2, 3, 4),
            (2, 4, 3, 3, 2, 5),
            (1, 6, 7, 1, 1, 1),
            (1, 2, 9, 4, 5, 3),
        ] {
            let x = rng.tensor(&[n, cin, d, h, w], 1.0);
            let wt = rng.tensor(&[cin, cout, 3, 3, 3], 1.0);
            let op = ConvTranspose3d::new();
            let shape = op.infer(&[&x.shape, &wt.shape]).unwrap().remove(0);
            assert_eq!(shape, vec![n, cout, 2 * d, 2 * h, 2 * w]);
            let got = run_cpu(&op, &[&x, &wt]);
            let what = format_args!("{:?}", x.shape);
            assert_near_f64(&got.data, &naive_gather(&x, &wt), 1e-5, what);
        }
    }

    fn case(x: &[usize], cout: usize, op: ConvTranspose3d) -> Case {
        let mut c = Case::new(op.clone())
            .input(x, 1.0)
            .constant(&[x[1], cout, 3, 3, 3], 0.2);
        if op.bias {
            c = c.input(&[cout], 0.5);
        }
        if op.residual {
            c = c.input(&[x[0], cout, 2 * x[2], 2 * x[3], 2 * x[4]], 1.0);
        }
        c
    }

    // Bound: f32 sums over <= 27 * Cin (<= 1080) terms in different orders (gather per parity
    // on the GPU, scatter-add on the CPU) land near 1e-6 of max|ref|.
    const TOL: f64 = 1e-5;

    #[test]
    fn gpu_matches_cpu_shapes_and_tiles() {
        for (x, cout, op) in [
            (vec![1, 3, 3, 4, 5], 1, ConvTranspose3d::new()),
            (vec![1, 5, 2, 3, 7], 7, ConvTranspose3d::new()),
            (vec![2, 9, 3, 5, 4], 13, ConvTranspose3d::new().with_bias()),
            (vec![1, 17, 4, 3, 5], 32, ConvTranspose3d::new()),
            (vec![1, 40, 2, 5, 9], 33, ConvTranspose3d::new()),
            (vec![2, 12, 3, 3, 3], 70, ConvTranspose3d::new().with_bias()),
            (vec![1, 7, 1, 1, 1], 5, ConvTranspose3d::new()),
        ] {
            check_op(case(&x, cout, op), TOL);
        }
    }

    /// The portable kernel (conv.wgsl) where the adapter would pick the subgroup kernel.
    #[test]
    fn gpu_portable_kernel_matches_cpu() {
        for (x, cout, op) in [
            (vec![1, 5, 2, 3, 7], 7, ConvTranspose3d::new()),
            (vec![2, 9, 3, 5, 4], 13, ConvTranspose3d::new().with_bias()),
            (
                vec![1, 17, 4, 3, 5],
                32,
                ConvTranspose3d::new().with_residual().act(Act::Relu),
            ),
            (vec![2, 12, 3, 3, 3], 70, ConvTranspose3d::new().with_bias()),
        ] {
            check_op_with(case(&x, cout, op), TOL, KernelPolicy::portable());
        }
    }

    #[test]
    fn gpu_matches_cpu_fused_epilogues() {
        // The hourglass: relu(convT(c) + redir(skip)), bias folded from BN.
        for act in [Act::None, Act::Relu] {
            let op = ConvTranspose3d::new().with_residual().act(act);
            check_op(case(&[1, 16, 2, 3, 5], 8, op.clone()), TOL);
            check_op(case(&[2, 24, 3, 5, 9], 20, op.with_bias()), TOL);
        }
    }

    #[test]
    fn shape_errors_name_the_problem() {
        let op = ConvTranspose3d::new();
        assert!(op
            .infer(&[&[1, 4, 2, 3, 4], &[5, 4, 3, 3, 3]])
            .unwrap_err()
            .contains("expects 5 input channels"));
        assert!(op
            .infer(&[&[1, 4, 2, 3, 4], &[4, 4, 2, 2, 2]])
            .unwrap_err()
            .contains("only k=3"));
        assert!(op
            .clone()
            .with_residual()
            .infer(&[&[1, 4, 2, 3, 4], &[4, 6, 3, 3, 3], &[1, 6, 4, 6, 7]])
            .unwrap_err()
            .contains("residual must be [1,6,4,6,8]"));
    }
}
