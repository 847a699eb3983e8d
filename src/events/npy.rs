//! NumPy `.npy` and `.npz` event files.
//!
//! - `.npy` with a structured dtype holding integer fields `x`, `y`, `p`, `t` (Metavision
//!   EventCD: `[('x','<u2'),('y','<u2'),('p','<i2'),('t','<i8')]`, t in µs), read by binary
//!   search on the records.
//! - `.npy` float (N, 4) in MVSEC column order `x, y, t [s], p` (C or Fortran order),
//!   t rounded to µs, p -1/+1 or 0/1.
//! - `.npz` (zip, stored or deflated, zip64 aware) with 1-D members `t`, `x`, `y`, `p`:
//!   integer `t` is µs, float `t` is seconds. Stored members are read by binary search;
//!   deflated ones are streamed (a window costs one pass).

use super::prophesee::{indexed_window, Indexed};
use super::{EventFileInfo, EventReader, Events, Format, WindowInfo};
use crate::error::{Context, Result};
use crate::{bail, err};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;

/// Numeric element type of a `.npy` array or field.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NumTy {
    Int {
        size: usize,
        signed: bool,
        big: bool,
    },
    Float {
        size: usize,
        big: bool,
    },
    Bool,
}

impl NumTy {
    pub fn parse(s: &str) -> Option<NumTy> {
        let b = s.as_bytes();
        if b.len() < 2 {
            return None;
        }
        let (order, rest) = match b[0] {
            b'<' | b'|' | b'=' => (false, &s[1..]),
            b'>' => (true, &s[1..]),
            _ => (false, s),
        };
        let (k, n) = rest.split_at(1);
        let size: usize = n.parse().ok()?;
        match (k, size) {
            ("b", 1) => Some(NumTy::Bool),
            ("u", 1 | 2 | 4 | 8) => Some(NumTy::Int {
                size,
                signed: false,
                big: order,
            }),
            ("i", 1 | 2 | 4 | 8) => Some(NumTy::Int {
                size,
                signed: true,
                big: order,
            }),
            ("f", 4 | 8) => Some(NumTy::Float { size, big: order }),
            _ => None,
        }
    }
    pub fn size(self) -> usize {
        match self {
            NumTy::Int { size, .. } | NumTy::Float { size, .. } => size,
            NumTy::Bool => 1,
        }
    }
    pub fn is_float(self) -> bool {
        matches!(self, NumTy::Float { .. })
    }
    /// Value as f64 (integers exact up to 2^53) and as i64 (floats truncated: not used).
    pub fn get_f64(self, b: &[u8]) -> f64 {
        match self {
            NumTy::Float { size: 4, big } => {
                let a = [b[0], b[1], b[2], b[3]];
                (if big {
                    f32::from_be_bytes(a)
                } else {
                    f32::from_le_bytes(a)
                }) as f64
            }
            NumTy::Float { big, .. } => {
                let a = [b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]];
                if big {
                    f64::from_be_bytes(a)
                } else {
                    f64::from_le_bytes(a)
                }
            }
            _ => self.get_i64(b) as f64,
        }
    }
    pub fn get_i64(self, b: &[u8]) -> i64 {
        match self {
            NumTy::Bool => (b[0] != 0) as i64,
            NumTy::Int { size, signed, big } => {
                let mut a = [0u8; 8];
                if big {
                    for k in 0..size {
                        a[k] = b[size - 1 - k];
                    }
                } else {
                    a[..size].copy_from_slice(&b[..size]);
                }
                let u = u64::from_le_bytes(a);
                if signed && size < 8 {
                    let sh = 64 - 8 * size as u32;
                    ((u << sh) as i64) >> sh
                } else {
                    u as i64
                }
            }
            NumTy::Float { .. } => self.get_f64(b) as i64,
        }
    }
}

/// A tiny parser for the Python literal in a `.npy` header.
#[derive(Clone, Debug, PartialEq)]
pub enum Py {
    Str(String),
    Int(i64),
    Bool(bool),
    List(Vec<Py>),
    Dict(Vec<(String, Py)>),
}

struct PyParser<'a> {
    s: &'a [u8],
    i: usize,
}

