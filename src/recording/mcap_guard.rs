//! Bounds checks on raw MCAP record bodies before they are parsed. The mcap
//! crate's record parser reserves a string's or map's declared length before
//! reading it, so a corrupt length inside a record makes it try to allocate
//! gigabytes (found by fuzzing). Every length field of the records kubm parses
//! is checked here against the bytes the record actually has.

use mcap::records::op;

struct Cursor<'a> {
    body: &'a [u8],
    pos: usize,
    what: &'static str,
}

impl Cursor<'_> {
    fn skip(&mut self, n: u64, field: &str) -> Result<(), String> {
        let remaining = (self.body.len() - self.pos) as u64;
        if n > remaining {
            return Err(format!(
                "{} record: field `{field}` needs {n} bytes, the record has {remaining} left",
                self.what
            ));
        }
        self.pos += n as usize;
        Ok(())
    }
    fn fixed(&mut self, n: u64, field: &str) -> Result<(), String> {
        self.skip(n, field)
    }
    fn len32(&mut self, field: &str) -> Result<u64, String> {
        let start = self.pos;
        self.skip(4, field)?;
        let b = &self.body[start..start + 4];
        Ok(u64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])))
    }
    fn len64(&mut self, field: &str) -> Result<u64, String> {
        let start = self.pos;
        self.skip(8, field)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(&self.body[start..start + 8]);
        Ok(u64::from_le_bytes(a))
    }
    /// A u32-prefixed string or byte array.
    fn bytes32(&mut self, field: &str) -> Result<(), String> {
        let n = self.len32(field)?;
        self.skip(n, field)
    }
    fn bytes64(&mut self, field: &str) -> Result<(), String> {
        let n = self.len64(field)?;
        self.skip(n, field)
    }
    /// A `map<string, string>`: u32 byte length, then key/value strings within it.
    fn string_map(&mut self, field: &str) -> Result<(), String> {
        let n = self.len32(field)?;
        let end = self.pos as u64 + n;
        self.skip(0, field)?;
        if end > self.body.len() as u64 {
            return Err(format!(
                "{} record: map `{field}` of {n} bytes runs past the record",
                self.what
            ));
        }
        let mut inner = Cursor {
            body: &self.body[..end as usize],
            pos: self.pos,
            what: self.what,
        };
        while inner.pos < end as usize {
            inner.bytes32(field)?;
            inner.bytes32(field)?;
        }
        self.pos = end as usize;
        Ok(())
    }
}

/// Checks the length fields of a record kubm parses (header, schema, channel,
/// message, metadata, chunk, and the chunk and metadata indexes of the
/// summary). Other records are not parsed and pass unchecked.
pub fn check_record(opcode: u8, body: &[u8]) -> Result<(), String> {
    let what = match opcode {
        op::HEADER => "header",
        op::SCHEMA => "schema",
        op::CHANNEL => "channel",
        op::MESSAGE => "message",
        op::METADATA => "metadata",
        op::CHUNK => "chunk",
        op::CHUNK_INDEX => "chunk index",
        op::METADATA_INDEX => "metadata index",
        _ => return Ok(()),
    };
    let mut c = Cursor { body, pos: 0, what };
    match opcode {
        op::HEADER => {
            c.bytes32("profile")?;
            c.bytes32("library")?;
        }
        op::SCHEMA => {
            c.fixed(2, "id")?;
            c.bytes32("name")?;
            c.bytes32("encoding")?;
            c.bytes32("data")?;
        }
        op::CHANNEL => {
            c.fixed(4, "id, schema_id")?;
            c.bytes32("topic")?;
            c.bytes32("message_encoding")?;
            c.string_map("metadata")?;
        }
        op::MESSAGE => c.fixed(2 + 4 + 8 + 8, "message header")?,
        op::METADATA => {
            c.bytes32("name")?;
            c.string_map("metadata")?;
        }
        op::CHUNK => {
            c.fixed(8 + 8 + 8 + 4, "chunk header")?;
            c.bytes32("compression")?;
            c.bytes64("records")?;
        }
        op::CHUNK_INDEX => {
            c.fixed(8 + 8 + 8 + 8, "chunk index header")?;
            c.bytes32("message_index_offsets")?;
            c.fixed(8, "message_index_length")?;
            c.bytes32("compression")?;
            c.fixed(8 + 8, "sizes")?;
        }
        op::METADATA_INDEX => {
            c.fixed(8 + 8, "offset, length")?;
            c.bytes32("name")?;
        }
        _ => {}
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn huge_string_length_is_caught() {
        let mut body = 8u32.to_le_bytes().to_vec();
        body.extend_from_slice(b"kubm.rec");
        body.extend_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
        let e = check_record(op::METADATA, &body).unwrap_err();
        assert!(
            e.contains("metadata record") && e.contains("metadata"),
            "{e}"
        );
        let mut ok = 4u32.to_le_bytes().to_vec();
        ok.extend_from_slice(b"name");
        let mut map = Vec::new();
        for s in ["k", "v"] {
            map.extend_from_slice(&(s.len() as u32).to_le_bytes());
            map.extend_from_slice(s.as_bytes());
        }
        ok.extend_from_slice(&(map.len() as u32).to_le_bytes());
        ok.extend_from_slice(&map);
        assert!(check_record(op::METADATA, &ok).is_ok());
    }
}
