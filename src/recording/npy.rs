//! A bounded reader for NumPy `.npy` arrays and `.npz` archives, enough for the
//! point tracks that trackers such as CoTracker save. Every size is checked
//! against the bytes present before anything is allocated.

use std::io::Read;

/// An array read as f64 values in C order, with its shape.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
    /// The NumPy dtype string, e.g. `<f4`.
    pub descr: String,
}

/// Why an array could not be read; `what` says which part of the file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{what}: {reason}")]
pub struct NpyError {
    pub what: String,
    pub reason: String,
}

fn err(what: &str, reason: impl Into<String>) -> NpyError {
    NpyError {
        what: what.into(),
        reason: reason.into(),
    }
}

/// Largest archive member we decompress (1 GiB).
const MAX_MEMBER_BYTES: u64 = 1 << 30;
/// Most values an array may hold: they are widened to f64, so this bounds
/// what reading allocates to 1 GiB whatever the stored type.
pub const MAX_VALUES: usize = (1 << 30) / 8;

/// Parses the value of `key` out of the header dict text.
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pat_single = format!("'{key}'");
    let pat_double = format!("\"{key}\"");
    let start = header
        .find(&pat_single)
        .map(|i| i + pat_single.len())
        .or_else(|| header.find(&pat_double).map(|i| i + pat_double.len()))?;
    let rest = header[start..].trim_start().strip_prefix(':')?.trim_start();
    let end = if rest.starts_with('(') {
        rest.find(')')? + 1
    } else {
        rest.find([',', '}']).unwrap_or(rest.len())
    };
    Some(rest[..end].trim())
}

/// Parses one `.npy` file's bytes.
pub fn parse_npy(bytes: &[u8]) -> Result<NpyArray, NpyError> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(err(
            "magic",
            "expected a NumPy .npy file (starts with \\x93NUMPY)",
        ));
    }
    let major = bytes[6];
    let (header_len, offset): (usize, usize) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(err("header length", "file ends inside the header"));
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => {
            return Err(err(
                "version",
                format!("expected format version 1, 2 or 3, found {v}"),
            ));
        }
    };
    let header_end = offset
        .checked_add(header_len)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| {
            err(
                "header",
                format!(
                    "header of {header_len} bytes runs past the end of the file ({} bytes)",
                    bytes.len()
                ),
            )
        })?;
    let header = std::str::from_utf8(&bytes[offset..header_end])
        .map_err(|_| err("header", "expected ASCII text"))?;
    let descr = dict_value(header, "descr")
        .map(|s| s.trim_matches(|c| c == '\'' || c == '"').to_string())
        .ok_or_else(|| err("header", "missing 'descr'"))?;
    let fortran = match dict_value(header, "fortran_order") {
        Some("False") => false,
        Some("True") => true,
        Some(other) => {
            return Err(err(
                "fortran_order",
                format!("expected True or False, found `{other}`"),
            ));
        }
        None => return Err(err("header", "missing 'fortran_order'")),
    };
    let shape_text = dict_value(header, "shape").ok_or_else(|| err("header", "missing 'shape'"))?;
    let inner = shape_text.trim_start_matches('(').trim_end_matches(')');
    let mut shape = Vec::new();
    for part in inner.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        shape.push(
            part.parse::<usize>()
                .map_err(|_| err("shape", format!("expected integers, found `{shape_text}`")))?,
        );
    }
    let (size, read) = element_reader(&descr)?;
    let count = shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| err("shape", "too large"))?;
    if count > MAX_VALUES {
        return Err(err(
            "shape",
            format!(
                "{shape:?} holds {count} values: more than the {MAX_VALUES} kubm reads (1 GiB as f64)"
            ),
        ));
    }
    let body = &bytes[header_end..];
    if count.checked_mul(size) != Some(body.len()) {
        return Err(err(
            "data",
            format!(
                "shape {shape:?} of {descr} needs {} bytes, file has {}",
                count.saturating_mul(size),
                body.len()
            ),
        ));
    }
    let data: Vec<f64> = body.chunks_exact(size).map(read).collect();
    let data = if fortran && shape.len() > 1 {
        fortran_to_c(&data, &shape)
    } else {
        data
    };
    Ok(NpyArray { shape, data, descr })
}

