//! Recognising what a weights file is from its first bytes, and the messages that tell a
//! user what to do with the wrong kind of file (or none).

use crate::err;
use crate::error::Error;
use std::io::Read;
use std::path::Path;

/// Where the official checkpoint comes from.
pub const OFFICIAL_REPO: &str = "https://github.com/xnh97/Bi-CMPStereo";
pub const OFFICIAL_DRIVE: &str =
    "https://drive.google.com/file/d/1KvUdpeWb9l8orTM8eBkOvLJD0m5RYbAS";

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// A zip archive: torch >= 1.6 `torch.save` (or some other zip).
    Zip,
    /// A bare pickle: torch < 1.6 legacy serialization.
    LegacyPickle,
    /// A tar archive: the oldest torch serialization.
    LegacyTar,
    Safetensors,
    /// An HTML page (typically Google Drive's "can't scan for viruses" page).
    Html,
    Empty,
    Other,
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::Zip => "zip archive",
            Kind::LegacyPickle => "legacy PyTorch file (pre-1.6 pickle)",
            Kind::LegacyTar => "legacy PyTorch file (tar)",
            Kind::Safetensors => "safetensors file",
            Kind::Html => "HTML page",
            Kind::Empty => "empty file",
            Kind::Other => "unrecognised file",
        }
    }
}

/// Classify a file from its first bytes (512 are enough).
pub fn sniff(head: &[u8]) -> Kind {
    if head.is_empty() {
        return Kind::Empty;
    }
    if head.starts_with(b"PK\x03\x04")
        || head.starts_with(b"PK\x05\x06")
        || head.starts_with(b"PK\x06\x06")
    {
        return Kind::Zip;
    }
    if head.len() >= 9 && head[8] == b'{' {
        let mut n = [0u8; 8];
        n.copy_from_slice(&head[..8]);
        if u64::from_le_bytes(n) < 100_000_000 {
            return Kind::Safetensors;
        }
    }
    if head.len() >= 2 && head[0] == 0x80 && head[1] <= 5 {
        return Kind::LegacyPickle;
    }
    if head.get(257..262) == Some(b"ustar") {
        return Kind::LegacyTar;
    }
    let text = String::from_utf8_lossy(&head[..head.len().min(256)]).to_ascii_lowercase();
    let t = text.trim_start();
    if t.starts_with("<!doctype html")
        || t.starts_with("<html")
        || t.starts_with("<?xml")
        || t.starts_with("<head")
    {
        return Kind::Html;
    }
    Kind::Other
}

/// The first bytes of a file.
pub fn read_head(path: &Path) -> std::io::Result<Vec<u8>> {
    let mut f = std::fs::File::open(path)?;
    let mut head = Vec::with_capacity(512);
    f.by_ref().take(512).read_to_end(&mut head)?;
    Ok(head)
}

/// How to get the weights, for messages.
pub fn how_to_get_weights(out: &str) -> String {
    format!(
        "download the official final.pth (Google Drive link in the README of {OFFICIAL_REPO}: {OFFICIAL_DRIVE}) \
         and convert it once with `bicmp weights convert final.pth {out}` (see weights/README.md)"
    )
}

/// The error for a weights file that does not exist.
pub fn missing_weights(path: &Path) -> Error {
    err!(
        "{}: no such file. bicmp needs the Bi-CMPStereo weights as safetensors: {}",
        path.display(),
        how_to_get_weights(&path.display().to_string())
    )
}

/// The error for an input checkpoint that does not exist.
pub fn missing_checkpoint(path: &Path) -> Error {
    err!(
        "{}: no such file. The official checkpoint final.pth is linked from the README of {OFFICIAL_REPO} \
         (Google Drive: {OFFICIAL_DRIVE})",
        path.display()
    )
}

/// A message for files of a kind the caller cannot use (`expected` is what it wanted).
pub fn wrong_kind(path: &Path, kind: Kind, expected: &str) -> Error {
    let p = path.display();
    match kind {
        Kind::Html => err!(
            "{p}: this is an HTML page, not a checkpoint. Google Drive serves a confirmation page instead of \
             large files to command-line downloaders; download final.pth in a browser from {OFFICIAL_DRIVE}"
        ),
        Kind::LegacyPickle | Kind::LegacyTar => err!(
            "{p}: {} is not supported (only the zip format torch >= 1.6 writes by default); load and re-save it \
             once with torch >= 1.6 (`torch.save(torch.load(IN), OUT)`) and convert that",
            kind.name()
        ),
        Kind::Zip => err!(
            "{p}: this is a PyTorch checkpoint, not {expected}; convert it first: bicmp weights convert {p} {}",
            path.with_extension("safetensors").display()
        ),
        Kind::Safetensors => err!(
            "{p}: this is already a safetensors file, not {expected}; use it directly (check it with \
             `bicmp weights check {p}`)"
        ),
        Kind::Empty => err!("{p}: the file is empty (an interrupted download?), not {expected}"),
        Kind::Other => err!("{p}: not {expected} (unrecognised first bytes)"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sniffing() {
        assert_eq!(sniff(b""), Kind::Empty);
        assert_eq!(sniff(b"PK\x03\x04rest"), Kind::Zip);
        assert_eq!(sniff(b"\x80\x02\x8a\x0alrest"), Kind::LegacyPickle);
        assert_eq!(
            sniff(b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\":1}"),
            Kind::Safetensors
        );
        assert_eq!(sniff(b"  <!DOCTYPE html><html>"), Kind::Html);
        assert_eq!(sniff(b"hello"), Kind::Other);
        let mut tar = vec![0u8; 512];
        tar[257..262].copy_from_slice(b"ustar");
        assert_eq!(sniff(&tar), Kind::LegacyTar);
    }
}
