//! The CPU code path of the hot non-GEMM loops, chosen at run time.
//!
//! The crate compiles for the target's baseline (x86-64: SSE2, 4 f32 lanes); the `gemm` crate
//! dispatches its own kernels. The loops around the GEMMs (the Winograd transforms and
//! epilogue, instance norm, the convolution epilogue, the activations) run through [`with`],
//! which calls them compiled for AVX2 + FMA (8 f32 lanes) when the CPU has both
//! (`is_x86_feature_detected!`, checked once), and as compiled otherwise.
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
}

impl Isa {
    /// The best path this CPU runs (detected once).
    pub fn detected() -> Isa {
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        {
            use std::sync::OnceLock;
            static ISA: OnceLock<Isa> = OnceLock::new();
            *ISA.get_or_init(|| {
                if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                    Isa::Avx2Fma
                } else {
                    Isa::Baseline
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
        let mut v = vec![Isa::Baseline];
        if Isa::detected() != Isa::Baseline {
            v.push(Isa::detected());
        }
        v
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
    match isa {
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        Isa::Avx2Fma if Isa::detected() == Isa::Avx2Fma => {
            // SAFETY: the CPU has AVX2 and FMA (detected above).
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The baseline path is always there; on a CPU with AVX2 + FMA both are, and a loop run
    /// through either gives the same bits (no contraction, no reassociation).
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
