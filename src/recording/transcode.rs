//! The same recording with its chunks stored uncompressed. The browser build
//! has no Zstandard decoder (its C library does not build for wasm32), so
//! `kubm serve` hands the page each recording transcoded this way, gzipped
//! on the wire; every record (schemas, channels with their ids, messages,
//! metadata, attachments) is kept as it was.

use std::borrow::Cow;
use std::io::Cursor;
use std::path::Path;

use mcap::records::{MessageHeader, Metadata, Record, op};
use mcap::sans_io::linear_reader::LinearReaderOptions;

use super::RecordingError;
use super::reader::{MAX_CHUNK_BYTES, check_chunk_size, for_each_record};

/// Re-encodes the MCAP file in `bytes` (named `path` in errors) with
/// uncompressed chunks, checking chunk CRCs and every record's lengths as
/// reading does.
pub fn uncompressed_mcap(bytes: &[u8], path: &Path) -> Result<Vec<u8>, RecordingError> {
    let mcap_err = |cause| RecordingError::Mcap {
        path: path.to_path_buf(),
        cause,
    };
    // Chunks are checked whole before any is decompressed (declared sizes).
    let outer = LinearReaderOptions::default()
        .with_record_length_limit(bytes.len())
        .with_emit_chunks(true);
    let mut profile = String::new();
    for_each_record(bytes, path, outer, |opcode, data| {
        match opcode {
            op::HEADER => {
                if let Record::Header(h) = mcap::parse_record(opcode, data).map_err(mcap_err)? {
                    profile = h.profile;
                }
            }
            op::CHUNK => check_chunk_size(data, path)?,
            _ => {}
        }
        Ok(())
    })?;

    let opts = mcap::WriteOptions::new()
        .profile(profile)
        .library(concat!(
            "kubm ",
            env!("CARGO_PKG_VERSION"),
            " (uncompressed copy)"
        ))
        .compression(None)
        .chunk_size(Some(4 << 20));
    let mut w = opts.create(Cursor::new(Vec::new())).map_err(mcap_err)?;
    let inner = LinearReaderOptions::default()
        .with_record_length_limit(MAX_CHUNK_BYTES as usize)
        .with_validate_chunk_crcs(true);
    let mut past_data_end = false;
    for_each_record(bytes, path, inner, |opcode, data| {
        if past_data_end {
            return Ok(());
        }
        match opcode {
            op::DATA_END => past_data_end = true,
            op::SCHEMA | op::CHANNEL | op::MESSAGE | op::METADATA | op::ATTACHMENT => {
                match mcap::parse_record(opcode, data).map_err(mcap_err)? {
                    Record::Schema { header, data } => {
                        w.add_schema_with_id(header.id, &header.name, &header.encoding, &data)
                            .map_err(mcap_err)?;
                    }
                    Record::Channel(c) => {
                        w.add_channel_with_id(
                            c.id,
                            c.schema_id,
                            &c.topic,
                            &c.message_encoding,
                            &c.metadata,
                        )
                        .map_err(mcap_err)?;
                    }
                    Record::Message { header, data } => {
                        let h = MessageHeader { ..header };
                        w.write_to_known_channel(&h, &data).map_err(mcap_err)?;
                    }
                    Record::Metadata(Metadata { name, metadata }) => {
                        w.write_metadata(&Metadata { name, metadata })
                            .map_err(mcap_err)?;
                    }
                    Record::Attachment { header, data, .. } => {
                        w.attach(&mcap::Attachment {
                            log_time: header.log_time,
                            create_time: header.create_time,
                            name: header.name,
                            media_type: header.media_type,
                            data: Cow::Borrowed(&data),
                        })
                        .map_err(mcap_err)?;
                    }
                    _ => {}
                }
            }
            _ => {}
        }
        Ok(())
    })?;
    w.finish().map_err(mcap_err)?;
    Ok(w.into_inner().into_inner())
}
