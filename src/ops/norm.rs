//! Normalisation: `InstanceNorm { act, residual }` (affine=False, biased variance, eps 1e-5),
//! the eval `BatchNorm { act }` op, and [`fold_bn`], which folds an eval BatchNorm into the
//! preceding convolution's weights and bias.
//!
//! InstanceNorm computes `y = act(IN(x) + residual)`, which covers every use in the network:
//! the adapters' `LeakyReLU(IN(conv))`, the encoders' BasicBlock `IN(conv2(..)) + IN(ds(x))`
//! (no activation) and the context encoder's `relu(IN(ds(x)) + y)`.
//! CPU: per plane, mean and sum of squared deviations in f64 (one shifted read pass), then one
//! pass writing `act(f32((x - mean) * rstd) + residual)`: the normalised value rounded once to
//! f32, the residual and the activation in f32.
//! GPU: `shaders/norm.wgsl`; each plane is split over `ceil(H*W / 4096)` workgroups (corrected
//! two-pass per piece, pieces combined with Chan's formula in a finish pass), then one
//! elementwise apply pass: two reads of x, one write.

use super::simd::{self, Isa};
use super::{want_rank, Act};
use crate::error::Result;
use crate::gpu::{grid, Kernel, Params};
use crate::graph::{DType, Encoder, GpuIo, Op};
use crate::tensor::shape_str;
use crate::{bail, Tensor};
use rayon::prelude::*;

/// The eps of every InstanceNorm2d / BatchNorm in the network (PyTorch's default).
pub const EPS: f32 = 1e-5;

/// Values per `in_stats` workgroup: WG * VPT of `shaders/norm.wgsl`.
const IN_CHUNK: usize = 256 * 16;

/// `y = act(IN(x) + residual)`: inputs `x [N,C,H,W]` and, if `residual`, a tensor of the same
/// shape. IN normalises every (n, c) plane over H*W with its mean and biased variance.
#[derive(Clone, Debug)]
pub struct InstanceNorm {
    pub act: Act,
    pub residual: bool,
}

impl InstanceNorm {
    pub fn new(act: Act) -> InstanceNorm {
        InstanceNorm {
            act,
            residual: false,
        }
    }
    pub fn with_residual(mut self) -> InstanceNorm {
        self.residual = true;
        self
    }
}

