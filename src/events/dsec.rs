//! DSEC `events.h5` and `rectify_map.h5`, through the pure-Rust `hdf5-reader` with our Blosc 1
//! decoder registered as HDF5 filter 32001.
//!
//! Layout: `/events/{x,y,p,t}` (x, y u16; p u8; t u32 µs relative to `t_offset`; other integer
//! widths are accepted), `/ms_to_idx` (u64; entry m = first index with `t >= 1000 m`),
//! `/t_offset` (i64 scalar). The reader reports times in absolute µs (`t + t_offset`).
//! Partial reads decode only the chunks they overlap (checked in a test with a byte-counting
//! storage).

use super::{blosc, EventFileInfo, EventReader, Events, Format, WindowInfo};
use crate::error::{Context, Error, Result};
use crate::{bail, err};
use hdf5_reader::{
    Dataset, Datatype, FilterRegistry, Hdf5File, OpenOptions, SliceInfo, SliceInfoElem, Storage,
};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// HDF5 filter id of Blosc.
pub const FILTER_BLOSC: u16 = 32001;
/// HDF5 filter id of Prophesee's ECF codec (Metavision HDF5 event files).
pub const FILTER_ECF: u16 = 0x8ECF;

fn registry() -> FilterRegistry {
    let mut reg = FilterRegistry::new();
    reg.register(
        FILTER_BLOSC,
        Box::new(|_desc, data, _elem| {
            blosc::decompress(data, u32::MAX as usize)
                .map_err(|e| hdf5_reader::error::Error::DecompressionError(e.0))
        }),
    );
    reg.register(
        FILTER_ECF,
        Box::new(|_, _, _| {
            Err(hdf5_reader::error::Error::UnsupportedFilter(
                "filter 0x8ECF (Prophesee ECF codec) is not supported; re-export the file without ECF (e.g. `metavision_file_to_hdf5` with no compression) or convert it to .raw/.dat first".into(),
            ))
        }),
    );
    reg
}

/// Open an HDF5 file with the Blosc filter registered.
pub fn open_h5(path: &Path) -> Result<Hdf5File> {
    Hdf5File::open_with_options(
        path,
        OpenOptions::default().with_filter_registry(registry()),
    )
    .map_err(|e| err!("{}: cannot open as HDF5: {e}", path.display()))
}

/// Open an HDF5 file from any storage (tests count the bytes read through it).
pub fn open_h5_storage(storage: Arc<dyn Storage>, name: &str) -> Result<Hdf5File> {
    Hdf5File::from_storage_with_options(
        storage,
        OpenOptions::default().with_filter_registry(registry()),
    )
    .map_err(|e| err!("{name}: cannot open as HDF5: {e}"))
}

fn h5err(name: &str, what: &str, e: hdf5_reader::error::Error) -> Error {
    let s = e.to_string();
    if s.contains("36559") || s.contains("0x8ECF") {
        return err!("{name}: {what}: filter 0x8ECF (Prophesee ECF codec) is not supported; re-export the file without ECF compression");
    }
    if s.contains("filter id") {
        return err!("{name}: {what}: unsupported HDF5 filter ({s}); supported: Blosc (32001: zstd/lz4/zlib), deflate, shuffle");
    }
    err!("{name}: {what}: {s}")
}

/// Integer dataset element type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum IntType {
    U8,
    U16,
    U32,
    U64,
    I8,
    I16,
    I32,
    I64,
}

fn int_type(ds: &Dataset, name: &str, what: &str) -> Result<IntType> {
    match ds.dtype() {
        Datatype::FixedPoint { size, signed, .. } => Ok(match (size, signed) {
            (1, false) => IntType::U8,
            (2, false) => IntType::U16,
            (4, false) => IntType::U32,
            (8, false) => IntType::U64,
            (1, true) => IntType::I8,
            (2, true) => IntType::I16,
            (4, true) => IntType::I32,
            (8, true) => IntType::I64,
            _ => bail!("{name}: {what} has a {size}-byte integer type"),
        }),
        d => bail!("{name}: {what} is not an integer dataset ({d:?})"),
    }
}

