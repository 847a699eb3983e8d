//! `bicmp tune`: measured convolution configurations per adapter, and the cache that holds
//! them.
//!
//! [`tune`] enumerates the distinct convolution shapes (2-D, 3-D and transposed 3-D, and the
//! attention's projection) of the network graph at one input size, times every candidate
//! configuration of each ([`crate::ops::conv::config::candidates`]) in a one-node program on
//! the present adapter (GPU timestamps where the adapter has them, else wall clock around a
//! submission and its wait; the median of a few repetitions after a warm-up) and keeps the
//! fastest per shape and kernel family: a [`TuneTable`].
//!
//! The table is saved as JSON ([`TuneTable::save`], atomically) keyed by the adapter (name,
//! vendor and device ids, backend), its driver and driver info, and the bicmp version
//! and a hash of the convolution shaders' sources ([`TuneKey`]). [`load_for`] reads it back for the present adapter: a file that is absent,
//! unreadable, corrupt, made by another bicmp version or other kernel sources (stale) or for another adapter or
//! driver (foreign) gives no table and says why in one line, never an error. Compilation
//! uses a table through `CompileOptions::tuning`, never through global state; the CLI loads
//! it at the edge (`--tune-cache FILE`, `BICMP_TUNE_CACHE`, `--no-tune-cache`).

use crate::error::Result;
use crate::gpu::{Gpu, KernelFamily, KernelPolicy};
use crate::graph::{CompileOptions, Graph, Program};
use crate::ops::conv::config::{candidates, ConvConfig, ConvShape};
use crate::ops::{Conv2d, Conv3d, ConvTranspose3d, Rng};
use crate::{bail, err, Tensor};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// The first line of the format: its name and version.
const FORMAT: &str = "bicmp tune cache 1";

/// What a cache is valid for: the adapter and driver it was measured on and the bicmp version
/// whose kernels were timed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TuneKey {
    pub adapter: String,
    pub vendor: u32,
    pub device: u32,
    pub backend: String,
    pub driver: String,
    pub driver_info: String,
    pub bicmp: String,
    /// A hash of the convolution shaders' sources as this build compiles them
    /// ([`kernels_hash`]): a development build whose kernels changed (or a `BICMP_SHADER_DIR`
    /// with other sources) must not reuse timings of other code under the same version.
    pub kernels: String,
}

/// The shader files whose code the tuned configurations select among.
const TUNED_SHADERS: &[&str] = &["common.wgsl", "conv_io.wgsl", "conv.wgsl", "conv_sg.wgsl"];

/// FNV-1a (64 bits, hex) over the convolution family's sources, as compiled by this process.
pub fn kernels_hash() -> String {
    let mut text = String::new();
    for name in TUNED_SHADERS {
        text.push_str(name);
        text.push('\0');
        text.push_str(crate::gpu::shaders::source(name).unwrap_or(""));
        text.push('\0');
    }
    format!("{:016x}", crate::weights::seeded::fnv1a64(&text))
}

impl TuneKey {
    /// The key of the present adapter and this build.
    pub fn of(gpu: &Gpu) -> TuneKey {
        let i = &gpu.info;
        TuneKey {
            adapter: i.name.clone(),
            vendor: i.vendor,
            device: i.device,
            backend: format!("{:?}", i.backend),
            driver: i.driver.clone(),
            driver_info: i.driver_info.clone(),
            bicmp: env!("CARGO_PKG_VERSION").to_string(),
            kernels: kernels_hash(),
        }
    }

    fn describe(&self) -> String {
        format!(
            "{} [{:04x}:{:04x}, {}, driver {} {}]",
            self.adapter, self.vendor, self.device, self.backend, self.driver, self.driver_info
        )
    }

    /// Why a cache with this key does not fit `present`, or `None` when it does.
    pub fn mismatch(&self, present: &TuneKey) -> Option<String> {
        if self.bicmp != present.bicmp {
            return Some(format!(
                "stale: made by bicmp {}, this is bicmp {}",
                self.bicmp, present.bicmp
            ));
        }
        if self.kernels != present.kernels {
            return Some(format!(
                "stale: timed with other convolution kernels (sources {}, these are {})",
                if self.kernels.is_empty() {
                    "unrecorded"
                } else {
                    &self.kernels
                },
                present.kernels
            ));
        }
        let same_adapter = self.adapter == present.adapter
            && self.vendor == present.vendor
            && self.device == present.device
            && self.backend == present.backend;
        if !same_adapter || self.driver != present.driver || self.driver_info != present.driver_info
        {
            return Some(format!(
                "foreign: measured on {}, the present adapter is {}",
                self.describe(),
                present.describe()
            ));
        }
        None
    }
}

