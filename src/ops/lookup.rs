//! The disparity pyramid and the correlation lookup of the update stages (spec §3.6,
//! official `geometry.Encoding_Volume` / `bigeometry.Encoding_Volume`).
//!
//! **Layout of the pyramid levels: pixel-major `[N·H·W, G, 1, D_l]`**, exactly the official
//! `(b*h*w, c, 1, D)` tensors (so the golden `geo8.pyr0.l1` compares as stored). Each pixel's
//! lookup then reads `G` short contiguous runs; the levels are built once per stage and read by
//! every one of its 6 iterations.
//!
//! [`DispPyramid`] `{ levels }`: volume `[N,G,D,H,W]` (PyTorch layout: a gwc volume or the
//! `classif` output) → `levels` outputs, level 0 the permuted volume and
//! `L_{l+1}[.., j] = (L_l[.., 2j] + L_l[.., 2j+1]) / 2` (avg_pool2d [1,2]); D must be divisible
//! by `2^(levels-1)`.
//!
//! [`Lookup`] `{ radius, level_scales }`: inputs `[disp [N,1,H,W], vol_0, vol_1, ...]` with
//! `vol_i [N·H·W, G_i, 1, D_i]`, one scale per volume. For every pixel and volume, the taps
//! `x_k = disp·scale_i + k`, `k = −r..r`, are sampled by 1-D linear interpolation with zero
//! outside `[0, D_i−1]`, reproducing grid_sample's (align_corners=True) normalise/unnormalise
//! round trip in f32: `xn = 2·x/(D−1) − 1`, `ix = ((xn+1)/2)·(D−1)`,
//! `out = v[i0]·(1−w) + v[i0+1]·w` (the second product fused with the sum, as the official
//! binary does it), `i0 = floor(ix)`, `w = ix − i0`. Output `[N, Σ G_i·(2r+1),
//! H, W]`, volume after volume in input order, channel `g·(2r+1) + (k+r)` within a volume.
//! The official code divides by `2^lvl`; a power-of-two scale multiplies identically.
//!
//! Network use: stage 1 = `[L0(V8_0), L0(V8_1), L1(V8_0), L1(V8_1)]` with scales
//! `[1, 1, 0.5, 0.5]` (288 channels); stage 2 = `[L0(G), L1(G), L2(G)]` with scales
//! `[1, 0.5, 0.25]` (216 channels).
//!
//! GPU: `shaders/lookup.wgsl`: pooling is one permute dispatch (4x4 tiles through vec4 loads
//! and stores when H·W and D are multiples of 4) plus one halving dispatch per further level; the lookup is one dispatch per volume, one invocation per (g, pixel), pixels
//! fastest (coalesced stores into the NCHW output).

use super::want_rank;
use crate::error::Result;
use crate::gpu::{grid, Kernel, Params};
use crate::graph::{Encoder, GpuIo, Op};
use crate::tensor::shape_str;
use crate::Tensor;
use rayon::prelude::*;

/// Workgroups of `wg` invocations along `n` elements of one row of a 3-D dispatch.
pub(crate) fn wg_count(enc: &Encoder<'_>, n: usize, wg: usize) -> Result<u32> {
    let x = n.div_ceil(wg);
    if x > enc.limits().max_compute_workgroups_per_dimension as usize {
        crate::bail!(
            "node '{}': {n} pixels per image are over the dispatch limit",
            enc.node_name()
        );
    }
    Ok(x as u32)
}

/// Average-pooling pyramid along D, stored pixel-major.
#[derive(Clone, Debug)]
pub struct DispPyramid {
    pub levels: usize,
}

impl DispPyramid {
    pub fn new(levels: usize) -> DispPyramid {
        DispPyramid { levels }
    }
}

