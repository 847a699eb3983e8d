//! 2-D convolution (cross-correlation, zero padding, groups 1, dilation 1) with a fused
//! epilogue: `y = act(conv(x, w) + bias + residual)`.
//!
//! Inputs: `x [N,Cin,H,W]`, `w [Cout,Cin,kh,kw]`, then `bias [Cout]` if `bias`, then
//! `residual [N,Cout,Ho,Wo]` if `residual`. Output `[N,Cout,Ho,Wo]` with
//! `Ho = (H + 2ph - kh)/sh + 1`.
//!
//! CPU: im2col over bands of output rows + `gemm` (the 1x1 stride-1 case reads x directly).
//! GPU: `shaders/conv2d.wgsl`, an implicit GEMM with register blocking; the tile shape is
//! chosen from Cout so that narrow layers don't waste most of a 128-row tile.

use super::{want_rank, Act};
use crate::error::Result;
use crate::gpu::{grid, Kernel, Params};
use crate::graph::{gpu::Encoder, GpuIo, Op};
use crate::Tensor;
use rayon::prelude::*;

#[derive(Clone, Debug)]
pub struct Conv2d {
    pub stride: (usize, usize),
    pub pad: (usize, usize),
    pub bias: bool,
    pub residual: bool,
    pub act: Act,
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
        }
    }
    pub fn pad2(mut self, ph: usize, pw: usize) -> Conv2d {
        self.pad = (ph, pw);
        self
    }
    pub fn with_bias(mut self) -> Conv2d {
        self.bias = true;
        self
    }
    pub fn with_residual(mut self) -> Conv2d {
        self.residual = true;
        self
    }
    pub fn act(mut self, a: Act) -> Conv2d {
        self.act = a;
        self
    }
}

/// Geometry of one convolution, shared by the CPU and GPU paths.
#[derive(Clone, Copy, Debug)]
struct Geo {
    n: usize,
    cin: usize,
    h: usize,
    w: usize,
    cout: usize,
    kh: usize,
    kw: usize,
    ho: usize,
    wo: usize,
}

impl Conv2d {
    fn geo(&self, x: &[usize], w: &[usize]) -> std::result::Result<Geo, String> {
        want_rank("input", x, 4)?;
        want_rank("weight", w, 4)?;
        let (n, cin, h, wd) = (x[0], x[1], x[2], x[3]);
        let (cout, wcin, kh, kw) = (w[0], w[1], w[2], w[3]);
        if wcin != cin {
            return Err(format!(
                "weight expects {wcin} input channels, input has {cin}"
            ));
        }
        if self.stride.0 == 0 || self.stride.1 == 0 {
            return Err("stride must be at least 1".into());
        }
        if h + 2 * self.pad.0 < kh || wd + 2 * self.pad.1 < kw {
            return Err(format!(
                "a {kh}x{kw} kernel does not fit a {h}x{wd} input with padding {:?}",
                self.pad
            ));
        }
        let ho = (h + 2 * self.pad.0 - kh) / self.stride.0 + 1;
        let wo = (wd + 2 * self.pad.1 - kw) / self.stride.1 + 1;
        Ok(Geo {
            n,
            cin,
            h,
            w: wd,
            cout,
            kh,
            kw,
            ho,
            wo,
        })
    }
}

