//! Operations. One file per op (family; the convolutions are one family in [`conv`]):
//! parameters, shape rule, CPU implementation, GPU dispatch and tests against the CPU through
//! the shared [`harness`]; the benchmark cases at the network's shapes are one registry,
//! [`cases`].

pub mod attention3d;
pub mod cases;
pub mod cast;
pub mod concat;
pub mod conv;
pub mod convex;
pub mod elementwise;
#[cfg(test)]
mod f16_tests;
pub mod gru;
pub mod gwc;
pub mod harness;
pub mod lookup;
pub mod norm;
pub mod permute;
pub mod resize;
pub mod simd;
pub mod softmax;

pub use attention3d::WindowAttention3d;
pub use cast::Cast;
pub use concat::{Concat, Slice};
pub use conv::{Conv2d, Conv3d, ConvTranspose3d};
pub use convex::ConvexUp;
pub use elementwise::{Affine, BinOp, Binary, Unary};
pub use gru::{GruRh, GruUpdate};
pub use gwc::Gwc;
pub use lookup::{DispPyramid, Lookup};
pub use norm::{fold_bn, BatchNorm, InstanceNorm};
pub use permute::Permute;
pub use resize::{AvgPool2, BilinearAC, Upsample2Nearest};
pub use softmax::{ChannelSoftmax, SoftmaxWeightedSum};

/// Activations used by the network (applied in conv epilogues and as standalone ops).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Act {
    None,
    Relu,
    /// LeakyReLU with the given negative slope (0.1 in the adapters / concentration net).
    LeakyRelu(f32),
    /// `x * tanh(softplus(x))`, PyTorch softplus with threshold 20.
    Mish,
    Tanh,
    Sigmoid,
}

impl Act {
    /// The names of the activation codes in the shaders (`const ACT_*` in common.wgsl, which
    /// `activate()` switches on). The shader preprocessor injects [`Act::code`]'s values into
    /// those lines, so Rust and WGSL cannot drift apart.
    pub const WGSL_CONSTS: [(&'static str, Act); 6] = [
        ("ACT_NONE", Act::None),
        ("ACT_RELU", Act::Relu),
        ("ACT_LEAKY_RELU", Act::LeakyRelu(0.0)),
        ("ACT_MISH", Act::Mish),
        ("ACT_TANH", Act::Tanh),
        ("ACT_SIGMOID", Act::Sigmoid),
    ];

    /// The code passed to the shaders' `activate()` (see [`Act::WGSL_CONSTS`]).
    pub fn code(self) -> u32 {
        match self {
            Act::None => 0,
            Act::Relu => 1,
            Act::LeakyRelu(_) => 2,
            Act::Mish => 3,
            Act::Tanh => 4,
            Act::Sigmoid => 5,
        }
    }
    pub fn alpha(self) -> f32 {
        match self {
            Act::LeakyRelu(a) => a,
            _ => 0.0,
        }
    }
    /// The CPU reference (float32 results; transcendental functions evaluated in f64).
    #[inline]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Act::None => x,
            Act::Relu => x.max(0.0),
            Act::LeakyRelu(a) => {
                if x >= 0.0 {
                    x
                } else {
                    x * a
                }
            }
            Act::Mish => {
                // x * tanh(softplus(x)) with one exp: tanh(ln(1 + e)) = n / (n + 2),
                // n = e (e + 2), e = exp(x); softplus(x) = x above the threshold 20, where
                // tanh(x) rounds to 1 in f32.
                // Branch-free (both sides computed, one selected) so that a loop of it
                // vectorises: `exp_f64` is plain arithmetic, not a libm call.
                let xd = x as f64;
                let e = exp_f64(xd.min(20.0));
                let n = e * (e + 2.0);
                let m = (xd * (n / (n + 2.0))) as f32;
                if x > 20.0 {
                    x
                } else {
                    m
                }
            }
            Act::Tanh => tanh_f64(x as f64) as f32,
            // exp_f64 clamps its argument: sigmoid(-800) is then 1 / (1 + e^708), 0 in f32
            // as the true value is
            Act::Sigmoid => (1.0 / (1.0 + exp_f64(-(x as f64)))) as f32,
        }
    }
    /// `apply` over a slice, with the activation chosen once outside the loop so that the
    /// piecewise-linear ones compile to branch-free vector code (a sign branch per value
    /// mispredicts on real data: ~10x slower), and the transcendental ones to vector code
    /// too (`exp_f64` is plain arithmetic). Same results as `apply`. Always inlined, so that
    /// inside [`simd::with`] it runs at that path's vector width.
    #[inline(always)]
    pub fn apply_slice(self, y: &mut [f32]) {
        match self {
            Act::None => {}
            Act::Relu => y.iter_mut().for_each(|v| *v = v.max(0.0)),
            Act::LeakyRelu(a) => y.iter_mut().for_each(|v| {
                let x = *v;
                *v = if x >= 0.0 { x } else { x * a };
            }),
            Act::Mish => y.iter_mut().for_each(|v| *v = Act::Mish.apply(*v)),
            Act::Tanh => y.iter_mut().for_each(|v| *v = Act::Tanh.apply(*v)),
            Act::Sigmoid => y.iter_mut().for_each(|v| *v = Act::Sigmoid.apply(*v)),
        }
    }
}

