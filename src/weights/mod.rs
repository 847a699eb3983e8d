//! Network weights: loading and validating safetensors files, importing the official PyTorch
//! checkpoint (`final.pth`) without Python, and the deterministic "seeded" test weights.
//!
//! - [`Weights::load`]: a safetensors file (F32, or F16/BF16 upcast exactly), streamed one
//!   tensor at a time, checked against the 655 expected keys ([`expected_keys`], from
//!   `weights/expected_keys.tsv`); every problem (missing, unexpected, wrong shape, wrong
//!   dtype, non-finite values) is reported in one message. Keys the model never reads (the
//!   two sub-networks' context encoders, `num_batches_tracked`) are accepted and skipped.
//! - [`read_pth`] / [`PthReader`]: torch zip checkpoints through an inert pickle reader
//!   ([`pickle`]): allow-listed globals only, nothing is executed.
//! - [`Weights::seeded`]: the reference weight generator ([`seeded`]).
//! - [`cli`]: `bicmp weights convert | check | seeded | keys`.

pub mod cli;
pub mod format;
pub mod manifest;
pub mod pickle;
pub mod pth;
pub mod seeded;
pub mod st;
pub mod validate;

pub use manifest::{expected_key, expected_keys, ExpectedKey, KeyStatus};
pub use pth::{read_pth, read_pth_bytes, PthCheckpoint, PthOptions, PthReader, PthTensor};
pub use validate::{validate, Found, Report};

use crate::error::{Context, Result};
use crate::tensor::{DType, RawTensor, Tensor};
use crate::{bail, err};
use format::Kind;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::io::{Read, Seek};
use std::path::Path;
use std::sync::Arc;

/// Which tensors a load keeps in memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Keep {
    /// The keys inference reads (`ExpectedKey::used`): what the model needs. Default.
    Used,
    /// Every expected key present (`num_batches_tracked` as f32).
    All,
    /// Nothing: validate and scan only.
    None,
}

/// Named f32 weights, ready for the model: key -> tensor with the PyTorch shape. Each tensor
/// is shared ([`Weights::shared`]): a model built from the weights holds the same values as
/// its constants wherever it uses a tensor unchanged, not a copy.
#[derive(Clone, Debug, PartialEq)]
pub struct Weights {
    tensors: BTreeMap<String, Arc<Tensor>>,
    source: String,
}

impl Weights {
    /// Load a safetensors weights file: validated against the model, all problems listed
    /// in one message; keeps the keys inference reads.
    pub fn load(path: &Path) -> Result<Weights> {
        Self::load_with(path, Keep::Used)
    }

    /// Like [`Weights::load`] but keeps every expected key present, including unused ones
    /// and `num_batches_tracked` (as f32).
    pub fn load_all(path: &Path) -> Result<Weights> {
        Self::load_with(path, Keep::All)
    }

    pub fn load_with(path: &Path, keep: Keep) -> Result<Weights> {
        let (report, tensors) = scan_safetensors_file(path, keep)?;
        if !report.ok() {
            return Err(report.error());
        }
        Ok(Weights {
            tensors: shared(tensors),
            source: path.display().to_string(),
        })
    }

    /// Load from safetensors bytes in memory (`name` appears in messages).
    pub fn from_safetensors_bytes(bytes: &[u8], name: &str, keep: Keep) -> Result<Weights> {
        let (report, tensors) = scan_safetensors_bytes(bytes, name, keep)?;
        if !report.ok() {
            return Err(report.error());
        }
        Ok(Weights {
            tensors: shared(tensors),
            source: name.to_string(),
        })
    }

    /// The deterministic reference weights, in memory: the keys inference reads.
    pub fn seeded() -> Weights {
        Self::seeded_filtered(|k| k.used)
    }

    /// The deterministic reference weights for all 655 keys (`num_batches_tracked` as 0.0).
    pub fn seeded_all() -> Weights {
        Self::seeded_filtered(|_| true)
    }

    fn seeded_filtered(f: impl Fn(&ExpectedKey) -> bool + Sync) -> Weights {
        let tensors: BTreeMap<String, Arc<Tensor>> = expected_keys()
            .par_iter()
            .filter(|k| f(k))
            .map(|k| {
                let t = seeded::seeded_tensor(k.key, &k.shape);
                (k.key.to_string(), Arc::new(t))
            })
            .collect();
        Weights {
            tensors,
            source: "seeded".to_string(),
        }
    }

    /// Wrap tensors that were built elsewhere (tests, tools); no validation.
    pub fn from_tensors(tensors: BTreeMap<String, Tensor>, source: &str) -> Weights {
        Weights {
            tensors: shared(tensors),
            source: source.to_string(),
        }
    }