/// Reads one element's bytes as f64.
type ElementReader = fn(&[u8]) -> f64;

/// How to read one element of a dtype: any byte order (`<`, `>`, `|`, `=`)
/// of booleans, signed and unsigned integers of 1 to 8 bytes, and floats of
/// 2, 4 and 8 bytes.
fn element_reader(descr: &str) -> Result<(usize, ElementReader), NpyError> {
    let unsupported = || {
        err(
            "descr",
            format!(
                "dtype `{descr}` not supported; expected a boolean, integer or float dtype \
                 (b1, i1/i2/i4/i8, u1/u2/u4/u8, f2/f4/f8, either byte order)"
            ),
        )
    };
    let (order, rest) = match descr.chars().next() {
        Some(c @ ('<' | '>' | '|' | '=')) => (c, &descr[1..]),
        _ => ('=', descr),
    };
    let big = order == '>';
    let r: ElementReader = match (rest, big) {
        ("b1", _) | ("u1", _) => |b| f64::from(b[0]),
        ("i1", _) => |b| f64::from(b[0] as i8),
        ("u2", false) => |b| f64::from(u16::from_le_bytes([b[0], b[1]])),
        ("u2", true) => |b| f64::from(u16::from_be_bytes([b[0], b[1]])),
        ("i2", false) => |b| f64::from(i16::from_le_bytes([b[0], b[1]])),
        ("i2", true) => |b| f64::from(i16::from_be_bytes([b[0], b[1]])),
        ("u4", false) => |b| f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        ("u4", true) => |b| f64::from(u32::from_be_bytes([b[0], b[1], b[2], b[3]])),
        ("i4", false) => |b| f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        ("i4", true) => |b| f64::from(i32::from_be_bytes([b[0], b[1], b[2], b[3]])),
        ("u8", false) => |b| u64::from_le_bytes(eight(b)) as f64,
        ("u8", true) => |b| u64::from_be_bytes(eight(b)) as f64,
        ("i8", false) => |b| i64::from_le_bytes(eight(b)) as f64,
        ("i8", true) => |b| i64::from_be_bytes(eight(b)) as f64,
        ("f2", false) => |b| half_to_f64(u16::from_le_bytes([b[0], b[1]])),
        ("f2", true) => |b| half_to_f64(u16::from_be_bytes([b[0], b[1]])),
        ("f4", false) => |b| f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        ("f4", true) => |b| f64::from(f32::from_be_bytes([b[0], b[1], b[2], b[3]])),
        ("f8", false) => |b| f64::from_le_bytes(eight(b)),
        ("f8", true) => |b| f64::from_be_bytes(eight(b)),
        _ => return Err(unsupported()),
    };
    let size = rest[1..].parse::<usize>().map_err(|_| unsupported())?;
    Ok((size, r))
}

fn eight(b: &[u8]) -> [u8; 8] {
    [b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]
}

/// IEEE 754 half precision to f64.
fn half_to_f64(h: u16) -> f64 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = i32::from((h >> 10) & 0x1f);
    let frac = f64::from(h & 0x3ff);
    match exp {
        0 => sign * frac * 2f64.powi(-24),
        31 if frac == 0.0 => sign * f64::INFINITY,
        31 => f64::NAN,
        e => sign * (1.0 + frac / 1024.0) * 2f64.powi(e - 15),
    }
}

