//! Windowed 3-D self-attention, the hourglass bottleneck `attention_block(128, heads 16,
//! block (4,4,4))` (spec §3.9, §3.11.1), up to but NOT including its `final1x1`: the model
//! applies `final1x1` as a [`Conv3d`](super::Conv3d) 1x1x1 with bias afterwards.
//!
//! Inputs: `x [N,C,D,H0,W0]`, `qkv_w [3C,C]`, `qkv_b [3C]`. Output `[N,C,D,H0,W0]`.
//! 1. H and W are zero-padded at the end to multiples of `window` (D is never padded: D must
//!    divide by the window, checked at build time);
//! 2. windows of `window`^3 tokens in (dz, hy, wx) row-major order, token
//!    `t = (z*window + y)*window + x` inside a window;
//! 3. `qkv = Linear(token)` for padded tokens too (their q/k/v are the bias slices);
//!    q = [0,C), k = [C,2C), v = [2C,3C), head h uses channels [h*hd, h*hd + hd), hd = C/heads;
//! 4. `A = softmax(q kᵀ * hd^-0.5 + M)` over the window's keys, `o = A v`, channel h*hd + j;
//! 5. M (additive, -1000) is active ONLY when both pads are non-zero (the official mask
//!    slicing bug: with a zero pad `-0:` selects the whole axis and M = 0); then
//!    `M[t,u] = -1000` iff exactly one of t, u is a padded position;
//! 6. crop back to H0 x W0.
//!
//! Both backends compute the projection on the unpadded input as the convolution family's
//! 1x1x1 conv (CPU: its band gemm; GPU: its kernel into a scratch buffer, the weight packed
//! like a conv weight when the program is compiled) and let padded tokens take the bias,
//! which equals the Linear of a zero token exactly.

use super::conv::{self, geo3, ConvBufs, Geo, WeightLayout};
use super::{want_rank, Act};
use crate::error::Result;
use crate::gpu::{grid, Kernel, Params};
use crate::graph::{Encoder, GpuIo, Op};
use crate::tensor::shape_str;
use crate::Tensor;
use rayon::prelude::*;

#[derive(Clone, Debug)]
pub struct WindowAttention3d {
    pub heads: usize,
    pub window: usize,
}

/// Limits of shaders/attention3d.wgsl (MAX_TOK, MAX_HD).
const MAX_TOKENS: usize = 64;
const MAX_HEAD_DIM: usize = 16;

/// Geometry of one attention call.
#[derive(Clone, Copy, Debug)]
struct GeoA {
    n: usize,
    c: usize,
    d: usize,
    h0: usize,
    w0: usize,
    hd: usize,
    win: usize,
    /// Windows along D, padded H, padded W.
    nwd: usize,
    nwh: usize,
    nww: usize,
    masked: bool,
}

impl GeoA {
    fn tokens(&self) -> usize {
        self.win * self.win * self.win
    }
    fn nwin(&self) -> usize {
        self.nwd * self.nwh * self.nww
    }
    fn vox(&self) -> usize {
        self.d * self.h0 * self.w0
    }
}

impl WindowAttention3d {
    pub fn new(heads: usize, window: usize) -> WindowAttention3d {
        WindowAttention3d { heads, window }
    }