/// Read elements `[a, b)` of a 1-D integer dataset as i64.
fn read_i64(ds: &Dataset, ty: IntType, a: u64, b: u64, name: &str, what: &str) -> Result<Vec<i64>> {
    let sel = SliceInfo {
        selections: vec![SliceInfoElem::Slice {
            start: a,
            end: b,
            step: 1,
        }],
    };
    macro_rules! rd {
        ($t:ty) => {
            ds.read_slice::<$t>(&sel)
                .map_err(|e| h5err(name, &format!("{what}[{a}..{b}]"), e))?
                .into_iter()
                .map(|v| v as i64)
                .collect()
        };
    }
    Ok(match ty {
        IntType::U8 => rd!(u8),
        IntType::U16 => rd!(u16),
        IntType::U32 => rd!(u32),
        IntType::I8 => rd!(i8),
        IntType::I16 => rd!(i16),
        IntType::I32 => rd!(i32),
        IntType::I64 => rd!(i64),
        IntType::U64 => {
            let v = ds
                .read_slice::<u64>(&sel)
                .map_err(|e| h5err(name, &format!("{what}[{a}..{b}]"), e))?;
            let mut out = Vec::with_capacity(v.len());
            for x in v {
                out.push(
                    i64::try_from(x).map_err(|_| err!("{name}: {what} holds {x}, too large"))?,
                );
            }
            out
        }
    })
}

struct Col {
    ds: Dataset,
    ty: IntType,
    what: &'static str,
}

impl Col {
    fn read(&self, a: u64, b: u64, name: &str) -> Result<Vec<i64>> {
        read_i64(&self.ds, self.ty, a, b, name, self.what)
    }
}

/// DSEC-layout `events.h5` reader.
pub struct DsecReader {
    info: EventFileInfo,
    name: String,
    x: Col,
    y: Col,
    p: Col,
    t: Col,
    n: u64,
    ms_to_idx: Option<Vec<i64>>,
    pos: u64,
}

impl DsecReader {
    pub fn open(path: &Path) -> Result<DsecReader> {
        let f = open_h5(path)?;
        DsecReader::from_file(f, path)
    }

