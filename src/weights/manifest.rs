//! The expected-keys manifest: every state-dict key of the official checkpoint with its shape,
//! dtype, status in the official forward and whether bicmp's inference reads it.
//! Source of truth: `weights/expected_keys.tsv`, embedded at compile time.

use crate::tensor::{shape_str, DType};
use std::collections::HashMap;
use std::sync::OnceLock;

/// The manifest text, embedded in the binary.
pub const EXPECTED_KEYS_TSV: &str = include_str!("../../weights/expected_keys.tsv");

/// What the official forward does with a key's module (spec Appendix A).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum KeyStatus {
    /// Executed and affects the prediction.
    Used,
    /// Executed by the official forward, result discarded (`f_net_V.layer5`, `outputs16`).
    Dead,
    /// Present in the checkpoint, never executed (the two sub-networks' context encoders,
    /// `image_modality_feat...f_net_D.upconv3/iconv2`).
    Unused,
}

impl KeyStatus {
    pub fn name(self) -> &'static str {
        match self {
            KeyStatus::Used => "used",
            KeyStatus::Dead => "dead",
            KeyStatus::Unused => "unused",
        }
    }
}

/// One expected state-dict key.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ExpectedKey {
    pub key: &'static str,
    pub shape: Vec<usize>,
    /// dtype in the official checkpoint: F32, or I64 for `num_batches_tracked`.
    pub dtype: DType,
    pub status: KeyStatus,
    /// bicmp's inference reads the values: the key must be present for the model to run.
    /// False for unused modules and for `num_batches_tracked` (eval-mode batch norm ignores it).
    pub used: bool,
}

impl ExpectedKey {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    /// `[32,5,3,3] F32`
    pub fn describe(&self) -> String {
        format!("{} {}", shape_str(&self.shape), self.dtype.name())
    }
    pub fn is_num_batches_tracked(&self) -> bool {
        self.key.ends_with(".num_batches_tracked")
    }
}

struct Manifest {
    keys: Vec<ExpectedKey>,
    index: HashMap<&'static str, usize>,
}

fn parse_shape(s: &str) -> Option<Vec<usize>> {
    let inner = s.strip_prefix('[')?.strip_suffix(']')?;
    if inner.is_empty() {
        return Some(vec![]);
    }
    inner.split(',').map(|d| d.trim().parse().ok()).collect()
}

/// Parse the manifest. Errors give the line number (the text is a compile-time constant, so
/// an error here is a bug in the committed file; a unit test parses it).
fn parse_manifest(text: &'static str) -> Result<Vec<ExpectedKey>, String> {
    let mut out = Vec::new();
    let mut header_seen = false;
    for (i, line) in text.lines().enumerate() {
        let ln = i + 1;
        if line.starts_with('#') || line.trim().is_empty() {
            continue;
        }
        let f: Vec<&'static str> = line.split('\t').collect();
        if !header_seen {
            if f != ["key", "shape", "dtype", "status", "used"] {
                return Err(format!("expected_keys.tsv line {ln}: bad header"));
            }
            header_seen = true;
            continue;
        }
        let [key, shape, dtype, status, used] = f[..] else {
            return Err(format!(
                "expected_keys.tsv line {ln}: expected 5 tab-separated fields"
            ));
        };
        let shape = parse_shape(shape)
            .ok_or_else(|| format!("expected_keys.tsv line {ln}: bad shape '{shape}'"))?;
        let dtype = match dtype {
            "F32" => DType::F32,
            "I64" => DType::I64,
            _ => return Err(format!("expected_keys.tsv line {ln}: bad dtype '{dtype}'")),
        };
        let status = match status {
            "used" => KeyStatus::Used,
            "dead" => KeyStatus::Dead,
            "unused" => KeyStatus::Unused,
            _ => {
                return Err(format!(
                    "expected_keys.tsv line {ln}: bad status '{status}'"
                ))
            }
        };
        let used = match used {
            "yes" => true,
            "no" => false,
            _ => {
                return Err(format!(
                    "expected_keys.tsv line {ln}: bad used flag '{used}'"
                ))
            }
        };
        out.push(ExpectedKey {
            key,
            shape,
            dtype,
            status,
            used,
        });
    }
    Ok(out)
}

