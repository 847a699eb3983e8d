//! 3-D transposed convolution as used by the hourglass upsamplers `conv5` / `conv6` (spec §3.1,
//! T7): kernel 3x3x3, stride 2, padding 1, output_padding 1, so the output is exactly twice the
//! input on D, H and W. Fused epilogue `y = act(convT(x, w) + bias + residual)` (the network:
//! `relu(conv5(c4) + redir2(c2))`, `relu(conv6(c5) + redir1(x))`, BN folded into w and bias).
//!
//! Inputs: `x [N,Cin,D,H,W]`, `w [Cin,Cout,3,3,3]` (PyTorch's ConvTranspose layout: Cin
//! first), then `bias [Cout]` if `bias`, then `residual [N,Cout,2D,2H,2W]` if `residual`.
//!
//! Both backends use the gather form of spec §3.1 as 8 parity sub-convolutions (an output
//! voxel 2m + par takes 1, 2, 4 or 8 taps, each reading one input voxel): CPU as im2col bands
//! and a gemm per parity; GPU `shaders/convt3d_sg.wgsl` (subgroups) or `shaders/convt3d.wgsl`.
//! The tests check the CPU path against the scatter form
//! `y[o, 2z-1+a, 2y-1+b, 2x-1+c] += W[i,o,a,b,c] x[i,z,y,x]` (outputs outside [0, 2n) dropped)
//! and against a naive f64 gather.

use super::conv2d::epilogue;
use super::conv3d::{
    check_bias_res, gemm_serial, input_count_msg, one_node_case, packed_cout, sg_rows, tile_config,
    use_subgroups, BANDS_PER_WAVE, BAND_VALUES, SG_NT,
};
use super::{want_rank, Act};
use crate::error::Result;
use crate::gpu::{grid, Kernel, Params};
use crate::graph::{gpu::Encoder, GpuIo, Op};
use crate::tensor::shape_str;
use crate::Tensor;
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
    pub fn with_bias(mut self) -> ConvTranspose3d {
        self.bias = true;
        self
    }
    pub fn with_residual(mut self) -> ConvTranspose3d {
        self.residual = true;
        self
    }
    pub fn act(mut self, a: Act) -> ConvTranspose3d {
        self.act = a;
        self
    }
}

#[derive(Clone, Copy, Debug)]
struct GeoT {
    n: usize,
    cin: usize,
    d: usize,
    h: usize,
    w: usize,
    cout: usize,
}

impl GeoT {
    fn new(x: &[usize], w: &[usize]) -> std::result::Result<GeoT, String> {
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
        Ok(GeoT {
            n: x[0],
            cin: x[1],
            d: x[2],
            h: x[3],
            w: x[4],
            cout: w[1],
        })
    }
    fn in_vox(&self) -> usize {
        self.d * self.h * self.w
    }
    fn out_vox(&self) -> usize {
        8 * self.in_vox()
    }
    fn out_shape(&self) -> Vec<usize> {
        vec![self.n, self.cout, 2 * self.d, 2 * self.h, 2 * self.w]
    }
}