    pub fn from_file(f: Hdf5File, path: &Path) -> Result<DsecReader> {
        let name = path.display().to_string();
        if f.dataset("/CD/events").is_ok() {
            bail!("{name}: this is a Metavision HDF5 event file (/CD/events), not the DSEC layout; convert it to .raw/.dat with Metavision, or to DSEC with a Metavision-aware tool (its ECF compression, filter 0x8ECF, is not supported here)");
        }
        let col = |what: &'static str| -> Result<Col> {
            let ds = f.dataset(what).map_err(|_| {
                err!("{name}: dataset {what} is missing (a DSEC events.h5 has /events/x, /events/y, /events/p, /events/t, /ms_to_idx, /t_offset)")
            })?;
            if ds.ndim() != 1 {
                bail!("{name}: {what} has {} dimensions, expected 1", ds.ndim());
            }
            let ty = int_type(&ds, &name, what)?;
            Ok(Col { ds, ty, what })
        };
        let (x, y, p, t) = (
            col("/events/x")?,
            col("/events/y")?,
            col("/events/p")?,
            col("/events/t")?,
        );
        let n = t.ds.shape()[0];
        for c in [&x, &y, &p] {
            if c.ds.shape()[0] != n {
                bail!(
                    "{name}: {} has {} elements but /events/t has {n}",
                    c.what,
                    c.ds.shape()[0]
                );
            }
        }
        let mut info = EventFileInfo::new(path, Format::DsecH5);
        info.count = Some(n);
        info.t_offset = match f.dataset("/t_offset") {
            Ok(ds) => {
                let ty = int_type(&ds, &name, "/t_offset")?;
                let n_el = ds
                    .num_elements()
                    .map_err(|e| h5err(&name, "/t_offset", e))?;
                if n_el != 1 {
                    bail!("{name}: /t_offset has {n_el} elements, expected a scalar");
                }
                let v: Vec<i64> = match ty {
                    IntType::I64 => ds
                        .read_array::<i64>()
                        .map_err(|e| h5err(&name, "/t_offset", e))?
                        .into_iter()
                        .collect(),
                    IntType::U64 => ds
                        .read_array::<u64>()
                        .map_err(|e| h5err(&name, "/t_offset", e))?
                        .into_iter()
                        .map(|v| v as i64)
                        .collect(),
                    IntType::I32 => ds
                        .read_array::<i32>()
                        .map_err(|e| h5err(&name, "/t_offset", e))?
                        .into_iter()
                        .map(i64::from)
                        .collect(),
                    IntType::U32 => ds
                        .read_array::<u32>()
                        .map_err(|e| h5err(&name, "/t_offset", e))?
                        .into_iter()
                        .map(i64::from)
                        .collect(),
                    _ => bail!("{name}: /t_offset has an unexpected integer type"),
                };
                v[0]
            }
            Err(_) => {
                info.notes
                    .push("no /t_offset dataset: times are taken as stored (offset 0)".into());
                0
            }
        };
        let ms_to_idx = match f.dataset("/ms_to_idx") {
            Ok(ds) => {
                let ty = int_type(&ds, &name, "/ms_to_idx")?;
                let len = ds.shape().first().copied().unwrap_or(0);
                let v = read_i64(&ds, ty, 0, len, &name, "/ms_to_idx")?;
                if v.iter().any(|&i| i < 0 || i as u64 > n) || v.windows(2).any(|w| w[1] < w[0]) {
                    info.notes.push("/ms_to_idx is inconsistent (decreasing or out of range): ignored, windows use a binary search".into());
                    None
                } else {
                    Some(v)
                }
            }
            Err(_) => {
                info.notes.push(
                    "no /ms_to_idx dataset: windows use a binary search over /events/t".into(),
                );
                None
            }
        };
        let mut r = DsecReader {
            info,
            name,
            x,
            y,
            p,
            t,
            n,
            ms_to_idx,
            pos: 0,
        };
        if n > 0 {
            let a = r.t.read(0, 1, &r.name)?[0];
            let b = r.t.read(n - 1, n, &r.name)?[0];
            r.info.t_first = Some(a + r.info.t_offset);
            r.info.t_last = Some(b + r.info.t_offset);
        }
        Ok(r)
    }

    /// Stored (relative) time of event `i`.
    fn t_at(&self, i: u64) -> Result<i64> {
        Ok(self.t.read(i, i + 1, &self.name)?[0])
    }

    /// Read events `[a, b)` (times absolute).
    pub fn read_range(&self, a: u64, b: u64) -> Result<Events> {
        if a > b || b > self.n {
            bail!("{}: event range {a}..{b} outside 0..{}", self.name, self.n);
        }
        if a == b {
            return Ok(Events::default());
        }
        let off = self.info.t_offset;
        let name = &self.name;
        let sel = SliceInfo {
            selections: vec![SliceInfoElem::Slice {
                start: a,
                end: b,
                step: 1,
            }],
        };
        let t: Vec<i64> = if self.t.ty == IntType::U32 {
            let v = self
                .t
                .ds
                .read_slice::<u32>(&sel)
                .map_err(|e| h5err(name, &format!("/events/t[{a}..{b}]"), e))?;
            v.iter().map(|&v| v as i64 + off).collect()
        } else {
            self.t
                .read(a, b, name)?
                .into_iter()
                .map(|v| v + off)
                .collect()
        };
        let conv = |c: &Col, what: &str| -> Result<Vec<u16>> {
            if c.ty == IntType::U16 {
                let v =
                    c.ds.read_slice::<u16>(&sel)
                        .map_err(|e| h5err(name, &format!("{}[{a}..{b}]", c.what), e))?;
                return Ok(v.into_raw_vec_and_offset().0);
            }
            c.read(a, b, name)?
                .into_iter()
                .enumerate()
                .map(|(i, v)| super::coord(v, what, a + i as u64, name))
                .collect()
        };
        let x = conv(&self.x, "x")?;
        let y = conv(&self.y, "y")?;
        let p: Vec<u8> = if self.p.ty == IntType::U8 {
            let v = self
                .p
                .ds
                .read_slice::<u8>(&sel)
                .map_err(|e| h5err(name, &format!("/events/p[{a}..{b}]"), e))?;
            let v = v.into_raw_vec_and_offset().0;
            if let Some(i) = v.iter().position(|&p| p > 1) {
                bail!(
                    "{name}: event {} has polarity {} (expected 0/1)",
                    a + i as u64,
                    v[i]
                );
            }
            v
        } else {
            self.p
                .read(a, b, name)?
                .into_iter()
                .enumerate()
                .map(|(i, v)| super::polarity(v, a + i as u64, name))
                .collect::<Result<Vec<u8>>>()?
        };
        if t.len() != (b - a) as usize
            || x.len() != t.len()
            || y.len() != t.len()
            || p.len() != t.len()
        {
            bail!("{name}: reading events {a}..{b} returned columns of different lengths");
        }
        Ok(Events { t, x, y, p })
    }

    /// Number of events with stored time `< t_rel` (searchsorted left), via `ms_to_idx` as
    /// the official slicer does, with a binary search over `t` as the fallback.
    pub fn index_before(&self, t_rel: i64) -> Result<u64> {
        if self.n == 0 {
            return Ok(0);
        }
        let (mut lo, mut hi) = (0u64, self.n);
        if let Some(m) = &self.ms_to_idx {
            // Official window: [ms_to_idx[floor((t-1000)/1000)], ms_to_idx[ceil(t/1000)]).
            let ms_a = (t_rel - 1000).div_euclid(1000);
            let ms_b = t_rel.div_euclid(1000) + i64::from(t_rel.rem_euclid(1000) != 0);
            let a = if ms_a < 0 {
                0
            } else {
                m.get(ms_a as usize).map_or(self.n, |&v| v as u64)
            };
            let b = if ms_b < 0 {
                0
            } else {
                m.get(ms_b as usize).map_or(self.n, |&v| v as u64)
            };
            if a <= b {
                lo = a;
                hi = b;
            }
        }
        // Binary search in [lo, hi) on blocks of t (one read per step for a wide range).
        let found = self.search(lo, hi, t_rel)?;
        // Check the boundaries; fall back to a global search if ms_to_idx misled us.
        let ok_left = found == 0 || self.t_at(found - 1)? < t_rel;
        let ok_right = found == self.n || self.t_at(found)? >= t_rel;
        if ok_left && ok_right {
            return Ok(found);
        }
        let g = self.search(0, self.n, t_rel)?;
        let ok_left = g == 0 || self.t_at(g - 1)? < t_rel;
        let ok_right = g == self.n || self.t_at(g)? >= t_rel;
        if !(ok_left && ok_right) {
            bail!(
                "{}: /events/t is not sorted around index {g}: cannot locate time {}",
                self.name,
                t_rel + self.info.t_offset
            );
        }
        Ok(g)
    }

    fn search(&self, mut lo: u64, mut hi: u64, t_rel: i64) -> Result<u64> {
        // Narrow with single-element probes while the range is wide, then read the rest.
        while hi - lo > 65536 {
            let mid = lo + (hi - lo) / 2;
            if self.t_at(mid)? < t_rel {
                lo = mid + 1;
            } else {
                hi = mid;
            }
        }
        let v = self.t.read(lo, hi, &self.name)?;
        Ok(lo + v.partition_point(|&t| t < t_rel) as u64)
    }
}