/// Reorders values stored in Fortran order (first index fastest) into C order.
fn fortran_to_c(data: &[f64], shape: &[usize]) -> Vec<f64> {
    // Fortran stride of each axis.
    let mut stride = vec![1usize; shape.len()];
    for k in 1..shape.len() {
        stride[k] = stride[k - 1] * shape[k - 1];
    }
    let mut out = Vec::with_capacity(data.len());
    let mut index = vec![0usize; shape.len()];
    for _ in 0..data.len() {
        let at: usize = index.iter().zip(&stride).map(|(i, s)| i * s).sum();
        out.push(data[at]);
        // Next C-order index: the last axis fastest.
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

/// Reads the named member (`name` or `name.npy`) of a `.npz` archive.
pub fn npz_member(bytes: &[u8], name: &str) -> Result<Option<NpyArray>, NpyError> {
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes))
        .map_err(|e| err("archive", format!("expected a .npz (zip) archive: {e}")))?;
    let file_name = format!("{name}.npy");
    let found = zip
        .file_names()
        .filter_map(Result::ok)
        .map(|n| n.into_owned())
        .find(|n| *n == file_name || n == name);
    let Some(found) = found else { return Ok(None) };
    let mut member = zip
        .by_name(&found)
        .map_err(|e| err(&found, e.to_string()))?;
    if member.size() > MAX_MEMBER_BYTES {
        return Err(err(
            &found,
            format!(
                "{} bytes uncompressed, more than the {MAX_MEMBER_BYTES} allowed",
                member.size()
            ),
        ));
    }
    let mut buf = Vec::with_capacity(member.size() as usize);
    (&mut member)
        .take(MAX_MEMBER_BYTES + 1)
        .read_to_end(&mut buf)
        .map_err(|e| err(&found, e.to_string()))?;
    if buf.len() as u64 > MAX_MEMBER_BYTES {
        return Err(err(&found, "too large"));
    }
    parse_npy(&buf)
        .map(Some)
        .map_err(|e| err(&format!("{found}: {}", e.what), e.reason))
}

/// Lists the members of a `.npz` archive (for error messages).
pub fn npz_members(bytes: &[u8]) -> Vec<String> {
    zip::ZipArchive::new(std::io::Cursor::new(bytes))
        .map(|z| {
            z.file_names()
                .filter_map(Result::ok)
                .map(|n| n.into_owned())
                .collect()
        })
        .unwrap_or_default()
}

/// Encodes a `.npy` (format 1.0, C order) from raw little-endian element bytes,
/// e.g. to hand tracks to NumPy or to build test inputs.
pub fn encode_npy(descr: &str, shape: &[usize], body: &[u8]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_s = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_s}, }}");
    // Pad so the data starts on a 64-byte boundary, as NumPy does.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(body);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_f4_array() {
        let body: Vec<u8> = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let a = parse_npy(&encode_npy("<f4", &[1, 3, 2], &body)).unwrap();
        assert_eq!(a.shape, vec![1, 3, 2]);
        assert_eq!(a.data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }

    #[test]
    fn reads_any_byte_order_and_width() {
        let be: Vec<u8> = [1.5f32, -2.0]
            .iter()
            .flat_map(|x| x.to_be_bytes())
            .collect();
        assert_eq!(
            parse_npy(&encode_npy(">f4", &[2], &be)).unwrap().data,
            [1.5, -2.0]
        );
        let h: Vec<u8> = [0x3e00u16, 0xc000]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        assert_eq!(
            parse_npy(&encode_npy("<f2", &[2], &h)).unwrap().data,
            [1.5, -2.0]
        );
        let u: Vec<u8> = [65535u16, 7].iter().flat_map(|x| x.to_le_bytes()).collect();
        assert_eq!(
            parse_npy(&encode_npy("<u2", &[2], &u)).unwrap().data,
            [65535.0, 7.0]
        );
    }

    #[test]
    fn fortran_order_comes_out_in_c_order() {
        // [[1, 2, 3], [4, 5, 6]] stored column by column.
        let body: Vec<u8> = [1.0f64, 4.0, 2.0, 5.0, 3.0, 6.0]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let mut f = encode_npy("<f8", &[2, 3], &body);
        let (from, to) = (b"'fortran_order': False", b"'fortran_order': True ");
        let at = f.windows(from.len()).position(|w| w == from).unwrap();
        f[at..at + to.len()].copy_from_slice(to);
        let a = parse_npy(&f).unwrap();
        assert_eq!(a.data, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }

    #[test]
    fn rejects_short_body_and_bad_dtype() {
        let e = parse_npy(&encode_npy("<f4", &[2, 2], &[0; 12])).unwrap_err();
        assert_eq!(e.what, "data");
        let e = parse_npy(&encode_npy("<c8", &[1], &[0; 8])).unwrap_err();
        assert_eq!(e.what, "descr");
        assert!(parse_npy(b"not numpy").is_err());
    }
}
