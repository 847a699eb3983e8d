//! Text events: one `t x y p` line per event, `t` in seconds (converted to µs exactly from
//! its decimal digits, rounding half to even beyond the 6th decimal), x and y integers,
//! p 0/1 or -1/+1. E2VID's variant starts with a `width height` line (told apart by its field
//! count), which also declares the sensor size. Blank lines and `#` comments are skipped.
//! Any other line is an error naming its number.

use super::{EventFileInfo, EventReader, Events, Format};
use crate::error::{Context, Result};
use crate::{bail, err};
use std::fs::File;
use std::io::{BufRead, BufReader, Seek, SeekFrom};
use std::path::Path;

pub struct TextReader {
    info: EventFileInfo,
    name: String,
    file: BufReader<File>,
    len: u64,
    pos: u64,
    data_start: u64,
    first_data_line: u64,
    line_no: u64,
    emitted: u64,
    line: String,
}

/// Parse seconds written in decimal into µs.
pub fn parse_seconds_us(s: &str) -> Option<i64> {
    let (neg, body) = match s.strip_prefix('-') {
        Some(b) => (true, b),
        None => (false, s.strip_prefix('+').unwrap_or(s)),
    };
    if body.contains(['e', 'E']) || body.is_empty() {
        let v: f64 = s.parse().ok()?;
        if !v.is_finite() || v.abs() > 9.0e12 {
            return None;
        }
        return Some((v * 1e6).round_ties_even() as i64);
    }
    let (ip, fp) = match body.split_once('.') {
        Some((a, b)) => (a, b),
        None => (body, ""),
    };
    if (ip.is_empty() && fp.is_empty())
        || !ip.bytes().all(|c| c.is_ascii_digit())
        || !fp.bytes().all(|c| c.is_ascii_digit())
    {
        return None;
    }
    let int: i64 = if ip.is_empty() { 0 } else { ip.parse().ok()? };
    let mut us = int.checked_mul(1_000_000)?;
    let fb = fp.as_bytes();
    let mut frac: i64 = 0;
    for k in 0..6 {
        frac = frac * 10 + fb.get(k).map_or(0, |&c| (c - b'0') as i64);
    }
    us = us.checked_add(frac)?;
    if fb.len() > 6 {
        let rest = &fb[6..];
        let first = rest[0] - b'0';
        let tail_nonzero = rest[1..].iter().any(|&c| c != b'0');
        let up = first > 5 || (first == 5 && (tail_nonzero || us % 2 == 1));
        if up {
            us += 1;
        }
    }
    Some(if neg { -us } else { us })
}

fn parse_int(s: &str) -> Option<i64> {
    s.parse::<i64>().ok()
}

impl TextReader {
    pub fn open(path: &Path) -> Result<TextReader> {
        let name = path.display().to_string();
        let f = File::open(path).with_context(|| format!("{name}: cannot open"))?;
        let len = f
            .metadata()
            .with_context(|| format!("{name}: cannot stat"))?
            .len();
        let mut file = BufReader::with_capacity(1 << 20, f);
        let mut info = EventFileInfo::new(path, Format::Text);
        // Find the first non-comment line to tell the two variants apart.
        let mut pos = 0u64;
        let mut line_no = 0u64;
        let mut line = String::new();
        let (data_start, first_data_line) = loop {
            line.clear();
            let n = file
                .read_line(&mut line)
                .map_err(|e| err!("{name}: line {}: {e} (not a text file?)", line_no + 1))?;
            if n == 0 {
                break (pos, line_no);
            }
            line_no += 1;
            let l = line.trim();
            if l.is_empty() || l.starts_with('#') {
                pos += n as u64;
                continue;
            }
            let fields: Vec<&str> = l.split_whitespace().collect();
            if fields.len() == 2 {
                let (w, h) = (parse_int(fields[0]), parse_int(fields[1]));
                match (w, h) {
                    (Some(w), Some(h)) if w > 0 && h > 0 && w <= 65536 && h <= 65536 => {
                        info.format = Format::TextE2vid;
                        info.width = Some(w as u32);
                        info.height = Some(h as u32);
                    }
                    _ => bail!("{name}: line {line_no}: '{l}' is neither a 'width height' line nor a 't x y p' event"),
                }
                pos += n as u64;
                break (pos, line_no);
            }
            if fields.len() != 4 {
                bail!("{name}: line {line_no}: expected 4 fields 't x y p' (or a 'width height' first line), found {}", fields.len());
            }
            break (pos, line_no - 1);
        };
        let mut r = TextReader {
            info,
            name,
            file,
            len,
            pos: data_start,
            data_start,
            first_data_line,
            line_no: first_data_line,
            emitted: 0,
            line,
        };
        r.rewind()?;
        Ok(r)
    }

