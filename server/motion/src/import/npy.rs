//! Minimal NumPy `.npy` / `.npz` reading (hand-written for a measured reason: the maintained
//! `npyz` crate does not check its shape arithmetic; see `server/motion/Cargo.toml`): numeric arrays (`f4`, `f8`, `i1`–`i8`, `u1`–`u8`,
//! `b1`, either byte order, C or Fortran order) converted to `f64` in C order. Only the arrays
//! asked for are decoded, so string or object arrays in the same archive (AMASS `gender`) are
//! never touched.
//!
//! `.npy` layout: magic `\x93NUMPY`, version major/minor, header length (u16 LE for v1, u32 LE
//! for v2/v3), then a Python dict literal `{'descr': '<f8', 'fortran_order': False,
//! 'shape': (N, 3), }` padded with spaces, then the raw data.

use std::io::{Cursor, Read};

use crate::MotionError;

/// Largest decompressed array accepted (1 GiB).
const MAX_ARRAY_BYTES: u64 = 1 << 30;

/// A numeric array, C order.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

impl NpyArray {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The single value of a scalar-like array (shape `()`, `(1,)`, `(1, 1)`, ...).
    pub fn scalar(&self) -> Option<f64> {
        match self.data.as_slice() {
            [v] => Some(*v),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Float,
    Int,
    Uint,
    Bool,
}

#[derive(Debug, Clone, PartialEq)]
enum Lit {
    Str(String),
    Bool(bool),
    Tuple(Vec<usize>),
}

/// Parses the header dict; returns (descr, fortran_order, shape).
fn parse_header(h: &str) -> Result<(String, bool, Vec<usize>), String> {
    let chars: Vec<char> = h.chars().collect();
    let mut i = 0;
    let skip_ws = |i: &mut usize| {
        while *i < chars.len() && chars[*i].is_whitespace() {
            *i += 1;
        }
    };
    let expect = |i: &mut usize, c: char| -> Result<(), String> {
        skip_ws(i);
        if chars.get(*i) == Some(&c) {
            *i += 1;
            Ok(())
        } else {
            Err(format!("header: expected `{c}`"))
        }
    };
    let string = |i: &mut usize| -> Result<String, String> {
        skip_ws(i);
        let quote = *chars.get(*i).ok_or("header: unexpected end")?;
        if quote != '\'' && quote != '"' {
            return Err("header: expected a quoted string".into());
        }
        let start = *i + 1;
        let end = (start..chars.len()).find(|k| chars[*k] == quote).ok_or("header: unterminated string")?;
        *i = end + 1;
        Ok(chars[start..end].iter().collect())
    };
    let word = |i: &mut usize| -> String {
        skip_ws(i);
        let start = *i;
        while *i < chars.len() && (chars[*i].is_ascii_alphanumeric() || chars[*i] == '_') {
            *i += 1;
        }
        chars[start..*i].iter().collect()
    };
    expect(&mut i, '{')?;
    let (mut descr, mut fortran, mut shape) = (None, None, None);
    loop {
        skip_ws(&mut i);
        if chars.get(i) == Some(&'}') {
            break;
        }
        let key = string(&mut i)?;
        expect(&mut i, ':')?;
        skip_ws(&mut i);
        let value = match chars.get(i) {
            Some('\'' | '"') => Lit::Str(string(&mut i)?),
            Some('(') => {
                i += 1;
                let mut dims = Vec::new();
                loop {
                    skip_ws(&mut i);
                    if chars.get(i) == Some(&')') {
                        i += 1;
                        break;
                    }
                    let w = word(&mut i);
                    let w = w.trim_end_matches('L');
                    dims.push(w.parse::<usize>().map_err(|_| format!("header: shape entry `{w}` is not a size"))?);
                    skip_ws(&mut i);
                    match chars.get(i) {
                        Some(',') => i += 1,
                        Some(')') => {}
                        _ => return Err("header: malformed shape".into()),
                    }
                }
                Lit::Tuple(dims)
            }
            Some('[') => return Err("header: structured dtypes are not supported".into()),
            _ => match word(&mut i).as_str() {
                "True" => Lit::Bool(true),
                "False" => Lit::Bool(false),
                other => return Err(format!("header: unexpected `{}`", super::show(other))),
            },
        };
        match (key.as_str(), value) {
            ("descr", Lit::Str(s)) => descr = Some(s),
            ("fortran_order", Lit::Bool(b)) => fortran = Some(b),
            ("shape", Lit::Tuple(t)) => shape = Some(t),
            (k, _) => return Err(format!("header: unexpected key or value for `{}`", super::show(k))),
        }
        skip_ws(&mut i);
        match chars.get(i) {
            Some(',') => i += 1,
            Some('}') => {}
            _ => return Err("header: expected `,` or `}`".into()),
        }
    }
    match (descr, fortran, shape) {
        (Some(d), Some(f), Some(s)) => Ok((d, f, s)),
        _ => Err("header: missing descr, fortran_order or shape".into()),
    }
}

/// Parses one `.npy` file.
pub fn parse_npy(bytes: &[u8]) -> Result<NpyArray, String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (bad magic)".into());
    }
    let (header_len, header_start): (usize, usize) = match bytes[6] {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 => {
            let b = bytes.get(8..12).ok_or("truncated header")?;
            (u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize, 12)
        }
        v => return Err(format!(".npy version {v} is not supported")),
    };
    let header_end = header_start.checked_add(header_len).ok_or("header length overflows")?;
    let header = bytes.get(header_start..header_end).ok_or("truncated header")?;
    let header = std::str::from_utf8(header).map_err(|_| "header is not text")?;
    let (descr, fortran, shape) = parse_header(header)?;