    fn geo(&self, x: &[usize], w: &[usize], b: &[usize]) -> std::result::Result<GeoA, String> {
        want_rank("input", x, 5)?;
        let (n, c, d, h0, w0) = (x[0], x[1], x[2], x[3], x[4]);
        let win = self.window;
        if self.heads == 0 || c % self.heads != 0 {
            return Err(format!(
                "{c} channels do not divide into {} heads",
                self.heads
            ));
        }
        let hd = c / self.heads;
        if hd > MAX_HEAD_DIM {
            return Err(format!("head dim {hd} is over the kernel's {MAX_HEAD_DIM}"));
        }
        if win == 0 || win * win * win > MAX_TOKENS {
            return Err(format!(
                "window {win} gives {} tokens, the kernel takes 1..={MAX_TOKENS}",
                win * win * win
            ));
        }
        if d % win != 0 {
            return Err(format!(
                "depth {d} is not a multiple of the window {win} (D is never padded)"
            ));
        }
        if w != [3 * c, c] {
            return Err(format!(
                "qkv weight must be [{},{c}], got {}",
                3 * c,
                shape_str(w)
            ));
        }
        if b != [3 * c] {
            return Err(format!(
                "qkv bias must be [{}], got {}",
                3 * c,
                shape_str(b)
            ));
        }
        let pad_b = (win - h0 % win) % win;
        let pad_r = (win - w0 % win) % win;
        Ok(GeoA {
            n,
            c,
            d,
            h0,
            w0,
            hd,
            win,
            nwd: d / win,
            nwh: (h0 + pad_b) / win,
            nww: (w0 + pad_r) / win,
            masked: pad_b > 0 && pad_r > 0,
        })
    }

    /// The projection as a 1x1x1 conv over the unpadded input.
    fn qkv_geo(g: &GeoA) -> Geo {
        geo3(&[g.n, g.c, g.d, g.h0, g.w0], &[3 * g.c, g.c, 1, 1, 1], 1, 0)
            .expect("1x1x1 always fits")
    }
}

impl Op for WindowAttention3d {
    fn kind(&self) -> &'static str {
        "attention3d"
    }

    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        if inputs.len() != 3 {
            return Err(format!(
                "expected 3 inputs (x, qkv weight, qkv bias), got {}",
                inputs.len()
            ));
        }
        self.geo(inputs[0], inputs[1], inputs[2])?;
        Ok(vec![inputs[0].to_vec()])
    }

    /// qkv Linear over all padded tokens plus the two attention matmuls (spec §6 counting).
    fn macs(&self, inputs: &[&[usize]], _outputs: &[&[usize]]) -> u64 {
        let Ok(g) = self.geo(inputs[0], inputs[1], inputs[2]) else {
            return 0;
        };
        let tokens = (g.n * g.nwin() * g.tokens()) as u64;
        tokens * (3 * g.c * g.c) as u64 + 2 * tokens * (g.tokens() * g.c) as u64
    }

    /// The projection's output (q, k, v of every voxel).
    fn scratch(&self, inputs: &[&[usize]]) -> Vec<usize> {
        match self.geo(inputs[0], inputs[1], inputs[2]) {
            Ok(g) => vec![g.n * 3 * g.c * g.vox()],
            Err(_) => Vec::new(),
        }
    }

    /// The qkv weight packed like a conv weight for the family's kernels.
    fn gpu_constant_layout(
        &self,
        input: usize,
        t: &Tensor,
        _gpu: &crate::gpu::Gpu,
    ) -> Option<(String, Vec<f32>)> {
        (input == 1 && t.shape.len() == 2)
            .then(|| conv::pack_weights(t, WeightLayout::Conv))
            .flatten()
    }

    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let g = self
            .geo(&inputs[0].shape, &inputs[1].shape, &inputs[2].shape)
            .expect("shapes checked at graph build");
        let bias = &inputs[2].data;
        let vox = g.vox();
        let mut qkv = vec![0f32; g.n * 3 * g.c * vox];
        // the bias added to each band of the projection while it is in cache
        let epi = conv::Epi {
            bias: Some(bias),
            res: None,
            act: Act::None,
        };
        conv::conv_cpu_epi(
            &Self::qkv_geo(&g),
            &inputs[0].data,
            &inputs[1].data,
            epi,
            &mut qkv,
        );
        let y = &mut outputs[0].data;
        for img in 0..g.n {
            let q_img = &qkv[img * 3 * g.c * vox..(img + 1) * 3 * g.c * vox];
            // Per window: (token voxels, output [tok][C]); real tokens only are written back.
            let isa = crate::ops::simd::Isa::detected();
            let wins: Vec<(Vec<Option<usize>>, Vec<f32>)> = (0..g.nwin())
                .into_par_iter()
                .map(|wi| {
                    crate::ops::simd::with(
                        isa,
                        #[inline(always)]
                        || window_cpu(&g, self.heads, q_img, bias, wi),
                    )
                })
                .collect();
            let yb = &mut y[img * g.c * vox..(img + 1) * g.c * vox];
            for (voxels, out) in wins {
                for (t, v) in voxels.iter().enumerate() {
                    if let Some(v) = v {
                        for ch in 0..g.c {
                            yb[ch * vox + v] = out[t * g.c + ch];
                        }
                    }
                }
            }
        }
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let g = self
            .geo(
                &io.inputs[0].shape,
                &io.inputs[1].shape,
                &io.inputs[2].shape,
            )
            .map_err(crate::Error)?;
        let qkv = io.scratch[0];
        if !io.inputs[1].relaid {
            crate::bail!("attention3d: the qkv weight must be a graph constant on the GPU backend (it is packed when the program is compiled)");
        }
        let bufs = ConvBufs {
            x: io.inputs[0].buf,
            w: io.inputs[1].buf,
            bias: Some(io.inputs[2].buf),
            res: None,
            y: qkv,
            // The projection writes the f32 scratch that the attention kernel reads.
            types: [
                io.inputs[0].dtype,
                io.inputs[1].dtype,
                io.inputs[2].dtype,
                crate::graph::DType::F32,
                crate::graph::DType::F32,
            ],
        };
        conv::dispatch(enc, &Self::qkv_geo(&g), Act::None, false, &bufs)?;
        let total = g.n * g.nwin() * self.heads;
        let p = Params::new()
            .u(g.c)
            .u(g.d)
            .u(g.h0)
            .u(g.w0)
            .u(self.heads)
            .u(g.hd)
            .u(g.win)
            .u(g.tokens())
            .u(g.nwh)
            .u(g.nww)
            .u(g.nwin())
            .u(total)
            .u(g.masked as usize)
            .f(scale(g.hd));
        enc.dispatch(
            &Kernel::new("attention3d.wgsl", "main").define("HQ", g.hd.div_ceil(4) as i64),
            p.words(),
            &[qkv, io.inputs[2].buf, io.outputs[0].buf],
            grid(total as u64)?,
        )
    }
}