impl PyParser<'_> {
    fn ws(&mut self) {
        while self.i < self.s.len() && (self.s[self.i] as char).is_whitespace() {
            self.i += 1;
        }
    }
    fn peek(&mut self) -> Option<u8> {
        self.ws();
        self.s.get(self.i).copied()
    }
    fn value(&mut self, depth: usize) -> Option<Py> {
        if depth > 16 {
            return None;
        }
        match self.peek()? {
            b'{' => {
                self.i += 1;
                let mut d = Vec::new();
                loop {
                    if self.peek()? == b'}' {
                        self.i += 1;
                        return Some(Py::Dict(d));
                    }
                    let Py::Str(k) = self.value(depth + 1)? else {
                        return None;
                    };
                    if self.peek()? != b':' {
                        return None;
                    }
                    self.i += 1;
                    let v = self.value(depth + 1)?;
                    d.push((k, v));
                    match self.peek()? {
                        b',' => self.i += 1,
                        b'}' => {}
                        _ => return None,
                    }
                }
            }
            c @ (b'[' | b'(') => {
                let close = if c == b'[' { b']' } else { b')' };
                self.i += 1;
                let mut l = Vec::new();
                loop {
                    if self.peek()? == close {
                        self.i += 1;
                        return Some(Py::List(l));
                    }
                    l.push(self.value(depth + 1)?);
                    match self.peek()? {
                        b',' => self.i += 1,
                        c2 if c2 == close => {}
                        _ => return None,
                    }
                }
            }
            q @ (b'\'' | b'"') => {
                self.i += 1;
                let st = self.i;
                while self.i < self.s.len() && self.s[self.i] != q {
                    self.i += 1;
                }
                let v = std::str::from_utf8(self.s.get(st..self.i)?)
                    .ok()?
                    .to_string();
                self.i += 1;
                Some(Py::Str(v))
            }
            _ => {
                let st = self.i;
                while self.i < self.s.len()
                    && (self.s[self.i].is_ascii_alphanumeric() || self.s[self.i] == b'-')
                {
                    self.i += 1;
                }
                let w = std::str::from_utf8(&self.s[st..self.i]).ok()?;
                match w {
                    "True" => Some(Py::Bool(true)),
                    "False" => Some(Py::Bool(false)),
                    _ => w.parse().ok().map(Py::Int),
                }
            }
        }
    }
}

/// The dtype of a `.npy` array.
#[derive(Clone, Debug, PartialEq)]
pub enum Dtype {
    Simple(NumTy),
    /// (name, type, byte offset) fields and the record size.
    Record(Vec<(String, NumTy, usize)>, usize),
}

/// A parsed `.npy` header.
#[derive(Clone, Debug)]
pub struct NpyHeader {
    pub dtype: Dtype,
    pub fortran: bool,
    pub shape: Vec<u64>,
    /// Offset of the data from the start of the `.npy` bytes.
    pub data_offset: u64,
}

impl NpyHeader {
    pub fn count(&self) -> u64 {
        self.shape.iter().product()
    }
}