    let (big_endian, rest) = match descr.chars().next() {
        Some('<') | Some('|') | Some('=') => (false, &descr[1..]),
        Some('>') => (true, &descr[1..]),
        _ => (false, descr.as_str()),
    };
    let kind = match rest.chars().next() {
        Some('f') => Kind::Float,
        Some('i') => Kind::Int,
        Some('u') => Kind::Uint,
        Some('b') => Kind::Bool,
        _ => return Err(format!("dtype `{}` is not numeric", super::show(&descr))),
    };
    let size: usize = rest[1..].parse().map_err(|_| format!("dtype `{}` is not supported", super::show(&descr)))?;
    let supported = match kind {
        Kind::Float => matches!(size, 4 | 8),
        Kind::Int | Kind::Uint => matches!(size, 1 | 2 | 4 | 8),
        Kind::Bool => size == 1,
    };
    if !supported {
        return Err(format!("dtype `{}` is not supported", super::show(&descr)));
    }
    let count = shape.iter().try_fold(1usize, |acc, d| acc.checked_mul(*d)).ok_or("shape overflows")?;
    let n_bytes = count.checked_mul(size).ok_or("shape overflows")?;
    let raw = &bytes[header_end.min(bytes.len())..];
    if raw.len() != n_bytes {
        return Err(format!("data has {} bytes, shape {shape:?} needs {n_bytes} (truncated?)", raw.len()));
    }
    let mut data = Vec::with_capacity(count);
    for chunk in raw.chunks_exact(size) {
        let mut b = [0u8; 8];
        b[..size].copy_from_slice(chunk);
        if big_endian {
            b[..size].reverse();
        }
        let v = match (kind, size) {
            (Kind::Float, 4) => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            (Kind::Float, _) => f64::from_le_bytes(b),
            (Kind::Int, 1) => f64::from(b[0] as i8),
            (Kind::Int, 2) => f64::from(i16::from_le_bytes([b[0], b[1]])),
            (Kind::Int, 4) => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            (Kind::Int, _) => i64::from_le_bytes(b) as f64,
            (Kind::Uint, _) | (Kind::Bool, _) => u64::from_le_bytes(b) as f64,
        };
        data.push(v);
    }
    if fortran && shape.len() > 1 {
        data = fortran_to_c(&data, &shape);
    }
    Ok(NpyArray { shape, data })
}

/// Reorders Fortran-order (first index fastest) data to C order (last index fastest).
fn fortran_to_c(data: &[f64], shape: &[usize]) -> Vec<f64> {
    let mut f_strides = vec![1usize; shape.len()];
    for k in 1..shape.len() {
        f_strides[k] = f_strides[k - 1] * shape[k - 1];
    }
    let mut out = Vec::with_capacity(data.len());
    let mut index = vec![0usize; shape.len()];
    for _ in 0..data.len() {
        let at: usize = index.iter().zip(&f_strides).map(|(i, s)| i * s).sum();
        out.push(data.get(at).copied().unwrap_or(0.0));
        for k in (0..shape.len()).rev() {
            index[k] += 1;
            if index[k] < shape[k] {
                break;
            }
            index[k] = 0;
        }
    }
    out
}

