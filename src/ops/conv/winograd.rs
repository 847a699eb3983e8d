//! Winograd (Toom-Cook) convolution for the CPU backend: fewer multiplies for the stride-1
//! 2-D convolutions.
//!
//! A transform `F(m, r)` along one axis computes `m` outputs of an `r`-tap correlation from
//! `alpha = m + r - 1` inputs with `alpha` multiplies instead of `m r`. Two axes compose:
//! `F(mh x mw, rh x rw)` on tiles of `mh x mw` outputs. A convolution then runs as
//! - the weights transformed once when the program is compiled (`Op::cpu_prepare`):
//!   `U[xi, co, ci] = (Gh w[co, ci] Gw^T)[xi]` for the `alpha_h alpha_w` positions `xi`,
//!   computed in f64 and rounded once ([`WinoWeights`]);
//! - per block of tiles, in parallel: the input tiles transformed into
//!   `V[xi, ci, t] = (BTh d[ci, t] BTw^T)[xi]`, one GEMM per position
//!   `M[xi] = U[xi] [Cout, Cin] x V[xi] [Cin, tiles]` (the `gemm` crate, single-threaded as in
//!   [`super::band_gemm`]), then the inverse transform `Y = ATh M ATw^T` fused with the
//!   epilogue (bias, residual, activation), written straight into the output. A block holds
//!   about [`BLOCK_VALUES`] values of `V` and `M`, so that one position's slices of them stay
//!   in the core's cache while its GEMM runs.
//!
//! Transforms ([`Kind`]): `F(2x2,3x3)` (alpha 4, points 0, 1, -1, inf), `F(4x4,3x3)` (alpha
//! 6, points 0, 1, -1, 1/2, -2, inf: the set of the five measured in the tests that gave the
//! smallest error), and the 1-D `F(4,5)` along W for the 1x5 layers and along H for the 5x1
//! layers (alpha 8, points 0, 1, -1, 1/2, -1/2, 2, -2, inf). The matrices come from the points
//! (Lagrange basis, [`Axis::new`]) at compile time; the `1/f_j` factors of the basis go into
//! `G` (the weights, exact in f64), so `BT` and `AT` hold small integers and powers of two.
//!
//! The policy ([`choose`]) is fixed from measurements on the 2-vCPU AMD EPYC development
//! machine (`benches/README.md`, "Winograd convolutions"; `speed::print_speed` and
//! `drift::print_drift` here, golden case 2 per stage):
//! - stride-1 3x3 layers with Cin and Cout >= [`MIN_CHANNELS_3X3`] (32) take `F(2x2,3x3)`:
//!   1.0-2.3x faster than direct at the network's shapes, its error no larger than direct's.
//!   The 32-63-channel full-resolution layers pay only with blocks of at most [`MAX_TILES`]
//!   tiles (32 -> 32 at 480x640: 0.5-0.9x direct's speed with the 1024 tiles [`BLOCK_VALUES`]
//!   would give, 1.2-1.3x with 256) and the AVX2 transforms; narrower ones keep the direct
//!   path (16 -> 16: 0.77x, bound by the transforms, not the multiplies);
//! - `F(4x4,3x3)` (1.2-1.4x faster again) only on the layers that allow it
//!   (`Conv2d::f4x4`, set by the model on the update blocks' convolutions): there its drift
//!   is that of F(2x2) (case 2: the iterations' worst tensor 3.76e-6 either way, the
//!   predictions 1.24e-6 against 1.27e-6); on every 3x3 layer it does not fit (see
//!   [`choose`]);
//! - 1x5 / 5x1 layers with Cin and Cout >= [`MIN_CHANNELS`] (32) take the 1-D `F(4,5)`
//!   (1.5-3x faster, golden drift no larger than direct's);
//! - stride-1 3x3x3 **3-D** layers with Cin and Cout >= [`MIN_CHANNELS_3D`] (32) take
//!   `F(2x2,3x3)` on their 2-D view ([`Planes::depth`], [`choose3`]): one 2-D convolution over
//!   (H, W) per output depth whose input channels are the (depth tap, channel) pairs, so each
//!   position's GEMM has K = 3 Cin and sums the depth taps too (the input planes of the three
//!   taps are transformed once per output depth each; zeros outside the volume). Measured on
//!   the 2-vCPU AMD EPYC (Zen 5, AVX-512) machine against the shifted-tap direct path (`bench
//!   vol3d --cpu-conv both`): 32 -> 32 @32x120x160 1.15x, 64 -> 64 @16x60x80 1.4x,
//!   128 -> 128 @8x30x40 1.6x; the 8 -> 16, 32 -> 16 and 16 -> 8 layers 0.9-0.95x (bound by
//!   the transforms), so they keep the direct path; F(4x4) was no faster on any of them;
//! - everything else (strided, 7x7, 1x1, 1x1x1, transposed) keeps the direct path.
//!
//! The transforms and the epilogue run compiled for AVX-512, or AVX2 + FMA, where the CPU
//! has them ([`simd::with`], chosen at run time; the same bits as the baseline x86-64 code). The
//! 16-channel layers still do not pay with it: their transforms are bound by memory traffic
//! (the 4x / 2.25x larger transformed tiles written and read again), not by the vector width.
//!
//! `CompileOptions::cpu_prepare = false` (`--cpu-conv direct` on the CLI) turns the whole
//! thing off: every convolution then runs the direct path, bit for bit as before.

use super::{Epi, Geo};
use crate::ops::simd::{self, Isa};
#[cfg(test)]
use crate::ops::Act;
use rayon::prelude::*;

/// Target f32 values of one block's transformed input and products (4 MiB; 1 MiB measured
/// 10-40 % slower at the network's shapes: the GEMMs want an N of 100+ tiles).
pub(crate) const BLOCK_VALUES: usize = 1 << 20;
/// Fewest tiles per block (the GEMMs' N).
const MIN_TILES: usize = 32;
/// Most tiles per block: narrow layers (where [`BLOCK_VALUES`] would give more) keep their
/// blocks' `V` and `M` near the core's L2 (32 -> 32 channels at 480x640, F(2x2): 1024 tiles,
/// 0.5-0.9x direct; 256 tiles, 1.2-1.3x; measured in `speed::print_speed`).
pub(crate) const MAX_TILES: usize = 256;

/// Tiles per block of `kind` for `cin -> cout` channels: about [`BLOCK_VALUES`] values of `V`
/// and `M`, within [`MIN_TILES`] ..= `max_tiles`.
fn block_tiles(kind: Kind, cin: usize, cout: usize, max_tiles: usize) -> usize {
    let (ah, aw) = kind.alpha();
    (BLOCK_VALUES / (ah * aw * (cin + cout)))
        .min(max_tiles)
        .max(MIN_TILES)
}
/// 1x5 / 5x1 layers narrower than this (in Cin or Cout) keep the direct path.
pub(crate) const MIN_CHANNELS: usize = 32;
/// 3x3 layers narrower than this (in Cin or Cout) keep the direct path.
pub(crate) const MIN_CHANNELS_3X3: usize = 32;

/// One axis of a transform `F(M, r)`, `A = M + r - 1` points: `A - 1` finite ones and
/// infinity. `bt` (input), `at` (output) in f32, `g` (weights, `r <= 8` taps) in f64.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Axis<const A: usize, const M: usize> {
    pub r: usize,
    pub bt: [[f32; A]; A],
    pub at: [[f32; A]; M],
    pub g: [[f64; 8]; A],
}

