//! A minimal HDF5 writer: superblock version 2, version-2 object headers, compact
//! ("new-style") groups, contiguous unfiltered datasets of little-endian integers or floats.
//! Enough for a DSEC-layout `events.h5` that h5py, h5dump and our reader open.
//!
//! The raw data is written by the caller anywhere after the first [`SUPERBLOCK_SIZE`] bytes
//! (so it can be streamed); [`finish`] then appends the object headers and writes the
//! superblock. Structures (HDF5 file format specification 3.x): superblock v2 (48 bytes,
//! lookup3 checksum), `OHDR` v2 headers with Link Info (0x02), Group Info (0x0A) and hard
//! Link (0x06) messages for groups; Dataspace v2 (0x01), Datatype v1 (0x03), Fill Value v3
//! (0x05) and Layout v3 contiguous (0x08) messages for datasets.

use crate::error::{Context, Result};
use crate::{bail, err};
use std::collections::BTreeMap;
use std::io::{Seek, SeekFrom, Write};

pub const SUPERBLOCK_SIZE: u64 = 48;
const UNDEF: u64 = u64::MAX;

/// Element type of a dataset.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum H5Type {
    U8,
    U16,
    U32,
    U64,
    I64,
    F32,
    F64,
}

impl H5Type {
    pub fn size(self) -> u32 {
        match self {
            H5Type::U8 => 1,
            H5Type::U16 => 2,
            H5Type::U32 | H5Type::F32 => 4,
            H5Type::U64 | H5Type::I64 | H5Type::F64 => 8,
        }
    }
    fn message(self) -> Vec<u8> {
        let mut m = Vec::with_capacity(20);
        let size = self.size();
        match self {
            H5Type::F32 | H5Type::F64 => {
                // Class 1 (floating point), version 1; bit fields: LE, mantissa normalisation 2
                // (implied MSB), sign bit location.
                m.push(0x11);
                let sign = size * 8 - 1;
                m.extend_from_slice(&[0x20, sign as u8, 0x00]);
                m.extend_from_slice(&size.to_le_bytes());
                let (eloc, esize, mloc, msize, bias): (u8, u8, u8, u8, u32) = if size == 4 {
                    (23, 8, 0, 23, 127)
                } else {
                    (52, 11, 0, 52, 1023)
                };
                m.extend_from_slice(&0u16.to_le_bytes()); // bit offset
                m.extend_from_slice(&((size * 8) as u16).to_le_bytes()); // precision
                m.extend_from_slice(&[eloc, esize, mloc, msize]);
                m.extend_from_slice(&bias.to_le_bytes());
            }
            _ => {
                m.push(0x10); // class 0 fixed point, version 1
                let signed = matches!(self, H5Type::I64);
                m.extend_from_slice(&[if signed { 0x08 } else { 0x00 }, 0, 0]);
                m.extend_from_slice(&size.to_le_bytes());
                m.extend_from_slice(&0u16.to_le_bytes());
                m.extend_from_slice(&((size * 8) as u16).to_le_bytes());
            }
        }
        m
    }
}

/// A contiguous dataset whose bytes the caller has written at `addr`.
#[derive(Clone, Debug)]
pub struct DatasetSpec {
    /// Path like `events/x` or `t_offset`.
    pub path: String,
    pub dtype: H5Type,
    /// Empty for a scalar.
    pub shape: Vec<u64>,
    pub addr: u64,
}

impl DatasetSpec {
    pub fn bytes(&self) -> u64 {
        self.shape.iter().product::<u64>() * self.dtype.size() as u64
    }
}

fn message(out: &mut Vec<u8>, ty: u8, flags: u8, body: &[u8]) -> Result<()> {
    let len = u16::try_from(body.len()).map_err(|_| err!("HDF5 message too large"))?;
    out.push(ty);
    out.extend_from_slice(&len.to_le_bytes());
    out.push(flags);
    out.extend_from_slice(body);
    Ok(())
}

fn object_header(messages: &[u8]) -> Vec<u8> {
    let mut h = Vec::with_capacity(messages.len() + 16);
    h.extend_from_slice(b"OHDR");
    h.push(2); // version
    h.push(0x02); // chunk-0 size stored in 4 bytes, no times, no attribute phase values
    h.extend_from_slice(&(messages.len() as u32).to_le_bytes());
    h.extend_from_slice(messages);
    let c = hdf5_reader::checksum::jenkins_lookup3(&h);
    h.extend_from_slice(&c.to_le_bytes());
    h
}

fn dataset_header(d: &DatasetSpec) -> Result<Vec<u8>> {
    let mut m = Vec::new();
    // Dataspace v2.
    let mut ds = vec![
        2u8,
        d.shape.len() as u8,
        0,
        if d.shape.is_empty() { 0 } else { 1 },
    ];
    for &n in &d.shape {
        ds.extend_from_slice(&n.to_le_bytes());
    }
    message(&mut m, 0x01, 0, &ds)?;
    message(&mut m, 0x03, 0x01, &d.dtype.message())?;
    // Fill value v3: allocation time late (2), write time "if set" (2), no value defined.
    message(&mut m, 0x05, 0x01, &[3, 0x02 | (0x02 << 2)])?;
    // Layout v3, contiguous.
    let mut l = vec![3u8, 1];
    l.extend_from_slice(&d.addr.to_le_bytes());
    l.extend_from_slice(&d.bytes().to_le_bytes());
    message(&mut m, 0x08, 0, &l)?;
    Ok(object_header(&m))
}