impl Op for DispPyramid {
    fn kind(&self) -> &'static str {
        "disp_pyramid"
    }

    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        if inputs.len() != 1 {
            return Err(format!("expected 1 input (volume), got {}", inputs.len()));
        }
        let s = inputs[0];
        want_rank("volume", s, 5)?;
        if self.levels == 0 {
            return Err("a pyramid needs at least 1 level".into());
        }
        let (n, g, d, h, w) = (s[0], s[1], s[2], s[3], s[4]);
        let f = 1usize
            .checked_shl(self.levels as u32 - 1)
            .filter(|f| *f <= d)
            .ok_or_else(|| format!("{} levels do not fit D = {d}", self.levels))?;
        if d % f != 0 {
            return Err(format!(
                "D = {d} must be divisible by {f} to average-pool it into {} levels",
                self.levels
            ));
        }
        Ok((0..self.levels)
            .map(|l| vec![n * h * w, g, 1, d >> l])
            .collect())
    }

    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let s = &inputs[0].shape;
        let (g, d, hw) = (s[1], s[2], s[3] * s[4]);
        let v = &inputs[0].data;
        // Blocks of 64 pixels (of one image): each (g, d) plane is read 64 values at a time.
        const PB: usize = 64;
        let n_img = s[0];
        let mut blocks = Vec::new();
        for n in 0..n_img {
            for q0 in (0..hw).step_by(PB) {
                blocks.push((n, q0, PB.min(hw - q0)));
            }
        }
        let mut rest = outputs[0].data.as_mut_slice();
        let mut chunks = Vec::with_capacity(blocks.len());
        for &(n, q0, len) in &blocks {
            let (a, b) = rest.split_at_mut(len * g * d);
            chunks.push((a, n, q0, len));
            rest = b;
        }
        chunks.into_par_iter().for_each(|(out, n, q0, len)| {
            for gi in 0..g {
                for di in 0..d {
                    let src = &v[((n * g + gi) * d + di) * hw + q0..][..len];
                    for (k, &x) in src.iter().enumerate() {
                        out[(k * g + gi) * d + di] = x;
                    }
                }
            }
        });
        for l in 1..self.levels {
            let (prev, rest) = outputs.split_at_mut(l);
            let src = &prev[l - 1].data;
            rest[0]
                .data
                .par_iter_mut()
                .enumerate()
                .for_each(|(i, o)| *o = (src[2 * i] + src[2 * i + 1]) / 2.0);
        }
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let s = &io.inputs[0].shape;
        let (g, d, hw) = (s[1], s[2], s[3] * s[4]);
        let bufs = [io.inputs[0].buf, io.outputs[0].buf];
        if hw % 4 == 0 && d % 4 == 0 {
            let p = Params::new().u(g).u(d / 4).u(hw / 4);
            let wg = [wg_count(enc, hw / 4, 64)?, (g * d / 4) as u32, s[0] as u32];
            enc.dispatch(
                &Kernel::new("lookup.wgsl", "pyr_permute4"),
                p.words(),
                &bufs,
                wg,
            )?;
        } else {
            let p = Params::new().u(g).u(d).u(hw);
            let wg = [wg_count(enc, hw, 256)?, (g * d) as u32, s[0] as u32];
            enc.dispatch(
                &Kernel::new("lookup.wgsl", "pyr_permute"),
                p.words(),
                &bufs,
                wg,
            )?;
        }
        for l in 1..self.levels {
            let n_out = io.outputs[l].numel();
            let (entry, n) = if n_out % 4 == 0 {
                ("pyr_halve4", n_out / 4)
            } else {
                ("pyr_halve", n_out)
            };
            enc.dispatch(
                &Kernel::new("lookup.wgsl", entry),
                Params::new().u(n).words(),
                &[io.outputs[l - 1].buf, io.outputs[l].buf],
                grid(n.div_ceil(256) as u64)?,
            )?;
        }
        Ok(())
    }
}

/// Correlation lookup around the current disparity in one or more pyramid levels.
#[derive(Clone, Debug)]
pub struct Lookup {
    /// Taps `k = −radius..radius` (4 in the network: 9 taps).
    pub radius: usize,
    /// One disparity scale per volume input (`1 / 2^level`).
    pub level_scales: Vec<f32>,
}

