//! A small, bounded CDR (XCDR1, little endian) encoder and decoder for the ROS 2
//! messages kubm reads and writes.
//!
//! Why our own: every length read from a file is checked against the bytes that
//! remain before anything is allocated, and every error names the field that
//! failed, so a damaged or hostile recording gives a precise message instead of
//! an out-of-memory abort.

use std::fmt;

/// The 4-byte encapsulation header ROS 2 puts in front of every message: CDR_LE.
const HEADER_CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];
/// Big-endian plain CDR, which ROS 2 peers may also send.
const HEADER_CDR_BE: [u8; 4] = [0x00, 0x00, 0x00, 0x00];

/// What went wrong while decoding one message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CdrError {
    /// Dotted path of the field being read, e.g. `position[3]` or `header.frame_id`.
    pub field: String,
    /// What was expected there.
    pub expected: String,
}

impl fmt::Display for CdrError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "field `{}`: expected {}", self.field, self.expected)
    }
}

impl std::error::Error for CdrError {}

/// Builds one CDR_LE message.
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::new()
    }
}

impl CdrWriter {
    pub fn new() -> Self {
        Self::with_capacity(64)
    }

    pub fn with_capacity(bytes: usize) -> Self {
        let mut buf = Vec::with_capacity(bytes + 4);
        buf.extend_from_slice(&HEADER_CDR_LE);
        Self { buf }
    }

    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - 4;
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    pub fn bool(&mut self, v: bool) {
        self.buf.push(u8::from(v));
    }
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// A sequence length; lengths never exceed u32 in the messages we write.
    pub fn len(&mut self, n: usize) {
        self.u32(u32::try_from(n).unwrap_or(u32::MAX));
    }
    pub fn string(&mut self, s: &str) {
        self.len(s.len() + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }
    pub fn bytes(&mut self, b: &[u8]) {
        self.len(b.len());
        self.buf.extend_from_slice(b);
    }
    pub fn f64_seq(&mut self, v: &[f64]) {
        self.len(v.len());
        for &x in v {
            self.f64(x);
        }
    }
    pub fn f32_seq(&mut self, v: &[f32]) {
        self.len(v.len());
        for &x in v {
            self.f32(x);
        }
    }
    pub fn bool_seq(&mut self, v: &[bool]) {
        self.len(v.len());
        for &x in v {
            self.bool(x);
        }
    }
    pub fn string_seq(&mut self, v: &[String]) {
        self.len(v.len());
        for s in v {
            self.string(s);
        }
    }
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// Reads one CDR message, little or big endian, with bounds checks on every read.
pub struct CdrReader<'a> {
    body: &'a [u8],
    pos: usize,
    little_endian: bool,
    field: &'static str,
}

impl<'a> CdrReader<'a> {
    pub fn new(data: &'a [u8]) -> Result<Self, CdrError> {
        if data.len() < 4 {
            return Err(CdrError {
                field: "encapsulation header".into(),
                expected: format!("4 bytes, message has {}", data.len()),
            });
        }
        let little_endian = match [data[0], data[1], data[2], data[3]] {
            h if h[..2] == HEADER_CDR_LE[..2] => true,
            h if h[..2] == HEADER_CDR_BE[..2] => false,
            h => {
                return Err(CdrError {
                    field: "encapsulation header".into(),
                    expected: format!(
                        "CDR_LE (00 01) or CDR_BE (00 00), found {:02x} {:02x}",
                        h[0], h[1]
                    ),
                });
            }
        };
        Ok(Self {
            body: &data[4..],
            pos: 0,
            little_endian,
            field: "",
        })
    }

    /// Names the field the following reads belong to, for error messages.
    pub fn field(&mut self, name: &'static str) -> &mut Self {
        self.field = name;
        self
    }

    fn err(&self, expected: String) -> CdrError {
        CdrError {
            field: self.field.to_string(),
            expected,
        }
    }

    fn take(&mut self, n: usize, align: usize) -> Result<&'a [u8], CdrError> {
        let pad = (align - self.pos % align) % align;
        let start = self.pos + pad;
        let end = start
            .checked_add(n)
            .filter(|&e| e <= self.body.len())
            .ok_or_else(|| {
                self.err(format!(
                    "{n} more bytes at offset {start}, message body has {}",
                    self.body.len()
                ))
            })?;
        self.pos = end;
        Ok(&self.body[start..end])
    }