impl<const A: usize, const M: usize> Axis<A, M> {
    /// The transform of the points `pts[..A - 1]` and infinity (`pts[A - 1]` is unused).
    ///
    /// Toom-Cook by the transposition principle: the linear convolution `c = a * g` (`a` of
    /// `M` values) is `c = C ((Ae a) . (Ge g))` with `Ae`, `Ge` evaluating at the points
    /// (infinity: the leading coefficient) and `C` interpolating in the Lagrange basis
    /// `prod_{l != j} (x - p_l) / f_j` (infinity: `prod_l (x - p_l)`); its transpose is the
    /// correlation `y_i = sum_k d_{i+k} g_k = (Ae^T ((Ge g) . (C^T d)))_i`. So `AT = Ae^T`,
    /// `BT = C^T` without the `1/f_j`, which go into `G`.
    pub const fn new(pts: [f64; A]) -> Self {
        let n = A - 1;
        let r = A - M + 1;
        let mut bt = [[0f32; A]; A];
        let mut at = [[0f32; A]; M];
        let mut g = [[0f64; 8]; A];
        let mut j = 0;
        while j < A {
            // coefficients of prod_{l != j, l < n} (x - p_l) (j == n: the full product)
            let mut poly = [0f64; A];
            poly[0] = 1.0;
            let mut deg = 0;
            let mut f = 1.0;
            let mut l = 0;
            while l < n {
                if l != j {
                    // poly *= (x - p_l)
                    let mut i = deg + 1;
                    while i > 0 {
                        poly[i] = poly[i - 1] - pts[l] * poly[i];
                        i -= 1;
                    }
                    poly[0] = -pts[l] * poly[0];
                    deg += 1;
                    if j < n {
                        f *= pts[j] - pts[l];
                    }
                }
                l += 1;
            }
            let mut i = 0;
            while i < A {
                bt[j][i] = poly[i] as f32;
                i += 1;
            }
            let mut k = 0;
            while k < r {
                g[j][k] = if j < n {
                    pow(pts[j], k) / f
                } else if k == r - 1 {
                    1.0
                } else {
                    0.0
                };
                k += 1;
            }
            let mut i = 0;
            while i < M {
                at[i][j] = if j < n {
                    pow(pts[j], i) as f32
                } else if i == M - 1 {
                    1.0
                } else {
                    0.0
                };
                i += 1;
            }
            j += 1;
        }
        Axis { r, bt, at, g }
    }
}

const fn pow(x: f64, k: usize) -> f64 {
    let mut v = 1.0;
    let mut i = 0;
    while i < k {
        v *= x;
        i += 1;
    }
    v
}

/// An axis with a transform known at compile time (so that its zeros and ones fold away).
pub(crate) trait AxisT<const A: usize, const M: usize> {
    const AX: Axis<A, M>;
}

/// No transform (the other axis of a 1-D one): one tap, one output.
pub(crate) struct Id;
impl AxisT<1, 1> for Id {
    const AX: Axis<1, 1> = Axis::new([0.0]);
}
/// F(2, 3): points 0, 1, -1, inf.
pub(crate) struct F23;
impl AxisT<4, 2> for F23 {
    const AX: Axis<4, 2> = Axis::new([0.0, 1.0, -1.0, 0.0]);
}
/// F(4, 3): points 0, 1, -1, 1/2, -2, inf.
pub(crate) struct F43;
impl AxisT<6, 4> for F43 {
    const AX: Axis<6, 4> = Axis::new(F43_POINTS);
}
pub(crate) const F43_POINTS: [f64; 6] = [0.0, 1.0, -1.0, 0.5, -2.0, 0.0];
/// F(4, 5): points 0, 1, -1, 1/2, -1/2, 2, -2, inf.
pub(crate) struct F45;
impl AxisT<8, 4> for F45 {
    const AX: Axis<8, 4> = Axis::new([0.0, 1.0, -1.0, 0.5, -0.5, 2.0, -2.0, 0.0]);
}

/// The transforms the CPU path has.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Kind {
    /// F(2x2, 3x3).
    F2x2,
    /// F(4x4, 3x3): on the layers that allow it ([`choose`]).
    F4x4,
    /// F(4, 5) along W (1x5 kernels).
    F4W,
    /// F(4, 5) along H (5x1 kernels).
    F4H,
}

impl Kind {
    /// (alpha_h, alpha_w).
    pub fn alpha(self) -> (usize, usize) {
        match self {
            Kind::F2x2 => (4, 4),
            Kind::F4x4 => (6, 6),
            Kind::F4W => (1, 8),
            Kind::F4H => (8, 1),
        }
    }
    /// The kernel (kh, kw) it computes.
    pub fn kernel(self) -> (usize, usize) {
        match self {
            Kind::F2x2 | Kind::F4x4 => (3, 3),
            Kind::F4W => (1, 5),
            Kind::F4H => (5, 1),
        }
    }
    /// Whether it can compute the convolution `g`: 2-D, stride 1, its kernel.
    pub fn fits(self, g: &Geo) -> bool {
        let (kh, kw) = self.kernel();
        g.i[0] == 1 && g.k == [1, kh, kw] && g.s == [1; 3] && g.p[0] == 0
    }
}

/// The measured policy (module docs): the transform for the convolution `g`, or `None` for the
/// direct path.
///
/// F(4x4,3x3) is picked only where the layer allows it (`f4x4`: the update blocks' layers). It
/// is 1.2-1.3x faster than F(2x2,3x3) at the network's 3x3 shapes, but on every 3x3 layer its
/// error does not fit (case 2 intermediates rel_l2 up to 1.6e-5 with every 3x3 layer on it,
/// 1.2e-5 with only the Cin >= 256 ones, against the bound 2e-5 and 7.5e-6 on the direct path;
/// the feature encoders' outputs `stage.*.image8` / `event8` lead); on the update blocks'
/// layers alone the case-2 drift is unchanged from F(2x2)'s (module docs).
pub(crate) fn choose(g: &Geo, f4x4: bool) -> Option<Kind> {
    let narrow = g.cin.min(g.cout);
    if Kind::F2x2.fits(g) {
        let kind = if f4x4 { Kind::F4x4 } else { Kind::F2x2 };
        (narrow >= MIN_CHANNELS_3X3).then_some(kind)
    } else if narrow >= MIN_CHANNELS {
        [Kind::F4W, Kind::F4H].into_iter().find(|k| k.fits(g))
    } else {
        None
    }
}

/// The measured policy for 3-D convolutions: stride-1 3x3x3 ones (padding 1 in H and W)
/// with at least [`MIN_CHANNELS_3D`] input and output channels take F(2x2,3x3) on their 2-D
/// view ([`Planes::depth`]); everything else keeps the direct (shifted-tap / im2col) path.
pub(crate) fn choose3(g3: &Geo) -> Option<Kind> {
    let (g2, _) = Planes::depth(g3)?;
    (Kind::F2x2.fits(&g2) && g3.k[0] == 3 && g3.cin.min(g3.cout) >= MIN_CHANNELS_3D)
        .then_some(Kind::F2x2)
}

/// 3-D layers narrower than this (in Cin or Cout) keep the direct path.
pub(crate) const MIN_CHANNELS_3D: usize = 32;

/// Weights transformed for one [`Kind`]: `u[(xi * cout + co) * cin + ci]`.
#[derive(Debug)]
pub(crate) struct WinoWeights {
    pub kind: Kind,
    pub cout: usize,
    pub cin: usize,
    pub u: Vec<f32>,
}

/// Transform `w [Cout, Cin, kh, kw]` for `kind` (f64, rounded once).
pub(crate) fn transform_weights(kind: Kind, w: &[f32], cout: usize, cin: usize) -> WinoWeights {
    fn go<const AH: usize, const MH: usize, const AW: usize, const MW: usize>(
        ah: &Axis<AH, MH>,
        aw: &Axis<AW, MW>,
        w: &[f32],
        cout: usize,
        cin: usize,
    ) -> Vec<f32> {
        let (rh, rw) = (ah.r, aw.r);
        let mut u = vec![0f32; AH * AW * cout * cin];
        for co in 0..cout {
            for ci in 0..cin {
                let k = &w[(co * cin + ci) * rh * rw..][..rh * rw];
                // t = Gh k  [AH, rw]
                let mut t = [[0f64; 8]; AH];
                for (a, ta) in t.iter_mut().enumerate() {
                    for (l, tv) in ta.iter_mut().enumerate().take(rw) {
                        *tv = (0..rh).map(|i| ah.g[a][i] * k[i * rw + l] as f64).sum();
                    }
                }
                for a in 0..AH {
                    for b in 0..AW {
                        let v: f64 = (0..rw).map(|l| t[a][l] * aw.g[b][l]).sum();
                        u[((a * AW + b) * cout + co) * cin + ci] = v as f32;
                    }
                }
            }
        }
        u
    }
    let u = match kind {
        Kind::F2x2 => go(&F23::AX, &F23::AX, w, cout, cin),
        Kind::F4x4 => go(&F43::AX, &F43::AX, w, cout, cin),
        Kind::F4W => go(&Id::AX, &F45::AX, w, cout, cin),
        Kind::F4H => go(&F45::AX, &Id::AX, w, cout, cin),
    };
    WinoWeights { kind, cout, cin, u }
}

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

