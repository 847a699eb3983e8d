//! Checking a set of tensors against the expected keys: every problem is collected, then
//! reported at once.

use super::manifest::{expected_index, expected_key, expected_keys, ExpectedKey};
use crate::err;
use crate::error::Error;
use crate::tensor::{shape_str, DType};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt::Write as _;

/// Does the model accept `got` for a key saved as `ek.dtype`? Float keys take F32 and
/// F16/BF16 (upcast exactly on load); `num_batches_tracked` (never read) takes any common
/// integer or float type.
pub fn accepts_dtype(ek: &ExpectedKey, got: DType) -> bool {
    match ek.dtype {
        DType::F32 => matches!(got, DType::F32 | DType::F16 | DType::BF16),
        _ => matches!(got, DType::I64 | DType::I32 | DType::F32),
    }
}

fn accepted_list(ek: &ExpectedKey) -> &'static str {
    match ek.dtype {
        DType::F32 => "F32 (F16 and BF16 are accepted too)",
        _ => "I64 (I32 and F32 are accepted too)",
    }
}

/// One tensor as found in a file, after `module.` stripping.
#[derive(Clone, Debug)]
pub struct Found {
    pub key: String,
    /// The key as stored (differs when a `module.` prefix was removed).
    pub stored_key: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
}

impl Found {
    pub fn new(stored_key: &str, dtype: DType, shape: &[usize]) -> Found {
        let key = stored_key
            .strip_prefix("module.")
            .unwrap_or(stored_key)
            .to_string();
        Found {
            key,
            stored_key: stored_key.to_string(),
            dtype,
            shape: shape.to_vec(),
        }
    }
}

/// The result of checking a file's tensors against the model.
#[derive(Clone, Debug, Default)]
pub struct Report {
    /// File name (or "seeded") for messages.
    pub source: String,
    pub tensors: usize,
    pub dtypes: BTreeMap<&'static str, usize>,
    pub stripped_prefix: usize,
    pub needed_present: usize,
    pub missing_needed: Vec<&'static ExpectedKey>,
    pub missing_ignored: Vec<&'static ExpectedKey>,
    pub ignored_present: Vec<&'static ExpectedKey>,
    pub unexpected: Vec<Found>,
    pub wrong_shape: Vec<(Found, &'static ExpectedKey)>,
    pub wrong_dtype: Vec<(Found, &'static ExpectedKey)>,
    pub duplicates: Vec<String>,
    /// Keys whose data holds NaN or infinity, with the count (filled when data is read).
    pub non_finite: Vec<(String, usize)>,
}

/// Check tensor metadata against the manifest.
pub fn validate(source: &str, found: &[Found]) -> Report {
    let mut r = Report {
        source: source.to_string(),
        tensors: found.len(),
        ..Default::default()
    };
    let mut seen: HashMap<&str, &str> = HashMap::new();
    for f in found {
        *r.dtypes.entry(f.dtype.name()).or_default() += 1;
        if f.key != f.stored_key {
            r.stripped_prefix += 1;
        }
        if let Some(prev) = seen.insert(&f.key, &f.stored_key) {
            r.duplicates.push(format!(
                "key '{}' appears twice (as '{prev}' and '{}')",
                f.key, f.stored_key
            ));
            continue;
        }
        let Some(ek) = expected_key(&f.key) else {
            r.unexpected.push(f.clone());
            continue;
        };
        let mut ok = true;
        if f.shape != ek.shape {
            r.wrong_shape.push((f.clone(), ek));
            ok = false;
        }
        if !accepts_dtype(ek, f.dtype) {
            r.wrong_dtype.push((f.clone(), ek));
            ok = false;
        }
        if ok {
            if ek.used {
                r.needed_present += 1;
            } else {
                r.ignored_present.push(ek);
            }
        }
    }
    for ek in expected_keys() {
        if !seen.contains_key(ek.key) {
            if ek.used {
                r.missing_needed.push(ek);
            } else {
                r.missing_ignored.push(ek);
            }
        }
    }
    r.unexpected.sort_by(|a, b| a.key.cmp(&b.key));
    r
}

impl Report {
    pub fn needed_total() -> usize {
        expected_keys().iter().filter(|k| k.used).count()
    }

    /// Every problem, one phrase each, in a stable order.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        for ek in &self.missing_needed {
            p.push(format!("missing key '{}' ({})", ek.key, ek.describe()));
        }
        for (f, ek) in &self.wrong_shape {
            p.push(format!(
                "key '{}' has shape {} but the model expects {}",
                f.stored_key,
                shape_str(&f.shape),
                shape_str(&ek.shape)
            ));
        }
        for (f, ek) in &self.wrong_dtype {
            p.push(format!(
                "key '{}' has dtype {} but the model expects {}",
                f.stored_key,
                f.dtype.name(),
                accepted_list(ek)
            ));
        }
        for f in &self.unexpected {
            p.push(format!(
                "unexpected key '{}' ({} {}): not a Bi-CMPStereo key",
                f.stored_key,
                shape_str(&f.shape),
                f.dtype.name()
            ));
        }
        p.extend(self.duplicates.iter().cloned());
        for (k, n) in &self.non_finite {
            p.push(format!(
                "key '{k}' holds {n} non-finite values (NaN or infinity)"
            ));
        }
        p
    }