    /// One tensor by key; the error names the key and says why it is absent.
    pub fn get(&self, key: &str) -> Result<&Tensor> {
        self.shared_ref(key).map(|t| t.as_ref())
    }

    /// One tensor by key, shared (no copy of its values); the errors of [`Weights::get`].
    pub fn shared(&self, key: &str) -> Result<Arc<Tensor>> {
        self.shared_ref(key).cloned()
    }

    fn shared_ref(&self, key: &str) -> Result<&Arc<Tensor>> {
        if let Some(t) = self.tensors.get(key) {
            return Ok(t);
        }
        let why = match expected_key(key) {
            Some(ek) if !ek.used => "a key inference does not read, so it is not loaded",
            Some(_) => "missing from these weights",
            None => "not a Bi-CMPStereo state-dict key",
        };
        Err(err!("weights ({}): no tensor '{key}' ({why})", self.source))
    }

    pub fn contains(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }

    /// Keys in sorted order.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(|k| k.as_str())
    }

    pub fn iter(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.tensors.iter().map(|(k, v)| (k.as_str(), v.as_ref()))
    }

    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Where the weights came from: the file path, or "seeded".
    pub fn source(&self) -> &str {
        &self.source
    }

    /// Total number of values held.
    pub fn numel(&self) -> usize {
        self.tensors.values().map(|t| t.numel()).sum()
    }

    /// The tensors by key (each one moved out, or copied where it is still shared).
    pub fn into_tensors(self) -> BTreeMap<String, Tensor> {
        self.tensors
            .into_iter()
            .map(|(k, t)| (k, Arc::try_unwrap(t).unwrap_or_else(|t| t.as_ref().clone())))
            .collect()
    }
}

fn shared(tensors: BTreeMap<String, Tensor>) -> BTreeMap<String, Arc<Tensor>> {
    tensors.into_iter().map(|(k, t)| (k, Arc::new(t))).collect()
}

/// Does the caller want this key's data?
/// The first 8 of `problems` joined by "; ", then "; and N more" for the rest.
pub(crate) fn first_problems(problems: Vec<String>) -> String {
    let n = problems.len();
    let mut s = problems.into_iter().take(8).collect::<Vec<_>>().join("; ");
    if n > 8 {
        s += &format!("; and {} more", n - 8);
    }
    s
}

fn wanted(ek: &ExpectedKey, keep: Keep) -> bool {
    match keep {
        Keep::Used => ek.used,
        Keep::All => true,
        Keep::None => false,
    }
}

pub(crate) fn count_non_finite(t: &RawTensor) -> usize {
    match t.dtype {
        DType::F32 | DType::F16 | DType::BF16 | DType::F64 => {
            t.to_f64().iter().filter(|v| !v.is_finite()).count()
        }
        _ => 0,
    }
}

/// Validate a safetensors file and read the tensors `keep` asks for. With `Keep::None`
/// every valid tensor is still read once to look for non-finite values (`check`).
pub fn scan_safetensors_file(
    path: &Path,
    keep: Keep,
) -> Result<(Report, BTreeMap<String, Tensor>)> {
    if !path.exists() {
        return Err(format::missing_weights(path));
    }
    let head = format::read_head(path).with_context(|| path.display())?;
    let kind = format::sniff(&head);
    if kind != Kind::Safetensors {
        return Err(format::wrong_kind(path, kind, "a safetensors weights file"));
    }
    let f = std::fs::File::open(path).with_context(|| path.display())?;
    let len = f.metadata().with_context(|| path.display())?.len();
    let mut r = std::io::BufReader::with_capacity(1 << 20, f);
    scan(&mut r, len, &path.display().to_string(), keep)
}

/// [`scan_safetensors_file`] on bytes in memory.
pub fn scan_safetensors_bytes(
    bytes: &[u8],
    name: &str,
    keep: Keep,
) -> Result<(Report, BTreeMap<String, Tensor>)> {
    let kind = format::sniff(&bytes[..bytes.len().min(512)]);
    if kind != Kind::Safetensors && kind != Kind::Other && kind != Kind::Empty {
        return Err(format::wrong_kind(
            Path::new(name),
            kind,
            "a safetensors weights file",
        ));
    }
    scan(
        &mut std::io::Cursor::new(bytes),
        bytes.len() as u64,
        name,
        keep,
    )
}

