//! Opening a large recording without reading it whole. The summary section
//! at the end of a file we wrote holds chunk and metadata indexes: from them
//! the episode metadata records are read directly, and each episode reads
//! only the chunks whose time range overlaps it. The first episode of a
//! gigabyte recording is ready in milliseconds; the viewer loads the rest in
//! the background. Files without indexes or episode metadata (bags recorded
//! elsewhere) are read whole with [`super::read_recording`].
//!
//! Every record is bounds-checked before it is parsed (`mcap_guard`) and
//! every read is limited, as in the whole-file reader.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use mcap::read::ChannelAccumulator;
use mcap::records::{ChunkIndex, Record, op};
use mcap::sans_io::LinearReaderOptions;

use super::episode::Episode;
use super::reader::{Collector, MAX_CHUNK_BYTES, for_each_record};
use super::writer::StoredRun;
use super::{META_EPISODE, META_RECORDING, ReadConfig, RecordingError};

const MAGIC_LEN: u64 = 8;
/// Footer record: opcode, length, summary start, summary offset start, CRC.
const FOOTER_LEN: u64 = 1 + 8 + 8 + 8 + 4;
/// Largest summary section and metadata record we read (64 MiB each).
const MAX_SUMMARY_BYTES: u64 = 64 << 20;

/// A recording opened through its indexes (a file, or any seekable bytes).
pub struct IndexedRecording<R: Read + Seek = File> {
    path: PathBuf,
    file: R,
    file_len: u64,
    cfg: ReadConfig,
    channels: ChannelAccumulator<'static>,
    chunks: Vec<ChunkIndex>,
    episodes: Vec<BTreeMap<String, String>>,
    /// The `kubm.recording` metadata record.
    pub info: BTreeMap<String, String>,
}

impl IndexedRecording<File> {
    /// Opens `path` through its summary. `Ok(None)`: the file has no summary,
    /// chunk indexes or kubm episode metadata; read it whole instead.
    pub fn open(path: &Path, cfg: &ReadConfig) -> Result<Option<Self>, RecordingError> {
        let io = |cause| RecordingError::Io {
            path: path.to_path_buf(),
            cause,
        };
        let file = File::open(path).map_err(io)?;
        Self::from_reader(file, path, cfg)
    }
}

impl<R: Read + Seek> IndexedRecording<R> {
    /// As [`IndexedRecording::open`] over any seekable bytes; `path` names
    /// them in errors.
    pub fn from_reader(
        mut file: R,
        path: &Path,
        cfg: &ReadConfig,
    ) -> Result<Option<Self>, RecordingError> {
        let io = |cause| RecordingError::Io {
            path: path.to_path_buf(),
            cause,
        };
        let corrupt = |reason: String| RecordingError::Corrupt {
            path: path.to_path_buf(),
            reason,
        };
        let mcap_err = |cause| RecordingError::Mcap {
            path: path.to_path_buf(),
            cause,
        };
        let file_len = file.seek(SeekFrom::End(0)).map_err(io)?;
        if file_len < 2 * MAGIC_LEN + FOOTER_LEN {
            return Ok(None);
        }
        let footer =
            read_at(&mut file, file_len - MAGIC_LEN - FOOTER_LEN, FOOTER_LEN).map_err(io)?;
        let tail = read_at(&mut file, file_len - MAGIC_LEN, MAGIC_LEN).map_err(io)?;
        if footer[0] != op::FOOTER || tail != mcap::MAGIC {
            return Ok(None);
        }
        let summary_start = u64_at(&footer, 9);
        let summary_end = file_len - MAGIC_LEN - FOOTER_LEN;
        if summary_start == 0 {
            return Ok(None);
        }
        if summary_start < MAGIC_LEN || summary_start > summary_end {
            return Err(corrupt(format!(
                "footer: summary_start {summary_start} is outside the file's {file_len} bytes"
            )));
        }
        if summary_end - summary_start > MAX_SUMMARY_BYTES {
            return Err(corrupt(format!(
                "the summary section has {} bytes; at most {MAX_SUMMARY_BYTES} are read",
                summary_end - summary_start
            )));
        }
        let summary = read_at(&mut file, summary_start, summary_end - summary_start).map_err(io)?;
        let mut channels = ChannelAccumulator::default();
        let mut chunks = Vec::new();
        let mut metadata = Vec::new();
        let options = LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_record_length_limit(MAX_SUMMARY_BYTES as usize);
        for_each_record(&summary, path, options, |opcode, data| {
            match opcode {
                op::SCHEMA | op::CHANNEL | op::CHUNK_INDEX | op::METADATA_INDEX => {
                    match mcap::parse_record(opcode, data).map_err(mcap_err)? {
                        Record::Schema { header, data } => channels
                            .add_schema(header, std::borrow::Cow::Owned(data.into_owned()))
                            .map_err(mcap_err)?,
                        Record::Channel(c) => channels.add_channel(c).map_err(mcap_err)?,
                        Record::ChunkIndex(c) => chunks.push(c),
                        Record::MetadataIndex(m) => metadata.push(m),
                        _ => {}
                    }
                }
                _ => {}
            }
            Ok(())
        })?;
        if chunks.is_empty() {
            return Ok(None);
        }
        let mut episodes = Vec::new();
        let mut info = BTreeMap::new();
        for m in metadata
            .iter()
            .filter(|m| m.name == META_EPISODE || m.name == META_RECORDING)
        {
            if m.length > MAX_SUMMARY_BYTES || m.offset.saturating_add(m.length) > file_len {
                return Err(corrupt(format!(
                    "metadata index `{}`: {} bytes at offset {} are outside the file's {file_len} bytes (or too many)",
                    m.name, m.length, m.offset
                )));
            }
            let record = read_at(&mut file, m.offset, m.length).map_err(io)?;
            if record.len() < 9 || record[0] != op::METADATA {
                return Err(corrupt(format!(
                    "metadata index `{}` points at offset {}, which holds no metadata record",
                    m.name, m.offset
                )));
            }
            let body = &record[9..];
            super::mcap_guard::check_record(op::METADATA, body).map_err(&corrupt)?;
            if let Record::Metadata(md) =
                mcap::parse_record(op::METADATA, body).map_err(mcap_err)?
            {
                if md.name == META_EPISODE {
                    episodes.push(md.metadata);
                } else {
                    info = md.metadata;
                }
            }
        }
        if episodes.is_empty() {
            return Ok(None);
        }
        // Episodes in file order (by start time).
        episodes.sort_by_key(|e| e.get("start_ns").and_then(|v| v.parse::<u64>().ok()));
        chunks.sort_by_key(|c| c.chunk_start_offset);
        Ok(Some(Self {
            path: path.to_path_buf(),
            file,
            file_len,
            cfg: cfg.clone(),
            channels,
            chunks,
            episodes,
            info,
        }))
    }

    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Reads episode `index` from the chunks that overlap it.
    pub fn episode(&mut self, index: usize) -> Result<Episode, RecordingError> {
        self.episode_with_run(index).map(|(ep, _)| ep)
    }