/// Parse a `.npy` header from its first bytes (`head` must hold the whole header).
pub fn parse_npy_header(head: &[u8], name: &str) -> Result<NpyHeader> {
    if !head.starts_with(b"\x93NUMPY") || head.len() < 10 {
        bail!("{name}: not a .npy file (no \\x93NUMPY signature)");
    }
    let major = head[6];
    let (hlen, hstart) = match major {
        1 => (u16::from_le_bytes([head[8], head[9]]) as usize, 10),
        2 | 3 => {
            if head.len() < 12 {
                bail!("{name}: truncated .npy header");
            }
            (
                u32::from_le_bytes([head[8], head[9], head[10], head[11]]) as usize,
                12,
            )
        }
        v => bail!("{name}: unsupported .npy format version {v}"),
    };
    let text = head
        .get(hstart..hstart + hlen)
        .ok_or_else(|| err!("{name}: truncated .npy header ({hlen} bytes announced)"))?;
    let mut p = PyParser { s: text, i: 0 };
    let Some(Py::Dict(d)) = p.value(0) else {
        bail!(
            "{name}: cannot parse the .npy header '{}'",
            String::from_utf8_lossy(text).trim()
        );
    };
    let get = |k: &str| d.iter().find(|(kk, _)| kk == k).map(|(_, v)| v.clone());
    let descr = get("descr").ok_or_else(|| err!("{name}: .npy header has no 'descr'"))?;
    let dtype = match descr {
        Py::Str(s) => Dtype::Simple(
            NumTy::parse(&s).ok_or_else(|| err!("{name}: unsupported .npy dtype '{s}'"))?,
        ),
        Py::List(fields) => {
            let mut out = Vec::new();
            let mut off = 0usize;
            for f in fields {
                let Py::List(parts) = f else {
                    bail!("{name}: unsupported structured dtype")
                };
                let (Some(Py::Str(n)), Some(Py::Str(t))) = (parts.first(), parts.get(1)) else {
                    bail!("{name}: unsupported structured dtype field");
                };
                if parts.len() != 2 {
                    bail!("{name}: structured field '{n}' has a sub-array shape (unsupported)");
                }
                let ty = NumTy::parse(t)
                    .ok_or_else(|| err!("{name}: field '{n}' has unsupported type '{t}'"))?;
                out.push((n.clone(), ty, off));
                off += ty.size();
            }
            Dtype::Record(out, off)
        }
        _ => bail!("{name}: unsupported .npy descr"),
    };
    let fortran = matches!(get("fortran_order"), Some(Py::Bool(true)));
    let shape = match get("shape") {
        Some(Py::List(l)) => l
            .iter()
            .map(|v| match v {
                Py::Int(i) if *i >= 0 => Ok(*i as u64),
                _ => Err(err!("{name}: bad .npy shape")),
            })
            .collect::<Result<Vec<u64>>>()?,
        _ => bail!("{name}: .npy header has no shape"),
    };
    Ok(NpyHeader {
        dtype,
        fortran,
        shape,
        data_offset: (hstart + hlen) as u64,
    })
}

fn read_at(f: &mut File, off: u64, buf: &mut [u8], name: &str) -> Result<()> {
    f.seek(SeekFrom::Start(off))
        .with_context(|| format!("{name}: seek"))?;
    f.read_exact(buf).map_err(|e| {
        err!(
            "{name}: truncated or unreadable at byte {off} ({} bytes): {e}",
            buf.len()
        )
    })
}

fn read_head(f: &mut File, off: u64, name: &str) -> Result<NpyHeader> {
    let mut head = Vec::new();
    f.seek(SeekFrom::Start(off))
        .with_context(|| format!("{name}: seek"))?;
    f.take(1 << 16)
        .read_to_end(&mut head)
        .with_context(|| format!("{name}: read"))?;
    parse_npy_header(&head, name)
}

fn time_us(v: f64, float_seconds: bool) -> i64 {
    if float_seconds {
        (v * 1e6).round_ties_even() as i64
    } else {
        v as i64
    }
}

/// Column access for a structured or (N,4) `.npy`.
#[derive(Clone, Debug)]
struct Layout {
    /// (type, byte offset inside the record or column start, stride)
    cols: [(NumTy, u64, u64); 4], // t, x, y, p
}

/// `.npy` reader (random access).
pub struct NpyReader {
    info: EventFileInfo,
    name: String,
    file: File,
    base: u64,
    n: u64,
    lay: Layout,
    pos: u64,
}

/// Open a `.npy` event file.
pub fn open_npy(path: &Path) -> Result<Box<dyn EventReader>> {
    Ok(Box::new(NpyReader::open(path)?))
}