/// `y = act(conv(x, w) + bias + residual)` for every image of `g` with the transformed
/// weights `ww` (`ww.kind.fits(g)`, its channels those of `g`).
pub(crate) fn conv(g: &Geo, x: &[f32], ww: &WinoWeights, epi: Epi<'_>, y: &mut [f32]) {
    let block = block_tiles(ww.kind, g.cin, g.cout, MAX_TILES);
    conv_blocked(g, x, ww, epi, y, block, Isa::detected())
}

/// [`conv`] with blocks of `block` tiles (tiles run over every image, row by row), the
/// transforms and the epilogue compiled for `isa` ([`simd::with`]: the same bits either way).
pub(crate) fn conv_blocked(
    g: &Geo,
    x: &[f32],
    ww: &WinoWeights,
    epi: Epi<'_>,
    y: &mut [f32],
    block: usize,
    isa: Isa,
) {
    conv_planes(g, Planes::flat(g), x, ww, epi, y, block, isa)
}

/// Where [`run`] reads its input planes and writes its output planes. A 2-D convolution's
/// own ([`Planes::flat`]), or a stride-1 3-D convolution's seen as a 2-D one
/// ([`Planes::depth`]): image `b = (batch, output depth z)`, input channel `ci = (depth tap a,
/// channel c)` reading the input plane at depth `z + a - pd` (zeros outside the volume), and
/// output plane `(batch, co, z)` of the `[N, Cout, Do, Ho, Wo]` output.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Planes {
    /// Input depth, output depth, depth taps, depth padding.
    d: usize,
    dout: usize,
    kd: usize,
    pd: usize,
    /// The true input channels (the 2-D view has `kd * cin`) and output channels.
    cin: usize,
    cout: usize,
}

impl Planes {
    /// The planes of the 2-D convolution `g` itself.
    pub fn flat(g: &Geo) -> Planes {
        Planes {
            d: 1,
            dout: 1,
            kd: 1,
            pd: 0,
            cin: g.cin,
            cout: g.cout,
        }
    }

    /// The stride-1 3-D convolution `g3` as a 2-D one over (H, W) whose input channels are
    /// the (depth tap, channel) pairs: that geometry and its planes, or `None` where `g3` is
    /// not a stride-1 3-D convolution.
    pub fn depth(g3: &Geo) -> Option<(Geo, Planes)> {
        if g3.s != [1; 3] || g3.k[0] < 2 {
            return None;
        }
        let g2 = Geo::new(
            g3.n * g3.o[0],
            g3.k[0] * g3.cin,
            [1, g3.i[1], g3.i[2]],
            g3.cout,
            [1, g3.k[1], g3.k[2]],
            [1; 3],
            [0, g3.p[1], g3.p[2]],
        )
        .ok()?;
        let planes = Planes {
            d: g3.i[0],
            dout: g3.o[0],
            kd: g3.k[0],
            pd: g3.p[0],
            cin: g3.cin,
            cout: g3.cout,
        };
        Some((g2, planes))
    }

    /// The input plane image `b`, channel `ci` of the 2-D view reads, `None` for zeros.
    #[inline]
    fn input(&self, b: usize, ci: usize) -> Option<usize> {
        let (nb, z) = (b / self.dout, b % self.dout);
        let (a, c) = (ci / self.cin, ci % self.cin);
        let iz = (z + a).checked_sub(self.pd).filter(|&iz| iz < self.d)?;
        Some((nb * self.cin + c) * self.d + iz)
    }

    /// The output plane of image `b`, channel `co` of the 2-D view.
    #[inline]
    fn output(&self, b: usize, co: usize) -> usize {
        let (nb, z) = (b / self.dout, b % self.dout);
        (nb * self.cout + co) * self.dout + z
    }
}

/// Weights `w [Cout, Cin, kd, kh, kw]` of a 3-D convolution as the 2-D view's of
/// [`Planes::depth`]: `[Cout, kd * Cin, kh, kw]`, input channel `a * Cin + c`.
pub(crate) fn depth_weights(w: &[f32], cout: usize, cin: usize, k: [usize; 3]) -> Vec<f32> {
    let [kd, kh, kw] = k;
    let tap = kh * kw;
    let mut out = vec![0f32; cout * kd * cin * tap];
    for co in 0..cout {
        for c in 0..cin {
            for a in 0..kd {
                let src = &w[((co * cin + c) * kd + a) * tap..][..tap];
                out[((co * kd + a) * cin + c) * tap..][..tap].copy_from_slice(src);
            }
        }
    }
    out
}

/// `y = act(conv(x, w) + bias + residual)` for a stride-1 3-D convolution `g3` with the
/// weights of its 2-D view ([`depth_weights`] transformed for `ww.kind`): one 2-D Winograd
/// convolution over (H, W) whose channels are the (depth tap, channel) pairs, so each GEMM
/// sums over the depth taps as well (K = kd * Cin).
pub(crate) fn conv3(g3: &Geo, x: &[f32], ww: &WinoWeights, epi: Epi<'_>, y: &mut [f32]) {
    let (g2, planes) = Planes::depth(g3).expect("a stride-1 3-D convolution");
    let block = block_tiles(ww.kind, g2.cin, g2.cout, MAX_TILES);
    conv_planes(&g2, planes, x, ww, epi, y, block, Isa::detected())
}

/// [`conv_blocked`] on the planes `planes` (the 2-D view `g` of them).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv_planes(
    g: &Geo,
    planes: Planes,
    x: &[f32],
    ww: &WinoWeights,
    epi: Epi<'_>,
    y: &mut [f32],
    block: usize,
    isa: Isa,
) {
    assert!(ww.kind.fits(g) && ww.cin == g.cin && ww.cout == g.cout);
    let pl = planes;
    match ww.kind {
        Kind::F2x2 => run::<4, 2, 4, 2, F23, F23>(g, pl, x, &ww.u, epi, y, block, isa),
        Kind::F4x4 => run::<6, 4, 6, 4, F43, F43>(g, pl, x, &ww.u, epi, y, block, isa),
        Kind::F4W => run::<1, 1, 8, 4, Id, F45>(g, pl, x, &ww.u, epi, y, block, isa),
        Kind::F4H => run::<8, 4, 1, 1, F45, Id>(g, pl, x, &ww.u, epi, y, block, isa),
    }
}