    fn arr<const N: usize>(&mut self) -> Result<[u8; N], CdrError> {
        let s = self.take(N, N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        if !self.little_endian {
            a.reverse();
        }
        Ok(a)
    }

    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take(1, 1)?[0])
    }
    pub fn bool(&mut self) -> Result<bool, CdrError> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(self.err(format!("a bool (0 or 1), found {v}"))),
        }
    }
    pub fn u32(&mut self) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.arr::<4>()?))
    }
    pub fn i32(&mut self) -> Result<i32, CdrError> {
        Ok(i32::from_le_bytes(self.arr::<4>()?))
    }
    pub fn f32(&mut self) -> Result<f32, CdrError> {
        Ok(f32::from_le_bytes(self.arr::<4>()?))
    }
    pub fn f64(&mut self) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.arr::<8>()?))
    }

    /// Reads a sequence length and checks that `len * min_elem_bytes` bytes remain.
    pub fn len(&mut self, min_elem_bytes: usize) -> Result<usize, CdrError> {
        let n = self.u32()? as usize;
        let remaining = self.body.len() - self.pos;
        if n.saturating_mul(min_elem_bytes.max(1)) > remaining {
            return Err(self.err(format!(
                "a sequence of {n} elements of at least {min_elem_bytes} bytes, only {remaining} bytes remain"
            )));
        }
        Ok(n)
    }

    pub fn string(&mut self) -> Result<String, CdrError> {
        let n = self.len(1)?;
        let raw = self.take(n, 1)?;
        let raw = match raw.split_last() {
            Some((0, rest)) => rest,
            Some(_) => return Err(self.err("a NUL-terminated string".into())),
            None => raw,
        };
        String::from_utf8(raw.to_vec()).map_err(|_| self.err("UTF-8 text".into()))
    }
    pub fn bytes(&mut self) -> Result<Vec<u8>, CdrError> {
        let n = self.len(1)?;
        Ok(self.take(n, 1)?.to_vec())
    }
    pub fn f64_seq(&mut self) -> Result<Vec<f64>, CdrError> {
        let n = self.len(8)?;
        (0..n).map(|_| self.f64()).collect()
    }
    pub fn f32_seq(&mut self) -> Result<Vec<f32>, CdrError> {
        let n = self.len(4)?;
        (0..n).map(|_| self.f32()).collect()
    }
    pub fn bool_seq(&mut self) -> Result<Vec<bool>, CdrError> {
        let n = self.len(1)?;
        (0..n).map(|_| self.bool()).collect()
    }
    pub fn string_seq(&mut self) -> Result<Vec<String>, CdrError> {
        let n = self.len(5)?;
        (0..n).map(|_| self.string()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_alignment() {
        let mut w = CdrWriter::new();
        w.u8(7);
        w.f64(1.5);
        w.string("ab");
        w.f32_seq(&[1.0, 2.0]);
        w.bool_seq(&[true, false]);
        let bytes = w.finish();
        // header + u8 + 7 pad + f64 + (len + "ab\0") + pad + len + 2 f32 + len + 2 bools
        assert_eq!(&bytes[..4], &HEADER_CDR_LE);
        let mut r = CdrReader::new(&bytes).unwrap();
        assert_eq!(r.u8().unwrap(), 7);
        assert_eq!(r.f64().unwrap(), 1.5);
        assert_eq!(r.string().unwrap(), "ab");
        assert_eq!(r.f32_seq().unwrap(), vec![1.0, 2.0]);
        assert_eq!(r.bool_seq().unwrap(), vec![true, false]);
        assert!(r.u8().is_err());
    }

    #[test]
    fn huge_length_is_rejected_before_allocation() {
        let mut bytes = HEADER_CDR_LE.to_vec();
        bytes.extend_from_slice(&u32::MAX.to_le_bytes());
        let mut r = CdrReader::new(&bytes).unwrap();
        let e = r.field("data").bytes().unwrap_err();
        assert_eq!(e.field, "data");
        assert!(e.expected.contains("4294967295"), "{e}");
    }
}