impl NpyReader {
    pub fn open(path: &Path) -> Result<NpyReader> {
        let name = path.display().to_string();
        let mut file = File::open(path).with_context(|| format!("{name}: cannot open"))?;
        let len = file
            .metadata()
            .with_context(|| format!("{name}: stat"))?
            .len();
        let h = read_head(&mut file, 0, &name)?;
        let (format, lay, n, bytes) = match &h.dtype {
            Dtype::Record(fields, rec) => {
                let find = |k: &str| -> Result<(NumTy, u64, u64)> {
                    let (_, ty, off) = fields.iter().find(|(n, _, _)| n == k).ok_or_else(|| {
                        err!(
                            "{name}: structured .npy has no field '{k}' (fields: {})",
                            fields
                                .iter()
                                .map(|f| f.0.as_str())
                                .collect::<Vec<_>>()
                                .join(", ")
                        )
                    })?;
                    Ok((*ty, *off as u64, *rec as u64))
                };
                if h.shape.len() != 1 {
                    bail!(
                        "{name}: structured .npy has shape {:?}, expected 1-D",
                        h.shape
                    );
                }
                let cols = [find("t")?, find("x")?, find("y")?, find("p")?];
                for (c, k) in cols.iter().zip(["t", "x", "y", "p"]) {
                    if c.0.is_float() && k != "t" {
                        bail!("{name}: field '{k}' is a float (expected integers)");
                    }
                }
                (
                    Format::NpyEventCd,
                    Layout { cols },
                    h.shape[0],
                    h.shape[0].checked_mul(*rec as u64),
                )
            }
            Dtype::Simple(ty) => {
                if h.shape.len() != 2 || h.shape[1] != 4 {
                    bail!("{name}: plain .npy of shape {:?}: expected (N, 4) columns x, y, t [s], p or a structured EventCD array", h.shape);
                }
                let n = h.shape[0];
                let es = ty.size() as u64;
                // Column c of row i: C order at (4i + c)*es, Fortran at (c*n + i)*es.
                let col = |c: u64| {
                    if h.fortran {
                        (*ty, c * n * es, es)
                    } else {
                        (*ty, c * es, 4 * es)
                    }
                };
                let cols = [col(2), col(0), col(1), col(3)];
                (Format::NpyXytp, Layout { cols }, n, n.checked_mul(4 * es))
            }
        };
        let bytes = bytes.ok_or_else(|| err!("{name}: .npy shape too large"))?;
        if h.data_offset + bytes > len {
            bail!(
                "{name}: truncated: the header promises {bytes} data bytes, the file has {}",
                len - h.data_offset.min(len)
            );
        }
        let mut info = EventFileInfo::new(path, format);
        info.count = Some(n);
        let mut r = NpyReader {
            info,
            name,
            file,
            base: h.data_offset,
            n,
            lay,
            pos: 0,
        };
        if n > 0 {
            r.info.t_first = Some(r.t_at(0)?);
            r.info.t_last = Some(r.t_at(n - 1)?);
        }
        Ok(r)
    }

    fn offset(&self, c: usize, i: u64) -> u64 {
        let (_, o, stride) = self.lay.cols[c];
        self.base + o + i * stride
    }
}

impl Indexed for NpyReader {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn count(&self) -> u64 {
        self.n
    }
    fn t_at(&mut self, i: u64) -> Result<i64> {
        let (ty, _, _) = self.lay.cols[0];
        let mut b = [0u8; 8];
        let off = self.offset(0, i);
        read_at(&mut self.file, off, &mut b[..ty.size()], &self.name)?;
        Ok(if ty.is_float() {
            time_us(ty.get_f64(&b), true)
        } else {
            ty.get_i64(&b)
        })
    }
    fn read_range(&mut self, a: u64, b: u64) -> Result<Events> {
        let n = (b - a) as usize;
        let mut ev = Events::with_capacity(n);
        if n == 0 {
            return Ok(ev);
        }
        // Read the byte span covering each column (records are interleaved in C order).
        let mut cols: Vec<Vec<u8>> = Vec::with_capacity(4);
        for c in 0..4 {
            let (ty, _, stride) = self.lay.cols[c];
            let start = self.offset(c, a);
            let span = (n as u64 - 1) * stride + ty.size() as u64;
            let mut buf = vec![0u8; span as usize];
            read_at(&mut self.file, start, &mut buf, &self.name)?;
            cols.push(buf);
        }
        let get = |c: usize, k: usize| -> &[u8] {
            let (ty, _, stride) = self.lay.cols[c];
            let o = k * stride as usize;
            &cols[c][o..o + ty.size()]
        };
        for k in 0..n {
            let i = a + k as u64;
            let (tt, xt, yt, pt) = (
                self.lay.cols[0].0,
                self.lay.cols[1].0,
                self.lay.cols[2].0,
                self.lay.cols[3].0,
            );
            let t = if tt.is_float() {
                time_us(tt.get_f64(get(0, k)), true)
            } else {
                tt.get_i64(get(0, k))
            };
            let xv = if xt.is_float() {
                float_int(xt.get_f64(get(1, k)), "x", i, &self.name)?
            } else {
                xt.get_i64(get(1, k))
            };
            let yv = if yt.is_float() {
                float_int(yt.get_f64(get(2, k)), "y", i, &self.name)?
            } else {
                yt.get_i64(get(2, k))
            };
            let pv = if pt.is_float() {
                float_int(pt.get_f64(get(3, k)), "p", i, &self.name)?
            } else {
                pt.get_i64(get(3, k))
            };
            ev.push(
                t,
                super::coord(xv, "x", i, &self.name)?,
                super::coord(yv, "y", i, &self.name)?,
                super::polarity(pv, i, &self.name)?,
            );
        }
        Ok(ev)
    }
}