impl Op for Conv2d {
    fn kind(&self) -> &'static str {
        "conv2d"
    }

    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        let want = 2 + self.bias as usize + self.residual as usize;
        if inputs.len() != want {
            return Err(format!(
                "expected {want} inputs (x, weight{}{}), got {}",
                if self.bias { ", bias" } else { "" },
                if self.residual { ", residual" } else { "" },
                inputs.len()
            ));
        }
        let g = self.geo(inputs[0], inputs[1])?;
        let out = vec![g.n, g.cout, g.ho, g.wo];
        let mut k = 2;
        if self.bias {
            if inputs[k] != [g.cout] {
                return Err(format!(
                    "bias must be [{}], got {}",
                    g.cout,
                    crate::tensor::shape_str(inputs[k])
                ));
            }
            k += 1;
        }
        if self.residual && inputs[k] != out.as_slice() {
            return Err(format!(
                "residual must be {}, got {}",
                crate::tensor::shape_str(&out),
                crate::tensor::shape_str(inputs[k])
            ));
        }
        Ok(vec![out])
    }

    fn macs(&self, inputs: &[&[usize]], outputs: &[&[usize]]) -> u64 {
        let w = inputs[1];
        let o = outputs[0];
        (o.iter().product::<usize>() * w[1] * w[2] * w[3]) as u64
    }

    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let g = self
            .geo(&inputs[0].shape, &inputs[1].shape)
            .expect("shapes checked at graph build");
        let bias = if self.bias {
            Some(inputs[2].data.as_slice())
        } else {
            None
        };
        let res = if self.residual {
            Some(inputs[2 + self.bias as usize].data.as_slice())
        } else {
            None
        };
        conv2d_cpu(
            self,
            &g,
            &inputs[0].data,
            &inputs[1].data,
            &mut outputs[0].data,
        );
        epilogue(
            &mut outputs[0].data,
            g.n,
            g.cout,
            g.ho * g.wo,
            bias,
            res,
            self.act,
        );
    }

    /// With subgroup kernels, constant weights are packed for conv2d_sg.wgsl:
    /// `Wp[(tap * Cin + ci) * Coutp + co]`, Cout padded with zeros to a multiple of its tile.
    fn gpu_constant_layout(
        &self,
        input: usize,
        t: &Tensor,
        gpu: &crate::gpu::Gpu,
    ) -> Option<(String, Vec<f32>)> {
        if input != 1 || t.shape.len() != 4 || !gpu.subgroup_kernels() {
            return None;
        }
        let (cout, cin, kh, kw) = (t.shape[0], t.shape[1], t.shape[2], t.shape[3]);
        let bm = sg_tile(cout).0;
        let coutp = cout.div_ceil(bm) * bm;
        let taps = kh * kw;
        let mut p = vec![0f32; taps * cin * coutp];
        for co in 0..cout {
            for ci in 0..cin {
                for tap in 0..taps {
                    p[(tap * cin + ci) * coutp + co] = t.data[(co * cin + ci) * taps + tap];
                }
            }
        }
        Some((format!("conv2d_sg/{bm}"), p))
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let g = self
            .geo(&io.inputs[0].shape, &io.inputs[1].shape)
            .map_err(crate::Error)?;
        // The geometry defines both kernel families share.
        let base = |shader| {
            Kernel::new(shader, "main")
                .define("KH", g.kh as i64)
                .define("KW", g.kw as i64)
                .define("SH", self.stride.0 as i64)
                .define("SW", self.stride.1 as i64)
        };
        let n_pix = g.ho * g.wo;
        if io.inputs[1].relaid {
            // conv2d_sg.wgsl on the weights packed by gpu_constant_layout.
            let (bm, rn) = sg_tile(g.cout);
            let coutp = g.cout.div_ceil(bm) * bm;
            let tiles_n = n_pix.div_ceil(SG_NT * rn);
            let k = base("conv2d_sg.wgsl")
                .define("BQ", (bm / 4) as i64)
                .define("RN", rn as i64);
            return self.dispatch(enc, io, &g, &k, coutp, tiles_n, (coutp / bm) * tiles_n);
        }
        let (tm, tn, rm, rn, bk) = tile_config(g.cout);
        let (bm, bn) = (tm * rm, tn * rn);
        let tiles_n = n_pix.div_ceil(bn);
        let k = base("conv2d.wgsl")
            .define("TM", tm as i64)
            .define("TN", tn as i64)
            .define("RM", rm as i64)
            .define("RN", rn as i64)
            .define("BK", bk as i64);
        let k_total = g.cin * g.kh * g.kw;
        let tiles = g.cout.div_ceil(bm) * tiles_n;
        self.dispatch(enc, io, &g, &k, k_total, tiles_n, tiles)
    }
}

/// (output channels, output pixels) per invocation of conv2d_sg.wgsl: 32 accumulators.
fn sg_tile(cout: usize) -> (usize, usize) {
    match cout {
        0..=8 => (8, 4),
        9..=16 => (16, 2),
        _ => (32, 1),
    }
}

/// Invocations per workgroup of conv2d_sg.wgsl.
const SG_NT: usize = 64;

impl Conv2d {
    /// One dispatch of either kernel family: both take the same Params (`extra` is K for the
    /// tiled kernel, the padded Cout of the packed weights for the subgroup kernel) and the
    /// same bindings (x, weights, bias, residual, y).
    #[allow(clippy::too_many_arguments)]
    fn dispatch(
        &self,
        enc: &mut Encoder<'_>,
        io: &GpuIo,
        g: &Geo,
        k: &Kernel,
        extra: usize,
        tiles_n: usize,
        tiles: usize,
    ) -> Result<()> {
        let p = Params::new()
            .u(g.cin)
            .u(g.h)
            .u(g.w)
            .u(g.cout)
            .u(g.ho)
            .u(g.wo)
            .u(self.pad.0)
            .u(self.pad.1)
            .u(g.ho * g.wo)
            .u(extra)
            .u(tiles_n)
            .u(tiles)
            .u(self.act.code() as usize)
            .f(self.act.alpha())
            .u(self.bias as usize)
            .u(self.residual as usize);
        let bias = if self.bias {
            io.inputs[2].buf
        } else {
            enc.dummy()
        };
        let res = if self.residual {
            io.inputs[2 + self.bias as usize].buf
        } else {
            enc.dummy()
        };
        let mut wg = grid(tiles as u64)?;
        wg[2] = g.n as u32;
        let bindings = [
            io.inputs[0].buf,
            io.inputs[1].buf,
            bias,
            res,
            io.outputs[0].buf,
        ];
        enc.dispatch(k, p.words(), &bindings, wg)
    }
}

