//! Writing copied messages: the output side of `recover`, `trim` and `merge`.
//!
//! Same layout as [`SessionWriter`](crate::SessionWriter) (zstd chunks closed every second of
//! log time, every index, CRCs, deterministic bytes), but messages keep their MCAP sequence
//! numbers and, on request, their channel and schema ids, so a copy of an intact file reads
//! back record for record.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;
use std::sync::Arc;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::reader::ChannelSpec;

/// What a [`CopyWriter`] wrote.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct CopyStats {
    /// Messages written.
    pub messages: u64,
    /// Messages per topic.
    pub per_topic: BTreeMap<String, u64>,
    /// Metadata records written.
    pub metadata: u64,
    /// Attachments written.
    pub attachments: u64,
    /// Chunks written.
    pub chunks: u64,
}

/// Schema name, encoding and data.
type SchemaKey = (String, String, Arc<[u8]>);

/// Copies messages, metadata and attachments into a new MCAP file.
pub struct CopyWriter<W: Write + Seek> {
    inner: mcap::Writer<W>,
    channels: Vec<(Arc<ChannelSpec>, Option<u16>, u16)>,
    schemas: Vec<(SchemaKey, Option<u16>, u16)>,
    chunk_start_ns: Option<u64>,
    chunk_duration_ns: u64,
    stats: CopyStats,
}

impl CopyWriter<BufWriter<File>> {
    /// Creates (truncates) `path`.
    pub fn create(path: &Path) -> Result<Self> {
        let f = File::create(path).map_err(|source| Error::Open {
            path: path.to_path_buf(),
            source,
        })?;
        Self::new(BufWriter::with_capacity(256 * 1024, f))
    }
}

impl<W: Write + Seek> CopyWriter<W> {
    /// Starts a file on any seekable stream.
    pub fn new(w: W) -> Result<Self> {
        let wo = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(3)
            .compression_threads(0)
            .chunk_size(Some(4 * 1024 * 1024))
            .library(crate::LIBRARY)
            .emit_summary_records(true)
            .emit_summary_offsets(true)
            .emit_message_indexes(true)
            .calculate_chunk_crcs(true)
            .calculate_data_section_crc(true)
            .calculate_summary_section_crc(true)
            .calculate_attachment_crcs(true);
        Ok(Self {
            inner: wo.create(w)?,
            channels: Vec::new(),
            schemas: Vec::new(),
            chunk_start_ns: None,
            chunk_duration_ns: 1_000_000_000,
            stats: CopyStats::default(),
        })
    }

    fn schema_id(&mut self, spec: &ChannelSpec, want: Option<u16>) -> Result<u16> {
        if spec.is_schemaless() {
            return Ok(0);
        }
        let key = (
            spec.schema_name.clone(),
            spec.schema_encoding.clone(),
            spec.schema_data.clone(),
        );
        if let Some((_, _, id)) = self
            .schemas
            .iter()
            .find(|(k, w, _)| *k == key && (want.is_none() || *w == want))
        {
            return Ok(*id);
        }
        let id = match want.filter(|w| *w != 0) {
            Some(w) => self.inner.add_schema_with_id(
                w,
                &spec.schema_name,
                &spec.schema_encoding,
                &spec.schema_data,
            ),
            None => {
                self.inner
                    .add_schema(&spec.schema_name, &spec.schema_encoding, &spec.schema_data)
            }
        };
        // An id already taken by other content: let the writer choose.
        let id = match id {
            Ok(id) => id,
            Err(_) => self.inner.add_schema(
                &spec.schema_name,
                &spec.schema_encoding,
                &spec.schema_data,
            )?,
        };
        self.schemas.push((key, want, id));
        Ok(id)
    }

    /// The output channel id for `spec`: created on first use; with `want` (the input's
    /// channel id and schema id) the ids are kept when free.
    pub fn channel(&mut self, spec: &Arc<ChannelSpec>, want: Option<(u16, u16)>) -> Result<u16> {
        let want_ch = want.map(|w| w.0);
        if let Some((_, _, id)) = self
            .channels
            .iter()
            .find(|(s, w, _)| (Arc::ptr_eq(s, spec) || **s == **spec) && *w == want_ch)
        {
            return Ok(*id);
        }
        let schema_id = self.schema_id(spec, want.map(|w| w.1))?;
        let id = match want_ch {
            Some(w) => self
                .inner
                .add_channel_with_id(
                    w,
                    schema_id,
                    &spec.topic,
                    &spec.message_encoding,
                    &spec.metadata,
                )
                .or_else(|_| {
                    self.inner.add_channel(
                        schema_id,
                        &spec.topic,
                        &spec.message_encoding,
                        &spec.metadata,
                    )
                })?,
            None => self.inner.add_channel(
                schema_id,
                &spec.topic,
                &spec.message_encoding,
                &spec.metadata,
            )?,
        };
        self.channels.push((spec.clone(), want_ch, id));
        Ok(id)
    }

    /// Writes one message (its sequence number kept).
    pub fn write(
        &mut self,
        spec: &Arc<ChannelSpec>,
        want: Option<(u16, u16)>,
        sequence: u32,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        let channel_id = self.channel(spec, want)?;
        if let Some(t0) = self.chunk_start_ns
            && log_time_ns.abs_diff(t0) >= self.chunk_duration_ns
        {
            self.inner.flush()?;
            self.chunk_start_ns = None;
        }
        if self.chunk_start_ns.is_none() {
            self.chunk_start_ns = Some(log_time_ns);
        }
        self.inner.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence,
                log_time: log_time_ns,
                publish_time: publish_time_ns,
            },
            data,
        )?;
        self.stats.messages += 1;
        *self.stats.per_topic.entry(spec.topic.clone()).or_insert(0) += 1;
        Ok(())
    }

    /// Writes a Metadata record.
    pub fn write_metadata(&mut self, name: &str, fields: &BTreeMap<String, String>) -> Result<()> {
        self.inner.write_metadata(&mcap::records::Metadata {
            name: name.to_string(),
            metadata: fields.clone(),
        })?;
        self.chunk_start_ns = None;
        self.stats.metadata += 1;
        Ok(())
    }

    /// Writes an attachment.
    pub fn write_attachment(
        &mut self,
        name: &str,
        media_type: &str,
        log_time_ns: u64,
        create_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        self.inner.attach(&mcap::Attachment {
            log_time: log_time_ns,
            create_time: create_time_ns,
            name: name.to_string(),
            media_type: media_type.to_string(),
            data: std::borrow::Cow::Borrowed(data),
        })?;
        self.chunk_start_ns = None;
        self.stats.attachments += 1;
        Ok(())
    }

    /// Writes the summary and footer; returns the stream and what was written.
    pub fn finish(mut self) -> Result<(W, CopyStats)> {
        let summary = self.inner.finish()?;
        self.stats.chunks = summary.stats.map_or(0, |s| u64::from(s.chunk_count));
        let mut w = self.inner.into_inner();
        w.flush()?;
        Ok((w, self.stats))
    }
}