impl Op for InstanceNorm {
    fn kind(&self) -> &'static str {
        "instance_norm"
    }

    fn unfused_passes(&self, _inputs: &[&[usize]], outputs: &[&[usize]]) -> (usize, u64) {
        let out = outputs.first().map_or(0, |o| o.iter().product());
        super::conv::unfused_epilogue(self.residual, self.act, out)
    }

    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        let want = 1 + self.residual as usize;
        if inputs.len() != want {
            return Err(format!(
                "expected {want} inputs (x{}), got {}",
                if self.residual { ", residual" } else { "" },
                inputs.len()
            ));
        }
        let x = inputs[0];
        want_rank("input", x, 4)?;
        if x[2] * x[3] <= 1 {
            return Err(format!(
                "instance norm needs more than one value per channel (PyTorch raises for H*W == 1), got {}x{}",
                x[2], x[3]
            ));
        }
        if self.residual && inputs[1] != x {
            return Err(format!(
                "residual must be {}, got {}",
                shape_str(x),
                shape_str(inputs[1])
            ));
        }
        Ok(vec![x.to_vec()])
    }

    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        self.cpu_isa(inputs, outputs, Isa::detected())
    }

    fn cpu_writes_all(&self) -> bool {
        true
    }

    /// Plane by plane, the statistics read before the plane is overwritten: in place gives
    /// the same bits (test `in_place_gives_the_same_bits`), and the executor then holds one
    /// buffer for the norm's input and output (the full-resolution 64-channel maps of the
    /// context encoder are 75 MiB each at 480x640).
    fn cpu_in_place_ok(&self) -> bool {
        true
    }

    fn cpu_in_place(&self, rest: &[&Tensor], io: &mut Tensor) {
        self.cpu_isa_io(None, rest, io, Isa::detected())
    }

    fn scratch(&self, inputs: &[&[usize]]) -> Vec<usize> {
        let x = inputs[0];
        let planes = x[0] * x[1];
        let chunks = (x[2] * x[3]).div_ceil(IN_CHUNK);
        vec![2 * planes * chunks, 2 * planes]
    }

    /// f16 programs: the input, residual and output in the precision of the inputs (f16
    /// when they are); the per-plane statistics (the mean / M2 partials and the final mean
    /// and 1/std) are reduced and kept in f32 scratch whatever the storage type: a sum of
    /// squares over up to 76800 values in f16 would overflow and lose all precision.
    fn gpu_dtypes(&self, have: &[DType], n_out: usize) -> Option<(Vec<DType>, Vec<DType>)> {
        crate::graph::follow_f16(have, n_out)
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let x = &io.inputs[0];
        let s = &x.shape;
        let planes = s[0] * s[1];
        let hw = s[2] * s[3];
        let chunks = hw.div_ceil(IN_CHUNK);
        let groups = planes * chunks;
        let p = Params::new()
            .u(planes)
            .u(hw)
            .u(chunks)
            .u(groups)
            .u(planes * hw)
            .u(self.act.code() as usize)
            .f(self.act.alpha())
            .u(self.residual as usize)
            .f(EPS)
            .u(0) // c, inner: batch norm's
            .u(0);
        let (part, stats) = (io.scratch[0], io.scratch[1]);
        enc.dispatch(
            &Kernel::new("norm.wgsl", "in_stats").dtype("XT", x.dtype),
            p.words(),
            &[x.buf, part],
            grid(groups as u64)?,
        )?;
        enc.dispatch(
            &Kernel::new("norm.wgsl", "in_finish"),
            p.words(),
            &[part, stats],
            grid(planes as u64)?,
        )?;
        let (res, rt) = if self.residual {
            (io.inputs[1].buf, io.inputs[1].dtype)
        } else {
            (enc.dummy(), DType::F32)
        };
        enc.dispatch(
            &Kernel::new("norm.wgsl", "in_apply")
                .dtype("XT", x.dtype)
                .dtype("RT", rt)
                .dtype("YT", io.outputs[0].dtype),
            p.words(),
            &[x.buf, stats, res, io.outputs[0].buf],
            grid((planes * hw).div_ceil(256) as u64)?,
        )
    }
}

impl InstanceNorm {
    /// [`Op::cpu`] with the loops compiled for `isa` ([`simd::with`]: the same bits on every
    /// path).
    fn cpu_isa(&self, inputs: &[&Tensor], outputs: &mut [Tensor], isa: Isa) {
        self.cpu_isa_io(Some(inputs[0]), &inputs[1..], &mut outputs[0], isa)
    }

    /// The norm of `x` into `y`, or of `y` in place where `x` is `None`; `rest` holds the
    /// residual (if any).
    fn cpu_isa_io(&self, x: Option<&Tensor>, rest: &[&Tensor], y: &mut Tensor, isa: Isa) {
        let hw = y.shape[2] * y.shape[3];
        let res = if self.residual {
            Some(rest[0].data.as_slice())
        } else {
            None
        };
        let act = self.act;
        y.data.par_chunks_mut(hw).enumerate().for_each(|(p, y)| {
            simd::with(
                isa,
                #[inline(always)]
                || {
                    let rp = res.map(|r| &r[p * hw..(p + 1) * hw]);
                    // None: in place, the plane's statistics read before it is rewritten
                    let xp = x.map(|x| &x.data[p * hw..(p + 1) * hw]);
                    let st = plane_stats(xp.unwrap_or(y));
                    // One pass: normalise, + residual, activation; the activation chosen
                    // once outside the loop (a constant one: its match folds) so the loop
                    // vectorises.
                    match act {
                        Act::None => apply_plane(y, xp, rp, st, |v| v),
                        Act::Relu => apply_plane(y, xp, rp, st, |v| v.max(0.0)),
                        Act::LeakyRelu(a) => {
                            apply_plane(y, xp, rp, st, |v| if v >= 0.0 { v } else { v * a })
                        }
                        Act::Mish => apply_plane(y, xp, rp, st, |v| Act::Mish.apply(v)),
                        _ => apply_plane(y, xp, rp, st, |v| act.apply(v)),
                    }
                },
            )
        });
    }
}