#[allow(clippy::too_many_arguments)]
fn run<const AH: usize, const MH: usize, const AW: usize, const MW: usize, H, W>(
    g: &Geo,
    planes: Planes,
    x: &[f32],
    u: &[f32],
    epi: Epi<'_>,
    y: &mut [f32],
    block: usize,
    isa: Isa,
) where
    H: AxisT<AH, MH>,
    W: AxisT<AW, MW>,
{
    let (n, cin, cout) = (g.n, g.cin, g.cout);
    let [_, h, w] = g.i;
    let [_, ho, wo] = g.o;
    let (ph, pw) = (g.p[1] as isize, g.p[2]);
    let a2 = AH * AW;
    let (th, tw) = (ho.div_ceil(MH), wo.div_ceil(MW));
    // Padded input row: input columns -pw .. tw * MW + AW - MW - pw.
    let wp = tw * MW + AW - MW;
    let rows = n * th;
    if rows == 0 || cout == 0 {
        return;
    }
    // Every plane the views read or write lies inside x / y (and the residual).
    let nb = n / planes.dout;
    assert!(n == nb * planes.dout && cin == planes.kd * planes.cin && cout == planes.cout);
    let (x_len, y_len) = (nb * planes.cin * planes.d * h * w, n * cout * ho * wo);
    assert!(x.len() >= x_len && y.len() >= y_len);
    assert!(u.len() >= a2 * cout * cin);
    assert!(epi.bias.is_none_or(|b| b.len() >= cout));
    assert!(epi.res.is_none_or(|r| r.len() >= y_len));
    // Blocks of whole tile rows.
    let brows = block.div_ceil(tw).clamp(1, rows);
    let yp = SendPtr(y.as_mut_ptr());
    (0..rows.div_ceil(brows)).into_par_iter().for_each_init(
        || (Vec::new(), Vec::new(), Vec::new()),
        |(v, m, s): &mut (Vec<f32>, Vec<f32>, Vec<f32>), bi| {
            simd::with(
                isa,
                #[inline(always)]
                || {
                    let (r0, r1) = (bi * brows, ((bi + 1) * brows).min(rows));
                    let nt = (r1 - r0) * tw;
                    v.resize(a2 * cin * nt, 0.0);
                    m.resize(a2 * cout * nt, 0.0);
                    s.resize((AH * wp).max(MH * AW * tw + MH * tw * MW), 0.0);
                    // 1. input transform: V[xi, ci, t], one (channel, tile row) at a time
                    for ci in 0..cin {
                        for (rl, r) in (r0..r1).enumerate() {
                            let (b, ty) = (r / th, r % th);
                            // None: a depth tap outside the volume, read as zeros
                            let plane = planes.input(b, ci).map(|p| &x[p * h * w..][..h * w]);
                            // vertical, straight from the input rows: rt[a][pw + x] = sum_i BTh[a][i]
                            // x[iy0 + i][x], zero outside the input
                            let rt = &mut s[..AH * wp];
                            let iy0 = (ty * MH) as isize - ph;
                            let hi = (pw + w).min(wp);
                            for a in 0..AH {
                                let out = &mut rt[a * wp..(a + 1) * wp];
                                out[..pw.min(wp)].fill(0.0);
                                out[hi.max(pw)..].fill(0.0);
                                if hi <= pw {
                                    continue;
                                }
                                let out = &mut out[pw..hi];
                                let mut first = true;
                                for i in 0..AH {
                                    let c = H::AX.bt[a][i];
                                    let iy = iy0 + i as isize;
                                    let Some(plane) = plane else { break };
                                    if c == 0.0 || iy < 0 || iy >= h as isize {
                                        continue;
                                    }
                                    let src = &plane[iy as usize * w..][..hi - pw];
                                    if first {
                                        for (o, d) in out.iter_mut().zip(src) {
                                            *o = c * d;
                                        }
                                        first = false;
                                    } else {
                                        for (o, d) in out.iter_mut().zip(src) {
                                            *o += c * d;
                                        }
                                    }
                                }
                                if first {
                                    out.fill(0.0);
                                }
                            }
                            // horizontal: V[a, b][tx] = sum_j BTw[b][j] rt[a][tx * MW + j]
                            for a in 0..AH {
                                let ra = &rt[a * wp..(a + 1) * wp];
                                let base = (a * AW * cin + ci) * nt + rl * tw;
                                let mut tx = 0;
                                while tx + LANES <= tw {
                                    in_h::<AW, MW, LANES, W>(ra, tx, v, base, cin * nt);
                                    tx += LANES;
                                }
                                while tx < tw {
                                    in_h::<AW, MW, 1, W>(ra, tx, v, base, cin * nt);
                                    tx += 1;
                                }
                            }
                        }
                    }
                    // 2. one GEMM per position: M[xi] = U[xi] x V[xi]
                    for xi in 0..a2 {
                        // SAFETY: m holds a2 * cout * nt values, written at [xi * cout * nt, ..) with
                        // row stride nt; u and v are bounds-checked by gemm_raw.
                        unsafe {
                            super::gemm_raw(
                                m.as_mut_ptr().add(xi * cout * nt),
                                nt,
                                cout,
                                nt,
                                cin,
                                &u[xi * cout * cin..(xi + 1) * cout * cin],
                                &v[xi * cin * nt..(xi + 1) * cin * nt],
                                nt,
                                gemm::Parallelism::None,
                            )
                        };
                    }
                    // 3. inverse transform + epilogue, one (channel, tile row) at a time, straight
                    // into y
                    let yp = yp;
                    for co in 0..cout {
                        let bias = epi.bias.map_or(0.0, |b| b[co]);
                        for (rl, r) in (r0..r1).enumerate() {
                            let (b, ty) = (r / th, r % th);
                            let (t, orow) = s.split_at_mut(MH * AW * tw);
                            // vertical: t[p, bb][tx] = sum_a ATh[p][a] M[a, bb][tx]
                            for p in 0..MH {
                                for bb in 0..AW {
                                    let out = &mut t[(p * AW + bb) * tw..][..tw];
                                    out.fill(0.0);
                                    for a in 0..AH {
                                        let c = H::AX.at[p][a];
                                        if c != 0.0 {
                                            let src = &m
                                                [((a * AW + bb) * cout + co) * nt + rl * tw..]
                                                [..tw];
                                            for (o, d) in out.iter_mut().zip(src) {
                                                *o += c * d;
                                            }
                                        }
                                    }
                                }
                            }
                            // horizontal: orow[p][tx * MW + q] = bias + sum_bb ATw[q][bb] t[p, bb][tx]
                            let orow = &mut orow[..MH * tw * MW];
                            for p in 0..MH {
                                let tp = &t[p * AW * tw..(p + 1) * AW * tw];
                                let op = &mut orow[p * tw * MW..(p + 1) * tw * MW];
                                let mut tx = 0;
                                while tx + LANES <= tw {
                                    out_h::<AW, MW, LANES, W>(tp, tw, tx, bias, op);
                                    tx += LANES;
                                }
                                while tx < tw {
                                    out_h::<AW, MW, 1, W>(tp, tw, tx, bias, op);
                                    tx += 1;
                                }
                            }
                            // epilogue into the output rows
                            for p in 0..MH {
                                let oy = ty * MH + p;
                                if oy >= ho {
                                    break;
                                }
                                let o = (planes.output(b, co) * ho + oy) * wo;
                                let vals = &mut orow[p * tw * MW..][..wo];
                                if let Some(res) = epi.res {
                                    for (v, r) in vals.iter_mut().zip(&res[o..o + wo]) {
                                        *v += r;
                                    }
                                }
                                epi.act.apply_slice(vals);
                                // SAFETY: o + wo <= n * cout * ho * wo (asserted above); tile rows
                                // are disjoint and `planes.output` is one-to-one, so blocks
                                // write disjoint output rows.
                                unsafe {
                                    std::ptr::copy_nonoverlapping(vals.as_ptr(), yp.0.add(o), wo)
                                };
                            }
                        }
                    }
                },
            )
        },
    );
}

/// Tiles whose horizontal transforms run side by side (SIMD lanes).
const LANES: usize = 8;

/// The horizontal input transform of the `L` tiles from `tx` of one transformed row `ra`:
/// `v[base + bb * stride + tx + l] = sum_j BTw[bb][j] ra[(tx + l) * MW + j]`.
#[inline(always)]
fn in_h<const AW: usize, const MW: usize, const L: usize, W: AxisT<AW, MW>>(
    ra: &[f32],
    tx: usize,
    v: &mut [f32],
    base: usize,
    stride: usize,
) {
    let mut d = [[0f32; L]; AW];
    for (j, dj) in d.iter_mut().enumerate() {
        for (l, dv) in dj.iter_mut().enumerate() {
            *dv = ra[(tx + l) * MW + j];
        }
    }
    for bb in 0..AW {
        let mut acc = [0f32; L];
        for (j, dj) in d.iter().enumerate() {
            let c = W::AX.bt[bb][j];
            if c != 0.0 {
                for l in 0..L {
                    acc[l] += c * dj[l];
                }
            }
        }
        v[base + bb * stride + tx..][..L].copy_from_slice(&acc);
    }
}