    pub fn ok(&self) -> bool {
        self.missing_needed.is_empty()
            && self.wrong_shape.is_empty()
            && self.wrong_dtype.is_empty()
            && self.unexpected.is_empty()
            && self.duplicates.is_empty()
            && self.non_finite.is_empty()
    }

    /// "12 missing, 1 wrong shape"
    fn counts(&self) -> String {
        let mut parts = Vec::new();
        let mut add = |n: usize, what: &str| {
            if n > 0 {
                parts.push(format!("{n} {what}"));
            }
        };
        add(self.missing_needed.len(), "missing");
        add(self.wrong_shape.len(), "wrong shape");
        add(self.wrong_dtype.len(), "wrong dtype");
        add(self.unexpected.len(), "unexpected");
        add(self.duplicates.len(), "duplicate");
        add(self.non_finite.len(), "non-finite");
        parts.join(", ")
    }

    /// A guess at why a file does not match, if one is obvious.
    pub fn hint(&self) -> Option<String> {
        if self.unexpected.len() >= 4 {
            // an extra leading component on most keys, e.g. "model." or "net."
            let mut counts: HashMap<&str, usize> = HashMap::new();
            for f in &self.unexpected {
                if let Some((head, rest)) = f.key.split_once('.') {
                    if expected_key(rest).is_some() {
                        *counts.entry(head).or_default() += 1;
                    }
                }
            }
            if let Some((head, n)) = counts.into_iter().max_by_key(|&(_, n)| n) {
                if n * 2 >= self.unexpected.len() {
                    return Some(format!(
                        "most unexpected keys carry an extra '{head}.' prefix"
                    ));
                }
            }
        }
        if self.needed_present == 0 && self.tensors > 0 {
            return Some("no Bi-CMPStereo key found: this is not a Bi-CMPStereo checkpoint".into());
        }
        None
    }

    /// All problems in one line (the first few listed), naming the file.
    pub fn error(&self) -> Error {
        let p = self.problems();
        let n = p.len();
        const SHOW: usize = 10;
        let shown: Vec<&str> = p.iter().take(SHOW).map(|s| s.as_str()).collect();
        let mut msg = format!(
            "{}: weights do not fit Bi-CMPStereo: {n} problem{} ({}): {}",
            self.source,
            if n == 1 { "" } else { "s" },
            self.counts(),
            shown.join("; ")
        );
        if n > SHOW {
            let _ = write!(
                msg,
                "; and {} more (list them all with `bicmp weights check {}`)",
                n - SHOW,
                self.source
            );
        }
        if let Some(h) = self.hint() {
            let _ = write!(msg, " [{h}]");
        }
        err!("{msg}")
    }