/// `y = act(f32((x - mean) * rstd) + residual)` over one plane, in one pass; `x` `None`: `y`
/// holds the plane's input (in place, the same operations, so the same bits).
#[inline(always)]
fn apply_plane(
    y: &mut [f32],
    x: Option<&[f32]>,
    res: Option<&[f32]>,
    (mean, rstd): (f64, f64),
    act: impl Fn(f32) -> f32,
) {
    let f = |xv: f32| ((xv as f64 - mean) * rstd) as f32;
    match (x, res) {
        (Some(x), Some(r)) => {
            for ((v, &xv), &rv) in y.iter_mut().zip(x).zip(r) {
                *v = act(f(xv) + rv);
            }
        }
        (Some(x), None) => {
            for (v, &xv) in y.iter_mut().zip(x) {
                *v = act(f(xv));
            }
        }
        (None, Some(r)) => {
            for (v, &rv) in y.iter_mut().zip(r) {
                *v = act(f(*v) + rv);
            }
        }
        (None, None) => {
            for v in y.iter_mut() {
                *v = act(f(*v));
            }
        }
    }
}

/// Mean and 1/sqrt(biased variance + eps) of one plane, in f64 and in one read of the plane:
/// sums of `d = x - k` and `d^2` about a shift `k`, the mean of the first [`SHIFT_VALUES`]
/// values (a value near the mean, so `sum d^2 - (sum d)^2 / n` does not cancel: the shifted
/// form of the textbook one-pass variance). Against the exact two-pass f64 value the
/// difference is a few f64 ulps (test `one_pass_stats_match_two_pass`).
#[inline(always)]
fn plane_stats(x: &[f32]) -> (f64, f64) {
    let n = x.len() as f64;
    let head = &x[..x.len().min(SHIFT_VALUES)];
    let k = head.iter().map(|&v| v as f64).sum::<f64>() / head.len().max(1) as f64;
    let (s1, s2) = sum8_shifted(x, k);
    let mean = k + s1 / n;
    let m2 = (s2 - s1 * s1 / n).max(0.0);
    (mean, 1.0 / (m2 / n + EPS as f64).sqrt())
}

/// Values the shift of [`plane_stats`] is taken from.
const SHIFT_VALUES: usize = 64;

/// `(sum d, sum d^2)` with `d = x_i - k` in f64, 8 independent accumulators each (no serial
/// dependency chain).
#[inline]
fn sum8_shifted(x: &[f32], k: f64) -> (f64, f64) {
    let (mut a1, mut a2) = ([0f64; 8], [0f64; 8]);
    let mut it = x.chunks_exact(8);
    for c in &mut it {
        for j in 0..8 {
            let d = c[j] as f64 - k;
            a1[j] += d;
            a2[j] += d * d;
        }
    }
    let (mut t1, mut t2) = (0f64, 0f64);
    for &v in it.remainder() {
        let d = v as f64 - k;
        t1 += d;
        t2 += d * d;
    }
    (a1.iter().sum::<f64>() + t1, a2.iter().sum::<f64>() + t2)
}

/// Eval BatchNorm over dim 1 of `[N, C, ...]`: inputs x, weight, bias, running_mean,
/// running_var (each `[C]`); `y = act(x * a + b)` with `a = weight / sqrt(var + eps)` and
/// `b = bias - mean * a` (PyTorch's CPU form), eps 1e-5. The network folds its BatchNorms into
/// the convolutions ([`fold_bn`]); this op is the unfolded reference.
#[derive(Clone, Debug)]
pub struct BatchNorm {
    pub act: Act,
}

impl Op for BatchNorm {
    fn unfused_passes(&self, _inputs: &[&[usize]], outputs: &[&[usize]]) -> (usize, u64) {
        let out = outputs.first().map_or(0, |o| o.iter().product());
        super::conv::unfused_epilogue(false, self.act, out)
    }