fn scan<R: Read + Seek>(
    r: &mut R,
    len: u64,
    name: &str,
    keep: Keep,
) -> Result<(Report, BTreeMap<String, Tensor>)> {
    let header = st::read_header(r, len).map_err(|e| e.context(name))?;
    let found: Vec<Found> = header
        .entries
        .iter()
        .map(|e| Found::new(&e.key, e.dtype, &e.shape))
        .collect();
    let mut report = validate(name, &found);
    let bad: std::collections::HashSet<&str> = report
        .wrong_shape
        .iter()
        .chain(&report.wrong_dtype)
        .map(|(f, _)| f.stored_key.as_str())
        .chain(report.unexpected.iter().map(|f| f.stored_key.as_str()))
        .collect();
    let mut out = BTreeMap::new();
    let mut non_finite = Vec::new();
    for (e, f) in header.entries.iter().zip(&found) {
        if bad.contains(e.key.as_str()) {
            continue;
        }
        let Some(ek) = expected_key(&f.key) else {
            continue;
        };
        // Keep::None is `check`: read everything once for the non-finite scan.
        if !wanted(ek, keep) && keep != Keep::None {
            continue;
        }
        let bytes = st::read_entry(r, e).map_err(|err| err.context(name))?;
        let raw = RawTensor {
            dtype: e.dtype,
            shape: e.shape.clone(),
            bytes,
        };
        let nf = count_non_finite(&raw);
        if nf > 0 {
            non_finite.push((f.key.clone(), nf));
        }
        if wanted(ek, keep) && !out.contains_key(&f.key) {
            out.insert(f.key.clone(), raw.to_f32());
        }
    }
    non_finite.sort_by_key(|(k, _)| manifest::expected_index(k).unwrap_or(usize::MAX));
    report.non_finite = non_finite;
    Ok((report, out))
}

/// Check a `.pth` checkpoint's contents against the model (reads every tensor once).
pub fn scan_pth(path: &Path, opts: &PthOptions) -> Result<(Report, PthReader)> {
    let mut reader = PthReader::open(path, opts)?;
    let found: Vec<Found> = reader
        .tensors
        .iter()
        .map(|t| Found::new(&t.key, t.dtype, &t.shape))
        .collect();
    let mut report = validate(&path.display().to_string(), &found);
    report.stripped_prefix = reader.stripped_prefix;
    for i in 0..reader.tensors.len() {
        let raw = reader.read(i)?;
        let nf = count_non_finite(&raw);
        if nf > 0 {
            report.non_finite.push((reader.tensors[i].key.clone(), nf));
        }
    }
    Ok((report, reader))
}

/// Keys of a state dict, checked; used by the converter before it writes anything.
pub fn check_pth_tensors(name: &str, tensors: &[PthTensor]) -> Report {
    let found: Vec<Found> = tensors
        .iter()
        .map(|t| Found::new(&t.key, t.dtype, &t.shape))
        .collect();
    validate(name, &found)
}

/// Fuzzing entry point: parse torch zip bytes and read every tensor. Never panics.
pub fn fuzz_pth(bytes: &[u8]) -> Result<usize> {
    let ck = read_pth_bytes(bytes.to_vec(), "fuzz.pth")?;
    Ok(ck.tensors.len())
}

/// Fuzzing entry point: run a raw pickle through the VM.
pub fn fuzz_pickle(bytes: &[u8]) -> Result<usize> {
    let p = pickle::parse(bytes)?;
    let _ = pickle::describe(&p, &p.root);
    Ok(p.objs.len())
}

/// Fuzzing entry point: validate safetensors bytes against the model and load them.
pub fn fuzz_safetensors(bytes: &[u8]) -> Result<usize> {
    let (_report, t) = scan_safetensors_bytes(bytes, "fuzz.safetensors", Keep::All)?;
    if t.is_empty() {
        bail!("no tensors");
    }
    Ok(t.len())
}

/// Build a minimal torch-style stored zip around a pickle (`archive/data.pkl`) and storage
/// records (`archive/data/<key>`), for fuzzing and mutation tests: mutations of the pickle
/// then reach the pickle reader instead of failing the zip CRC.
pub fn fuzz_wrap_pickle(pkl: &[u8], storages: &[(&str, &[u8])]) -> Vec<u8> {
    use std::io::Write;
    let mut buf = std::io::Cursor::new(Vec::new());
    let mut z = zip::ZipWriter::new(&mut buf);
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut put = |name: &str, bytes: &[u8]| -> zip::result::ZipResult<()> {
        z.start_file(name, opts)?;
        z.write_all(bytes)?;
        Ok(())
    };
    let mut ok = put("archive/data.pkl", pkl).is_ok();
    for (k, b) in storages {
        ok &= put(&format!("archive/data/{k}"), b).is_ok();
    }
    ok &= put("archive/version", b"3\n").is_ok();
    ok &= z.finish().is_ok();
    if !ok {
        return Vec::new();
    }
    buf.into_inner()
}
