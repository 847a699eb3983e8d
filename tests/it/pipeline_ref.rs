//! The outputs of bicmp before the pipeline existed (commit 8807e9c), as SHA-256 digests in
//! `tests/data/pipeline/reference.json`, and what decides whether they apply here: float
//! results are bit-exact only on the same CPU kernels (the gemm crate picks them by CPU
//! features) and the same software Vulkan device. CI runs on the machine kind they were
//! recorded on.
//!
//! When the numerics change on purpose, rerun the tests that check digests with
//! `BICMP_RECORD_DIGESTS=1` on the recorded machine kind: every mismatching digest is then
//! written into reference.json (and printed) instead of failing; review the diff and commit it.
#![allow(dead_code)]

use sha2::{Digest, Sha256};
use std::path::Path;

pub fn reference() -> serde_json::Value {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/pipeline/reference.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// CPU architecture and the features that change the CPU backend's float results.
pub fn machine() -> String {
    let mut f: Vec<&str> = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        for (name, on) in [
            ("avx2", is_x86_feature_detected!("avx2")),
            ("fma", is_x86_feature_detected!("fma")),
            ("avx512f", is_x86_feature_detected!("avx512f")),
        ] {
            if on {
                f.push(name);
            }
        }
    }
    format!("{} {}", std::env::consts::ARCH, f.join("+"))
}

/// The version of the CPU backend's float results: bumped when they change on purpose, so
/// that digests of CPU outputs recorded before no longer apply (until re-recorded with
/// `BICMP_RECORD_DIGESTS=1` on the recorded machine kind, which also writes this version into
/// reference.json). 2: Mish and the window attention's softmax through `exp_f64`,
/// the 3-D Winograd path and the gemm crate's AVX-512 kernels (2026-12-24).
pub const CPU_NUMERICS: u64 = 2;

/// This machine is the kind the digests were recorded on (CPU features, see [`machine`]).
fn machine_matches() -> bool {
    let ok = reference()["machine"]["signature"].as_str() == Some(machine().as_str());
    if !ok {
        eprintln!(
            "note: byte-identity with the recorded outputs not checked: recorded on {}, this is {}",
            reference()["machine"]["signature"],
            machine()
        );
    }
    ok
}

/// The digests apply to the CPU backend here: the recorded machine kind, and CPU results of
/// the recorded version ([`CPU_NUMERICS`]).
pub fn cpu_digests_apply() -> bool {
    if !machine_matches() {
        return false;
    }
    let recorded = reference()["machine"]["cpu_numerics"].as_u64().unwrap_or(1);
    if recorded == CPU_NUMERICS {
        return true;
    }
    if std::env::var_os("BICMP_RECORD_DIGESTS").is_some() {
        record_numerics(recorded);
        return true;
    }
    eprintln!(
        "note: CPU byte-identity not checked: the digests are of CPU numerics version \
         {recorded}, this build's is {CPU_NUMERICS} (re-record with BICMP_RECORD_DIGESTS=1 on \
         the recorded machine kind)"
    );
    false
}

/// Write [`CPU_NUMERICS`] over the recorded version `old` in reference.json.
fn record_numerics(old: u64) {
    edit_reference(|text| {
        let from = format!("\"cpu_numerics\": {old}");
        if let Some(i) = text.find(&from) {
            text.replace_range(
                i..i + from.len(),
                &format!("\"cpu_numerics\": {CPU_NUMERICS}"),
            );
            eprintln!("recorded machine.cpu_numerics = {CPU_NUMERICS}");
        }
    })
}

/// Edit reference.json's text in place, one edit at a time (tests run in parallel threads).
fn edit_reference(edit: impl FnOnce(&mut String)) {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/pipeline/reference.json");
    let mut text = std::fs::read_to_string(&p).unwrap();
    edit(&mut text);
    std::fs::write(&p, text).unwrap();
}

/// The digests apply to this GPU backend (lavapipe of the recorded version on the recorded
/// machine kind).
pub fn gpu_digests_apply(b: &bicmp::graph::Backend) -> bool {
    let name = match b {
        bicmp::graph::Backend::Gpu(g) => g.info.name.clone(),
        bicmp::graph::Backend::Cpu => return false,
    };
    // The GPU outputs do not depend on the CPU numerics version (only the CPU features:
    // the event representations and the warp run on the CPU first).
    let ok =
        machine_matches() && reference()["machine"]["lavapipe"].as_str() == Some(name.as_str());
    if !ok {
        eprintln!("note: GPU byte-identity not checked on {name}");
    }
    ok
}

pub fn sha_file(p: &Path) -> String {
    let b = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    Sha256::digest(&b)
        .iter()
        .map(|v| format!("{v:02x}"))
        .collect()
}

/// Every file named in `reference()["dsec_mini"][set]` has that digest in `dir`.
pub fn assert_files_match(set: &str, dir: &Path) {
    assert_some_files_match(set, dir, None)
}

/// [`assert_files_match`] for the files of `set` whose names start with `prefix`.
pub fn assert_some_files_match(set: &str, dir: &Path, prefix: Option<&str>) {
    let r = reference();
    let files = r["dsec_mini"][set]
        .as_object()
        .unwrap_or_else(|| panic!("no reference set {set}"));
    let files: Vec<_> = files
        .iter()
        .filter(|(n, _)| prefix.is_none_or(|p| n.starts_with(p)))
        .collect();
    assert!(!files.is_empty());
    for (name, want) in files {
        let got = sha_file(&dir.join(name));
        if got != want.as_str().unwrap() && record(set, name, want.as_str().unwrap(), &got) {
            continue;
        }
        assert_eq!(
            got,
            want.as_str().unwrap(),
            "{}: not byte-identical to bicmp before the pipeline ({set})",
            dir.join(name).display()
        );
    }
}

/// With `BICMP_RECORD_DIGESTS` set: replace the digest `old` of `key` in the object `set` of
/// reference.json by `new` (a textual edit: the file keeps its layout) and say so (true);
/// without it: false (the caller asserts).
pub fn record(set: &str, key: &str, old: &str, new: &str) -> bool {
    if std::env::var_os("BICMP_RECORD_DIGESTS").is_none() {
        return false;
    }
    edit_reference(|text| {
        let at = text
            .find(&format!("\"{set}\": {{"))
            .unwrap_or_else(|| panic!("reference.json: no object {set}"));
        let entry = format!("\"{key}\": \"{old}\"");
        let i = at
            + text[at..]
                .find(&entry)
                .unwrap_or_else(|| panic!("reference.json: no {entry} in {set}"));
        text.replace_range(i..i + entry.len(), &format!("\"{key}\": \"{new}\""));
    });
    eprintln!("recorded {set}.{key} = {new}");
    true
}