    /// "610 F32, 45 I64"
    pub fn dtype_summary(&self) -> String {
        let mut v: Vec<(&str, usize)> = self.dtypes.iter().map(|(k, v)| (*k, *v)).collect();
        v.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(b.0)));
        v.iter()
            .map(|(k, n)| format!("{n} {k}"))
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// Multi-line summary for the CLI: what is there, what is ignored, what is wrong.
    pub fn summary(&self, verbose: bool) -> String {
        let mut s = String::new();
        let needed_total = Self::needed_total();
        let _ = writeln!(s, "  tensors: {} ({})", self.tensors, self.dtype_summary());
        if self.stripped_prefix > 0 {
            let _ = writeln!(
                s,
                "  'module.' prefix removed from {} keys",
                self.stripped_prefix
            );
        }
        let _ = writeln!(
            s,
            "  keys the model needs: {} of {needed_total} present",
            self.needed_present
        );
        let ignored: Vec<&str> = self.ignored_present.iter().map(|k| k.key).collect();
        if ignored.is_empty() {
            let _ = writeln!(s, "  keys unused by the model: none");
        } else {
            let _ = writeln!(
                s,
                "  keys unused by the model (accepted, ignored at load): {}",
                ignored.len()
            );
            for line in group_unused(&ignored, verbose) {
                let _ = writeln!(s, "    {line}");
            }
        }
        if !self.missing_ignored.is_empty() {
            let _ = writeln!(
                s,
                "  absent keys the model does not need: {} (fine)",
                self.missing_ignored.len()
            );
        }
        if self.missing_needed.is_empty() {
            let _ = writeln!(s, "  keys the model needs that are missing: none");
        } else {
            let _ = writeln!(
                s,
                "  keys the model needs that are missing: {}",
                self.missing_needed.len()
            );
            for line in group_missing(self, verbose) {
                let _ = writeln!(s, "    {line}");
            }
        }
        // the other problems, one per line
        let missing = self.missing_needed.len();
        let p = self.problems();
        let other: Vec<&String> = p.iter().skip(missing).collect();
        if p.is_empty() {
            let _ = writeln!(s, "  problems: none");
        } else {
            let _ = writeln!(s, "  problems: {} ({})", p.len(), self.counts());
            let limit = if verbose { usize::MAX } else { 40 };
            for line in other.iter().take(limit) {
                let _ = writeln!(s, "    {line}");
            }
            if other.len() > limit {
                let _ = writeln!(
                    s,
                    "    ... and {} more (--verbose lists all)",
                    other.len() - limit
                );
            }
            if let Some(h) = self.hint() {
                let _ = writeln!(s, "  hint: {h}");
            }
        }
        s
    }
}

/// A run of keys shown as one line: a whole module (`prefix.*`) or a single key.
#[derive(Clone, Debug, PartialEq)]
pub struct Group<'a> {
    pub prefix: Option<String>,
    pub members: Vec<&'a str>,
}

impl Group<'_> {
    pub fn values(&self) -> usize {
        self.members
            .iter()
            .filter_map(|m| expected_key(m))
            .map(|e| e.numel())
            .sum()
    }
    pub fn label(&self) -> String {
        match &self.prefix {
            Some(p) => format!("{p}.*"),
            None => self
                .members
                .first()
                .map(|s| s.to_string())
                .unwrap_or_default(),
        }
    }
}