fn float_int(v: f64, what: &str, i: u64, name: &str) -> Result<i64> {
    if v.fract() != 0.0 || !v.is_finite() {
        bail!("{name}: event {i} has non-integer {what} = {v}");
    }
    Ok(v as i64)
}

impl EventReader for NpyReader {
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
        indexed_window(self, t_end, n)
    }
}

// ---------------------------------------------------------------------------------------
// ZIP (npz)

/// One member of a zip archive.
#[derive(Clone, Debug)]
pub struct ZipEntry {
    pub name: String,
    pub method: u16,
    pub compressed: u64,
    pub size: u64,
    pub crc: u32,
    /// Offset of the member's data (after its local header).
    pub data_offset: u64,
}

fn le16(b: &[u8], o: usize) -> u16 {
    u16::from_le_bytes([b[o], b[o + 1]])
}
fn le32(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}
fn le64(b: &[u8], o: usize) -> u64 {
    u64::from_le_bytes([
        b[o],
        b[o + 1],
        b[o + 2],
        b[o + 3],
        b[o + 4],
        b[o + 5],
        b[o + 6],
        b[o + 7],
    ])
}

/// List the members of a zip file from its central directory (zip64 aware).
pub fn zip_entries(f: &mut File, name: &str) -> Result<Vec<ZipEntry>> {
    let len = f.metadata().with_context(|| format!("{name}: stat"))?.len();
    let tail_len = len.min(65536 + 22);
    let mut tail = vec![0u8; tail_len as usize];
    read_at(f, len - tail_len, &mut tail, name)?;
    let eocd = (0..tail.len().saturating_sub(21))
        .rev()
        .find(|&i| le32(&tail, i) == 0x0605_4b50)
        .ok_or_else(|| {
            err!("{name}: not a zip/npz archive or truncated (no end-of-central-directory record)")
        })?;
    let mut count = le16(&tail, eocd + 10) as u64;
    let mut cd_size = le32(&tail, eocd + 12) as u64;
    let mut cd_off = le32(&tail, eocd + 16) as u64;
    if cd_off == 0xFFFF_FFFF || count == 0xFFFF || cd_size == 0xFFFF_FFFF {
        // zip64 end of central directory locator just before the EOCD.
        if eocd < 20 || le32(&tail, eocd - 20) != 0x0706_4b50 {
            bail!("{name}: zip64 archive without a zip64 locator");
        }
        let z64 = le64(&tail, eocd - 20 + 8);
        let mut rec = [0u8; 56];
        read_at(f, z64, &mut rec, name)?;
        if le32(&rec, 0) != 0x0606_4b50 {
            bail!("{name}: bad zip64 end-of-central-directory record");
        }
        count = le64(&rec, 32);
        cd_size = le64(&rec, 40);
        cd_off = le64(&rec, 48);
    }
    if cd_off.checked_add(cd_size).is_none_or(|e| e > len) || cd_size > 1 << 26 {
        bail!("{name}: truncated: the zip central directory lies outside the file");
    }
    let mut cd = vec![0u8; cd_size as usize];
    read_at(f, cd_off, &mut cd, name)?;
    let mut out = Vec::new();
    let mut o = 0usize;
    for _ in 0..count {
        if o + 46 > cd.len() || le32(&cd, o) != 0x0201_4b50 {
            bail!(
                "{name}: damaged zip central directory at entry {}",
                out.len()
            );
        }
        let method = le16(&cd, o + 10);
        let crc = le32(&cd, o + 16);
        let mut comp = le32(&cd, o + 20) as u64;
        let mut size = le32(&cd, o + 24) as u64;
        let nlen = le16(&cd, o + 28) as usize;
        let xlen = le16(&cd, o + 30) as usize;
        let clen = le16(&cd, o + 32) as usize;
        let mut lho = le32(&cd, o + 42) as u64;
        let end = o + 46 + nlen + xlen + clen;
        if end > cd.len() {
            bail!("{name}: damaged zip central directory");
        }
        let ename = String::from_utf8_lossy(&cd[o + 46..o + 46 + nlen]).to_string();
        // zip64 extra field.
        let mut x = o + 46 + nlen;
        let xend = x + xlen;
        while x + 4 <= xend {
            let id = le16(&cd, x);
            let sz = le16(&cd, x + 2) as usize;
            if id == 1 {
                let mut q = x + 4;
                if size == 0xFFFF_FFFF && q + 8 <= xend {
                    size = le64(&cd, q);
                    q += 8;
                }
                if comp == 0xFFFF_FFFF && q + 8 <= xend {
                    comp = le64(&cd, q);
                    q += 8;
                }
                if lho == 0xFFFF_FFFF && q + 8 <= xend {
                    lho = le64(&cd, q);
                }
            }
            x += 4 + sz;
        }
        let mut lh = [0u8; 30];
        read_at(f, lho, &mut lh, name)?;
        if le32(&lh, 0) != 0x0403_4b50 {
            bail!("{name}: damaged zip: no local header for '{ename}' at byte {lho}");
        }
        let data_offset = lho + 30 + le16(&lh, 26) as u64 + le16(&lh, 28) as u64;
        if data_offset.checked_add(comp).is_none_or(|e| e > len) {
            bail!("{name}: truncated: member '{ename}' ends past the end of the file");
        }
        out.push(ZipEntry {
            name: ename,
            method,
            compressed: comp,
            size,
            crc,
            data_offset,
        });
        o = end;
    }
    Ok(out)
}