impl Op for ConvTranspose3d {
    fn kind(&self) -> &'static str {
        "convt3d"
    }

    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        let want = 2 + self.bias as usize + self.residual as usize;
        if inputs.len() != want {
            return Err(input_count_msg(
                want,
                self.bias,
                self.residual,
                inputs.len(),
            ));
        }
        let g = GeoT::new(inputs[0], inputs[1])?;
        let out = g.out_shape();
        check_bias_res(inputs, 2, self.bias, self.residual, g.cout, &out)?;
        Ok(vec![out])
    }

    /// Counted like PyTorch's hooks (spec §6): every input voxel times every tap.
    fn macs(&self, inputs: &[&[usize]], _outputs: &[&[usize]]) -> u64 {
        let (x, w) = (inputs[0], inputs[1]);
        (x.iter().product::<usize>() * w[1] * 27) as u64
    }

    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let g = GeoT::new(&inputs[0].shape, &inputs[1].shape).expect("shapes checked at build");
        let bias = self.bias.then(|| inputs[2].data.as_slice());
        let res = self
            .residual
            .then(|| inputs[2 + self.bias as usize].data.as_slice());
        convt3d_cpu(&g, &inputs[0].data, &inputs[1].data, &mut outputs[0].data);
        epilogue(
            &mut outputs[0].data,
            g.n,
            g.cout,
            g.out_vox(),
            bias,
            res,
            self.act,
        );
    }

    /// The weights packed for the subgroup kernel.
    fn scratch(&self, inputs: &[&[usize]]) -> Vec<usize> {
        match GeoT::new(inputs[0], inputs[1]) {
            Ok(g) => vec![27 * g.cin * packed_cout(g.cout)],
            Err(_) => Vec::new(),
        }
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let g = GeoT::new(&io.inputs[0].shape, &io.inputs[1].shape).map_err(crate::Error)?;
        let n_pix = g.in_vox();
        let sg = use_subgroups(enc);
        let coutp = packed_cout(g.cout);
        let (kernel, tiles_n, tiles) = if sg {
            let bm = sg_rows(g.cout);
            let tiles_n = n_pix.div_ceil(SG_NT);
            let k = Kernel::new("convt3d_sg.wgsl", "main")
                .define("BQ", bm as i64 / 4)
                .define("NT", SG_NT as i64);
            (k, tiles_n, g.cout.div_ceil(bm) * tiles_n)
        } else {
            let (tm, tn, rm, rn, cpt) = tile_config(g.cout);
            let (bm, bn) = (tm * rm, tn * rn);
            let tiles_n = n_pix.div_ceil(bn);
            let k = Kernel::new("convt3d.wgsl", "main")
                .define("TM", tm as i64)
                .define("TN", tn as i64)
                .define("RQ", rm as i64 / 4)
                .define("CQ", rn as i64 / 4)
                .define("CPT", cpt as i64);
            (k, tiles_n, g.cout.div_ceil(bm) * tiles_n)
        };
        let p = Params::new()
            .u(g.cin)
            .u(g.d)
            .u(g.h)
            .u(g.w)
            .u(g.cout)
            .u(n_pix)
            .u(tiles_n)
            .u(tiles)
            .u(self.act.code() as usize)
            .f(self.act.alpha())
            .u(self.bias as usize)
            .u(self.residual as usize)
            .u(coutp);
        let dummy = enc.dummy();
        let bias = if self.bias { io.inputs[2].buf } else { dummy };
        let res = if self.residual {
            io.inputs[2 + self.bias as usize].buf
        } else {
            dummy
        };
        let mut w = io.inputs[1].buf;
        if sg {
            let n = 27 * g.cin * coutp;
            let pp = Params::new().u(g.cin).u(g.cout).u(27).u(coutp).u(n);
            enc.dispatch(
                &Kernel::new("conv3d_pack.wgsl", "pack_convt"),
                pp.words(),
                &[w, io.scratch[0]],
                grid(n.div_ceil(256) as u64)?,
            )?;
            w = io.scratch[0];
        }
        let mut wg = grid(tiles as u64)?;
        wg[2] = (g.n * 8) as u32;
        enc.dispatch(
            &kernel,
            p.words(),
            &[io.inputs[0].buf, w, bias, res, io.outputs[0].buf],
            wg,
        )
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
/// an im2col over bands of input rows (mz, my) times the parity's weight matrix
/// [Cout, taps * Cin] (bands in parallel, serial gemm each), and every output voxel is written
/// by exactly one parity.
fn convt3d_cpu(g: &GeoT, x: &[f32], w: &[f32], y: &mut [f32]) {
    let (hw, vin, vout) = (g.h * g.w, g.in_vox(), g.out_vox());
    let (oh, ow) = (2 * g.h, 2 * g.w);
    let rows_total = g.d * g.h;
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
        let rows = (BAND_VALUES / (k * g.w).max(1)).clamp(1, rows_total.max(1));
        let bands: Vec<(usize, usize)> = (0..rows_total)
            .step_by(rows)
            .map(|r0| (r0, (r0 + rows).min(rows_total)))
            .collect();
        for b in 0..g.n {
            let xb = &x[b * g.cin * vin..(b + 1) * g.cin * vin];
            let yb = &mut y[b * g.cout * vout..(b + 1) * g.cout * vout];
            for wave in bands.chunks(BANDS_PER_WAVE) {
                let outs: Vec<Vec<f32>> = wave
                    .par_iter()
                    .map_init(Vec::new, |col: &mut Vec<f32>, &(r0, r1)| {
                        let cols = (r1 - r0) * g.w;
                        col.resize(k * cols, 0.0);
                        for (t, &(_, [oz, oy, ox])) in taps.iter().enumerate() {
                            for ci in 0..g.cin {
                                let row = &mut col[(t * g.cin + ci) * cols..][..cols];
                                for r in r0..r1 {
                                    let (iz, iy) = (r / g.h + oz, r % g.h + oy);
                                    let out = &mut row[(r - r0) * g.w..][..g.w];
                                    if iz >= g.d || iy >= g.h {
                                        out.fill(0.0);
                                        continue;
                                    }
                                    let src = &xb[ci * vin + iz * hw + iy * g.w..][..g.w];
                                    // Input x + ox, zero past the end.
                                    out[..g.w - ox].copy_from_slice(&src[ox..]);
                                    out[g.w - ox..].fill(0.0);
                                }
                            }
                        }
                        let mut out = vec![0f32; g.cout * cols];
                        gemm_serial(&mut out, g.cout, cols, k, &wp, col, cols);
                        out
                    })
                    .collect();
                yb.par_chunks_mut(vout).enumerate().for_each(|(o, yo)| {
                    for (&(r0, r1), out) in wave.iter().zip(&outs) {
                        let cols = (r1 - r0) * g.w;
                        let src = &out[o * cols..(o + 1) * cols];
                        for r in r0..r1 {
                            let (mz, my) = (r / g.h, r % g.h);
                            let dst = &mut yo[((2 * mz + pz) * oh + 2 * my + py) * ow..][..ow];
                            let line = &src[(r - r0) * g.w..][..g.w];
                            for (mx, &v) in line.iter().enumerate() {
                                dst[2 * mx + px] = v;
                            }
                        }
                    }
                });
            }
        }
    }
}