fn group_header(links: &BTreeMap<String, u64>) -> Result<Vec<u8>> {
    let mut m = Vec::new();
    let mut li = vec![0u8, 0];
    li.extend_from_slice(&UNDEF.to_le_bytes()); // fractal heap
    li.extend_from_slice(&UNDEF.to_le_bytes()); // name index B-tree
    message(&mut m, 0x02, 0, &li)?;
    message(&mut m, 0x0A, 0, &[0, 0])?;
    for (name, &addr) in links {
        let nb = name.as_bytes();
        if nb.is_empty() || nb.len() > 255 {
            bail!("HDF5 link name '{name}' must be 1..255 bytes");
        }
        let mut lk = vec![1u8, 0, nb.len() as u8];
        lk.extend_from_slice(nb);
        lk.extend_from_slice(&addr.to_le_bytes());
        message(&mut m, 0x06, 0, &lk)?;
    }
    Ok(object_header(&m))
}

#[derive(Default)]
struct Node {
    groups: BTreeMap<String, Node>,
    datasets: BTreeMap<String, usize>,
}

/// Append the object headers for `datasets` at the end of `f` and write the superblock.
pub fn finish<F: Write + Seek>(f: &mut F, datasets: &[DatasetSpec]) -> Result<()> {
    let mut root = Node::default();
    for (i, d) in datasets.iter().enumerate() {
        let parts: Vec<&str> = d.path.split('/').filter(|s| !s.is_empty()).collect();
        let Some((last, dirs)) = parts.split_last() else {
            bail!("empty HDF5 dataset path")
        };
        let mut node = &mut root;
        for p in dirs {
            node = node.groups.entry(p.to_string()).or_default();
        }
        node.datasets.insert(last.to_string(), i);
    }
    let mut end = f.seek(SeekFrom::End(0)).context("seek")?;
    if end < SUPERBLOCK_SIZE {
        end = SUPERBLOCK_SIZE;
        f.seek(SeekFrom::Start(end)).context("seek")?;
    }
    fn write_node<F: Write + Seek>(
        f: &mut F,
        node: &Node,
        ds: &[DatasetSpec],
        end: &mut u64,
    ) -> Result<u64> {
        let mut links = BTreeMap::new();
        for (name, child) in &node.groups {
            links.insert(name.clone(), write_node(f, child, ds, end)?);
        }
        for (name, &i) in &node.datasets {
            let h = dataset_header(&ds[i])?;
            f.write_all(&h).context("write")?;
            links.insert(name.clone(), *end);
            *end += h.len() as u64;
        }
        let h = group_header(&links)?;
        f.write_all(&h).context("write")?;
        let addr = *end;
        *end += h.len() as u64;
        Ok(addr)
    }
    let root_addr = write_node(f, &root, datasets, &mut end)?;
    let mut sb = Vec::with_capacity(48);
    sb.extend_from_slice(b"\x89HDF\r\n\x1a\n");
    sb.extend_from_slice(&[2, 8, 8, 0]);
    sb.extend_from_slice(&0u64.to_le_bytes());
    sb.extend_from_slice(&UNDEF.to_le_bytes());
    sb.extend_from_slice(&end.to_le_bytes());
    sb.extend_from_slice(&root_addr.to_le_bytes());
    let c = hdf5_reader::checksum::jenkins_lookup3(&sb);
    sb.extend_from_slice(&c.to_le_bytes());
    f.seek(SeekFrom::Start(0)).context("seek")?;
    f.write_all(&sb).context("write")?;
    f.flush().context("flush")?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_through_hdf5_reader() {
        let mut f = std::io::Cursor::new(vec![0u8; SUPERBLOCK_SIZE as usize]);
        let xs: Vec<u16> = (0..1000).map(|i| (i * 7 % 640) as u16).collect();
        let addr = f.seek(SeekFrom::End(0)).unwrap();
        for v in &xs {
            f.write_all(&v.to_le_bytes()).unwrap();
        }
        let a2 = f.seek(SeekFrom::End(0)).unwrap();
        f.write_all(&(-42i64).to_le_bytes()).unwrap();
        let a3 = f.seek(SeekFrom::End(0)).unwrap();
        for v in [1.5f32, -2.25] {
            f.write_all(&v.to_le_bytes()).unwrap();
        }
        let ds = vec![
            DatasetSpec {
                path: "events/x".into(),
                dtype: H5Type::U16,
                shape: vec![1000],
                addr,
            },
            DatasetSpec {
                path: "t_offset".into(),
                dtype: H5Type::I64,
                shape: vec![],
                addr: a2,
            },
            DatasetSpec {
                path: "m".into(),
                dtype: H5Type::F32,
                shape: vec![1, 2],
                addr: a3,
            },
        ];
        finish(&mut f, &ds).unwrap();
        let file = hdf5_reader::Hdf5File::from_bytes(f.get_ref()).unwrap();
        let x: Vec<u16> = file
            .dataset("/events/x")
            .unwrap()
            .read_array::<u16>()
            .unwrap()
            .into_iter()
            .collect();
        assert_eq!(x, xs);
        let t: Vec<i64> = file
            .dataset("/t_offset")
            .unwrap()
            .read_array::<i64>()
            .unwrap()
            .into_iter()
            .collect();
        assert_eq!(t, vec![-42]);
        let m: Vec<f32> = file
            .dataset("/m")
            .unwrap()
            .read_array::<f32>()
            .unwrap()
            .into_iter()
            .collect();
        assert_eq!(m, vec![1.5, -2.25]);
    }
}