/// (threads along Cout, threads along pixels, rows per thread, columns per thread, K step).
/// `BICMP_CONV_TILE=tm,tn,rm,rn,bk` overrides it (for tuning experiments).
fn tile_config(cout: usize) -> (usize, usize, usize, usize, usize) {
    if let Ok(s) = std::env::var("BICMP_CONV_TILE") {
        let v: Vec<usize> = s.split(',').filter_map(|x| x.trim().parse().ok()).collect();
        if v.len() == 5 {
            return (v[0], v[1], v[2], v[3], v[4]);
        }
    }
    if cout <= 32 {
        (4, 64, 8, 4, 8)
    } else if cout <= 64 {
        (8, 32, 8, 4, 8)
    } else {
        (16, 16, 8, 8, 8)
    }
}

/// Floats of an im2col band (1 MiB: stays in a core's cache while gemm consumes it).
const BAND_FLOATS: usize = 256 << 10;

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

fn conv2d_cpu(c: &Conv2d, g: &Geo, x: &[f32], w: &[f32], y: &mut [f32]) {
    let k = g.cin * g.kh * g.kw;
    let p = g.ho * g.wo;
    let direct = g.kh == 1 && g.kw == 1 && c.stride == (1, 1) && c.pad == (0, 0);
    for b in 0..g.n {
        let xb = &x[b * g.cin * g.h * g.w..(b + 1) * g.cin * g.h * g.w];
        let yb = &mut y[b * g.cout * p..(b + 1) * g.cout * p];
        if direct {
            gemm_into(yb, p, 0, g.cout, p, k, w, xb, p);
            continue;
        }
        // Bands of output rows, in parallel: each thread builds a cache-sized column matrix
        // and multiplies it with a single-threaded gemm into its own output columns.
        let band_rows = (BAND_FLOATS / (k * g.wo).max(1)).clamp(1, g.ho);
        let n_bands = g.ho.div_ceil(band_rows);
        let yp = SendPtr(yb.as_mut_ptr());
        let ylen = yb.len();
        (0..n_bands).into_par_iter().for_each_init(
            || vec![0f32; k * band_rows * g.wo],
            |col, bi| {
                let r0 = bi * band_rows;
                let r1 = (r0 + band_rows).min(g.ho);
                let cols = (r1 - r0) * g.wo;
                im2col(c, g, xb, r0, r1, &mut col[..k * cols]);
                assert!(g.cout == 0 || (g.cout - 1) * p + r0 * g.wo + cols <= ylen);
                // SAFETY: bands write disjoint column ranges [r0*wo, r1*wo) of every output
                // row; the assert above bounds the last element written.
                unsafe {
                    let yp = yp;
                    gemm::gemm(
                        g.cout,
                        cols,
                        k,
                        yp.0.add(r0 * g.wo),
                        1,
                        p as isize,
                        false,
                        w.as_ptr(),
                        1,
                        k as isize,
                        col.as_ptr(),
                        1,
                        cols as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
            },
        );
    }
}

/// Column matrix [k, (r1-r0)*wo] for output rows r0..r1.
fn im2col(c: &Conv2d, g: &Geo, xb: &[f32], r0: usize, r1: usize, col: &mut [f32]) {
    let cols = (r1 - r0) * g.wo;
    let (sh, sw) = c.stride;
    let (ph, pw) = (c.pad.0 as isize, c.pad.1 as isize);
    for (kk, row) in col.chunks_mut(cols).enumerate() {
        let ci = kk / (g.kh * g.kw);
        let u = (kk / g.kw) % g.kh;
        let v = kk % g.kw;
        let plane = &xb[ci * g.h * g.w..(ci + 1) * g.h * g.w];
        for oy in r0..r1 {
            let iy = (oy * sh) as isize + u as isize - ph;
            let out = &mut row[(oy - r0) * g.wo..(oy - r0 + 1) * g.wo];
            if iy < 0 || iy >= g.h as isize {
                out.fill(0.0);
                continue;
            }
            let src = &plane[iy as usize * g.w..(iy as usize + 1) * g.w];
            if sw == 1 {
                // Contiguous run of valid columns, zeros at the padded ends.
                let lo = (pw - v as isize).clamp(0, g.wo as isize) as usize;
                let hi = ((g.w as isize + pw - v as isize).clamp(0, g.wo as isize)) as usize;
                out[..lo].fill(0.0);
                if hi > lo {
                    let s0 = (lo as isize + v as isize - pw) as usize;
                    out[lo..hi].copy_from_slice(&src[s0..s0 + (hi - lo)]);
                }
                out[hi.max(lo)..].fill(0.0);
            } else {
                for (ox, o) in out.iter_mut().enumerate() {
                    let ix = (ox * sw) as isize + v as isize - pw;
                    *o = if ix >= 0 && ix < g.w as isize {
                        src[ix as usize]
                    } else {
                        0.0
                    };
                }
            }
        }
    }
}

/// dst[m, col0 + j] = sum_k a[m, k] * b[k, j] for j < n; `dst` has row stride `dst_rs`,
/// `b` has row stride `b_rs`; `a` is [m, k] row-major.
#[allow(clippy::too_many_arguments)]
pub fn gemm_into(
    dst: &mut [f32],
    dst_rs: usize,
    col0: usize,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    b_rs: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        a.len() >= m * k
            && b.len() >= (k.max(1) - 1) * b_rs + n
            && dst.len() >= (m - 1) * dst_rs + col0 + n
    );
    if k == 0 {
        for r in 0..m {
            dst[r * dst_rs + col0..r * dst_rs + col0 + n].fill(0.0);
        }
        return;
    }
    // SAFETY: the bounds above cover every element gemm touches with these strides.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr().add(col0),
            1,
            dst_rs as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            b_rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::Rayon(0),
        );
    }
}