/// `e^x` in f64 with plain arithmetic (no libm call, no branch: it vectorises), within 2 f64
/// ulps of the correctly rounded value for `x` in [-708, 709] (test `exp_f64_is_exp`);
/// below that it gives a tiny positive value instead of 0 or a subnormal, above it a large
/// finite one instead of infinity (its callers clamp the argument first).
///
/// `x = k ln 2 + r`, `|r| <= ln 2 / 2` (Cody-Waite: `ln 2` in two parts, so `r` is exact to
/// f64 rounding), `e^r` by its Taylor polynomial of degree 13 (truncation below 1e-17
/// relative), times `2^k` made from its exponent bits.
#[inline(always)]
pub fn exp_f64(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    // ln 2 = LN2_HI + LN2_LO, LN2_HI with its low 20 bits zero (k * LN2_HI is exact)
    const LN2_HI: f64 = 6.931_471_803_691_238_2e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    // 1.5 * 2^52: adding it rounds to an integer (nearest, ties to even), in the low bits
    const SHIFTER: f64 = 6_755_399_441_055_744.0;
    let x = x.clamp(-708.0, 709.0);
    let t = x * LOG2E + SHIFTER;
    let k = t - SHIFTER;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    // Horner, 1/13! .. 1/1!, 1
    const C: [f64; 14] = [
        1.0 / 6_227_020_800.0,
        1.0 / 479_001_600.0,
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5_040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ];
    let mut p = C[0];
    for &c in &C[1..] {
        p = p * r + c;
    }
    // 2^k: k in [-1022, 1023] after the clamp, a normal f64
    let ki = (t.to_bits() as i64).wrapping_sub(SHIFTER.to_bits() as i64);
    let scale = f64::from_bits(((ki + 1023) as u64) << 52);
    p * scale
}

/// `tanh(x)` in f64 with plain arithmetic (no libm call, no branch: it vectorises), within
/// 1e-14 relative of libm's everywhere (test `tanh_and_sigmoid_match_libm`), far below f32
/// rounding: its callers round to f32.
///
/// `|x| < TANH_SMALL`: the odd Taylor polynomial to `x^9` (the next term is below 1e-17
/// relative there); above it `1 - 2 / (e^{2|x|} + 1)` (no cancellation left that matters:
/// the absolute error ~3e-16 is under 1e-14 relative at `|x| >= TANH_SMALL`), the sign put
/// back last. `e^{2|x|}` saturates through `exp_f64`'s clamp, giving 1; NaN stays NaN.
#[inline(always)]
pub fn tanh_f64(x: f64) -> f64 {
    const TANH_SMALL: f64 = 0.03;
    let a = x.abs();
    let a2 = a * a;
    let small = a
        * (1.0
            + a2 * (-1.0 / 3.0 + a2 * (2.0 / 15.0 + a2 * (-17.0 / 315.0 + a2 * (62.0 / 2835.0)))));
    let big = 1.0 - 2.0 / (exp_f64(2.0 * a) + 1.0);
    let t = if a < TANH_SMALL { small } else { big };
    t.copysign(x)
}