impl Lookup {
    pub fn new(radius: usize, level_scales: &[f32]) -> Lookup {
        Lookup {
            radius,
            level_scales: level_scales.to_vec(),
        }
    }
    fn taps(&self) -> usize {
        2 * self.radius + 1
    }
}

/// One tap: grid_sample(align_corners=True, zeros) at pixel position `x` of the row `v`,
/// with the f32 normalise/unnormalise round trip of the official code.
#[inline]
pub fn sample_1d(v: &[f32], x: f32) -> f32 {
    let dm1 = (v.len() - 1) as f32;
    let xn = 2.0 * x / dm1 - 1.0;
    let ix = (xn + 1.0) / 2.0 * dm1;
    if ix <= -1.0 || ix >= dm1 + 1.0 {
        // Both taps outside [0, D-1]: fma(0, w, 0 * e) = +0.
        return 0.0;
    }
    if ix.is_nan() {
        return f32::NAN;
    }
    // floor(ix) for ix in (-1, D) without a libm call (x86-64's baseline has no roundss).
    let t = ix as i32 as f32;
    let i0 = if t > ix { t - 1.0 } else { t };
    let w = ix - i0;
    let e = 1.0 - w;
    let at = |i: f32| {
        if i >= 0.0 && i <= dm1 {
            v[i as usize]
        } else {
            0.0
        }
    };
    // The official binary's grid_sample (AVX2 build, GCC contracting `a*b + c`) computes
    // `fma(v1, w, v0*e)`; with it case 2's lookups match bit for bit (separate roundings are
    // off by up to 3e-8 on 2791 of 51840 values).
    at(i0 + 1.0).mul_add(w, at(i0) * e)
}