    /// Episode `index` and the model's run stored with it, if any.
    pub fn episode_with_run(
        &mut self,
        index: usize,
    ) -> Result<(Episode, Option<StoredRun>), RecordingError> {
        let path = self.path.clone();
        let corrupt = |reason: String| RecordingError::Corrupt {
            path: path.clone(),
            reason,
        };
        let rec = self
            .episodes
            .get(index)
            .ok_or_else(|| corrupt(format!("episode {index} does not exist")))?
            .clone();
        let bound = |key: &str| -> Result<u64, RecordingError> {
            rec.get(key)
                .and_then(|v| v.parse::<u64>().ok())
                .ok_or_else(|| {
                    corrupt(format!(
                        "metadata `{META_EPISODE}` {index}: key `{key}`: expected an integer"
                    ))
                })
        };
        let (start, end) = (bound("start_ns")?, bound("end_ns")?);
        let mut collector = Collector::new(&path, &self.cfg.topics);
        let wanted: Vec<ChunkIndex> = self
            .chunks
            .iter()
            .filter(|c| c.message_start_time <= end && c.message_end_time >= start)
            .cloned()
            .collect();
        for c in &wanted {
            self.read_chunk(c, &mut collector)?;
        }
        collector.sort();
        collector.require_joints()?;
        let streams = collector.streams();
        let ep = streams.native_episode(index, &rec)?;
        let run = streams.stored_run(index, &ep)?;
        Ok((ep, run))
    }

    fn read_chunk(
        &mut self,
        c: &ChunkIndex,
        out: &mut Collector<'_>,
    ) -> Result<(), RecordingError> {
        let path = self.path.clone();
        let io = |cause| RecordingError::Io {
            path: path.clone(),
            cause,
        };
        let corrupt = |reason: String| RecordingError::Corrupt {
            path: path.clone(),
            reason,
        };
        let mcap_err = |cause| RecordingError::Mcap {
            path: path.clone(),
            cause,
        };
        if c.chunk_length > MAX_CHUNK_BYTES + 64
            || c.chunk_start_offset.saturating_add(c.chunk_length) > self.file_len
            || c.chunk_length < 9
        {
            return Err(corrupt(format!(
                "chunk index: {} bytes at offset {} are outside the file's {} bytes (or too many)",
                c.chunk_length, c.chunk_start_offset, self.file_len
            )));
        }
        let record = read_at(&mut self.file, c.chunk_start_offset, c.chunk_length).map_err(io)?;
        if record[0] != op::CHUNK {
            return Err(corrupt(format!(
                "chunk index points at offset {}, which holds no chunk",
                c.chunk_start_offset
            )));
        }
        let body = &record[9..];
        super::mcap_guard::check_record(op::CHUNK, body).map_err(&corrupt)?;
        let declared = u64_at(body, 16);
        if declared > MAX_CHUNK_BYTES {
            return Err(corrupt(format!(
                "a chunk ({} bytes) declares {declared} bytes uncompressed; at most {MAX_CHUNK_BYTES} are read",
                body.len()
            )));
        }
        // The same checked path as the whole-file reader: CRC, decompression
        // and every inner record's lengths.
        let options = LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_validate_chunk_crcs(true)
            .with_record_length_limit(MAX_CHUNK_BYTES as usize);
        let channels = &self.channels;
        for_each_record(&record, &path, options, |opcode, data| {
            if opcode != op::MESSAGE {
                return Ok(());
            }
            if let Record::Message { header, data } =
                mcap::parse_record(opcode, data).map_err(mcap_err)?
            {
                let channel = channels.get(header.channel_id).ok_or_else(|| {
                    corrupt(format!(
                        "message {} on channel {}, which the summary does not list",
                        header.sequence, header.channel_id
                    ))
                })?;
                out.take(&mcap::Message {
                    channel,
                    sequence: header.sequence,
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    data,
                })?;
            }
            Ok(())
        })?;
        Ok(())
    }
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

fn read_at<F: Read + Seek>(file: &mut F, offset: u64, len: u64) -> std::io::Result<Vec<u8>> {
    file.seek(SeekFrom::Start(offset))?;
    let mut buf = vec![0u8; len as usize];
    file.read_exact(&mut buf)?;
    Ok(buf)
}