impl EventReader for DsecReader {
    fn info(&self) -> &EventFileInfo {
        &self.info
    }
    fn rewind(&mut self) -> Result<()> {
        self.pos = 0;
        Ok(())
    }
    fn read_chunk(&mut self, max: usize) -> Result<Option<Events>> {
        if self.pos >= self.n {
            return Ok(None);
        }
        let b = (self.pos + max.max(1) as u64).min(self.n);
        let ev = self.read_range(self.pos, b)?;
        self.pos = b;
        Ok(Some(ev))
    }
    fn progress(&self) -> (u64, u64) {
        (self.pos, self.n)
    }
    fn window_before(&mut self, t_end: i64, n: usize) -> Result<(Events, WindowInfo)> {
        let t_rel = t_end
            .checked_sub(self.info.t_offset)
            .context("time overflow")?;
        let end = self.index_before(t_rel)?;
        let start = end.saturating_sub(n as u64);
        let ev = self.read_range(start, end)?;
        if let Some(i) = ev.first_unsorted() {
            bail!("{}: timestamps decrease at event {} inside the window: the file is not sorted by time", self.name, start + i as u64);
        }
        Ok((ev, WindowInfo { t_end, start, end }))
    }
}

/// A DSEC rectify map: `(x_rect, y_rect) = data[(y * width + x) * 2 ..][..2]`.
#[derive(Clone, Debug, PartialEq)]
pub struct RectifyMap {
    pub width: usize,
    pub height: usize,
    /// `[height, width, 2]` row-major.
    pub data: Vec<f32>,
}