/// One measured winner.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TuneEntry {
    pub config: ConvConfig,
    /// Its median time (seconds) when tuned.
    pub seconds: f64,
    /// The median time of the adapter class's default for the shape, in the same run.
    pub default_seconds: f64,
}

/// Measured configurations per (convolution shape key, kernel family), for one adapter.
#[derive(Clone, Debug)]
pub struct TuneTable {
    pub key: TuneKey,
    /// The input size tuned at (`WxH`), for messages.
    pub size: String,
    pub entries: BTreeMap<(String, KernelFamily), TuneEntry>,
    /// The file it was read from.
    pub path: Option<PathBuf>,
}

impl TuneTable {
    pub fn new(key: TuneKey, size: String) -> TuneTable {
        TuneTable {
            key,
            size,
            entries: BTreeMap::new(),
            path: None,
        }
    }

    /// A table that makes the shape `key` use `config` (for timing and tests).
    pub fn forced(gpu: &Gpu, key: &str, config: ConvConfig) -> TuneTable {
        let mut t = TuneTable::new(TuneKey::of(gpu), String::new());
        t.entries.insert(
            (key.to_string(), config.family()),
            TuneEntry {
                config,
                seconds: 0.0,
                default_seconds: 0.0,
            },
        );
        t
    }

    pub fn get(&self, shape: &str, family: KernelFamily) -> Option<&TuneEntry> {
        self.entries.get(&(shape.to_string(), family))
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The table as the cache file's JSON text.
    pub fn to_json(&self) -> String {
        let k = &self.key;
        let entries: Vec<serde_json::Value> = self
            .entries
            .iter()
            .map(|((shape, fam), e)| {
                serde_json::json!({
                    "shape": shape,
                    "family": fam.name(),
                    "config": e.config.name(),
                    "seconds": e.seconds,
                    "default_seconds": e.default_seconds,
                })
            })
            .collect();
        let v = serde_json::json!({
            "format": FORMAT,
            "bicmp": k.bicmp,
            "kernels": k.kernels,
            "adapter": {
                "name": k.adapter,
                "vendor": k.vendor,
                "device": k.device,
                "backend": k.backend,
                "driver": k.driver,
                "driver_info": k.driver_info,
            },
            "size": self.size,
            "entries": entries,
        });
        serde_json::to_string_pretty(&v).unwrap_or_default() + "\n"
    }

    /// Parse a cache file's text; errors are one line naming what is wrong.
    pub fn parse(text: &str) -> std::result::Result<TuneTable, String> {
        let v: serde_json::Value =
            serde_json::from_str(text).map_err(|e| format!("corrupt: not JSON ({e})"))?;
        let fmt = v.get("format").and_then(|f| f.as_str()).unwrap_or("");
        if fmt != FORMAT {
            return Err(format!("corrupt: format '{fmt}', expected '{FORMAT}'"));
        }
        let s = |o: &serde_json::Value, k: &str| -> std::result::Result<String, String> {
            o.get(k)
                .and_then(|x| x.as_str())
                .map(str::to_string)
                .ok_or_else(|| format!("corrupt: no string '{k}'"))
        };
        let u = |o: &serde_json::Value, k: &str| -> std::result::Result<u32, String> {
            o.get(k)
                .and_then(|x| x.as_u64())
                .and_then(|x| u32::try_from(x).ok())
                .ok_or_else(|| format!("corrupt: no integer '{k}'"))
        };
        let a = v.get("adapter").ok_or("corrupt: no 'adapter'")?;
        let key = TuneKey {
            adapter: s(a, "name")?,
            vendor: u(a, "vendor")?,
            device: u(a, "device")?,
            backend: s(a, "backend")?,
            driver: s(a, "driver")?,
            driver_info: s(a, "driver_info")?,
            bicmp: s(&v, "bicmp")?,
            // Absent in caches written before the hash was recorded: stale, not corrupt.
            kernels: v
                .get("kernels")
                .and_then(|x| x.as_str())
                .unwrap_or("")
                .to_string(),
        };
        let mut t = TuneTable::new(key, s(&v, "size")?);
        let list = v
            .get("entries")
            .and_then(|e| e.as_array())
            .ok_or("corrupt: no 'entries' list")?;
        for (i, e) in list.iter().enumerate() {
            let at = |m: String| format!("corrupt: entry {i}: {m}");
            let shape = s(e, "shape").map_err(at)?;
            if ConvShape::parse(&shape).is_none() {
                return Err(at(format!("bad shape '{shape}'")));
            }
            let fam: KernelFamily = s(e, "family")
                .map_err(at)?
                .parse()
                .map_err(|_| at("bad family".into()))?;
            let name = s(e, "config").map_err(at)?;
            let config = ConvConfig::parse(&name)
                .filter(|c| c.family() == fam)
                .ok_or_else(|| at(format!("bad {} config '{name}'", fam.name())))?;
            let secs = |k: &str| {
                e.get(k)
                    .and_then(|x| x.as_f64())
                    .filter(|x| x.is_finite() && *x >= 0.0)
                    .ok_or_else(|| at(format!("no time '{k}'")))
            };
            let entry = TuneEntry {
                config,
                seconds: secs("seconds")?,
                default_seconds: secs("default_seconds")?,
            };
            if t.entries.insert((shape.clone(), fam), entry).is_some() {
                return Err(at(format!("'{shape}' {} twice", fam.name())));
            }
        }
        Ok(t)
    }

    /// Write the table to `path` atomically (the folder is created).
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::io::atomic_write(path, self.to_json().as_bytes())
    }
}

