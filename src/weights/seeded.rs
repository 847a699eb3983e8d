//! Deterministic "seeded" weights: the generator the reference tensors were produced with
//! (`reference/manifest.json["weight_generator"]`). Every value is a pure function of the
//! state-dict key, the tensor's shape and the flat index, so any tensor can be generated on
//! its own, in parallel, and bit-exactly.
//!
//! Rules: `key_seed = FNV-1a 64(key without "module.")`; for flat index `i`,
//! `z = splitmix64-finaliser(key_seed ^ i * 0x9E3779B97F4A7C15)`; `u = (z >> 40) / 2^24`,
//! `s = 2u - 1`. Then by key suffix / rank: `num_batches_tracked` 0 (int64),
//! `running_mean` 0.1 s, `running_var` 1 + 0.5 u, rank-1 `weight` 1 + 0.1 s, rank-1 `bias`
//! 0.1 s, rank >= 2 `s * gain * sqrt(3 / fan_in)` with `fan_in = numel / shape[0]`, any other
//! rank-0/1 tensor 0.1 s. Computed in f64, rounded to f32 (nearest-even).

use crate::tensor::{numel, DType, RawTensor, Tensor};
use rayon::prelude::*;

/// The generator's gain (manifest `weight_generator.gain`).
pub const GAIN: f64 = 1.0;

/// FNV-1a 64-bit hash of a string's UTF-8 bytes.
pub fn fnv1a64(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in s.as_bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The splitmix64 finaliser applied to `seed ^ (i * golden)`.
pub fn mix(seed: u64, i: u64) -> u64 {
    let mut z = seed ^ i.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// `u` in [0, 1): the top 24 bits of the mixed value (exact in f32 and f64).
pub fn uniform(seed: u64, i: u64) -> f64 {
    (mix(seed, i) >> 40) as f64 / 16_777_216.0
}

/// The key the seed is computed from (any `module.` prefix removed).
pub fn seed_key(key: &str) -> &str {
    key.strip_prefix("module.").unwrap_or(key)
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Rule {
    Zero,
    RunningMean,
    RunningVar,
    Rank1Weight,
    Small,
    Fan(f64),
}

fn rule(key: &str, shape: &[usize]) -> Rule {
    let key = seed_key(key);
    if key.ends_with("num_batches_tracked") {
        Rule::Zero
    } else if key.ends_with("running_mean") {
        Rule::RunningMean
    } else if key.ends_with("running_var") {
        Rule::RunningVar
    } else if shape.len() == 1 && key.ends_with("weight") {
        Rule::Rank1Weight
    } else if shape.len() >= 2 {
        let n = numel(shape);
        let fan_in = n.checked_div(shape[0]).unwrap_or(0);
        Rule::Fan(if fan_in == 0 {
            0.0
        } else {
            (3.0 / fan_in as f64).sqrt()
        })
    } else {
        // rank-1 bias and any other rank-0/1 tensor
        Rule::Small
    }
}

fn value(rule: Rule, seed: u64, i: u64) -> f32 {
    let u = uniform(seed, i);
    let s = 2.0 * u - 1.0;
    let v = match rule {
        Rule::Zero => 0.0,
        Rule::RunningMean | Rule::Small => 0.1 * s,
        Rule::RunningVar => 1.0 + 0.5 * u,
        Rule::Rank1Weight => 1.0 + 0.1 * s,
        Rule::Fan(scale) => s * GAIN * scale,
    };
    v as f32
}

/// The seeded values of one tensor as f32 (`num_batches_tracked` gives zeros).
/// Parallel over chunks; bit-identical regardless of thread count.
pub fn seeded_values(key: &str, shape: &[usize]) -> Vec<f32> {
    let r = rule(key, shape);
    let seed = fnv1a64(seed_key(key));
    let n = numel(shape);
    let mut out = vec![0f32; n];
    if r == Rule::Zero {
        return out;
    }
    const CHUNK: usize = 1 << 15;
    out.par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(c, chunk)| {
            let base = (c * CHUNK) as u64;
            for (j, v) in chunk.iter_mut().enumerate() {
                *v = value(r, seed, base + j as u64);
            }
        });
    out
}

/// One seeded tensor as f32.
pub fn seeded_tensor(key: &str, shape: &[usize]) -> Tensor {
    Tensor {
        shape: shape.to_vec(),
        data: seeded_values(key, shape),
    }
}

/// One seeded tensor in the checkpoint's dtype (F32, or I64 zeros for `num_batches_tracked`).
pub fn seeded_raw(key: &str, shape: &[usize], dtype: DType) -> RawTensor {
    match dtype {
        DType::I64 => RawTensor::from_i64(shape, &vec![0i64; numel(shape)]),
        _ => RawTensor::from_f32(&seeded_tensor(key, shape)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv_and_mix_known_values() {
        // FNV-1a 64 of "" is the offset basis; of "a" the published test vector.
        assert_eq!(fnv1a64(""), 0xcbf29ce484222325);
        assert_eq!(fnv1a64("a"), 0xaf63dc4c8601ec8c);
        // splitmix64 finaliser of golden*1 from seed 0 is the first splitmix64 output for state 0.
        assert_eq!(mix(0, 1), 0xe220a8397b1dcdaf);
    }

    #[test]
    fn rules_by_suffix_and_rank() {
        assert_eq!(rule("a.num_batches_tracked", &[]), Rule::Zero);
        assert_eq!(rule("a.running_mean", &[4]), Rule::RunningMean);
        assert_eq!(rule("a.running_var", &[4]), Rule::RunningVar);
        assert_eq!(rule("a.weight", &[4]), Rule::Rank1Weight);
        assert_eq!(rule("a.bias", &[4]), Rule::Small);
        assert_eq!(
            rule("a.weight", &[4, 3, 2]),
            Rule::Fan((3.0f64 / 6.0).sqrt())
        );
        assert_eq!(rule("module.a.weight", &[4]), Rule::Rank1Weight);
    }
}