/// A `.npz` archive (a zip of `<name>.npy` entries, stored or deflated).
pub struct Npz<'a> {
    archive: zip::ZipArchive<Cursor<&'a [u8]>>,
    source_name: String,
}

impl<'a> Npz<'a> {
    pub fn new(bytes: &'a [u8], source_name: &str) -> Result<Self, MotionError> {
        if bytes.is_empty() {
            return Err(MotionError::invalid(source_name, "empty input"));
        }
        let archive = zip::ZipArchive::new(Cursor::new(bytes))
            .map_err(|e| MotionError::invalid(source_name, format!("not a readable .npz (zip) archive: {e}")))?;
        Ok(Self { archive, source_name: source_name.to_owned() })
    }

    /// The array names (entry names without `.npy`).
    pub fn names(&self) -> Vec<String> {
        self.archive.file_names().map(|n| n.strip_suffix(".npy").unwrap_or(n).to_owned()).collect()
    }

    pub fn contains(&self, name: &str) -> bool {
        self.archive.file_names().any(|n| n.strip_suffix(".npy") == Some(name))
    }

    /// The array `name`, or `None` when the archive has no such entry.
    pub fn get(&mut self, name: &str) -> Result<Option<NpyArray>, MotionError> {
        if !self.contains(name) {
            return Ok(None);
        }
        let bad = |msg: String| MotionError::array(&self.source_name, name, msg);
        let mut entry = self.archive.by_name(&format!("{name}.npy")).map_err(|e| bad(e.to_string()))?;
        if entry.size() > MAX_ARRAY_BYTES {
            return Err(bad(format!("{} bytes is too large", entry.size())));
        }
        let mut bytes = Vec::with_capacity(usize::try_from(entry.size()).unwrap_or(0));
        (&mut entry).take(MAX_ARRAY_BYTES + 1).read_to_end(&mut bytes).map_err(|e| bad(format!("cannot read: {e}")))?;
        drop(entry);
        parse_npy(&bytes).map(Some).map_err(|m| MotionError::array(&self.source_name, name, m))
    }

    /// The array `name`; its absence is an error.
    pub fn array(&mut self, name: &str) -> Result<NpyArray, MotionError> {
        let names = self.names().join(", ");
        self.get(name)?
            .ok_or_else(|| MotionError::invalid(&self.source_name, format!("no array `{name}` (arrays: {names})")))
    }

