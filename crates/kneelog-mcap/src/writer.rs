//! Session writer: deterministic, zstd-chunked MCAP with every index and summary record.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;
use std::sync::Arc;

use kneelog_schema::SchemaMessage;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::reader::ChannelSpec;

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Compression {
    /// zstd (the default: smallest files, fast enough in-line).
    Zstd,
    /// lz4 (faster, ~20% larger).
    Lz4,
    /// No compression.
    None,
}

/// Options of [`SessionWriter`].
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// A chunk is closed (and the file flushed) once it spans this much log time, so a crash
    /// loses at most about this much data. Default 1 s.
    pub chunk_duration_ns: u64,
    /// A chunk is also closed once its uncompressed size passes this many bytes. Default 4 MiB.
    pub chunk_size: u64,
    /// zstd level (1..=22; 0 means zstd's default, 3). Negative levels are not supported by
    /// the mcap writer and are rejected.
    pub zstd_level: i32,
    /// Chunk compression. Default zstd.
    pub compression: Compression,
    /// MCAP header profile. Default empty (no well-known profile applies).
    pub profile: String,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            chunk_duration_ns: 1_000_000_000,
            chunk_size: 4 * 1024 * 1024,
            zstd_level: 3,
            compression: Compression::Zstd,
            profile: String::new(),
        }
    }
}

/// What a finished writer wrote.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct WriteStats {
    /// Messages per topic.
    pub per_topic: BTreeMap<String, u64>,
    /// Total messages.
    pub messages: u64,
    /// Metadata records.
    pub metadata: u64,
    /// Attachments.
    pub attachments: u64,
    /// Chunks.
    pub chunks: u64,
    /// First and last message log time, ns.
    pub time_range_ns: Option<(u64, u64)>,
}

struct ChannelState {
    spec: Arc<ChannelSpec>,
    id: u16,
    sequence: u32,
}

/// Writes a kneelog session (or any MCAP) with the layout described in docs/format.md.
pub struct SessionWriter<W: Write + Seek> {
    inner: mcap::Writer<W>,
    opts: WriterOptions,
    channels: BTreeMap<String, Vec<ChannelState>>,
    schemas: BTreeMap<(String, String, Arc<[u8]>), u16>,
    chunk_start_ns: Option<u64>,
    stats: WriteStats,
    buf: Vec<u8>,
}

impl SessionWriter<BufWriter<File>> {
    /// Creates (truncates) `path` and starts a session file there.
    pub fn create(path: &Path, opts: WriterOptions) -> Result<Self> {
        let f = File::create(path).map_err(|source| Error::Open {
            path: path.to_path_buf(),
            source,
        })?;
        Self::new(BufWriter::with_capacity(256 * 1024, f), opts)
    }
}

impl<W: Write + Seek> SessionWriter<W> {
    /// Starts a session on any seekable stream (a file, a `Cursor<Vec<u8>>`).
    pub fn new(w: W, opts: WriterOptions) -> Result<Self> {
        if opts.zstd_level < 0 || opts.zstd_level > 22 {
            return Err(Error::InvalidOption(format!(
                "zstd_level {} outside 0..=22",
                opts.zstd_level
            )));
        }
        if opts.chunk_duration_ns == 0 || opts.chunk_size == 0 {
            return Err(Error::InvalidOption(
                "chunk_duration_ns and chunk_size must be positive".into(),
            ));
        }
        let compression = match opts.compression {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        };
        // In-line compression: multithreaded zstd is slower on 2 cores
        // (shared/reference/performance-notes.md) and would add thread timing to the picture.
        let wo = mcap::WriteOptions::new()
            .compression(compression)
            .compression_level(opts.zstd_level as u32)
            .compression_threads(0)
            .chunk_size(Some(opts.chunk_size))
            .library(crate::LIBRARY)
            .profile(opts.profile.clone())
            .emit_summary_records(true)
            .emit_summary_offsets(true)
            .emit_message_indexes(true)
            .calculate_chunk_crcs(true)
            .calculate_data_section_crc(true)
            .calculate_summary_section_crc(true)
            .calculate_attachment_crcs(true);
        let inner = wo.create(w)?;
        Ok(Self {
            inner,
            opts,
            channels: BTreeMap::new(),
            schemas: BTreeMap::new(),
            chunk_start_ns: None,
            stats: WriteStats::default(),
            buf: Vec::with_capacity(256),
        })
    }

    /// Writes one protobuf message on `topic` (its channel is created on first use; a topic
    /// keeps the type it was first written with). `log_time_ns` should equal the message's
    /// own timestamp.
    pub fn write<M: SchemaMessage>(
        &mut self,
        topic: &str,
        log_time_ns: u64,
        msg: &M,
    ) -> Result<()> {
        let idx = match self.channels.get(topic) {
            Some(list) => list
                .iter()
                .position(|c| c.spec.schema_name == M::FULL_NAME && c.spec.metadata.is_empty())
                .ok_or_else(|| Error::TopicTypeConflict {
                    topic: topic.to_string(),
                    existing: list[0].spec.schema_name.clone(),
                    requested: M::FULL_NAME.to_string(),
                })?,
            None => {
                let spec = ChannelSpec::for_message::<M>(topic);
                self.add_channel(spec)?
            }
        };
        self.buf.clear();
        msg.encode(&mut self.buf)
            .map_err(|e| Error::InvalidOption(format!("protobuf encode: {e}")))?;
        let data = std::mem::take(&mut self.buf);
        let r = self.write_indexed(topic, idx, log_time_ns, log_time_ns, &data);
        self.buf = data;
        r
    }