/// One 1-D array member of an npz.
struct Member {
    ty: NumTy,
    n: u64,
    src: MemberSrc,
    pos: u64,
}

enum MemberSrc {
    /// Stored: data at this absolute offset in the file.
    Stored { file: File, data: u64 },
    /// Deflated: a streaming decoder positioned after the npy header.
    Deflated {
        entry: ZipEntry,
        path: std::path::PathBuf,
        dec: Box<flate2::read::DeflateDecoder<std::io::Take<BufReader<File>>>>,
        data_in_member: u64,
    },
}

impl Member {
    fn open(path: &Path, e: &ZipEntry, name: &str) -> Result<Member> {
        let mname = format!("{name}:{}", e.name);
        match e.method {
            0 => {
                let mut file = File::open(path).with_context(|| format!("{name}: open"))?;
                let h = read_head(&mut file, e.data_offset, &mname)?;
                let ty = member_type(&h, &mname)?;
                let n = h.count();
                if h.data_offset + n * ty.size() as u64 > e.size {
                    bail!(
                        "{mname}: truncated: the member holds fewer bytes than its header promises"
                    );
                }
                Ok(Member {
                    ty,
                    n,
                    src: MemberSrc::Stored {
                        file,
                        data: e.data_offset + h.data_offset,
                    },
                    pos: 0,
                })
            }
            8 => {
                let mut dec = deflater(path, e, name)?;
                let io =
                    |err: std::io::Error| err!("{mname}: cannot inflate the .npy header: {err}");
                let mut head = vec![0u8; 10];
                dec.read_exact(&mut head).map_err(io)?;
                let hl = if head[6] == 1 {
                    u16::from_le_bytes([head[8], head[9]]) as usize
                } else {
                    let mut two = [0u8; 2];
                    dec.read_exact(&mut two).map_err(io)?;
                    head.extend_from_slice(&two);
                    u32::from_le_bytes([head[8], head[9], head[10], head[11]]) as usize
                };
                if hl > 1 << 16 {
                    bail!("{mname}: .npy header of {hl} bytes is too long");
                }
                let mut rest = vec![0u8; hl];
                dec.read_exact(&mut rest).map_err(io)?;
                head.extend_from_slice(&rest);
                let h = parse_npy_header(&head, &mname)?;
                let ty = member_type(&h, &mname)?;
                let n = h.count();
                Ok(Member {
                    ty,
                    n,
                    src: MemberSrc::Deflated {
                        entry: e.clone(),
                        path: path.to_path_buf(),
                        dec: Box::new(dec),
                        data_in_member: h.data_offset,
                    },
                    pos: 0,
                })
            }
            m => bail!(
                "{mname}: zip compression method {m} is not supported (stored and deflate are)"
            ),
        }
    }