    fn kind(&self) -> &'static str {
        "batch_norm"
    }

    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        if inputs.len() != 5 {
            return Err(format!(
                "expected 5 inputs (x, weight, bias, running_mean, running_var), got {}",
                inputs.len()
            ));
        }
        let x = inputs[0];
        if x.len() < 2 {
            return Err(format!(
                "input must have at least 2 dimensions [N, C, ...], got {}",
                shape_str(x)
            ));
        }
        for (k, name) in ["weight", "bias", "running_mean", "running_var"]
            .iter()
            .enumerate()
        {
            if inputs[k + 1] != [x[1]] {
                return Err(format!(
                    "{name} must be [{}], got {}",
                    x[1],
                    shape_str(inputs[k + 1])
                ));
            }
        }
        Ok(vec![x.to_vec()])
    }

    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let x = inputs[0];
        let c = x.shape[1];
        let inner: usize = x.shape[2..].iter().product();
        let (a, b) = bn_scale_shift(inputs[1], inputs[2], inputs[3], inputs[4], EPS);
        let act = self.act;
        if inner == 0 {
            return;
        }
        outputs[0]
            .data
            .par_chunks_mut(inner)
            .enumerate()
            .for_each(|(p, y)| {
                let ch = p % c;
                let xp = &x.data[p * inner..(p + 1) * inner];
                for (v, &xv) in y.iter_mut().zip(xp) {
                    *v = act.apply(xv * a[ch] + b[ch]);
                }
            });
    }

    /// f16 programs: x and y in the precision of x; the four per-channel parameters f32.
    fn gpu_dtypes(&self, have: &[DType], n_out: usize) -> Option<(Vec<DType>, Vec<DType>)> {
        (have[0] == DType::F16).then(|| {
            let mut ins = vec![DType::F32; have.len()];
            ins[0] = DType::F16;
            (ins, vec![DType::F16; n_out])
        })
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let x = &io.inputs[0];
        let total = x.numel();
        let inner: usize = x.shape[2..].iter().product();
        let p = Params::new()
            .u(0)
            .u(0)
            .u(0)
            .u(0)
            .u(total)
            .u(self.act.code() as usize)
            .f(self.act.alpha())
            .u(0)
            .f(EPS)
            .u(x.shape[1])
            .u(inner);
        let b: Vec<_> = io.inputs.iter().map(|t| t.buf).collect();
        enc.dispatch(
            &Kernel::new("norm.wgsl", "bn")
                .dtype("XT", x.dtype)
                .dtype("YT", io.outputs[0].dtype),
            p.words(),
            &[b[0], b[1], b[2], b[3], b[4], io.outputs[0].buf],
            grid(total.div_ceil(256) as u64)?,
        )
    }
}

/// Per-channel `a = weight / sqrt(var + eps)`, `b = bias - mean * a`, in f64, rounded once.
fn bn_scale_shift(
    w: &Tensor,
    b: &Tensor,
    m: &Tensor,
    v: &Tensor,
    eps: f32,
) -> (Vec<f32>, Vec<f32>) {
    let mut a = Vec::with_capacity(w.data.len());
    let mut s = Vec::with_capacity(w.data.len());
    for c in 0..w.data.len() {
        let ac = w.data[c] as f64 / (v.data[c] as f64 + eps as f64).sqrt();
        a.push(ac as f32);
        s.push((b.data[c] as f64 - m.data[c] as f64 * ac) as f32);
    }
    (a, s)
}