/// Benchmark cases: the hourglass upsamplers at 480x640 (with their residual + relu).
pub fn bench_cases() -> Vec<crate::bench::BenchCase> {
    let op = ConvTranspose3d::new().with_residual().act(Act::Relu);
    vec![
        one_node_case(
            "convt3d 128->64 @8x30x40 (hg conv5)",
            op.clone(),
            vec![
                vec![1, 128, 8, 30, 40],
                vec![128, 64, 3, 3, 3],
                vec![1, 64, 16, 60, 80],
            ],
            vec![1.0, 0.1, 1.0],
        ),
        one_node_case(
            "convt3d 64->32 @16x60x80 (hg conv6)",
            op,
            vec![
                vec![1, 64, 16, 60, 80],
                vec![64, 32, 3, 3, 3],
                vec![1, 32, 32, 120, 160],
            ],
            vec![1.0, 0.1, 1.0],
        ),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::conv2d::gemm_into;
    use crate::ops::conv3d::tests::max_err;
    use crate::ops::harness::{check_op, Case};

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
    fn convt3d_scatter(g: &GeoT, x: &[f32], w: &[f32], y: &mut [f32]) {
        let rows = g.cout * 27;
        // A[(o, tap), i] = W[i, o, tap]: the weight transposed to [Cout*27, Cin].
        let mut a = vec![0f32; rows * g.cin];
        for i in 0..g.cin {
            for r in 0..rows {
                a[r * g.cin + i] = w[i * rows + r];
            }
        }
        let (hw, vin, vout) = (g.h * g.w, g.in_vox(), g.out_vox());
        let slices = (COL_BUDGET / (rows * hw).max(1)).clamp(1, g.d.max(1));
        let mut col = vec![0f32; rows * slices * hw];
        let (od, oh, ow) = (2 * g.d, 2 * g.h, 2 * g.w);
        for b in 0..g.n {
            let xb = &x[b * g.cin * vin..(b + 1) * g.cin * vin];
            let yb = &mut y[b * g.cout * vout..(b + 1) * g.cout * vout];
            let mut z0 = 0;
            while z0 < g.d {
                let z1 = (z0 + slices).min(g.d);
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
                            for yy in 0..g.h {
                                let Some(ty) = (2 * yy + kb).checked_sub(1).filter(|&t| t < oh)
                                else {
                                    continue;
                                };
                                let line = &src[((z - z0) * g.h + yy) * g.w..][..g.w];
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
            let g = GeoT::new(&x.shape, &wt.shape).unwrap();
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
            let mut out = vec![Tensor::zeros(&shape)];
            op.cpu(&[&x, &wt], &mut out);
            let (err, max_ref) = max_err(&out[0].data, &naive_gather(&x, &wt));
            assert!(
                err <= 1e-5 * max_ref.max(1.0),
                "{:?}: err {err:e} vs max {max_ref}",
                x.shape
            );
        }
    }

    fn case(x: &[usize], cout: usize, op: ConvTranspose3d) -> Case {
        let mut c = Case::new(op.clone())
            .input(x, 1.0)
            .input(&[x[1], cout, 3, 3, 3], 0.2);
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

    /// The portable kernel (convt3d.wgsl) where the adapter would pick the subgroup kernel.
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
            crate::gpu::with_portable_kernels(|| check_op(case(&x, cout, op), TOL));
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