    fn rewind(&mut self, name: &str) -> Result<()> {
        if let MemberSrc::Deflated {
            entry,
            path,
            dec,
            data_in_member,
        } = &mut self.src
        {
            let mut d = deflater(path, entry, name)?;
            std::io::copy(&mut (&mut d).take(*data_in_member), &mut std::io::sink())
                .with_context(|| format!("{name}: inflate"))?;
            *dec = Box::new(d);
        }
        self.pos = 0;
        Ok(())
    }

    /// Raw bytes of elements [pos, pos + k).
    fn next(&mut self, k: usize, name: &str) -> Result<Vec<u8>> {
        let mut buf = vec![0u8; k * self.ty.size()];
        match &mut self.src {
            MemberSrc::Stored { file, data } => {
                let off = *data + self.pos * self.ty.size() as u64;
                read_at(file, off, &mut buf, name)?;
            }
            MemberSrc::Deflated { dec, .. } => {
                dec.read_exact(&mut buf).map_err(|e| {
                    err!(
                        "{name}: truncated or damaged deflate stream at element {}: {e}",
                        self.pos
                    )
                })?;
            }
        }
        self.pos += k as u64;
        Ok(buf)
    }

    fn value_at(&mut self, i: u64, name: &str) -> Result<Option<Vec<u8>>> {
        match &mut self.src {
            MemberSrc::Stored { file, data } => {
                let mut b = vec![0u8; self.ty.size()];
                read_at(file, *data + i * self.ty.size() as u64, &mut b, name)?;
                Ok(Some(b))
            }
            MemberSrc::Deflated { .. } => Ok(None),
        }
    }
}

fn deflater(
    path: &Path,
    e: &ZipEntry,
    name: &str,
) -> Result<flate2::read::DeflateDecoder<std::io::Take<BufReader<File>>>> {
    let mut f = File::open(path).with_context(|| format!("{name}: open"))?;
    f.seek(SeekFrom::Start(e.data_offset))
        .with_context(|| format!("{name}: seek"))?;
    Ok(flate2::read::DeflateDecoder::new(
        BufReader::with_capacity(1 << 20, f).take(e.compressed),
    ))
}

fn member_type(h: &NpyHeader, name: &str) -> Result<NumTy> {
    match h.dtype {
        Dtype::Simple(t) if h.shape.len() == 1 => Ok(t),
        _ => bail!(
            "{name}: expected a 1-D numeric array, found shape {:?}",
            h.shape
        ),
    }
}

/// `.npz` reader with members t, x, y, p.
pub struct NpzReader {
    info: EventFileInfo,
    name: String,
    m: Vec<Member>, // t, x, y, p
    n: u64,
    pos: u64,
    random: bool,
}

/// Open a `.npz` event file.
pub fn open_npz(path: &Path) -> Result<Box<dyn EventReader>> {
    Ok(Box::new(NpzReader::open(path)?))
}