impl RectifyMap {
    #[inline]
    pub fn get(&self, x: usize, y: usize) -> (f32, f32) {
        let i = (y * self.width + x) * 2;
        (self.data[i], self.data[i + 1])
    }
}

/// Load `rectify_map.h5` (dataset `rectify_map`, float32/float64 `[H, W, 2]`).
pub fn load_rectify_map(path: &Path) -> Result<RectifyMap> {
    let name = path.display().to_string();
    let f = open_h5(path)?;
    let ds = f
        .dataset("/rectify_map")
        .map_err(|_| err!("{name}: dataset /rectify_map is missing (a DSEC rectify_map.h5 holds float32 [480, 640, 2])"))?;
    let shape = ds.shape().to_vec();
    if shape.len() != 3 || shape[2] != 2 || shape[0] == 0 || shape[1] == 0 {
        bail!("{name}: /rectify_map has shape {shape:?}, expected [H, W, 2]");
    }
    let data: Vec<f32> = match ds.dtype() {
        Datatype::FloatingPoint { size: 4, .. } => ds
            .read_array::<f32>()
            .map_err(|e| h5err(&name, "/rectify_map", e))?
            .into_iter()
            .collect(),
        Datatype::FloatingPoint { size: 8, .. } => ds
            .read_array::<f64>()
            .map_err(|e| h5err(&name, "/rectify_map", e))?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        d => bail!("{name}: /rectify_map is not a float dataset ({d:?})"),
    };
    let (h, w) = (shape[0] as usize, shape[1] as usize);
    if data.len() != h * w * 2 {
        bail!(
            "{name}: /rectify_map holds {} values, expected {}",
            data.len(),
            h * w * 2
        );
    }
    Ok(RectifyMap {
        width: w,
        height: h,
        data,
    })
}

/// Path of the `rectify_map.h5` beside a DSEC `events.h5`, if it exists.
pub fn sibling_rectify_map(events: &Path) -> Option<PathBuf> {
    let p = events.parent()?.join("rectify_map.h5");
    p.exists().then_some(p)
}
