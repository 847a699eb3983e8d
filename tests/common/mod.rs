#![allow(dead_code)]
use bicmp::events::Events;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

pub fn data(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(rel)
}

/// A file under /work/shared (or $BICMP_SHARED), if present.
pub fn shared(rel: &str) -> Option<PathBuf> {
    let root = std::env::var("BICMP_SHARED").unwrap_or_else(|_| {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../shared")
            .to_string_lossy()
            .into_owned()
    });
    for r in [PathBuf::from(&root), PathBuf::from("/work/shared")] {
        let p = r.join(rel);
        if p.exists() {
            return Some(p);
        }
    }
    None
}

/// The fixtures README checksum: t as LE i64, then x, y as LE u16, then p as u8.
pub fn sha(ev: &Events, t_offset: i64) -> String {
    let mut h = Sha256::new();
    for &t in &ev.t {
        h.update((t - t_offset).to_le_bytes());
    }
    for &x in &ev.x {
        h.update(x.to_le_bytes());
    }
    for &y in &ev.y {
        h.update(y.to_le_bytes());
    }
    h.update(&ev.p);
    hex(&h.finalize())
}

pub fn sha_bytes(b: &[u8]) -> String {
    hex(&Sha256::digest(b))
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|v| format!("{v:02x}")).collect()
}

pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

pub fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bicmp-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}