impl NpzReader {
    pub fn open(path: &Path) -> Result<NpzReader> {
        let name = path.display().to_string();
        let mut f = File::open(path).with_context(|| format!("{name}: cannot open"))?;
        let entries = zip_entries(&mut f, &name)?;
        let find = |k: &str| -> Result<&ZipEntry> {
            entries.iter().find(|e| e.name == format!("{k}.npy") || e.name == k).ok_or_else(|| {
                err!("{name}: array '{k}' is missing (an event .npz holds t, x, y, p; found: {})", entries.iter().map(|e| e.name.as_str()).collect::<Vec<_>>().join(", "))
            })
        };
        let mut m = Vec::new();
        for k in ["t", "x", "y", "p"] {
            m.push(Member::open(path, find(k)?, &name)?);
        }
        let n = m[0].n;
        for (mm, k) in m.iter().zip(["t", "x", "y", "p"]) {
            if mm.n != n {
                bail!("{name}: array '{k}' has {} elements but 't' has {n}", mm.n);
            }
            if k != "t" && mm.ty.is_float() {
                bail!("{name}: array '{k}' is float (expected integers)");
            }
        }
        let random = m
            .iter()
            .all(|mm| matches!(mm.src, MemberSrc::Stored { .. }));
        let mut info = EventFileInfo::new(path, Format::Npz);
        info.count = Some(n);
        if m[0].ty.is_float() {
            info.notes.push("'t' is float: read as seconds".into());
        }
        if !random {
            info.notes
                .push("deflated members: windows are found by streaming".into());
        }
        let mut r = NpzReader {
            info,
            name,
            m,
            n,
            pos: 0,
            random,
        };
        if random && n > 0 {
            r.info.t_first = Some(r.t_at(0)?);
            r.info.t_last = Some(r.t_at(n - 1)?);
        }
        Ok(r)
    }

    fn decode(&self, raw: &[Vec<u8>], a: u64, k: usize) -> Result<Events> {
        let mut ev = Events::with_capacity(k);
        let ty: Vec<NumTy> = self.m.iter().map(|m| m.ty).collect();
        for j in 0..k {
            let i = a + j as u64;
            let el = |c: usize| &raw[c][j * ty[c].size()..(j + 1) * ty[c].size()];
            let t = if ty[0].is_float() {
                time_us(ty[0].get_f64(el(0)), true)
            } else {
                ty[0].get_i64(el(0))
            };
            ev.push(
                t,
                super::coord(ty[1].get_i64(el(1)), "x", i, &self.name)?,
                super::coord(ty[2].get_i64(el(2)), "y", i, &self.name)?,
                super::polarity(ty[3].get_i64(el(3)), i, &self.name)?,
            );
        }
        Ok(ev)
    }
}

impl Indexed for NpzReader {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn count(&self) -> u64 {
        self.n
    }
    fn t_at(&mut self, i: u64) -> Result<i64> {
        let ty = self.m[0].ty;
        let b = self.m[0]
            .value_at(i, &self.name)?
            .ok_or_else(|| err!("{}: no random access in a deflated member", self.name))?;
        Ok(if ty.is_float() {
            time_us(ty.get_f64(&b), true)
        } else {
            ty.get_i64(&b)
        })
    }
    fn read_range(&mut self, a: u64, b: u64) -> Result<Events> {
        let k = (b - a) as usize;
        let mut raw = Vec::with_capacity(4);
        for c in 0..4 {
            self.m[c].pos = a;
            raw.push(self.m[c].next(k, &self.name)?);
        }
        self.decode(&raw, a, k)
    }
}

impl EventReader for NpzReader {
    fn info(&self) -> &EventFileInfo {
        &self.info
    }
    fn rewind(&mut self) -> Result<()> {
        for c in 0..4 {
            self.m[c].rewind(&self.name)?;
        }
        self.pos = 0;
        Ok(())
    }
    fn read_chunk(&mut self, max: usize) -> Result<Option<Events>> {
        if self.pos >= self.n {
            return Ok(None);
        }
        let k = (max.max(1) as u64).min(self.n - self.pos) as usize;
        let a = self.pos;
        let mut raw = Vec::with_capacity(4);
        for c in 0..4 {
            if let MemberSrc::Stored { .. } = self.m[c].src {
                self.m[c].pos = a;
            }
            raw.push(self.m[c].next(k, &self.name)?);
        }
        self.pos += k as u64;
        Ok(Some(self.decode(&raw, a, k)?))
    }
    fn progress(&self) -> (u64, u64) {
        (self.pos, self.n)
    }
    fn window_before(&mut self, t_end: i64, n: usize) -> Result<(Events, WindowInfo)> {
        if self.random {
            indexed_window(self, t_end, n)
        } else {
            super::scan_window(self, t_end, n)
        }
    }
}