/// The cache file name for the present adapter (one file per adapter, in the folder the
/// CLI picks): `tune-VVVV-DDDD-<adapter name>.json`.
pub fn file_name(gpu: &Gpu) -> String {
    let slug: String = gpu
        .info
        .name
        .to_lowercase()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    let slug: Vec<&str> = slug.split('-').filter(|s| !s.is_empty()).collect();
    let slug: String = slug.join("-").chars().take(48).collect();
    format!(
        "tune-{:04x}-{:04x}-{slug}.json",
        gpu.info.vendor, gpu.info.device
    )
}

/// What [`load_for`] found.
#[derive(Clone, Debug)]
pub enum TuneStatus {
    /// In use: the table (its path and entries).
    Used(Arc<TuneTable>),
    /// No file there (not an error: the class defaults apply).
    Absent(PathBuf),
    /// Ignored deliberately (`--no-tune-cache`).
    Disabled,
    /// Ignored: unreadable, corrupt, stale or foreign; the one-line notice.
    Ignored(String),
}

impl TuneStatus {
    /// The table to compile with, if any.
    pub fn table(&self) -> Option<Arc<TuneTable>> {
        match self {
            TuneStatus::Used(t) => Some(t.clone()),
            _ => None,
        }
    }

    /// The notice to print on stderr (only for an ignored cache).
    pub fn notice(&self) -> Option<&str> {
        match self {
            TuneStatus::Ignored(n) => Some(n),
            _ => None,
        }
    }

    /// What `bicmp info` says.
    pub fn describe(&self) -> String {
        match self {
            TuneStatus::Used(t) => format!(
                "in use: {} ({} entries, tuned at {})",
                t.path
                    .as_deref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_default(),
                t.len(),
                t.size
            ),
            TuneStatus::Absent(p) => format!(
                "none at {} (class defaults; `bicmp tune` writes it)",
                p.display()
            ),
            TuneStatus::Disabled => "not used (--no-tune-cache)".into(),
            TuneStatus::Ignored(n) => n.clone(),
        }
    }
}

/// Read the cache at `path` for the present adapter. Never fails: whatever is wrong with the
/// file becomes [`TuneStatus::Ignored`] with a one-line notice naming the file.
pub fn load_for(gpu: &Gpu, path: &Path) -> TuneStatus {
    let ignored = |why: String| {
        TuneStatus::Ignored(format!(
            "notice: tuning cache {} ignored ({why}); the adapter's defaults are used (`bicmp tune` rewrites it, --no-tune-cache skips it)",
            path.display()
        ))
    };
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return TuneStatus::Absent(path.to_path_buf())
        }
        Err(e) => return ignored(format!("unreadable: {e}")),
    };
    if bytes.len() > 16 << 20 {
        return ignored(format!("corrupt: {} bytes", bytes.len()));
    }
    let Ok(text) = String::from_utf8(bytes) else {
        return ignored("corrupt: not UTF-8".into());
    };
    let mut t = match TuneTable::parse(&text) {
        Ok(t) => t,
        Err(why) => return ignored(why.lines().next().unwrap_or("").to_string()),
    };
    if let Some(why) = t.key.mismatch(&TuneKey::of(gpu)) {
        return ignored(why);
    }
    t.path = Some(path.to_path_buf());
    TuneStatus::Used(Arc::new(t))
}