/// Small deterministic generator (splitmix64) for test inputs and benchmarks.
#[derive(Clone, Debug)]
pub struct Rng(pub u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
    /// Uniform in [-a, a).
    pub fn sym(&mut self, a: f32) -> f32 {
        (2.0 * self.uniform() - 1.0) * a
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
    pub fn tensor(&mut self, shape: &[usize], a: f32) -> crate::Tensor {
        let n: usize = shape.iter().product();
        crate::Tensor {
            shape: shape.to_vec(),
            data: (0..n).map(|_| self.sym(a)).collect(),
        }
    }
}

/// Check helper for `Op::infer`: `shape` must have `rank` dimensions.
pub fn want_rank(what: &str, shape: &[usize], rank: usize) -> Result<(), String> {
    if shape.len() != rank {
        return Err(format!(
            "{what} must have {rank} dimensions, got {}",
            crate::tensor::shape_str(shape)
        ));
    }
    Ok(())
}

#[cfg(test)]
mod act_tests {
    use super::*;

    /// `exp_f64` against libm's `exp` over the clamped range, within 2 f64 ulps (relative
    /// 4.5e-16): random arguments in [-708, 709], the ends, and the range Mish uses.
    #[test]
    fn exp_f64_is_exp() {
        let mut rng = Rng::new(17);
        let mut xs: Vec<f64> = (0..200_000)
            .map(|_| rng.uniform() as f64 * 1417.0 - 708.0)
            .collect();
        xs.extend((0..200_000).map(|_| rng.sym(30.0) as f64));
        xs.extend([-708.0, 709.0, 0.0, -0.0, 1e-300, -1e-300, 0.5, -0.5]);
        let mut worst = 0f64;
        for x in xs {
            let (got, want) = (exp_f64(x), x.exp());
            let rel = ((got - want) / want).abs();
            worst = worst.max(rel);
            assert!(
                rel <= 4.5e-16,
                "exp({x:e}): {got:e} vs {want:e} (rel {rel:.2e})"
            );
        }
        eprintln!("exp_f64: worst relative error {worst:.2e}");
        // the clamp: finite, positive, monotone at the ends
        assert!(exp_f64(-1e6) > 0.0 && exp_f64(-1e6) <= exp_f64(-708.0));
        assert!(exp_f64(1e6).is_finite());
    }

    /// How many of `xs` give other bits in `got` than in `want`; asserts that each of those is
    /// within one f32 ulp of `want`.
    fn differing_within_an_ulp(
        xs: &[f32],
        got: impl Fn(f32) -> f32,
        want: impl Fn(f32) -> f32,
    ) -> usize {
        let mut differ = 0;
        for &x in xs {
            let (g, w) = (got(x), want(x));
            if g.to_bits() != w.to_bits() {
                differ += 1;
                let ulp = (w.abs().max(f32::MIN_POSITIVE) * f32::EPSILON) as f64;
                assert!(
                    ((g - w) as f64).abs() <= ulp,
                    "f({x:e}) = {g:e}, want {w:e}"
                );
            }
        }
        differ
    }

    /// Tanh and sigmoid through `tanh_f64` / `exp_f64` against libm's f64 functions: within
    /// 1e-14 relative in f64, and the f32 results within one f32 ulp of libm's rounded to f32
    /// (the same bits but where the f64 value lies within ~1e-14 of an f32 rounding
    /// boundary: none of the 400,013 here, bounded at 1 in 100,000), on random inputs of
    /// every magnitude, the special values, and through `apply_slice` the same bits as
    /// `apply`.
    #[test]
    fn tanh_and_sigmoid_match_libm() {
        let mut rng = Rng::new(29);
        let mut xs: Vec<f32> = (0..200_000).map(|_| rng.sym(25.0)).collect();
        // every magnitude from 1e-30 to 1e30, both signs
        xs.extend((0..200_000).map(|_| {
            let m = 10f32.powf(rng.sym(30.0));
            if rng.uniform() < 0.5 {
                -m
            } else {
                m
            }
        }));
        xs.extend([
            0.0,
            -0.0,
            0.03,
            -0.03,
            0.029_999,
            f32::MIN_POSITIVE,
            1e-45,
            -800.0,
            800.0,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ]);
        for x in [
            0.0f64, -0.0, 1e-300, 0.029_999, 0.03, 0.5, 3.0, 19.0, 300.0, 1e300,
        ] {
            for x in [x, -x] {
                let (t, want) = (tanh_f64(x), x.tanh());
                assert!((t - want).abs() <= 1e-14 * want.abs(), "tanh({x:e}): {t:e}");
                assert_eq!(t.to_bits() >> 63, want.to_bits() >> 63, "tanh({x:e}) sign");
                let (s, want) = (1.0 / (1.0 + exp_f64(-x)), 1.0 / (1.0 + (-x).exp()));
                // (below 1e-300 absolute: sigmoid(-1e300) is 1e-308 through the clamp, 0 in
                // libm, 0 either way in f32)
                assert!(
                    (s - want).abs() <= 1e-14 * want + 1e-300,
                    "sigmoid({x:e}): {s:e}"
                );
            }
        }
        assert!(tanh_f64(f64::NAN).is_nan() && Act::Sigmoid.apply(f32::NAN).is_nan());
        for (act, libm) in [
            (Act::Tanh, (|x: f64| x.tanh()) as fn(f64) -> f64),
            (Act::Sigmoid, |x: f64| 1.0 / (1.0 + (-x).exp())),
        ] {
            let differ = differing_within_an_ulp(&xs, |x| act.apply(x), |x| libm(x as f64) as f32);
            // measured: none of the 400,013 differ (so the CPU outputs kept their bytes)
            eprintln!(
                "{act:?}: {differ} of {} differ from libm's, rounded to f32",
                xs.len()
            );
            assert!(differ * 100_000 < xs.len(), "{act:?}: {differ} differ");
            let mut y = xs.clone();
            act.apply_slice(&mut y);
            for (x, v) in xs.iter().zip(&y) {
                assert_eq!(v.to_bits(), act.apply(*x).to_bits(), "{act:?}({x:e})");
            }
        }
    }

    /// Mish with `exp_f64` against the f64 formula `x tanh(ln_1p(e^x))` rounded to
    /// f32: within one f32 ulp everywhere (the same value but where the f64 result lies
    /// within ~1e-15 of an f32 rounding boundary), on random f32 inputs in [-60, 60], values
    /// near the threshold 20, tiny and huge ones, and through `apply_slice` the same bits as
    /// `apply`.
    #[test]
    fn mish_matches_the_f64_formula() {
        let mut rng = Rng::new(23);
        let mut xs: Vec<f32> = (0..400_000).map(|_| rng.sym(60.0)).collect();
        xs.extend([
            0.0, -0.0, 19.999, 20.0, 20.001, -20.0, 1e-30, -1e-30, 1e30, -1e30, -800.0, 800.0,
        ]);
        let differ = differing_within_an_ulp(
            &xs,
            |x| Act::Mish.apply(x),
            |x| {
                let xd = x as f64;
                if x > 20.0 {
                    x
                } else {
                    (xd * xd.exp().ln_1p().tanh()) as f32
                }
            },
        );
        assert!(differ * 1000 < xs.len(), "{differ} of {} differ", xs.len());
        let mut y = xs.clone();
        Act::Mish.apply_slice(&mut y);
        for (x, v) in xs.iter().zip(&y) {
            assert_eq!(v.to_bits(), Act::Mish.apply(*x).to_bits(), "{x:e}");
        }
    }
}