/// Fold an eval BatchNorm (`gamma`, `beta`, running `mean`, `var`, `eps`) into the preceding
/// convolution with weights `w` and optional bias `b`: returns `(w', b')` with
/// `w'[.., o, ..] = w[.., o, ..] * s[o]` and `b'[o] = (b[o] - mean[o]) * s[o] + beta[o]`,
/// `s = gamma / sqrt(var + eps)`; `s` and every product are computed in f64 and rounded once.
/// `cout_axis` is the output-channel axis of `w`: 0 for Conv2d/Conv3d weights `[Cout, ..]`, 1 for
/// ConvTranspose weights `[Cin, Cout, ..]`.
#[allow(clippy::too_many_arguments)]
pub fn fold_bn(
    w: &Tensor,
    b: Option<&Tensor>,
    gamma: &Tensor,
    beta: &Tensor,
    mean: &Tensor,
    var: &Tensor,
    eps: f32,
    cout_axis: usize,
) -> Result<(Tensor, Tensor)> {
    if w.shape.len() < 2 || cout_axis >= w.shape.len() {
        bail!(
            "fold_bn: output-channel axis {cout_axis} does not exist in weight {}",
            shape_str(&w.shape)
        );
    }
    if w.data.len() != w.shape.iter().product::<usize>() {
        bail!(
            "fold_bn: weight {} holds {} values",
            shape_str(&w.shape),
            w.data.len()
        );
    }
    let c = w.shape[cout_axis];
    let mut named = vec![
        ("weight (gamma)", gamma),
        ("bias (beta)", beta),
        ("running_mean", mean),
        ("running_var", var),
    ];
    if let Some(b) = b {
        named.push(("conv bias", b));
    }
    for (name, t) in named {
        if t.shape != [c] || t.data.len() != c {
            bail!(
                "fold_bn: {name} must be [{c}] for weight {} (axis {cout_axis}), got {}",
                shape_str(&w.shape),
                shape_str(&t.shape)
            );
        }
    }
    let mut s = Vec::with_capacity(c);
    for o in 0..c {
        let d = var.data[o] as f64 + eps as f64;
        if d.is_nan() || d <= 0.0 || d.is_infinite() {
            bail!(
                "fold_bn: running_var[{o}] + eps = {d} is not a positive number (weight {})",
                shape_str(&w.shape)
            );
        }
        s.push(gamma.data[o] as f64 / d.sqrt());
    }
    let inner: usize = w.shape[cout_axis + 1..].iter().product();
    let wf: Vec<f32> = w
        .data
        .iter()
        .enumerate()
        .map(|(i, &v)| (v as f64 * s[(i / inner) % c]) as f32)
        .collect();
    let bf: Vec<f32> = (0..c)
        .map(|o| {
            let b0 = b.map(|b| b.data[o] as f64).unwrap_or(0.0);
            ((b0 - mean.data[o] as f64) * s[o] + beta.data[o] as f64) as f32
        })
        .collect();
    Ok((Tensor::new(&w.shape, wf)?, Tensor::new(&[c], bf)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::harness::{check_op, run_cpu, Case};
    use crate::ops::{Conv2d, Rng};

    /// Textbook instance norm in f64: E[x], then E[(x - E[x])^2].
    fn naive_in(x: &Tensor, res: Option<&Tensor>, act: Act) -> Vec<f64> {
        let s = &x.shape;
        let hw = s[2] * s[3];
        let mut y = vec![0f64; x.data.len()];
        for p in 0..s[0] * s[1] {
            let mut mean = 0f64;
            for j in 0..hw {
                mean += x.data[p * hw + j] as f64;
            }
            mean /= hw as f64;
            let mut var = 0f64;
            for j in 0..hw {
                var += (x.data[p * hw + j] as f64 - mean).powi(2);
            }
            var /= hw as f64;
            for j in 0..hw {
                let i = p * hw + j;
                let mut v = (x.data[i] as f64 - mean) / (var + 1e-5f32 as f64).sqrt();
                if let Some(r) = res {
                    v += r.data[i] as f64;
                }
                y[i] = act.apply(v as f32) as f64;
            }
        }
        y
    }

    fn max_err(got: &Tensor, want: &[f64]) -> (f64, f64) {
        let max_ref = want.iter().fold(0f64, |m, v| m.max(v.abs()));
        let err = got
            .data
            .iter()
            .zip(want)
            .fold(0f64, |m, (&a, &b)| m.max((a as f64 - b).abs()));
        (err, max_ref)
    }

    #[test]
    fn instance_norm_cpu_matches_naive_f64() {
        let mut rng = Rng::new(21);
        for (shape, offset, res, act) in [
            ([2, 3, 7, 9], 0.0, false, Act::None),
            ([1, 5, 13, 11], 100.0, false, Act::LeakyRelu(0.1)),
            ([2, 2, 1, 2], 0.0, true, Act::Relu),
            ([1, 4, 64, 80], -3.0, true, Act::None),
            ([1, 3, 31, 37], 1e3, true, Act::LeakyRelu(0.01)),
            ([1, 2, 5, 3], -50.0, false, Act::Mish),
        ] {
            let mut x = rng.tensor(&shape, 1.0);
            x.data.iter_mut().for_each(|v| *v += offset);
            let r = rng.tensor(&shape, 1.0);
            let op = InstanceNorm { act, residual: res };
            let got = if res {
                run_cpu(&op, &[&x, &r])
            } else {
                run_cpu(&op, &[&x])
            };
            let want = naive_in(&x, res.then_some(&r), act);
            let (err, max_ref) = max_err(&got, &want);
            // Same f64 math up to summation order; only the final f32 roundings (IN value,
            // then + residual) remain: <= ~2 ulp of max|ref|.
            assert!(
                err <= 2.5e-7 * max_ref,
                "{shape:?}: {err:e} (max {max_ref})"
            );
            // every code path: the same bits as the op's own run
            for isa in Isa::available() {
                let mut out = vec![Tensor::zeros(&shape)];
                let ins: Vec<&Tensor> = if res { vec![&x, &r] } else { vec![&x] };
                op.cpu_isa(&ins, &mut out, isa);
                assert!(
                    out[0]
                        .data
                        .iter()
                        .zip(&got.data)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{shape:?} {act:?} {isa:?}: other bits"
                );
                // in place (the CPU executor's path when the input is read last here)
                let mut io = x.clone();
                let rest: Vec<&Tensor> = if res { vec![&r] } else { vec![] };
                op.cpu_isa_io(None, &rest, &mut io, isa);
                assert!(
                    io.data
                        .iter()
                        .zip(&got.data)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{shape:?} {act:?} {isa:?}: in place, other bits"
                );
            }
        }
    }

    /// The one-pass shifted statistics against the exact two-pass f64 ones: planes with a mean
    /// 1e4 times their spread (where an unshifted one-pass variance would lose every digit),
    /// a trend (the shift from the first values is far from the mean), odd lengths shorter
    /// and longer than the shift window, and a constant plane (variance 0, not negative).
    #[test]
    fn one_pass_stats_match_two_pass() {
        let mut rng = Rng::new(8);
        let two_pass = |x: &[f32]| {
            let n = x.len() as f64;
            let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n;
            let m2 = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>();
            (mean, 1.0 / (m2 / n + EPS as f64).sqrt())
        };
        let mut planes: Vec<Vec<f32>> = Vec::new();
        for len in [2, 9, 63, 65, 1001, 40_000] {
            planes.push((0..len).map(|_| 1e4 + rng.sym(1.0)).collect());
            planes.push((0..len).map(|i| i as f32 * 0.5 + rng.sym(3.0)).collect());
            planes.push((0..len).map(|_| -2.0 + rng.sym(1e-3)).collect());
        }
        planes.push(vec![7.25; 300]);
        for x in &planes {
            let (m1, r1) = plane_stats(x);
            let (m2, r2) = two_pass(x);
            let scale = m2.abs().max(1.0 / r2);
            assert!(
                (m1 - m2).abs() <= 1e-13 * scale,
                "{} values: mean {m1} vs {m2}",
                x.len()
            );
            assert!(
                (r1 - r2).abs() <= 1e-11 * r2,
                "{} values: rstd {r1} vs {r2}",
                x.len()
            );
        }
    }

    #[test]
    fn instance_norm_gpu_matches_cpu() {
        // Bound: f32 statistics on the GPU (tree sums of <= 4096 values per piece, corrected
        // two-pass, Chan combination) put mean and rstd within a few ulp; rsqrt/division may be
        // 2-3 ulp on GPUs; outputs are O(1..4) -> measured ~3e-7 of max|ref|, bound 2e-6.
        for n in [1, 2] {
            for (c, h, w) in [(3, 7, 9), (5, 13, 11), (1, 2, 1), (33, 17, 19), (2, 67, 61)] {
                for (res, act) in [
                    (false, Act::None),
                    (false, Act::LeakyRelu(0.1)),
                    (true, Act::Relu),
                    (true, Act::None),
                ] {
                    let op = InstanceNorm { act, residual: res };
                    let mut case = Case::new(op).input(&[n, c, h, w], 2.0);
                    if res {
                        // IN(x) + residual can cancel (a 2-value plane normalises to +-1, a
                        // residual near -1 leaves ~1e-3): the error is that of the addends,
                        // |IN(x)| >= 1 somewhere in every plane, so the bound scales with 1
                        // at least (a seed gave 6e-8 = half an ulp of 1 against max|ref|
                        // 2.5e-3).
                        case = case.input(&[n, c, h, w], 1.0).scale(1.0);
                    }
                    check_op(case, 2e-6);
                }
            }
        }
        // Several pieces per plane (4096 values each), a last piece of 1 value, and a mean far
        // from zero (the corrected two-pass keeps the mean accurate to ~1 ulp of |mean| =
        // 1e-5 absolute, i.e. ~1e-5 relative to sigma; bound 4e-6 of max|ref| ~ 1.7 + offset
        // effects measured ~1e-6).
        check_op(
            Case::new(InstanceNorm::new(Act::None)).input(&[1, 2, 97, 169], 1.0),
            2e-6,
        );
        check_op(
            Case::new(InstanceNorm::new(Act::None))
                .input_fn(&[2, 3, 33, 31], |r| 10.0 + r.sym(1.0)),
            4e-6,
        );
    }

    #[test]
    fn batch_norm_gpu_matches_cpu() {
        // Bound: the GPU computes a = w / sqrt(v + eps) in f32 (sqrt and division within a few
        // ulp on GPUs), the CPU in f64 rounded once: ~1e-7 relative per output; 1e-6.
        for shape in [vec![1, 5, 7, 9], vec![2, 3, 4, 5, 6], vec![2, 33, 3, 5]] {
            let c = shape[1];
            for act in [Act::None, Act::LeakyRelu(0.1), Act::Relu] {
                let case = Case::new(BatchNorm { act })
                    .input(&shape, 2.0)
                    .input_fn(&[c], |r| 1.0 + 0.1 * r.sym(1.0))
                    .input(&[c], 0.1)
                    .input(&[c], 0.1)
                    .input_fn(&[c], |r| 1.0 + 0.5 * r.uniform());
                check_op(case, 1e-6);
            }
        }
    }

    #[test]
    fn batch_norm_cpu_matches_naive_f64() {
        let mut rng = Rng::new(4);
        let x = rng.tensor(&[2, 3, 4, 5], 2.0);
        let w = rng.tensor(&[3], 1.0);
        let b = rng.tensor(&[3], 1.0);
        let m = rng.tensor(&[3], 1.0);
        let mut v = rng.tensor(&[3], 1.0);
        v.data.iter_mut().for_each(|x| *x = x.abs() + 0.5);
        let got = run_cpu(&BatchNorm { act: Act::None }, &[&x, &w, &b, &m, &v]);
        for (i, &g) in got.data.iter().enumerate() {
            let c = (i / 20) % 3;
            let want = (x.data[i] as f64 - m.data[c] as f64)
                / (v.data[c] as f64 + 1e-5f32 as f64).sqrt()
                * w.data[c] as f64
                + b.data[c] as f64;
            // x * a + b in f32 with a, b rounded: a few ulp of |x * a| + |b|.
            assert!((g as f64 - want).abs() <= 4e-7 * 4.0, "{i}: {g} vs {want}");
        }
    }

    #[test]
    fn fold_bn_matches_conv_then_batch_norm() {
        let mut rng = Rng::new(8);
        for (cin, cout, bias) in [(5, 7, false), (10, 32, true), (3, 1, true)] {
            let x = rng.tensor(&[1, cin, 11, 13], 1.0);
            let w = rng.tensor(&[cout, cin, 3, 3], 0.3);
            let cb = rng.tensor(&[cout], 0.1);
            let g = Tensor::new(&[cout], (0..cout).map(|_| 1.0 + rng.sym(0.1)).collect()).unwrap();
            let be = rng.tensor(&[cout], 0.1);
            let m = rng.tensor(&[cout], 0.1);
            let v = Tensor::new(
                &[cout],
                (0..cout).map(|_| 1.0 + 0.5 * rng.uniform()).collect(),
            )
            .unwrap();
            // conv (+ bias) then eval BatchNorm, both CPU references.
            let conv = if bias {
                run_cpu(&Conv2d::new(1, 1).with_bias(), &[&x, &w, &cb])
            } else {
                run_cpu(&Conv2d::new(1, 1), &[&x, &w])
            };
            let want = run_cpu(&BatchNorm { act: Act::None }, &[&conv, &g, &be, &m, &v]);
            let (wf, bf) = fold_bn(&w, bias.then_some(&cb), &g, &be, &m, &v, EPS, 0).unwrap();
            let got = run_cpu(&Conv2d::new(1, 1).with_bias(), &[&x, &wf, &bf]);
            let d = crate::tensor::diff(&got.data, &want.data);
            // The folded conv reassociates one multiply: sum(w*s*x) instead of s*sum(w*x) (plus
            // one rounding of each w*s and of the bias): the two differ by f32 rounding of the
            // K = 9*cin term sums only, measured up to 4e-7 of max|ref| (bound 2e-6, far inside the
            // 2e-5 golden-tensor tolerance).
            assert!(
                d.max_abs <= 2e-6 * d.max_abs_ref,
                "cin {cin} cout {cout}: {d}"
            );
        }
    }

    #[test]
    fn fold_bn_axis_1_for_transposed_weights() {
        let mut rng = Rng::new(2);
        let w = rng.tensor(&[4, 3, 2, 2, 2], 1.0);
        let g = rng.tensor(&[3], 1.0);
        let be = rng.tensor(&[3], 1.0);
        let m = rng.tensor(&[3], 1.0);
        let v = Tensor::full(&[3], 0.25);
        let (wf, bf) = fold_bn(&w, None, &g, &be, &m, &v, 0.0, 1).unwrap();
        for (i, &x) in wf.data.iter().enumerate() {
            let o = (i / 8) % 3;
            assert_eq!(x, (w.data[i] as f64 * g.data[o] as f64 * 2.0) as f32);
        }
        for o in 0..3 {
            let want = (-(m.data[o] as f64) * g.data[o] as f64 * 2.0 + be.data[o] as f64) as f32;
            assert_eq!(bf.data[o], want);
        }
        let e = fold_bn(&w, None, &g, &be, &m, &v, EPS, 0).unwrap_err().0;
        assert!(e.contains("must be [4]"), "{e}");
        let e = fold_bn(&w, None, &g, &be, &m, &v, EPS, 5).unwrap_err().0;
        assert!(e.contains("axis 5"), "{e}");
        let neg = Tensor::full(&[3], -1.0);
        let e = fold_bn(&w, None, &g, &be, &m, &neg, EPS, 1).unwrap_err().0;
        assert!(e.contains("running_var[0]"), "{e}");
    }

    #[test]
    fn shape_errors_name_the_problem() {
        let op = InstanceNorm::new(Act::None);
        let e = op.infer(&[&[1, 4, 1, 1]]).unwrap_err();
        assert!(e.contains("H*W == 1"), "{e}");
        assert!(op
            .infer(&[&[1, 4, 5]])
            .unwrap_err()
            .contains("4 dimensions"));
        let r = InstanceNorm::new(Act::Relu).with_residual();
        assert!(r
            .infer(&[&[1, 4, 5, 5], &[1, 4, 5, 6]])
            .unwrap_err()
            .contains("residual must be [1,4,5,5]"));
        assert!(r
            .infer(&[&[1, 4, 5, 5]])
            .unwrap_err()
            .contains("expected 2"));
        let bn = BatchNorm { act: Act::None };
        let e = bn
            .infer(&[&[1, 4, 5, 5], &[4], &[4], &[3], &[4]])
            .unwrap_err();
        assert!(e.contains("running_mean must be [4]"), "{e}");
    }
}