fn manifest() -> &'static Manifest {
    static M: OnceLock<Manifest> = OnceLock::new();
    M.get_or_init(|| {
        // The text is embedded at compile time and parsed by a unit test, so failing here
        // means the committed manifest is broken: not a user-input condition.
        let keys = parse_manifest(EXPECTED_KEYS_TSV).unwrap_or_else(|e| panic!("{e}"));
        let index = keys.iter().enumerate().map(|(i, k)| (k.key, i)).collect();
        Manifest { keys, index }
    })
}

/// All 655 keys of the official checkpoint, in `state_dict()` order.
pub fn expected_keys() -> &'static [ExpectedKey] {
    &manifest().keys
}

/// Look up one expected key.
pub fn expected_key(key: &str) -> Option<&'static ExpectedKey> {
    let m = manifest();
    m.index.get(key).map(|&i| &m.keys[i])
}

/// Position of a key in `state_dict()` order (for stable, readable listings).
pub fn expected_index(key: &str) -> Option<usize> {
    manifest().index.get(key).copied()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manifest_parses_and_matches_the_spec_counts() {
        let keys = parse_manifest(EXPECTED_KEYS_TSV).unwrap();
        assert_eq!(keys.len(), 655);
        let count = |f: &dyn Fn(&ExpectedKey) -> bool| keys.iter().filter(|k| f(k)).count();
        // Spec §5 / Appendix A: 509 used, 12 dead, 134 unused; 45 BN layers; 610 F32 + 45 I64.
        assert_eq!(count(&|k| k.status == KeyStatus::Used), 509);
        assert_eq!(count(&|k| k.status == KeyStatus::Dead), 12);
        assert_eq!(count(&|k| k.status == KeyStatus::Unused), 134);
        assert_eq!(count(&|k| k.dtype == DType::I64), 45);
        assert_eq!(count(&|k| k.is_num_batches_tracked()), 45);
        assert_eq!(count(&|k| k.used), 509 - 45 + 12);
        // Parameter totals from spec §0 (parameters only: buffers excluded).
        let is_buffer = |k: &ExpectedKey| {
            k.key.ends_with(".running_mean")
                || k.key.ends_with(".running_var")
                || k.is_num_batches_tracked()
        };
        let params: usize = keys
            .iter()
            .filter(|k| !is_buffer(k))
            .map(|k| k.numel())
            .sum();
        assert_eq!(params, 55_849_524);
        let buffers: usize = keys
            .iter()
            .filter(|k| is_buffer(k))
            .map(|k| k.numel())
            .sum();
        assert_eq!(buffers, 6_925);
        let used_params: usize = keys
            .iter()
            .filter(|k| k.status == KeyStatus::Used && !is_buffer(k))
            .map(|k| k.numel())
            .sum();
        assert_eq!(used_params, 47_058_164);
        let dead_params: usize = keys
            .iter()
            .filter(|k| k.status == KeyStatus::Dead)
            .map(|k| k.numel())
            .sum();
        assert_eq!(dead_params, 902_016);
        let unused_params: usize = keys
            .iter()
            .filter(|k| k.status == KeyStatus::Unused)
            .map(|k| k.numel())
            .sum();
        assert_eq!(unused_params, 3_723_360 + 4_018_528 + 147_456);
        for k in &keys {
            assert_eq!(k.is_num_batches_tracked(), k.shape.is_empty(), "{}", k.key);
            assert_eq!(k.dtype == DType::I64, k.shape.is_empty(), "{}", k.key);
            assert!(!k.key.starts_with("module."));
        }
        let mut names: Vec<_> = keys.iter().map(|k| k.key).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), 655, "duplicate keys in the manifest");
    }

    #[test]
    fn bad_manifest_lines_are_reported_with_line_numbers() {
        let e = parse_manifest("key\tshape\tdtype\tstatus\tused\na\t[1,x]\tF32\tused\tyes\n")
            .unwrap_err();
        assert!(e.contains("line 2") && e.contains("bad shape"), "{e}");
        let e = parse_manifest("key\tshape\tdtype\tstatus\tused\na\t[1]\tF32\tused\n").unwrap_err();
        assert!(e.contains("5 tab-separated"), "{e}");
    }
}