/// y = act(y + bias[c] + res) over [n, c, p].
pub fn epilogue(
    y: &mut [f32],
    n: usize,
    c: usize,
    p: usize,
    bias: Option<&[f32]>,
    res: Option<&[f32]>,
    act: Act,
) {
    if bias.is_none() && res.is_none() && act == Act::None {
        return;
    }
    y.par_chunks_mut(p).enumerate().for_each(|(nc, row)| {
        let ch = nc % c;
        let b = bias.map(|b| b[ch]).unwrap_or(0.0);
        let r = res.map(|r| &r[nc * p..(nc + 1) * p]);
        for (j, v) in row.iter_mut().enumerate() {
            let mut t = *v + b;
            if let Some(r) = r {
                t += r[j];
            }
            *v = act.apply(t);
        }
    });
    let _ = n;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::harness::{check_op, Case};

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
            let shape = op.infer(&[&x.shape, &wt.shape]).unwrap().remove(0);
            let mut out = vec![Tensor::zeros(&shape)];
            op.cpu(&[&x, &wt], &mut out);
            let want = naive(&x, &wt, (s, s), (ph, pw));
            let max_ref = want.iter().fold(0f64, |m, v| m.max(v.abs()));
            let err = out[0]
                .data
                .iter()
                .zip(&want)
                .fold(0f64, |m, (a, b)| m.max((*a as f64 - b).abs()));
            assert!(
                err <= 1e-5 * max_ref.max(1.0),
                "k{kh}x{kw} s{s}: err {err:e} vs max {max_ref}"
            );
        }
    }

    /// The weights are a graph constant, as in the model: with subgroups the GPU runs
    /// conv2d_sg.wgsl on weights packed at compile time, else (or forced) conv2d.wgsl.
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
        kernels_and_strides();
    }

    #[test]
    fn portable_kernel_matches_cpu_kernels_and_strides() {
        crate::gpu::with_portable_kernels(kernels_and_strides);
    }

    #[test]
    fn portable_kernel_matches_cpu_fused_epilogues() {
        crate::gpu::with_portable_kernels(fused_epilogues);
    }

    fn kernels_and_strides() {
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
            check_op(case(&x, &w, op), TOL);
        }
    }

    #[test]
    fn gpu_matches_cpu_fused_epilogues() {
        fused_epilogues();
    }

    fn fused_epilogues() {
        for act in [
            Act::Relu,
            Act::LeakyRelu(0.1),
            Act::Mish,
            Act::Tanh,
            Act::Sigmoid,
        ] {
            let op = Conv2d::new(1, 1).with_bias().with_residual().act(act);
            check_op(case(&[1, 9, 10, 15], &[17, 9, 3, 3], op), TOL);
        }
        let op = Conv2d::new(2, 1).with_residual().act(Act::Relu);
        check_op(case(&[1, 16, 17, 19], &[70, 16, 3, 3], op), TOL);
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