/// Group `show` (expected keys, `num_batches_tracked` excluded) by the shortest module
/// prefix all of whose expected keys are in `set`; keys not covered by such a prefix stay
/// single. Order: `state_dict()` order.
pub fn group_keys<'a>(set: &HashSet<&str>, show: &[&'a str]) -> Vec<Group<'a>> {
    let mut sorted: Vec<&'a str> = show.to_vec();
    sorted.sort_by_key(|k| expected_index(k).unwrap_or(usize::MAX));
    let mut done: HashSet<&str> = HashSet::new();
    let mut out = Vec::new();
    for k in &sorted {
        if done.contains(k) {
            continue;
        }
        let parts: Vec<&str> = k.split('.').collect();
        let mut chosen = None;
        for n in 1..parts.len() {
            let dot = format!("{}.", parts[..n].join("."));
            let all_in = expected_keys()
                .iter()
                .filter(|e| e.key.starts_with(&dot) && !e.is_num_batches_tracked())
                .all(|e| set.contains(e.key));
            if all_in {
                chosen = Some(parts[..n].join("."));
                break;
            }
        }
        match chosen {
            Some(prefix) => {
                let dot = format!("{prefix}.");
                let members: Vec<&'a str> = sorted
                    .iter()
                    .copied()
                    .filter(|x| x.starts_with(&dot))
                    .collect();
                done.extend(members.iter().copied());
                if members.len() == 1 {
                    out.push(Group {
                        prefix: None,
                        members,
                    });
                } else {
                    out.push(Group {
                        prefix: Some(prefix),
                        members,
                    });
                }
            }
            None => {
                done.insert(k);
                out.push(Group {
                    prefix: None,
                    members: vec![k],
                });
            }
        }
    }
    out
}

fn plural(n: usize, one: &str, many: &str) -> String {
    format!("{n} {}", if n == 1 { one } else { many })
}

/// Describe ignored keys compactly: whole unused modules as `prefix.*`, and the
/// `num_batches_tracked` buffers as one count.
pub fn group_unused(keys: &[&str], verbose: bool) -> Vec<String> {
    let (nbt, rest): (Vec<&str>, Vec<&str>) = keys
        .iter()
        .partition(|k| k.ends_with(".num_batches_tracked"));
    if verbose {
        let mut all: Vec<&str> = rest.clone();
        all.extend(nbt.iter());
        all.sort_by_key(|k| expected_index(k).unwrap_or(usize::MAX));
        return all.into_iter().map(|k| k.to_string()).collect();
    }
    let set: HashSet<&str> = rest.iter().copied().collect();
    let mut out: Vec<String> = group_keys(&set, &rest)
        .iter()
        .map(|g| {
            let status = g
                .members
                .first()
                .and_then(|m| expected_key(m))
                .map(|e| e.status.name())
                .unwrap_or("unused");
            match &g.prefix {
                Some(_) => format!(
                    "{} ({}, {} values, {status} module)",
                    g.label(),
                    plural(g.members.len(), "key", "keys"),
                    g.values()
                ),
                None => format!("{} ({} values, {status})", g.label(), g.values()),
            }
        })
        .collect();
    if !nbt.is_empty() {
        out.push(format!(
            "{} x num_batches_tracked (eval-mode batch norm does not read them)",
            nbt.len()
        ));
    }
    out
}

/// Describe missing needed keys compactly (whole absent modules as `prefix.*`).
pub fn group_missing(r: &Report, verbose: bool) -> Vec<String> {
    let show: Vec<&str> = r.missing_needed.iter().map(|k| k.key).collect();
    if verbose {
        return r
            .missing_needed
            .iter()
            .map(|k| format!("{} ({})", k.key, k.describe()))
            .collect();
    }
    let set: HashSet<&str> = r
        .missing_needed
        .iter()
        .chain(&r.missing_ignored)
        .map(|k| k.key)
        .collect();
    group_keys(&set, &show)
        .iter()
        .map(|g| match &g.prefix {
            Some(_) => format!(
                "{} ({}, {} values)",
                g.label(),
                plural(g.members.len(), "key", "keys"),
                g.values()
            ),
            None => match expected_key(g.label().as_str()) {
                Some(k) => format!("{} ({})", k.key, k.describe()),
                None => g.label(),
            },
        })
        .collect()
}