    fn parse_line(&self, l: &str) -> Result<(i64, u16, u16, u8)> {
        let mut it = l.split_whitespace();
        let (Some(ts), Some(xs), Some(ys), Some(ps), None) =
            (it.next(), it.next(), it.next(), it.next(), it.next())
        else {
            bail!(
                "{}: line {}: expected 4 fields 't x y p': '{l}'",
                self.name,
                self.line_no
            );
        };
        let t = parse_seconds_us(ts).ok_or_else(|| {
            err!(
                "{}: line {}: time '{ts}' is not a number of seconds",
                self.name,
                self.line_no
            )
        })?;
        let x = parse_int(xs).ok_or_else(|| {
            err!(
                "{}: line {}: x '{xs}' is not an integer",
                self.name,
                self.line_no
            )
        })?;
        let y = parse_int(ys).ok_or_else(|| {
            err!(
                "{}: line {}: y '{ys}' is not an integer",
                self.name,
                self.line_no
            )
        })?;
        let p = parse_int(ps).ok_or_else(|| {
            err!(
                "{}: line {}: polarity '{ps}' is not an integer",
                self.name,
                self.line_no
            )
        })?;
        let where_ = format!("{} line {}", self.name, self.line_no);
        let x = super::coord(x, "x", self.emitted, &where_)?;
        let y = super::coord(y, "y", self.emitted, &where_)?;
        let p = super::polarity(p, self.emitted, &where_)?;
        if let (Some(w), Some(h)) = (self.info.width, self.info.height) {
            if x as u32 >= w || y as u32 >= h {
                bail!("{}: line {}: event at ({x}, {y}) is outside the {w}x{h} sensor of the first line", self.name, self.line_no);
            }
        }
        Ok((t, x, y, p))
    }
}

impl EventReader for TextReader {
    fn info(&self) -> &EventFileInfo {
        &self.info
    }
    fn rewind(&mut self) -> Result<()> {
        self.file
            .seek(SeekFrom::Start(self.data_start))
            .with_context(|| format!("{}: seek", self.name))?;
        self.pos = self.data_start;
        self.line_no = self.first_data_line;
        self.emitted = 0;
        Ok(())
    }
    fn read_chunk(&mut self, max: usize) -> Result<Option<Events>> {
        let mut out = Events::with_capacity(max.min(1 << 16));
        let mut line = std::mem::take(&mut self.line);
        while out.len() < max.max(1) {
            line.clear();
            let n = self
                .file
                .read_line(&mut line)
                .map_err(|e| err!("{}: line {}: {e}", self.name, self.line_no + 1))?;
            if n == 0 {
                break;
            }
            self.pos += n as u64;
            self.line_no += 1;
            let l = line.trim();
            if l.is_empty() || l.starts_with('#') {
                continue;
            }
            let (t, x, y, p) = self.parse_line(l)?;
            out.push(t, x, y, p);
            self.emitted += 1;
        }
        self.line = line;
        Ok(if out.is_empty() { None } else { Some(out) })
    }
    fn progress(&self) -> (u64, u64) {
        (self.pos, self.len)
    }
}

#[cfg(test)]
mod tests {
    use super::parse_seconds_us as p;

    #[test]
    fn seconds_parse_exactly() {
        assert_eq!(p("0.002781000"), Some(2781));
        assert_eq!(p("49599.402840000"), Some(49_599_402_840));
        assert_eq!(p("1"), Some(1_000_000));
        assert_eq!(p(".5"), Some(500_000));
        assert_eq!(p("0.0000005"), Some(0)); // half to even
        assert_eq!(p("0.0000015"), Some(2));
        assert_eq!(p("0.00000051"), Some(1));
        assert_eq!(p("-0.000002"), Some(-2));
        assert_eq!(p("2.5e-3"), Some(2500));
        assert_eq!(p("abc"), None);
        assert_eq!(p("1.2.3"), None);
        assert_eq!(p(""), None);
    }
}