/// `head_dim^-0.5` as PyTorch's `head_dim ** -0.5` (a python float, rounded to f32 on use).
fn scale(hd: usize) -> f32 {
    (hd as f64).powf(-0.5) as f32
}

/// One window of one image: the voxel index of each token (None when padded) and the output
/// rows [token][C].
#[inline(always)]
fn window_cpu(
    g: &GeoA,
    heads: usize,
    qkv: &[f32],
    bias: &[f32],
    wi: usize,
) -> (Vec<Option<usize>>, Vec<f32>) {
    let (win, tok, c, hd, vox) = (g.win, g.tokens(), g.c, g.hd, g.vox());
    let (wz, wy, wx) = (wi / (g.nwh * g.nww), (wi / g.nww) % g.nwh, wi % g.nww);
    let voxels: Vec<Option<usize>> = (0..tok)
        .map(|t| {
            let (z, y, x) = (t / (win * win), (t / win) % win, t % win);
            let (gd, gh, gw) = (wz * win + z, wy * win + y, wx * win + x);
            (gh < g.h0 && gw < g.w0).then_some((gd * g.h0 + gh) * g.w0 + gw)
        })
        .collect();
    // Token features [tok][3C]: the projection, or the bias for padded tokens.
    let mut f = vec![0f32; tok * 3 * c];
    for (t, v) in voxels.iter().enumerate() {
        for ch in 0..3 * c {
            f[t * 3 * c + ch] = match v {
                Some(v) => qkv[ch * vox + v],
                None => bias[ch],
            };
        }
    }
    let sc = scale(hd);
    let mut out = vec![0f32; tok * c];
    let mut s = vec![0f32; tok];
    // The head's keys transposed, kt[j * tok + u]: the scores of one query are then a loop
    // over the keys u (it vectorises) per feature j, each score summed over j in order, as
    // a dot product would.
    let mut kt = vec![0f32; hd * tok];
    for h in 0..heads {
        let (q0, k0, v0) = (h * hd, c + h * hd, 2 * c + h * hd);
        for u in 0..tok {
            for j in 0..hd {
                kt[j * tok + u] = f[u * 3 * c + k0 + j];
            }
        }
        for t in 0..tok {
            let q = &f[t * 3 * c + q0..][..hd];
            s.fill(0.0);
            for (j, &qj) in q.iter().enumerate() {
                for (su, &k) in s.iter_mut().zip(&kt[j * tok..(j + 1) * tok]) {
                    *su += qj * k;
                }
            }
            for (u, su) in s.iter_mut().enumerate() {
                let mut v = *su * sc;
                if g.masked && voxels[t].is_none() != voxels[u].is_none() {
                    v += -1000.0;
                }
                *su = v;
            }
            let mx = s.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
            // the exponentials in a loop of their own (it vectorises: `exp_f64` is plain
            // arithmetic; rounded to f32 it is the correctly rounded expf but in rare ties),
            // then their sum in order
            for v in s.iter_mut() {
                *v = crate::ops::exp_f64((*v - mx) as f64) as f32;
            }
            let sum: f32 = s.iter().fold(0f32, |a, &v| a + v);
            let o = &mut out[t * c + h * hd..][..hd];
            for (u, &e) in s.iter().enumerate() {
                let a = e / sum;
                let vrow = &f[u * 3 * c + v0..][..hd];
                for (oj, vj) in o.iter_mut().zip(vrow) {
                    *oj += a * vj;
                }
            }
        }
    }
    (voxels, out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::harness::{assert_near_f64, check_op, Case};

    /// The spec's steps literally, in f64: pad, cut windows, Linear on every padded token,
    /// the official mask construction (`mask[:, -pad_b:, :] = 1`, `mask[:, :, -pad_r:] = 1`
    /// with python's `-0:` = whole axis, then -1000 where the two tokens' mask values differ),
    /// softmax, crop.
    #[allow(clippy::needless_range_loop)]
    fn naive(x: &Tensor, w: &Tensor, b: &Tensor, heads: usize, win: usize) -> Vec<f64> {
        let [n, c, d, h0, w0] = x.shape[..] else {
            panic!()
        };
        let pad_b = (win - h0 % win) % win;
        let pad_r = (win - w0 % win) % win;
        let (hp, wp) = (h0 + pad_b, w0 + pad_r);
        let neg = |pad: usize, len: usize| if pad == 0 { 0 } else { len - pad };
        let mut mask2d = vec![0u8; hp * wp];
        for hh in neg(pad_b, hp)..hp {
            for ww in 0..wp {
                mask2d[hh * wp + ww] = 1;
            }
        }
        for hh in 0..hp {
            for ww in neg(pad_r, wp)..wp {
                mask2d[hh * wp + ww] = 1;
            }
        }
        let hd = c / heads;
        let tok = win * win * win;
        let mut y = vec![0f64; n * c * d * h0 * w0];
        for img in 0..n {
            for wz in 0..d / win {
                for wy in 0..hp / win {
                    for wx in 0..wp / win {
                        // Tokens of the padded input, their qkv and mask value.
                        let mut f = vec![vec![0f64; 3 * c]; tok];
                        let mut m = vec![0u8; tok];
                        let mut pos = vec![None; tok];
                        for t in 0..tok {
                            let (zz, yy, xx) = (t / (win * win), (t / win) % win, t % win);
                            let (gd, gh, gw) = (wz * win + zz, wy * win + yy, wx * win + xx);
                            m[t] = mask2d[gh * wp + gw];
                            let real = gh < h0 && gw < w0;
                            if real {
                                pos[t] = Some((gd, gh, gw));
                            }
                            for o in 0..3 * c {
                                let mut acc = b.data[o] as f64;
                                for ci in 0..c {
                                    let xv = if real {
                                        x.data[(((img * c + ci) * d + gd) * h0 + gh) * w0 + gw]
                                            as f64
                                    } else {
                                        0.0
                                    };
                                    acc += w.data[o * c + ci] as f64 * xv;
                                }
                                f[t][o] = acc;
                            }
                        }
                        for hh in 0..heads {
                            for t in 0..tok {
                                let Some((gd, gh, gw)) = pos[t] else { continue };
                                let s: Vec<f64> = (0..tok)
                                    .map(|u| {
                                        let dot: f64 = (0..hd)
                                            .map(|j| f[t][hh * hd + j] * f[u][c + hh * hd + j])
                                            .sum();
                                        let mm = if m[t] != m[u] { -1000.0 } else { 0.0 };
                                        dot * (hd as f64).powf(-0.5) + mm
                                    })
                                    .collect();
                                let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                                let e: Vec<f64> = s.iter().map(|v| (v - mx).exp()).collect();
                                let sum: f64 = e.iter().sum();
                                for j in 0..hd {
                                    let o: f64 = (0..tok)
                                        .map(|u| e[u] / sum * f[u][2 * c + hh * hd + j])
                                        .sum();
                                    y[(((img * c + hh * hd + j) * d + gd) * h0 + gh) * w0 + gw] = o;
                                }
                            }
                        }
                    }
                }
            }
        }
        y
    }

    fn run_cpu(op: &WindowAttention3d, x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
        crate::ops::harness::run_cpu(op, &[x, w, b])
    }

    /// Inputs scaled like the network's (|x| <= 0.3, Linear weights ~ sqrt(3/C)) so that the
    /// softmax is neither flat nor one-hot; weights larger make the masked test sharper.
    fn inputs(rng: &mut crate::ops::Rng, x: &[usize], wa: f32) -> (Tensor, Tensor, Tensor) {
        let c = x[1];
        (
            rng.tensor(x, 1.0),
            rng.tensor(&[3 * c, c], wa),
            rng.tensor(&[3 * c], 0.5),
        )
    }

    #[test]
    fn cpu_matches_naive_f64_masked_and_unmasked() {
        let mut rng = crate::ops::Rng::new(17);
        // (shape, heads): 5x9 (both pads: mask active), 30x40 (pad_b 2, pad_r 0: the
        // 480x640 case, no mask), 8x10 (pad_r only), 8x8 (no padding), 7x5 with N=2, window 2.
        for (x, heads, win) in [
            (vec![1, 32, 4, 5, 9], 4, 4),
            (vec![1, 128, 4, 30, 40], 16, 4),
            (vec![1, 24, 4, 8, 10], 2, 4),
            (vec![1, 16, 8, 8, 8], 2, 4),
            (vec![2, 12, 4, 7, 5], 3, 4),
            (vec![1, 8, 2, 3, 5], 2, 2),
        ] {
            let (xt, w, b) = inputs(&mut rng, &x, (3.0 / x[1] as f32).sqrt() * 2.0);
            let op = WindowAttention3d::new(heads, win);
            let got = run_cpu(&op, &xt, &w, &b);
            let want = naive(&xt, &w, &b, heads, win);
            // f32 projections over C <= 128 terms and a 64-term softmax: ~1e-6 of max|ref|.
            assert_near_f64(&got.data, &want, 1e-5, format_args!("{x:?}"));
        }
    }

    /// The mask is enabled exactly when both pads are non-zero, and then it matters: the result
    /// differs from the same windows computed without it.
    #[test]
    fn mask_is_active_only_with_both_pads() {
        let mut rng = crate::ops::Rng::new(23);
        let (x, w, b) = inputs(&mut rng, &[1, 16, 4, 5, 9], 1.0);
        let op = WindowAttention3d::new(2, 4);
        let g = op.geo(&x.shape, &w.shape, &b.shape).unwrap();
        assert!(g.masked);
        assert!(
            !op.geo(&[1, 16, 4, 30, 40], &w.shape, &b.shape)
                .unwrap()
                .masked
        );
        assert!(
            !op.geo(&[1, 16, 4, 8, 10], &w.shape, &b.shape)
                .unwrap()
                .masked
        );
        assert!(
            !op.geo(&[1, 16, 4, 8, 8], &w.shape, &b.shape)
                .unwrap()
                .masked
        );
        let masked = run_cpu(&op, &x, &w, &b);
        let want = naive(&x, &w, &b, 2, 4);
        assert_near_f64(&masked.data, &want, 1e-5, "masked");
        // The same windows without the mask: the padded keys then pull on the real queries.
        let mut unmasked = Tensor::zeros(&x.shape);
        let vox = g.vox();
        let qkv_g = WindowAttention3d::qkv_geo(&g);
        let mut qkv = vec![0f32; 3 * 16 * vox];
        conv::conv_cpu(&qkv_g, &x.data, &w.data, &mut qkv);
        for (i, v) in qkv.iter_mut().enumerate() {
            *v += b.data[i / vox];
        }
        let g_off = GeoA { masked: false, ..g };
        for wi in 0..g.nwin() {
            let (vx, out) = window_cpu(&g_off, 2, &qkv, &b.data, wi);
            for (t, v) in vx.iter().enumerate() {
                if let Some(v) = v {
                    for ch in 0..16 {
                        unmasked.data[ch * vox + v] = out[t * 16 + ch];
                    }
                }
            }
        }
        let d = crate::tensor::diff(&unmasked.data, &masked.data);
        assert!(d.max_abs > 1e-3, "mask had no effect: {d}");
    }

    // Bound: f32 on both sides, different summation orders in the 128-term projection and
    // the 64-term softmax sums, exp on lavapipe within a few ulp: ~1e-6 of max|ref|.
    const TOL: f64 = 1e-5;

    #[test]
    fn gpu_matches_cpu() {
        for (x, heads, win) in [
            (vec![1, 32, 4, 5, 9], 4, 4),
            (vec![1, 128, 8, 6, 8], 16, 4),
            (vec![1, 24, 4, 8, 10], 2, 4),
            (vec![2, 12, 8, 7, 5], 3, 4),
            (vec![1, 20, 4, 4, 4], 5, 4),
            (vec![1, 8, 2, 3, 5], 2, 2),
            (vec![1, 48, 3, 5, 4], 3, 3),
        ] {
            let c = x[1];
            let wa = (3.0 / c as f32).sqrt() * 2.0;
            check_op(
                Case::new(WindowAttention3d::new(heads, win))
                    .input(&x, 1.0)
                    .constant(&[3 * c, c], wa)
                    .input(&[3 * c], 0.5),
                TOL,
            );
        }
    }

    /// With the portable qkv projection kernel.
    #[test]
    fn gpu_portable_kernel_matches_cpu() {
        let op = WindowAttention3d::new(4, 4);
        let wa = (3.0f32 / 32.0).sqrt() * 2.0;
        crate::ops::harness::check_op_with(
            Case::new(op)
                .input(&[2, 32, 4, 5, 9], 1.0)
                .constant(&[96, 32], wa)
                .input(&[96], 0.5),
            TOL,
            crate::gpu::KernelPolicy::portable(),
        );
    }

    #[test]
    fn shape_errors_name_the_problem() {
        let op = WindowAttention3d::new(16, 4);
        let e = op
            .infer(&[&[1, 120, 8, 5, 9], &[360, 120], &[360]])
            .unwrap_err();
        assert!(
            e.contains("120 channels do not divide into 16 heads"),
            "{e}"
        );
        let e = op
            .infer(&[&[1, 128, 6, 5, 9], &[384, 128], &[384]])
            .unwrap_err();
        assert!(e.contains("depth 6"), "{e}");
        let e = op
            .infer(&[&[1, 128, 8, 5, 9], &[128, 384], &[384]])
            .unwrap_err();
        assert!(e.contains("qkv weight must be [384,128]"), "{e}");
        let e = WindowAttention3d::new(4, 4)
            .infer(&[&[1, 128, 8, 5, 9], &[384, 128], &[384]])
            .unwrap_err();
        assert!(e.contains("head dim 32"), "{e}");
        let e = WindowAttention3d::new(1, 5)
            .infer(&[&[1, 8, 5, 5, 5], &[24, 8], &[24]])
            .unwrap_err();
        assert!(e.contains("125 tokens"), "{e}");
    }
}