/// How to tune.
#[derive(Clone, Debug)]
pub struct TuneOptions {
    pub height: usize,
    pub width: usize,
    /// Which families to time: Auto: both where the adapter serves the subgroup kernels.
    pub family: KernelFamily,
    /// Timed repetitions per candidate (the median is kept), after one warm-up.
    pub reps: usize,
    /// Only shapes whose key contains this.
    pub filter: Option<String>,
    /// At most this many shapes (the first in graph order).
    pub max_shapes: Option<usize>,
    /// At most this many candidates per shape and family (the first of the list; the default
    /// is always timed): for smoke tests on slow adapters.
    pub max_candidates: Option<usize>,
}

/// A one-node graph computing a convolution of `shape` on random inputs, and its inputs.
fn shape_graph(shape: &ConvShape) -> Result<(Graph, Vec<(crate::graph::TensorId, Tensor)>)> {
    let mut rng = Rng::new(11);
    let mut g = Graph::new();
    let (n, ci, co) = (shape.n, shape.cin, shape.cout);
    let [d, h, w] = shape.i;
    let [kd, kh, kw] = shape.k;
    let (xs, ws): (Vec<usize>, Vec<usize>) = if shape.transposed {
        (vec![n, ci, d, h, w], vec![ci, co, 3, 3, 3])
    } else if d == 1 && kd == 1 && shape.p[0] == 0 && shape.s[0] == 1 {
        (vec![n, ci, h, w], vec![co, ci, kh, kw])
    } else {
        (vec![n, ci, d, h, w], vec![co, ci, kd, kh, kw])
    };
    let x = g.input("x", &xs);
    let wt = g.constant("w", rng.tensor(&ws, 0.1));
    let y = if shape.transposed {
        g.op1("tune.convt3d", ConvTranspose3d::new(), &[x, wt])?
    } else if xs.len() == 4 {
        let mut op = Conv2d::new(1, 0);
        op.stride = (shape.s[1], shape.s[2]);
        op.pad = (shape.p[1], shape.p[2]);
        g.op1("tune.conv2d", op, &[x, wt])?
    } else {
        let iso = |v: [usize; 3]| v[0] == v[1] && v[1] == v[2];
        if !iso(shape.s) || !iso(shape.p) {
            bail!("{}: no op builds this shape", shape.key());
        }
        g.op1("tune.conv3d", Conv3d::new(shape.s[0], shape.p[0]), &[x, wt])?
    };
    g.mark_output(y);
    let xv = rng.tensor(&xs, 1.0);
    Ok((g, vec![(x, xv)]))
}

/// Median seconds of `reps` runs of `p` after one warm-up: GPU timestamps where the adapter
/// has them, else wall clock around each submission and its wait.
fn time_program(p: &mut Program, reps: usize) -> Result<f64> {
    let gp = p
        .gpu_program()
        .ok_or_else(|| err!("tuning needs the gpu backend"))?;
    let mut times = Vec::with_capacity(reps);
    if gp.gpu().has_timestamps() {
        gp.run()?;
        for _ in 0..reps.max(1) {
            times.push(gp.profile()?.iter().sum::<f64>());
        }
    } else {
        p.run()?;
        for _ in 0..reps.max(1) {
            let t = Instant::now();
            p.run()?;
            times.push(t.elapsed().as_secs_f64());
        }
    }
    times.sort_by(|a, b| a.total_cmp(b));
    Ok(times[times.len() / 2])
}

/// The distinct convolution shapes of the network at `opts`' size (its filter and shape
/// limit applied), in graph order.
pub fn network_shapes(
    gpu: &Arc<Gpu>,
    weights: &crate::weights::Weights,
    opts: &TuneOptions,
) -> Result<Vec<String>> {
    use crate::model::{Model, ModelOptions};
    let model = Model::build(weights, opts.height, opts.width, &ModelOptions::default())?;
    let all = crate::graph::record::conv_shapes(gpu, &model.graph, &CompileOptions::default())?;
    let mut shapes: Vec<String> = all
        .into_iter()
        .map(|(k, _)| k)
        .filter(|k| opts.filter.as_ref().is_none_or(|f| k.contains(f.as_str())))
        .collect();
    if let Some(m) = opts.max_shapes {
        shapes.truncate(m);
    }
    Ok(shapes)
}