    /// The first present of `names`, with its name.
    pub fn first_of(&mut self, names: &[&'static str]) -> Result<Option<(&'static str, NpyArray)>, MotionError> {
        for n in names {
            if let Some(a) = self.get(n)? {
                return Ok(Some((n, a)));
            }
        }
        Ok(None)
    }

    pub fn source_name(&self) -> &str {
        &self.source_name
    }
}

/// Rows of a 2-D array `(N, width)` (or `(N, A, B)` flattened to `A·B`), checked finite; errors
/// name the array and the frame.
pub(crate) fn rows(
    source_name: &str,
    name: &str,
    a: &NpyArray,
    width: usize,
) -> Result<Vec<Vec<f64>>, MotionError> {
    let bad = |msg: String| MotionError::array(source_name, name, msg);
    let n = *a.shape.first().ok_or_else(|| bad("is a scalar, expected one row per frame".into()))?;
    let per_row: usize = a.shape[1..].iter().product();
    if per_row != width {
        return Err(bad(format!("shape {:?}: expected {width} values per frame", a.shape)));
    }
    let mut out = Vec::with_capacity(n);
    for (f, row) in a.data.chunks_exact(width.max(1)).take(n).enumerate() {
        if let Some(k) = row.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!("frame {f}: value {k} is not finite ({})", row[k])));
        }
        out.push(row.to_vec());
    }
    Ok(out)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::io::Write;

    /// A `.npy` (v1.0, little-endian f8, C order).
    pub(crate) fn npy_f8(shape: &[usize], data: &[f64]) -> Vec<u8> {
        npy_raw(shape, "<f8", false, &data.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>())
    }

    pub(crate) fn npy_raw(shape: &[usize], descr: &str, fortran: bool, raw: &[u8]) -> Vec<u8> {
        let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
        let shape_txt = match dims.len() {
            1 => format!("({},)", dims[0]),
            _ => format!("({})", dims.join(", ")),
        };
        let fo = if fortran { "True" } else { "False" };
        let mut header = format!("{{'descr': '{descr}', 'fortran_order': {fo}, 'shape': {shape_txt}, }}");
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend((header.len() as u16).to_le_bytes());
        out.extend(header.as_bytes());
        out.extend(raw);
        out
    }

    /// A `.npz` of the given `(name, .npy bytes)`, deflated or stored.
    pub(crate) fn npz(entries: &[(&str, Vec<u8>)], deflate: bool) -> Vec<u8> {
        let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
        let method = if deflate { zip::CompressionMethod::Deflated } else { zip::CompressionMethod::Stored };
        let opts = zip::write::SimpleFileOptions::default().compression_method(method);
        for (name, bytes) in entries {
            w.start_file(format!("{name}.npy"), opts).expect("start entry");
            w.write_all(bytes).expect("write entry");
        }
        w.finish().expect("finish zip").into_inner()
    }

    #[test]
    fn reads_f8_f4_ints_big_endian_and_fortran() {
        let a = parse_npy(&npy_f8(&[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])).expect("f8");
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let f4: Vec<u8> = [1.5f32, -2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(parse_npy(&npy_raw(&[2], "<f4", false, &f4)).expect("f4").data, vec![1.5, -2.0]);
        let be: Vec<u8> = [7.25f64].iter().flat_map(|v| v.to_be_bytes()).collect();
        assert_eq!(parse_npy(&npy_raw(&[], ">f8", false, &be)).expect("be").scalar(), Some(7.25));
        let i8s: Vec<u8> = [-3i64, 120].iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(parse_npy(&npy_raw(&[2], "<i8", false, &i8s)).expect("i8").data, vec![-3.0, 120.0]);
        // Fortran order: columns first. [[1,2,3],[4,5,6]] is stored 1,4,2,5,3,6.
        let f: Vec<u8> = [1.0f64, 4.0, 2.0, 5.0, 3.0, 6.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let a = parse_npy(&npy_raw(&[2, 3], "<f8", true, &f)).expect("fortran");
        assert_eq!(a.data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }

    #[test]
    fn refuses_malformed_npy() {
        assert!(parse_npy(b"").is_err());
        assert!(parse_npy(b"\x93NUMPY\x09\x00\x00\x00").expect_err("refused").contains("version"));
        let good = npy_f8(&[4], &[1.0, 2.0, 3.0, 4.0]);
        assert!(parse_npy(&good[..good.len() - 3]).expect_err("refused").contains("truncated"));
        assert!(parse_npy(&npy_raw(&[1], "<U6", false, &[0; 24])).expect_err("refused").contains("not numeric"));
        assert!(parse_npy(&npy_raw(&[1], "<c16", false, &[0; 16])).is_err());
        // Shapes whose element count overflows (npyz 0.9.1 panics on both, or in a release
        // build takes the second as an empty array: see Cargo.toml).
        for shape in [[usize::MAX, 4], [1 << 32, 1 << 32]] {
            let huge = npy_raw(&shape, "<f8", false, &[]);
            assert!(parse_npy(&huge).expect_err("refused").contains("overflows"), "{shape:?}");
        }
    }

    #[test]
    fn npz_lists_and_reads_arrays() {
        for deflate in [false, true] {
            let bytes = npz(&[("a", npy_f8(&[2], &[1.0, 2.0])), ("b", npy_f8(&[], &[3.0]))], deflate);
            let mut z = Npz::new(&bytes, "t.npz").expect("open");
            assert_eq!(z.names(), vec!["a".to_owned(), "b".to_owned()]);
            assert_eq!(z.array("a").expect("a").data, vec![1.0, 2.0]);
            assert_eq!(z.array("b").expect("b").scalar(), Some(3.0));
            assert!(z.get("c").expect("c").is_none());
            let e = z.array("c").expect_err("refused").to_string();
            assert!(e.contains("t.npz") && e.contains("`c`"), "{e}");
        }
    }
}