/// The horizontal output transform of the `L` tiles from `tx`: `op[(tx + l) * MW + q] = bias +
/// sum_bb ATw[q][bb] tp[bb * tw + tx + l]`.
#[inline(always)]
fn out_h<const AW: usize, const MW: usize, const L: usize, W: AxisT<AW, MW>>(
    tp: &[f32],
    tw: usize,
    tx: usize,
    bias: f32,
    op: &mut [f32],
) {
    let mut d = [[0f32; L]; AW];
    for (bb, db) in d.iter_mut().enumerate() {
        db.copy_from_slice(&tp[bb * tw + tx..][..L]);
    }
    for q in 0..MW {
        let mut acc = [bias; L];
        for (bb, db) in d.iter().enumerate() {
            let c = W::AX.at[q][bb];
            if c != 0.0 {
                for l in 0..L {
                    acc[l] += c * db[l];
                }
            }
        }
        for (l, a) in acc.iter().enumerate() {
            op[(tx + l) * MW + q] = *a;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 1-D transforms compute the correlation exactly in f64 terms: checked on random
    /// values with a bound far below f32 rounding of the result.
    fn check_axis<const A: usize, const M: usize>(ax: &Axis<A, M>) {
        let mut rng = crate::ops::Rng::new(11);
        let r = ax.r;
        let d: Vec<f64> = (0..A).map(|_| rng.sym(1.0) as f64).collect();
        let k: Vec<f64> = (0..r).map(|_| rng.sym(1.0) as f64).collect();
        let gk: Vec<f64> = (0..A)
            .map(|j| (0..r).map(|l| ax.g[j][l] * k[l]).sum())
            .collect();
        let bd: Vec<f64> = (0..A)
            .map(|j| (0..A).map(|i| ax.bt[j][i] as f64 * d[i]).sum())
            .collect();
        for i in 0..M {
            let got: f64 = (0..A).map(|j| ax.at[i][j] as f64 * gk[j] * bd[j]).sum();
            let want: f64 = (0..r).map(|l| d[i + l] * k[l]).sum();
            assert!(
                (got - want).abs() < 1e-6,
                "F({M},{r}) output {i}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn axis_transforms_compute_the_correlation() {
        check_axis(&Id::AX);
        check_axis(&F23::AX);
        check_axis(&F43::AX);
        check_axis(&F45::AX);
        check_axis(&Axis::<6, 4>::new([0.0, 1.0, -1.0, 2.0, -2.0, 0.0]));
        check_axis(&Axis::<6, 2>::new([0.0, 1.0, -1.0, 2.0, -2.0, 0.0]));
    }

    /// The F(2,3) matrices are the textbook ones up to the sign of each point's row.
    #[test]
    fn f23_is_the_textbook_transform() {
        let bt = F23::AX.bt;
        let want = [
            [1.0, 0.0, -1.0, 0.0],
            [0.0, 1.0, 1.0, 0.0],
            [0.0, -1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0, -1.0],
        ];
        for j in 0..4 {
            let s = if bt[j] == want[j] { 1.0 } else { -1.0 };
            assert_eq!(bt[j].map(|v| v * s), want[j], "row {j}");
        }
    }
}

#[cfg(test)]
mod drift {
    use super::*;
    use crate::Tensor;

    /// `act(conv(x, w) + bias + res)` in f64 (the activation on the f64 sum).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn naive(
        x: &Tensor,
        w: &Tensor,
        p: (usize, usize),
        bias: Option<&[f32]>,
        res: Option<&[f32]>,
        act: Act,
    ) -> Vec<f64> {
        let (n, cin, h, wd) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
        let (cout, kh, kw) = (w.shape[0], w.shape[2], w.shape[3]);
        let (ho, wo) = (h + 2 * p.0 - kh + 1, wd + 2 * p.1 - kw + 1);
        let mut y = vec![0f64; n * cout * ho * wo];
        for b in 0..n {
            for o in 0..cout {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let mut acc = bias.map_or(0.0, |b| b[o] as f64);
                        for c in 0..cin {
                            for u in 0..kh {
                                for v in 0..kw {
                                    let iy = (oy + u) as isize - p.0 as isize;
                                    let ix = (ox + v) as isize - p.1 as isize;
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
                        let i = ((b * cout + o) * ho + oy) * wo + ox;
                        if let Some(r) = res {
                            acc += r[i] as f64;
                        }
                        y[i] = match act {
                            Act::None => acc,
                            Act::Relu => acc.max(0.0),
                            Act::LeakyRelu(a) => {
                                if acc >= 0.0 {
                                    acc
                                } else {
                                    acc * a as f64
                                }
                            }
                            Act::Tanh => acc.tanh(),
                            Act::Sigmoid => 1.0 / (1.0 + (-acc).exp()),
                            Act::Mish => acc * (1.0 + acc.exp()).ln().tanh(),
                        };
                    }
                }
            }
        }
        y
    }

    /// max |got - want| / max(1, max |want|).
    pub(super) fn err(got: &[f32], want: &[f64]) -> f64 {
        let m = want.iter().fold(1f64, |m, v| m.max(v.abs()));
        got.iter()
            .zip(want)
            .fold(0f64, |e, (g, w)| e.max((*g as f64 - w).abs()))
            / m
    }

    /// Print the f32 error of the direct path and of every transform against f64 at a few
    /// sizes (`cargo test --release --lib winograd::drift -- --ignored --nocapture`): where
    /// the bounds of the tests come from.
    #[test]
    #[ignore = "measurement: prints the drift table"]
    fn print_drift() {
        use crate::ops::harness::run_cpu;
        let mut rng = crate::ops::Rng::new(5);
        for &(cin, cout, h, w) in &[(5, 3, 7, 13), (32, 32, 31, 45), (128, 128, 24, 40)] {
            for kind in [Kind::F2x2, Kind::F4x4, Kind::F4W, Kind::F4H] {
                let (kh, kw) = kind.kernel();
                let p = (kh / 2, kw / 2);
                let x = rng.tensor(&[2, cin, h, w], 1.0);
                let sc = 1.0 / ((cin * kh * kw) as f32).sqrt();
                let wt = rng.tensor(&[cout, cin, kh, kw], sc);
                let op = crate::ops::Conv2d::new(1, 0).pad2(p.0, p.1);
                let direct = run_cpu(&op, &[&x, &wt]);
                let want = naive(&x, &wt, p, None, None, Act::None);
                let g =
                    super::super::conv_geo(&x.shape, &wt.shape, 4, [1; 3], [0, p.0, p.1]).unwrap();
                let ww = transform_weights(kind, &wt.data, cout, cin);
                let mut y = vec![0f32; want.len()];
                let e = Epi {
                    bias: None,
                    res: None,
                    act: Act::None,
                };
                conv(&g, &x.data, &ww, e, &mut y);
                println!(
                    "{kind:?} cin {cin} cout {cout} {h}x{w}: direct {:.2e} winograd {:.2e}",
                    err(&direct.data, &want),
                    err(&y, &want)
                );
            }
        }
        // F(4,3) point sets
        for pts in [
            [0.0, 1.0, -1.0, 2.0, -2.0, 0.0],
            [0.0, 1.0, -1.0, 0.5, -2.0, 0.0],
            [0.0, 1.0, -1.0, 0.5, -0.5, 0.0],
            [0.0, 1.0, -1.0, 2.0, -0.5, 0.0],
            [0.0, -1.0, 1.0, 0.5, 2.0, 0.0],
        ] {
            let ax = Axis::<6, 4>::new(pts);
            let (cin, cout, h, w) = (128usize, 64usize, 24usize, 40usize);
            let x = rng.tensor(&[1, cin, h, w], 1.0);
            let wt = rng.tensor(&[cout, cin, 3, 3], 1.0 / ((cin * 9) as f32).sqrt());
            let want = naive(&x, &wt, (1, 1), None, None, Act::None);
            // the transform along both axes in f32 like `run`, but with runtime matrices
            let mut worst = 0f64;
            let m = want.iter().fold(1f64, |m, v| m.max(v.abs()));
            for co in 0..cout {
                for ty in 0..h / 4 {
                    for tx in 0..w / 4 {
                        let mut acc = [[0f32; 4]; 4];
                        let mut mm = [[0f32; 6]; 6];
                        for ci in 0..cin {
                            let mut d = [[0f32; 6]; 6];
                            for i in 0..6 {
                                for j in 0..6 {
                                    let (iy, ix) =
                                        ((ty * 4 + i) as isize - 1, (tx * 4 + j) as isize - 1);
                                    if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w
                                    {
                                        d[i][j] = x.data[(ci * h + iy as usize) * w + ix as usize];
                                    }
                                }
                            }
                            let k = &wt.data[(co * cin + ci) * 9..][..9];
                            for a in 0..6 {
                                for b in 0..6 {
                                    let mut v = 0f32;
                                    let mut u = 0f64;
                                    for i in 0..6 {
                                        for j in 0..6 {
                                            v += ax.bt[a][i] * d[i][j] * ax.bt[b][j];
                                        }
                                    }
                                    for i in 0..3 {
                                        for j in 0..3 {
                                            u += ax.g[a][i] * k[i * 3 + j] as f64 * ax.g[b][j];
                                        }
                                    }
                                    mm[a][b] += v * u as f32;
                                }
                            }
                        }
                        for p in 0..4 {
                            for q in 0..4 {
                                for a in 0..6 {
                                    for b in 0..6 {
                                        acc[p][q] += ax.at[p][a] * mm[a][b] * ax.at[q][b];
                                    }
                                }
                                let o = (co * h + ty * 4 + p) * w + tx * 4 + q;
                                worst = worst.max((acc[p][q] as f64 - want[o]).abs() / m);
                            }
                        }
                    }
                }
            }
            println!("F(4,3) points {:?}: {worst:.2e}", &pts[..5]);
        }
    }
}

#[cfg(test)]
mod exact {
    use super::drift::{err, naive};
    use super::*;
    use crate::graph::{CompileOptions, Op};
    use crate::ops::harness::{run_cpu, Case};
    use crate::ops::Conv2d;
    use crate::Tensor;

    /// Bound on max|winograd - f64| / max(1, max|f64|). The direct path's f32 error at these
    /// sizes measured <= 2.5e-7 (`drift::print_drift`, cin 5: 1.2e-7 .. 2.4e-7); F(2x2,3x3)
    /// measured no worse than direct (1.7e-7), bound 4x direct; the alpha 6 and 8 transforms
    /// amplify rounding (F(4x4,3x3) 1.1e-6, F(4,5) 5.8e-7 at cin 5; 3.2e-6 / 2.1e-6 at
    /// cin 128), bound 16x direct.
    fn tol(kind: Kind) -> f64 {
        let direct = 2.5e-7;
        match kind {
            Kind::F2x2 => 4.0 * direct,
            _ => 16.0 * direct,
        }
    }

    /// Every transform against the f64 convolution at odd sizes (H 7, W 13 and 37, two images,
    /// 5 -> 3 channels), padding 0 and "same", with bias, residual and an activation, in one
    /// block and in blocks of one tile row (blocks across the image boundary), on the baseline
    /// and the AVX2 path (where the CPU has it): both within the bound, with the same bits.
    #[test]
    fn transforms_match_naive_f64_at_odd_sizes() {
        let mut rng = crate::ops::Rng::new(21);
        let (n, cin, cout, h) = (2, 5, 3, 7);
        // W 37: full groups of LANES tiles and a tail in every transform
        for (kind, w) in [Kind::F2x2, Kind::F4x4, Kind::F4W, Kind::F4H]
            .into_iter()
            .flat_map(|k| [(k, 13), (k, 37)])
        {
            let (kh, kw) = kind.kernel();
            for p in [(0, 0), (kh / 2, kw / 2)] {
                for (act, epi_on) in [
                    (Act::None, false),
                    (Act::Mish, true),
                    (Act::LeakyRelu(0.1), true),
                ] {
                    let (ho, wo) = (h + 2 * p.0 - kh + 1, w + 2 * p.1 - kw + 1);
                    let x = rng.tensor(&[n, cin, h, w], 1.0);
                    let wt = rng.tensor(&[cout, cin, kh, kw], 0.5);
                    let bias = rng.tensor(&[cout], 0.5);
                    let res = rng.tensor(&[n, cout, ho, wo], 1.0);
                    let (b, r) = if epi_on {
                        (Some(bias.data.as_slice()), Some(res.data.as_slice()))
                    } else {
                        (None, None)
                    };
                    let want = naive(&x, &wt, p, b, r, act);
                    let g = super::super::conv_geo(&x.shape, &wt.shape, 4, [1; 3], [0, p.0, p.1])
                        .unwrap();
                    let ww = transform_weights(kind, &wt.data, cout, cin);
                    for block in [1, 1000] {
                        let mut first: Option<Vec<f32>> = None;
                        for isa in Isa::available() {
                            let mut y = vec![f32::NAN; want.len()];
                            let e = Epi {
                                bias: b,
                                res: r,
                                act,
                            };
                            conv_blocked(&g, &x.data, &ww, e, &mut y, block, isa);
                            let e = err(&y, &want);
                            assert!(
                                e <= tol(kind),
                                "{kind:?} W {w} pad {p:?} {act:?} block {block} {isa:?}: \
                                 error {e:.2e} > {:.2e}",
                                tol(kind)
                            );
                            // the AVX2 path gives the baseline's bits
                            match &first {
                                None => first = Some(y),
                                Some(f) => assert!(
                                    f.iter().zip(&y).all(|(a, b)| a.to_bits() == b.to_bits()),
                                    "{kind:?} W {w} pad {p:?} {act:?} {isa:?}: other bits"
                                ),
                            }
                        }
                    }
                }
            }
        }
    }

    /// `act(conv3d(x, w) + bias + res)` in f64, stride 1, padding `p` on every axis: the
    /// 3-D convolution's own oracle with the epilogue applied after it.
    fn naive3(
        x: &Tensor,
        w: &Tensor,
        p: usize,
        bias: Option<&[f32]>,
        res: Option<&[f32]>,
        act: Act,
    ) -> Vec<f64> {
        let mut y = super::super::conv3d::tests::naive(x, w, 1, p);
        let plane = y.len() / (x.shape[0] * w.shape[0]);
        for (i, v) in y.iter_mut().enumerate() {
            *v += bias.map_or(0.0, |b| b[(i / plane) % w.shape[0]] as f64);
            *v += res.map_or(0.0, |r| r[i] as f64);
            if act == Act::Relu {
                *v = v.max(0.0);
            }
        }
        y
    }

    /// The 3-D path (F(2x2,3x3) on the 2-D view whose channels are the depth taps x channels,
    /// [`Planes::depth`]) against the f64 convolution at odd sizes (two volumes, D 5, H 7,
    /// W 13 and 37, 3 -> 5 channels), padding 1 ("same", zeros read for the depth taps outside
    /// the volume) and 0, with and without bias + residual + ReLU, in one block and in blocks
    /// of one tile row, on every code path this CPU has: within F(2x2)'s bound of the 2-D
    /// test, with the same bits on every path.
    #[test]
    fn conv3_matches_naive_f64_at_odd_sizes() {
        let mut rng = crate::ops::Rng::new(31);
        let (n, cin, cout, d, h) = (2, 3, 5, 5, 7);
        for w in [13, 37] {
            for p in [1, 0] {
                for epi_on in [false, true] {
                    let o = |i: usize| i + 2 * p - 2;
                    let x = rng.tensor(&[n, cin, d, h, w], 1.0);
                    let wt = rng.tensor(&[cout, cin, 3, 3, 3], 0.5);
                    let bias = rng.tensor(&[cout], 0.5);
                    let res = rng.tensor(&[n, cout, o(d), o(h), o(w)], 1.0);
                    let act = if epi_on { Act::Relu } else { Act::None };
                    let (b, r) = if epi_on {
                        (Some(bias.data.as_slice()), Some(res.data.as_slice()))
                    } else {
                        (None, None)
                    };
                    let want = naive3(&x, &wt, p, b, r, act);
                    let g3 =
                        super::super::conv_geo(&x.shape, &wt.shape, 5, [1; 3], [p; 3]).unwrap();
                    let (g2, planes) = Planes::depth(&g3).unwrap();
                    assert_eq!((g2.n, g2.cin), (n * o(d), 3 * cin));
                    let w2 = depth_weights(&wt.data, cout, cin, [3, 3, 3]);
                    let ww = transform_weights(Kind::F2x2, &w2, cout, 3 * cin);
                    for block in [1, 1000] {
                        let mut first: Option<Vec<f32>> = None;
                        for isa in Isa::available() {
                            let mut y = vec![f32::NAN; want.len()];
                            let e = Epi {
                                bias: b,
                                res: r,
                                act,
                            };
                            conv_planes(&g2, planes, &x.data, &ww, e, &mut y, block, isa);
                            let e = err(&y, &want);
                            assert!(
                                e <= tol(Kind::F2x2),
                                "W {w} pad {p} epilogue {epi_on} block {block} {isa:?}: \
                                 error {e:.2e} > {:.2e}",
                                tol(Kind::F2x2)
                            );
                            match &first {
                                None => first = Some(y),
                                Some(f) => assert!(
                                    f.iter().zip(&y).all(|(a, b)| a.to_bits() == b.to_bits()),
                                    "W {w} pad {p} {isa:?}: other bits"
                                ),
                            }
                        }
                    }
                }
            }
        }
    }

    /// The 3-D policy: stride-1 3x3x3 layers of 32+ channels take F(2x2) on their 2-D view;
    /// strided, 1x1x1 and narrower ones (the network's 8 -> 16, 16 -> 16, 32 -> 16, 16 -> 8)
    /// keep the direct path, and a compiled program runs the prepared weights (the op's own
    /// prepared run, bit for bit).
    #[test]
    fn policy_3d_and_prepared_run() {
        use crate::ops::Conv3d;
        let prep = |op: &Conv3d, x: &[usize], w: &[usize]| {
            let wt = Tensor::zeros(w);
            op.cpu_prepare(&[None, Some(&wt)], &[x, w])
                .and_then(|p| p.downcast_ref::<WinoWeights>().map(|ww| ww.kind))
        };
        let x = [1, 32, 5, 7, 9];
        assert_eq!(
            prep(&Conv3d::new(1, 1), &x, &[32, 32, 3, 3, 3]),
            Some(Kind::F2x2)
        );
        assert_eq!(
            prep(&Conv3d::new(1, 1), &x, &[64, 32, 3, 3, 3]),
            Some(Kind::F2x2)
        );
        assert_eq!(prep(&Conv3d::new(1, 1), &x, &[16, 32, 3, 3, 3]), None);
        assert_eq!(prep(&Conv3d::new(2, 1), &x, &[64, 32, 3, 3, 3]), None);
        assert_eq!(prep(&Conv3d::new(1, 0), &x, &[32, 32, 1, 1, 1]), None);
        assert_eq!(
            prep(&Conv3d::new(1, 1), &[1, 16, 5, 7, 9], &[16, 16, 3, 3, 3]),
            None
        );
        // the compiled program against the op's own prepared run and the direct path
        let op = Conv3d::new(1, 1).with_bias().with_residual().act(Act::Relu);
        let case = Case::new(op.clone())
            .input(&[1, 32, 5, 7, 9], 1.0)
            .constant(&[33, 32, 3, 3, 3], 0.1)
            .constant(&[33], 0.5)
            .input(&[1, 33, 5, 7, 9], 1.0);
        let (got, direct, by_hand) = compiled_direct_by_hand(&op, case, true);
        assert_eq!(got.data, by_hand.expect("a 32 -> 33 3x3x3 layer").data);
        assert_ne!(
            got.data, direct.data,
            "the Winograd path gave the direct bits"
        );
        let e = got
            .data
            .iter()
            .zip(&direct.data)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(e < 1e-4, "Winograd vs direct: {e:e}");
    }

    /// The policy: stride-1 3x3 layers of 32+ channels take F(2x2), or F(4x4) where the layer
    /// allows it (`Conv2d::allow_f4x4`), 1x5 / 5x1 layers of 32+ channels the 1-D F(4,5);
    /// strided, 7x7, 1x1 and narrower layers keep the direct path (no prepared data), allowed
    /// F(4x4) or not, and so do weights that are not graph constants.
    #[test]
    fn policy_takes_only_what_it_fits() {
        let prep = |op: &Conv2d, x: &[usize], w: &[usize]| {
            let wt = Tensor::zeros(w);
            op.cpu_prepare(&[None, Some(&wt)], &[x, w])
                .and_then(|p| p.downcast_ref::<WinoWeights>().map(|ww| ww.kind))
        };
        let x = [1, 64, 9, 11];
        assert_eq!(
            prep(&Conv2d::new(1, 1), &x, &[64, 64, 3, 3]),
            Some(Kind::F2x2)
        );
        assert_eq!(
            prep(&Conv2d::new(1, 0), &x, &[64, 64, 3, 3]),
            Some(Kind::F2x2)
        );
        assert_eq!(
            prep(&Conv2d::new(1, 1), &[1, 32, 9, 11], &[64, 32, 3, 3]),
            Some(Kind::F2x2)
        );
        assert_eq!(
            prep(&Conv2d::new(1, 1), &[1, 16, 9, 11], &[64, 16, 3, 3]),
            None
        );
        assert_eq!(prep(&Conv2d::new(1, 1), &x, &[16, 64, 3, 3]), None);
        let x32 = [1, 32, 9, 11];
        assert_eq!(
            prep(&Conv2d::new(1, 0).pad2(0, 2), &x32, &[32, 32, 1, 5]),
            Some(Kind::F4W)
        );
        assert_eq!(
            prep(&Conv2d::new(1, 0).pad2(2, 0), &x32, &[32, 32, 5, 1]),
            Some(Kind::F4H)
        );
        assert_eq!(
            prep(
                &Conv2d::new(1, 0).pad2(0, 2),
                &[1, 16, 9, 11],
                &[32, 16, 1, 5]
            ),
            None
        );
        let f4 = Conv2d::new(1, 1).allow_f4x4();
        assert_eq!(prep(&f4, &x, &[64, 64, 3, 3]), Some(Kind::F4x4));
        assert_eq!(prep(&f4, &x, &[127, 64, 3, 3]), Some(Kind::F4x4));
        assert_eq!(prep(&f4, &x, &[32, 64, 3, 3]), Some(Kind::F4x4));
        assert_eq!(prep(&f4, &x, &[16, 64, 3, 3]), None);
        assert_eq!(
            prep(&Conv2d::new(2, 1).allow_f4x4(), &x, &[64, 64, 3, 3]),
            None
        );
        assert_eq!(
            prep(
                &Conv2d::new(1, 0).pad2(0, 2).allow_f4x4(),
                &x32,
                &[32, 32, 1, 5]
            ),
            Some(Kind::F4W)
        );
        assert_eq!(prep(&Conv2d::new(2, 1), &x, &[64, 64, 3, 3]), None);
        assert_eq!(prep(&Conv2d::new(1, 3), &x, &[64, 64, 7, 7]), None);
        assert_eq!(prep(&Conv2d::new(1, 0), &x, &[64, 64, 1, 1]), None);
        assert_eq!(
            prep(&Conv2d::new(2, 0).pad2(0, 2), &x32, &[32, 32, 1, 5]),
            None
        );
        let w = [64, 64, 3, 3];
        assert!(Conv2d::new(1, 1)
            .cpu_prepare(&[None, None], &[&x, &w])
            .is_none());
    }

    /// In the network, exactly the update blocks' convolutions allow F(4x4) (the layers whose
    /// measured drift fits, module docs), and at least their five 3x3 layers of 32+ channels
    /// per block take it; every other convolution keeps the F(2x2) / F(4,5) / direct policy.
    #[test]
    fn only_the_update_blocks_take_f4x4() {
        let m = crate::model::Model::build(
            &crate::weights::Weights::seeded(),
            80,
            144,
            &Default::default(),
        )
        .unwrap();
        let g = &m.graph;
        let (mut allowed, mut taken) = (0, 0);
        for node in g.nodes.iter().filter(|n| n.op.kind() == "conv2d") {
            let f4 = format!("{:?}", node.op).contains("f4x4: true");
            assert_eq!(
                f4,
                node.name.contains(".update_block_stair"),
                "{}",
                node.name
            );
            let shape = |i: usize| g.tensors[node.inputs[i].idx()].shape.clone();
            let geo = super::super::conv_geo(&shape(0), &shape(1), 4, [1; 3], [0, 1, 1]);
            if f4 {
                allowed += 1;
                let kind = geo.ok().and_then(|g| choose(&g, true));
                taken += (kind == Some(Kind::F4x4)) as usize;
            }
        }
        assert!(
            allowed > 0 && taken >= 2 * 5,
            "{allowed} allowed, {taken} take F(4x4)"
        );
    }

    /// The one-node program `case` of `op` compiled for the CPU with `prepare`: its output,
    /// the op's direct run, and the op's own prepare + prepared run (`None` where it prepares
    /// nothing), all on the program's inputs.
    fn compiled_direct_by_hand<O: Op + Clone + 'static>(
        op: &O,
        case: Case,
        prepare: bool,
    ) -> (Tensor, Tensor, Option<Tensor>) {
        let b = case.build(3).unwrap();
        let opts = CompileOptions {
            cpu_prepare: prepare,
            ..Default::default()
        };
        let mut p = b.program(&crate::graph::Backend::Cpu, opts).unwrap();
        p.run().unwrap();
        let got = p.read(b.outputs[0]).unwrap();
        // the same inputs by hand
        let node = &b.graph.nodes[0];
        let (ins, is_const): (Vec<Tensor>, Vec<bool>) = node
            .inputs
            .iter()
            .map(|&i| match &b.graph.tensors[i.idx()].kind {
                crate::graph::TensorKind::Constant(c) => ((**c).clone(), true),
                _ => (
                    b.values.iter().find(|(id, _)| *id == i).unwrap().1.clone(),
                    false,
                ),
            })
            .unzip();
        let refs: Vec<&Tensor> = ins.iter().collect();
        let direct = run_cpu(op, &refs);
        let shapes: Vec<&[usize]> = ins.iter().map(|t| t.shape.as_slice()).collect();
        let consts: Vec<Option<&Tensor>> = ins
            .iter()
            .zip(&is_const)
            .map(|(t, &c)| c.then_some(t))
            .collect();
        let by_hand = op.cpu_prepare(&consts, &shapes).map(|pr| {
            let mut out = vec![Tensor::zeros(&got.shape)];
            op.cpu_prepared(&refs, &pr, &mut out);
            out.remove(0)
        });
        (got, direct, by_hand)
    }

    /// A compiled CPU program runs the prepared (transformed) weights: bit for bit the op's
    /// own prepare + prepared run, and not the direct path's bits; with `cpu_prepare: false`
    /// (and for a strided layer either way) bit for bit the direct path.
    #[test]
    fn compiled_program_runs_the_prepared_weights() {
        let run = |op: Conv2d, w: &[usize], prepare: bool| {
            let case = Case::new(op.clone())
                .input(&[2, 64, 11, 9], 1.0)
                .constant(w, 0.3)
                .constant(&[w[0]], 0.5);
            compiled_direct_by_hand(&op, case, prepare)
        };
        let op = Conv2d::new(1, 1).with_bias().act(Act::Relu);
        let (got, direct, by_hand) = run(op.clone(), &[65, 64, 3, 3], true);
        assert_eq!(
            got.data,
            by_hand.expect("a 3x3 64->65 layer is prepared").data
        );
        assert_ne!(
            got.data, direct.data,
            "the Winograd path gave the direct path's bits"
        );
        let (got, direct, _) = run(op, &[65, 64, 3, 3], false);
        assert_eq!(got.data, direct.data);
        for prepare in [true, false] {
            let (got, direct, by_hand) =
                run(Conv2d::new(2, 1).with_bias(), &[65, 64, 3, 3], prepare);
            assert!(by_hand.is_none());
            assert_eq!(got.data, direct.data);
        }
    }
}

#[cfg(test)]
mod speed {
    use super::*;

    /// Times the direct path and every transform that fits at the network's 2-D shapes, each
    /// transform on every code path this CPU has (baseline, AVX2), in one run, medians of 5
    /// (`cargo test --release --lib winograd::speed -- --ignored --nocapture`; `BICMP_SHAPES=
    /// 64,32` keeps the shapes whose Cin,Cout start so, `BICMP_MAX_TILES=N` another cap on the
    /// tiles per block): where the policy's numbers come from. A measurement, not a test.
    #[test]
    #[ignore = "measurement: prints timings"]
    fn print_speed() {
        let mut rng = crate::ops::Rng::new(9);
        // The stride-1 3x3 / 1x5 / 5x1 geometries of the network at 480x640 with the most
        // time, then narrow ones.
        let shapes: &[(usize, usize, usize, usize, (usize, usize))] = &[
            (384, 256, 120, 160, (1, 5)),
            (384, 256, 120, 160, (5, 1)),
            (256, 192, 120, 160, (3, 3)),
            (128, 256, 120, 160, (3, 3)),
            (384, 128, 120, 160, (1, 5)),
            (384, 128, 120, 160, (5, 1)),
            (256, 128, 120, 160, (3, 3)),
            (128, 128, 120, 160, (3, 3)),
            (64, 64, 480, 640, (3, 3)),
            (32, 32, 480, 640, (3, 3)),
            (64, 32, 480, 640, (3, 3)),
            (64, 64, 240, 320, (3, 3)),
            (128, 64, 240, 320, (3, 3)),
            (256, 256, 60, 80, (3, 3)),
            (512, 256, 60, 80, (3, 3)),
            (384, 256, 60, 80, (1, 5)),
            (384, 128, 60, 80, (5, 1)),
            (128, 256, 60, 80, (3, 3)),
            (512, 512, 30, 40, (3, 3)),
            (16, 16, 480, 640, (3, 3)),
        ];
        let only = std::env::var("BICMP_SHAPES").ok();
        for &(cin, cout, h, w, k) in shapes {
            if only
                .as_ref()
                .is_some_and(|o| !format!("{cin},{cout},{h}").starts_with(o.as_str()))
            {
                continue;
            }
            let p = (k.0 / 2, k.1 / 2);
            let x = rng.tensor(&[1, cin, h, w], 1.0);
            let wt = rng.tensor(&[cout, cin, k.0, k.1], 0.1);
            let g = super::super::conv_geo(&x.shape, &wt.shape, 4, [1; 3], [0, p.0, p.1]).unwrap();
            let mut y = vec![0f32; cout * g.out_vox()];
            let time = |f: &mut dyn FnMut()| {
                f();
                let mut t: Vec<f64> = (0..5)
                    .map(|_| {
                        let t0 = std::time::Instant::now();
                        f();
                        t0.elapsed().as_secs_f64() * 1e3
                    })
                    .collect();
                t.sort_by(|a, b| a.partial_cmp(b).unwrap());
                t[2]
            };
            let direct = time(&mut || super::super::conv_cpu(&g, &x.data, &wt.data, &mut y));
            let mut line = format!(
                "{cin}->{cout} {}x{} @{h}x{w}: direct {direct:.1} ms",
                k.0, k.1
            );
            for kind in [Kind::F2x2, Kind::F4x4, Kind::F4W, Kind::F4H] {
                if !kind.fits(&g) {
                    continue;
                }
                let ww = transform_weights(kind, &wt.data, cout, cin);
                let e = Epi {
                    bias: None,
                    res: None,
                    act: Act::None,
                };
                // BICMP_MAX_TILES: another cap on the tiles per block
                let max_tiles = std::env::var("BICMP_MAX_TILES")
                    .ok()
                    .and_then(|v| v.parse().ok())
                    .unwrap_or(MAX_TILES);
                let block = block_tiles(kind, cin, cout, max_tiles);
                for isa in Isa::available() {
                    let t = time(&mut || conv_blocked(&g, &x.data, &ww, e, &mut y, block, isa));
                    line += &format!(", {kind:?} {isa:?} {t:.1} ms ({:.2}x)", direct / t);
                }
            }
            println!("{line}");
        }
    }
}