/// Tune the convolutions of the network at `opts`' size on `gpu` (see the module docs);
/// `progress` gets one line per shape (the winner per family and its speedup over the
/// default). The table is keyed by the present adapter.
pub fn tune(
    gpu: &Arc<Gpu>,
    weights: &crate::weights::Weights,
    opts: &TuneOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<TuneTable> {
    let families: Vec<(KernelFamily, Option<u32>)> = match opts.family {
        KernelFamily::Portable => vec![(KernelFamily::Portable, None)],
        KernelFamily::Subgroup => {
            let k = gpu.kernels(&KernelPolicy::subgroup())?;
            vec![(KernelFamily::Subgroup, k.subgroup_lanes)]
        }
        KernelFamily::Auto => {
            let mut v = vec![(KernelFamily::Portable, None)];
            if let Ok(l) = gpu.subgroup_support() {
                v.push((KernelFamily::Subgroup, Some(l)));
            }
            v
        }
    };
    let shapes = network_shapes(gpu, weights, opts)?;
    if shapes.is_empty() {
        bail!("no convolution shape to tune (--filter matches none)");
    }
    let backend = crate::backend::Backend::Gpu(gpu.clone());
    let timer = if gpu.has_timestamps() {
        "GPU timestamps"
    } else {
        "wall clock"
    };
    progress(&format!(
        "tuning {} convolution shapes at {}x{} on {} ({}; median of {} after a warm-up)",
        shapes.len(),
        opts.width,
        opts.height,
        gpu.name(),
        timer,
        opts.reps.max(1)
    ));
    let mut table = TuneTable::new(TuneKey::of(gpu), format!("{}x{}", opts.width, opts.height));
    for (si, key) in shapes.iter().enumerate() {
        let shape = ConvShape::parse(key).ok_or_else(|| err!("internal: shape key '{key}'"))?;
        let (g, inputs) = shape_graph(&shape)?;
        let g = Arc::new(g);
        let seen = crate::graph::record::conv_shapes(gpu, &g, &CompileOptions::default())?;
        if seen.len() != 1 || &seen[0].0 != key {
            progress(&format!(
                "  {key}: skipped (its one-node graph dispatches another shape)"
            ));
            continue;
        }
        let mut line = format!("[{}/{}] {key}:", si + 1, shapes.len());
        for &(fam, lanes) in &families {
            let policy = KernelPolicy {
                family: fam,
                ..Default::default()
            };
            let k = gpu.kernels(&policy)?;
            let default = ConvConfig::default_for(gpu.class(), k, shape.cout);
            let mut cands = candidates(fam, shape.cout, lanes, &gpu.limits);
            if let Some(m) = opts.max_candidates {
                cands.truncate(m);
            }
            let mut results: Vec<(ConvConfig, f64)> = Vec::new();
            for c in cands
                .iter()
                .chain((!cands.contains(&default)).then_some(&default))
            {
                let o = CompileOptions {
                    kernels: policy,
                    tuning: Some(Arc::new(TuneTable::forced(gpu, key, *c))),
                    ..Default::default()
                };
                let mut p = Program::compile(&backend, g.clone(), o)
                    .map_err(|e| e.context(format!("{key} with {}", c.name())))?;
                for (id, t) in &inputs {
                    p.set_input(*id, t)?;
                }
                let s = time_program(&mut p, opts.reps)
                    .map_err(|e| e.context(format!("{key} with {}", c.name())))?;
                results.push((*c, s));
            }
            let def_s = results
                .iter()
                .find(|(c, _)| *c == default)
                .map(|r| r.1)
                .unwrap_or(f64::NAN);
            let Some(&(best, best_s)) = results.iter().min_by(|a, b| a.1.total_cmp(&b.1)) else {
                continue;
            };
            table.entries.insert(
                (key.clone(), fam),
                TuneEntry {
                    config: best,
                    seconds: best_s,
                    default_seconds: def_s,
                },
            );
            line += &format!(
                " {} {} {:.3} ms, {:.2}x the default{} ({} candidates);",
                fam.name(),
                best.name(),
                best_s * 1e3,
                def_s / best_s,
                if best == default { " (it)" } else { "" },
                results.len()
            );
        }
        progress(line.trim_end_matches(';'));
    }
    Ok(table)
}