impl Op for Lookup {
    fn kind(&self) -> &'static str {
        "lookup"
    }

    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        let nv = self.level_scales.len();
        if nv == 0 {
            return Err("level_scales is empty: give one scale per volume".into());
        }
        if inputs.len() != 1 + nv {
            return Err(format!(
                "expected {} inputs (disp and {nv} volumes, one per level scale), got {}",
                1 + nv,
                inputs.len()
            ));
        }
        let ds = inputs[0];
        want_rank("disparity", ds, 4)?;
        if ds[1] != 1 {
            return Err(format!(
                "disparity must have 1 channel, got {}",
                shape_str(ds)
            ));
        }
        let np = ds[0] * ds[2] * ds[3];
        let mut c = 0;
        for (i, v) in inputs[1..].iter().enumerate() {
            if v.len() != 4 || v[2] != 1 {
                return Err(format!(
                    "volume {i} must be a pyramid level [N*H*W, G, 1, D], got {}",
                    shape_str(v)
                ));
            }
            if v[0] != np {
                return Err(format!(
                    "volume {i} {} has {} pixels, the disparity {} has {np}",
                    shape_str(v),
                    v[0],
                    shape_str(ds)
                ));
            }
            if v[3] < 2 {
                return Err(format!(
                    "volume {i} {} needs at least 2 disparities",
                    shape_str(v)
                ));
            }
            c += v[1] * self.taps();
        }
        Ok(vec![vec![ds[0], c, ds[2], ds[3]]])
    }

    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let ds = &inputs[0].shape;
        let hw = ds[2] * ds[3];
        let t = self.taps();
        // The 2r+1 tap planes of one (n, volume, group) are contiguous in the output: one task
        // each, pixel by pixel.
        let mut groups = Vec::new();
        for n in 0..ds[0] {
            for (i, v) in inputs[1..].iter().enumerate() {
                for g in 0..v.shape[1] {
                    groups.push((n, i, g));
                }
            }
        }
        let disp = &inputs[0].data;
        // Compiled for the CPU's best path (simd::with): `sample_1d`'s `mul_add` is then one
        // FMA instruction instead of a call to libm's software `fmaf` (both round once: the
        // same bits).
        let isa = crate::ops::simd::Isa::detected();
        outputs[0]
            .data
            .par_chunks_mut(t * hw)
            .zip(groups)
            .for_each(|(out, (n, i, g))| {
                crate::ops::simd::with(
                    isa,
                    #[inline(always)]
                    || {
                        let vol = inputs[1 + i];
                        let (gn, dn) = (vol.shape[1], vol.shape[3]);
                        let scale = self.level_scales[i];
                        for q in 0..hw {
                            let p = n * hw + q;
                            let row = &vol.data[(p * gn + g) * dn..][..dn];
                            let x0 = disp[p] * scale;
                            for k in 0..t {
                                let dx = k as f32 - self.radius as f32;
                                out[k * hw + q] = sample_1d(row, dx + x0);
                            }
                        }
                    },
                )
            });
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let ds = &io.inputs[0].shape;
        let hw = ds[2] * ds[3];
        let c_total = io.outputs[0].shape[1];
        let mut c_off = 0;
        for (i, v) in io.inputs[1..].iter().enumerate() {
            let (g, d) = (v.shape[1], v.shape[3]);
            let p = Params::new()
                .u(hw)
                .u(g)
                .u(d)
                .u(self.radius)
                .u(c_total)
                .u(c_off)
                .f(self.level_scales[i]);
            enc.dispatch(
                &Kernel::new("lookup.wgsl", "lookup"),
                p.words(),
                &[io.inputs[0].buf, v.buf, io.outputs[0].buf],
                [wg_count(enc, hw, 64)?, g as u32, ds[0] as u32],
            )?;
            c_off += g * self.taps();
        }
        Ok(())
    }

    fn macs(&self, _inputs: &[&[usize]], outputs: &[&[usize]]) -> u64 {
        // Two multiply-adds per tap.
        2 * outputs[0].iter().product::<usize>() as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::harness::{check_op, Case};
    use crate::ops::Rng;

    /// Linear interpolation in f64 straight from the definition (no normalise round trip).
    fn naive_tap(v: &[f32], x: f64) -> f64 {
        let i0 = x.floor();
        let w = x - i0;
        let at = |i: f64| {
            if i >= 0.0 && i <= (v.len() - 1) as f64 {
                v[i as usize] as f64
            } else {
                0.0
            }
        };
        at(i0) * (1.0 - w) + at(i0 + 1.0) * w
    }

    #[test]
    fn pyramid_cpu_matches_naive() {
        let mut rng = Rng::new(3);
        let (n, g, d, h, w) = (2, 3, 12, 5, 7);
        let v = rng.tensor(&[n, g, d, h, w], 1.0);
        let op = DispPyramid::new(3);
        let shapes = op.infer(&[&v.shape]).unwrap();
        assert_eq!(shapes[2], vec![n * h * w, g, 1, 3]);
        let mut outs: Vec<Tensor> = shapes.iter().map(|s| Tensor::zeros(s)).collect();
        op.cpu(&[&v], &mut outs);
        for b in 0..n {
            for y in 0..h {
                for x in 0..w {
                    let p = (b * h + y) * w + x;
                    for gi in 0..g {
                        for (l, lvl) in outs.iter().enumerate() {
                            let dl = d >> l;
                            for j in 0..dl {
                                // Mean of the 2^l original bins (exact in f64; the f32 pooling
                                // tree rounds at most l times).
                                let f = 1 << l;
                                let s: f64 = (0..f)
                                    .map(|u| {
                                        v.data[(((b * g + gi) * d + j * f + u) * h + y) * w + x]
                                            as f64
                                    })
                                    .sum();
                                let got = lvl.data[(p * g + gi) * dl + j] as f64;
                                assert!((got - s / f as f64).abs() <= 1e-6, "l{l} p{p} g{gi} j{j}");
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn lookup_cpu_matches_naive_f64() {
        let mut rng = Rng::new(5);
        let (n, h, w) = (2, 3, 5);
        let np = n * h * w;
        let vols = [
            rng.tensor(&[np, 4, 1, 16], 1.0),
            rng.tensor(&[np, 3, 1, 8], 1.0),
        ];
        // Disparities over [-8, 24]: taps fall below 0, inside, and past D-1.
        let disp = Tensor {
            shape: vec![n, 1, h, w],
            data: (0..np).map(|_| rng.sym(16.0) + 8.0).collect(),
        };
        let op = Lookup::new(4, &[1.0, 0.5]);
        let shape = op
            .infer(&[&disp.shape, &vols[0].shape, &vols[1].shape])
            .unwrap()
            .remove(0);
        assert_eq!(shape, vec![n, 7 * 9, h, w]);
        let mut out = vec![Tensor::zeros(&shape)];
        op.cpu(&[&disp, &vols[0], &vols[1]], &mut out);
        let mut c0 = 0;
        for (i, vol) in vols.iter().enumerate() {
            let (g, d) = (vol.shape[1], vol.shape[3]);
            for b in 0..n {
                for q in 0..h * w {
                    let p = b * h * w + q;
                    for gi in 0..g {
                        let row = &vol.data[(p * g + gi) * d..(p * g + gi + 1) * d];
                        for k in 0..9 {
                            let x = disp.data[p] as f64 * [1.0, 0.5][i] + k as f64 - 4.0;
                            let want = naive_tap(row, x);
                            let c = c0 + gi * 9 + k;
                            let got = out[0].data[(b * 63 + c) * h * w + q] as f64;
                            // The f32 round trip moves the sample position by a few ulps of D.
                            assert!(
                                (got - want).abs() <= 2e-6,
                                "vol {i} p {p} g {gi} k {k}: {got} vs {want}"
                            );
                        }
                    }
                }
            }
            c0 += g * 9;
        }
    }

    /// `sample_1d` with `f32::floor`, no shortcuts.
    fn sample_plain(v: &[f32], x: f32) -> f32 {
        let dm1 = (v.len() - 1) as f32;
        let xn = 2.0 * x / dm1 - 1.0;
        let ix = (xn + 1.0) / 2.0 * dm1;
        let i0 = ix.floor();
        let (w, e) = (ix - i0, 1.0 - (ix - i0));
        let at = |i: f32| {
            if i >= 0.0 && i <= dm1 {
                v[i as usize]
            } else {
                0.0
            }
        };
        at(i0 + 1.0).mul_add(w, at(i0) * e)
    }

    #[test]
    fn sample_1d_shortcuts_are_exact() {
        let mut rng = Rng::new(23);
        for d in [2usize, 8, 16, 31, 32] {
            let row: Vec<f32> = (0..d).map(|_| rng.sym(1.0)).collect();
            for i in 0..20_000 {
                // Around every bin edge, far outside, and at exact integers and half-integers.
                let x = match i % 4 {
                    0 => rng.sym(d as f32 + 3.0) + d as f32 / 2.0,
                    1 => rng.sym(1e6),
                    2 => (rng.below(d + 6) as f32) - 3.0,
                    _ => (rng.below(2 * d + 8) as f32) * 0.5 - 2.0,
                };
                let (a, b) = (sample_1d(&row, x), sample_plain(&row, x));
                assert_eq!(a.to_bits(), b.to_bits(), "D {d} x {x}: {a} vs {b}");
            }
        }
        assert!(sample_1d(&[1.0, 2.0], f32::NAN).is_nan());
    }

    #[test]
    fn integer_positions_read_exact_bins_and_zero_outside() {
        let row: Vec<f32> = (0..16).map(|i| i as f32 * 0.25 - 1.0).collect();
        for i in 0..16 {
            // Round trip at integer positions lands on the bin (D-1 = 15: 2i/15 is inexact).
            let got = sample_1d(&row, i as f32);
            assert!((got - row[i]).abs() <= 1e-6, "{i}: {got}");
        }
        // One bin outside: the round trip may leave a weight of an ulp on the edge bin (as
        // grid_sample does), so "zero" is up to ~1e-7 here and exact further out.
        assert!(sample_1d(&row, -1.0).abs() <= 1e-6);
        assert!(sample_1d(&row, 16.0).abs() <= 1e-6);
        assert_eq!(sample_1d(&row, -3.5), 0.0);
        assert_eq!(sample_1d(&row, 17.25), 0.0);
        // Half a bin past the end: the west tap only.
        let got = sample_1d(&row, 15.5);
        assert!((got - row[15] * 0.5).abs() <= 1e-6, "{got}");
    }

    #[test]
    fn pyramid_gpu_matches_cpu() {
        // Exact op (copies and one f32 add + halving per element): tol 0.
        // Scalar kernels (H*W or D not multiples of 4), 4x4-tile / vec4 kernels, and mixed
        // (4x4 permute, scalar last halving).
        for &(n, g, d, h, w, l) in &[
            (1, 8, 16, 7, 13, 2),
            (2, 3, 32, 5, 11, 3),
            (1, 2, 6, 3, 3, 1),
            (1, 8, 16, 6, 10, 2),
            (2, 3, 32, 4, 5, 3),
            (1, 1, 8, 2, 2, 3),
        ] {
            check_op(
                Case::new(DispPyramid::new(l)).input(&[n, g, d, h, w], 1.0),
                0.0,
            );
        }
    }

    // Bound: per tap two products and a sum; fused multiply-adds and the GPU's division move
    // the result by a few ulps of max|v| (interpolation weights are in [0, 1]): 1e-6.
    const TOL: f64 = 1e-6;

    #[test]
    fn lookup_gpu_matches_cpu() {
        let (n, h, w) = (1, 7, 13);
        let np = n * h * w;
        // Stage-1 like: 2 volumes x 2 levels.
        let mut c = Case::new(Lookup::new(4, &[1.0, 1.0, 0.5, 0.5]))
            .input_fn(&[n, 1, h, w], |r| r.sym(14.0) + 6.0);
        for d in [16, 16, 8, 8] {
            c = c.input(&[np, 8, 1, d], 1.0);
        }
        check_op(c, TOL);
        // Stage-2 like, batch 2, odd group count, radius 2.
        let (n, h, w) = (2, 5, 9);
        let np = n * h * w;
        let mut c = Case::new(Lookup::new(2, &[1.0, 0.5, 0.25]))
            .input_fn(&[n, 1, h, w], |r| r.sym(40.0) + 10.0);
        for d in [32, 16, 8] {
            c = c.input(&[np, 5, 1, d], 1.0);
        }
        check_op(c, TOL);
    }

    #[test]
    fn shape_errors_name_the_problem() {
        let e = DispPyramid::new(3).infer(&[&[1, 8, 12, 4, 4]]).unwrap();
        assert_eq!(e[2][3], 3);
        let e = DispPyramid::new(3).infer(&[&[1, 8, 10, 4, 4]]).unwrap_err();
        assert!(e.contains("D = 10") && e.contains("divisible by 4"), "{e}");
        let e = DispPyramid::new(6).infer(&[&[1, 8, 16, 4, 4]]).unwrap_err();
        assert!(e.contains("6 levels"), "{e}");
        let op = Lookup::new(4, &[1.0, 0.5]);
        let e = op.infer(&[&[1, 1, 2, 3], &[6, 8, 1, 16]]).unwrap_err();
        assert!(e.contains("expected 3 inputs"), "{e}");
        let e = op
            .infer(&[&[1, 1, 2, 3], &[6, 8, 1, 16], &[7, 8, 1, 8]])
            .unwrap_err();
        assert!(e.contains("volume 1") && e.contains("pixels"), "{e}");
        let mut g = crate::graph::Graph::new();
        let v = g.input("vol4.att_weights", &[1, 8, 30, 4, 4]);
        let e = g.op("geo4.pyr", DispPyramid::new(3), &[v]).unwrap_err().0;
        assert!(e.contains("geo4.pyr") && e.contains("disp_pyramid"), "{e}");
    }
}