    /// Writes an already-encoded message on the channel described by `channel` (created on
    /// first use, matched by full content afterwards): copies any channel unchanged.
    pub fn write_raw(
        &mut self,
        channel: &ChannelSpec,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        let found = self
            .channels
            .get(&channel.topic)
            .and_then(|list| list.iter().position(|c| *c.spec == *channel));
        let idx = match found {
            Some(i) => i,
            None => self.add_channel(channel.clone())?,
        };
        let topic = channel.topic.clone();
        self.write_indexed(&topic, idx, log_time_ns, publish_time_ns, data)
    }

    fn add_channel(&mut self, spec: ChannelSpec) -> Result<usize> {
        let schema_id = if spec.is_schemaless() {
            0
        } else {
            let key = (
                spec.schema_name.clone(),
                spec.schema_encoding.clone(),
                spec.schema_data.clone(),
            );
            match self.schemas.get(&key) {
                Some(id) => *id,
                None => {
                    let id = self.inner.add_schema(
                        &spec.schema_name,
                        &spec.schema_encoding,
                        &spec.schema_data,
                    )?;
                    self.schemas.insert(key, id);
                    id
                }
            }
        };
        let id = self.inner.add_channel(
            schema_id,
            &spec.topic,
            &spec.message_encoding,
            &spec.metadata,
        )?;
        let list = self.channels.entry(spec.topic.clone()).or_default();
        list.push(ChannelState {
            spec: Arc::new(spec),
            id,
            sequence: 0,
        });
        Ok(list.len() - 1)
    }

    fn write_indexed(
        &mut self,
        topic: &str,
        idx: usize,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        // Close the chunk once it spans the configured duration (either direction, so a
        // clock jump backwards cannot keep one chunk open forever).
        if let Some(t0) = self.chunk_start_ns
            && log_time_ns.abs_diff(t0) >= self.opts.chunk_duration_ns
        {
            self.inner.flush()?;
            self.chunk_start_ns = None;
        }
        if self.chunk_start_ns.is_none() {
            self.chunk_start_ns = Some(log_time_ns);
        }
        let list = self
            .channels
            .get_mut(topic)
            .ok_or_else(|| Error::InvalidOption(format!("internal: no channel for {topic}")))?;
        let ch = &mut list[idx];
        let header = mcap::records::MessageHeader {
            channel_id: ch.id,
            sequence: ch.sequence,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        ch.sequence = ch.sequence.wrapping_add(1);
        self.inner.write_to_known_channel(&header, data)?;
        *self.stats.per_topic.entry(topic.to_string()).or_insert(0) += 1;
        self.stats.messages += 1;
        self.stats.time_range_ns = Some(match self.stats.time_range_ns {
            None => (log_time_ns, log_time_ns),
            Some((a, b)) => (a.min(log_time_ns), b.max(log_time_ns)),
        });
        Ok(())
    }

    /// Writes an MCAP Metadata record (closes the current chunk).
    pub fn write_metadata(&mut self, name: &str, fields: &BTreeMap<String, String>) -> Result<()> {
        self.inner.write_metadata(&mcap::records::Metadata {
            name: name.to_string(),
            metadata: fields.clone(),
        })?;
        self.chunk_start_ns = None;
        self.stats.metadata += 1;
        Ok(())
    }

    /// Writes an attachment (closes the current chunk). Its create time is set to
    /// `log_time_ns`, never the wall clock, to keep files deterministic.
    pub fn write_attachment(
        &mut self,
        name: &str,
        media_type: &str,
        log_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        self.inner.attach(&mcap::Attachment {
            log_time: log_time_ns,
            create_time: log_time_ns,
            name: name.to_string(),
            media_type: media_type.to_string(),
            data: std::borrow::Cow::Borrowed(data),
        })?;
        self.chunk_start_ns = None;
        self.stats.attachments += 1;
        Ok(())
    }

    /// Closes the current chunk and flushes the stream, so everything written so far is
    /// readable even if the process dies.
    pub fn flush(&mut self) -> Result<()> {
        self.inner.flush()?;
        self.chunk_start_ns = None;
        Ok(())
    }

    /// Per-topic counts so far.
    pub fn stats(&self) -> &WriteStats {
        &self.stats
    }

    /// Writes the summary and footer, flushes, and returns what was written.
    pub fn finish(self) -> Result<WriteStats> {
        self.finish_into_inner().map(|(_, s)| s)
    }

    /// Like [`finish`](Self::finish), also handing back the stream (for in-memory files).
    pub fn finish_into_inner(mut self) -> Result<(W, WriteStats)> {
        let summary = self.inner.finish()?;
        self.stats.chunks = summary.stats.map_or(0, |s| u64::from(s.chunk_count));
        let mut w = self.inner.into_inner();
        w.flush()?;
        Ok((w, self.stats))
    }
}
