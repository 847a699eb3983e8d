//! The CPU code path of the hot non-GEMM loops, chosen at run time.
//!
//! The crate compiles for the target's baseline (x86-64: SSE2, 4 f32 lanes); the `gemm` crate
//! dispatches its own kernels. The loops around the GEMMs (the Winograd transforms and
//! epilogue, instance norm, the convolution epilogue, the activations) run through [`with`],
//! which calls them compiled for AVX-512 (F, VL, BW, DQ: 16 f32 lanes) where the CPU has it,
//! else for AVX2 + FMA (8 f32 lanes) when the CPU has both (`is_x86_feature_detected!`,
//! checked once), and as compiled otherwise.
//!
//! **Same bits on both paths.** The two paths run the same Rust code: only the vector width
//! the compiler may use differs. Rust never contracts `a * b + c` into a fused multiply-add
//! (LLVM fuses only with fast-math flags, which Rust does not set) and never reassociates a
//! float sum, so every value is computed by the same operations in the same order on both
//! paths: the direct convolution path stays bit for bit what it was, and so does the Winograd
//! path. The tests hold that ([`tests`] here, and each kernel's own against its f64 reference
//! on both paths).

/// A code path of the hot CPU loops.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// The target's baseline (x86-64: SSE2).
    Baseline,
    /// AVX2 and FMA (x86 / x86-64 CPUs that have both).
    Avx2Fma,
    /// AVX-512 F, VL, BW and DQ besides AVX2 and FMA (x86 / x86-64 CPUs that have them all).
    Avx512,
}

impl Isa {
    /// The best path this CPU runs (detected once).
    pub fn detected() -> Isa {
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        {
            use std::sync::OnceLock;
            static ISA: OnceLock<Isa> = OnceLock::new();
            *ISA.get_or_init(|| {
                let avx2 = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
                let avx512 = is_x86_feature_detected!("avx512f")
                    && is_x86_feature_detected!("avx512vl")
                    && is_x86_feature_detected!("avx512bw")
                    && is_x86_feature_detected!("avx512dq");
                match (avx2, avx512) {
                    (true, true) => Isa::Avx512,
                    (true, false) => Isa::Avx2Fma,
                    _ => Isa::Baseline,
                }
            })
        }
        #[cfg(not(any(target_arch = "x86", target_arch = "x86_64")))]
        {
            Isa::Baseline
        }
    }

    /// Every path this CPU runs, the baseline first (for tests that run both).
    pub fn available() -> Vec<Isa> {
        match Isa::detected() {
            Isa::Baseline => vec![Isa::Baseline],
            Isa::Avx2Fma => vec![Isa::Baseline, Isa::Avx2Fma],
            Isa::Avx512 => vec![Isa::Baseline, Isa::Avx2Fma, Isa::Avx512],
        }
    }
}

/// `f()`, compiled for `isa` where the CPU runs it (else for the baseline: asking for a path
/// the CPU lacks is never unsafe, only slower).
///
/// Pass `f` as `#[inline(always)] || { ... }`: it is then inlined into the per-path function,
/// so its loops, and the `#[inline]` functions it calls, are compiled with that path's target
/// features (a plain closure with a large body is called, not inlined: measured, it then runs
/// the baseline code on both paths); functions it calls that are not inlined run as compiled
/// (baseline). Call it inside each parallel task (a rayon task's closure is compiled on its
/// own, without the features).
#[inline(always)]
pub fn with<R>(isa: Isa, f: impl FnOnce() -> R) -> R {
    match (isa, Isa::detected()) {
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        (Isa::Avx512, Isa::Avx512) => {
            // SAFETY: the CPU has AVX-512 F/VL/BW/DQ, AVX2 and FMA (detected).
            unsafe { avx512(f) }
        }
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        (Isa::Avx2Fma | Isa::Avx512, Isa::Avx2Fma | Isa::Avx512) => {
            // SAFETY: the CPU has AVX2 and FMA (detected).
            unsafe { avx2_fma(f) }
        }
        _ => f(),
    }
}

#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
#[target_feature(enable = "avx2,fma")]
unsafe fn avx2_fma<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
#[target_feature(enable = "avx2,fma,avx512f,avx512vl,avx512bw,avx512dq")]
unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The baseline path is always there; on a CPU with AVX2 + FMA (and AVX-512) those are
    /// too, and a loop run through any of them gives the same bits (no contraction, no
    /// reassociation).
    #[test]
    fn both_paths_run_and_agree() {
        let isas = Isa::available();
        assert_eq!(isas[0], Isa::Baseline);
        let mut rng = crate::ops::Rng::new(5);
        let a = rng.tensor(&[1001], 1.0).data;
        let b = rng.tensor(&[1001], 1.0).data;
        let run = |isa| {
            with(
                isa,
                #[inline(always)]
                || {
                    let mut s = [0f32; 8];
                    let y: Vec<f32> = a
                        .iter()
                        .zip(&b)
                        .map(|(x, y)| x * 1.7 + y * x - 0.3)
                        .collect();
                    for c in y.chunks(8) {
                        for (sj, v) in s.iter_mut().zip(c) {
                            *sj += v * v;
                        }
                    }
                    (y, s)
                },
            )
        };
        let base = run(Isa::Baseline);
        for &isa in &isas {
            assert_eq!(run(isa), base, "{isa:?}");
        }
        // the same arithmetic in f64 is within f32 rounding of it
        for ((x, y), v) in a.iter().zip(&b).zip(&base.0) {
            let want = (*x as f64) * 1.7f32 as f64 + (*y as f64) * (*x as f64) - 0.3f32 as f64;
            assert!((*v as f64 - want).abs() <= 1e-6 * (1.0 + want.abs()));
        }
    }
}
