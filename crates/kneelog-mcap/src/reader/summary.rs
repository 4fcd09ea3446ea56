//! The summary section: read, CRC-checked and trusted only when complete.

use crate::error::{Error, Result};
use crate::parse::{self, op};

use super::{AttachmentInfo, Block, BlockKind, MetadataEntry, SessionReader};

impl SessionReader {
    /// Reads and checks the summary the footer points to; true when complete. Any error
    /// leaves the index to be rebuilt by the caller's scan.
    pub(super) fn load_summary(
        &mut self,
        foff: u64,
        f: &parse::Footer,
        tail: &[u8],
        data_start: u64,
    ) -> Result<bool> {
        if f.summary_start < data_start || f.summary_start > foff {
            return Err(Error::Malformed {
                offset: foff,
                what: "footer",
                detail: format!("summary start {} outside the file", f.summary_start),
            });
        }
        let summary = self.read_at(f.summary_start, foff - f.summary_start, "summary")?;
        if self.opts.verify_crc && f.summary_crc != 0 {
            let mut h = crc32fast::Hasher::new();
            h.update(&summary);
            h.update(&tail[..25]);
            let computed = h.finalize();
            if computed != f.summary_crc {
                return Err(Error::Crc {
                    offset: f.summary_start,
                    what: "summary",
                    stored: f.summary_crc,
                    computed,
                });
            }
        }
        let complete = self.read_summary(&summary, f.summary_start)?;
        // A chunk index pointing outside the data section is damage a CRC of 0 let through.
        if let Some(b) = self
            .blocks
            .iter()
            .find(|b| b.offset < data_start || b.offset.saturating_add(b.length) > f.summary_start)
        {
            return Err(Error::Malformed {
                offset: f.summary_start,
                what: "chunk index",
                detail: format!(
                    "chunk at {} of {} bytes lies outside the data section",
                    b.offset, b.length
                ),
            });
        }
        Ok(complete)
    }

    /// Parses the summary section; true when it is complete enough to skip the scan.
    fn read_summary(&mut self, summary: &[u8], base: u64) -> Result<bool> {
        let mut stats = None;
        let mut channels = Vec::new();
        // Each chunk index becomes its compact block at once: a day-long file has ~90 k of
        // them, and their parsed form (a map per chunk) held all at once was ~25 MB.
        let mut chunk_blocks = Vec::new();
        let mut attachment_indexes = 0u64;
        for rec in parse::Records::new(summary, base, "summary") {
            let (opcode, pos, body) = rec?;
            let off = base + pos as u64 - 9;
            match opcode {
                op::SCHEMA => {
                    let s = parse::schema(body, off)?;
                    self.add_schema(s);
                }
                op::CHANNEL => channels.push((parse::channel(body, off)?, off)),
                op::CHUNK_INDEX => {
                    let ci = parse::chunk_index(body, off, parse::Tail::Lenient)?;
                    chunk_blocks.push(Block {
                        start_ns: ci.message_start_time,
                        end_ns: ci.message_end_time,
                        offset: ci.chunk_start_offset,
                        length: ci.chunk_length,
                        kind: BlockKind::Chunk,
                        channels: if ci.message_index_offsets.is_empty() {
                            None
                        } else {
                            Some(ci.message_index_offsets.keys().copied().collect())
                        },
                        index_len: if ci.message_index_offsets.is_empty() {
                            0
                        } else {
                            ci.message_index_length
                        },
                        uncompressed: ci.uncompressed_size,
                    });
                }
                op::ATTACHMENT_INDEX => {
                    let a = parse::attachment_index(body, off)?;
                    attachment_indexes += 1;
                    self.attachments.push(AttachmentInfo {
                        name: a.name,
                        media_type: a.media_type,
                        log_time_ns: a.log_time,
                        create_time_ns: a.create_time,
                        size: a.data_size,
                        offset: a.offset,
                        length: a.length,
                    });
                }
                op::METADATA_INDEX => {
                    let m = parse::metadata_index(body, off)?;
                    self.metadata.push(MetadataEntry {
                        offset: m.offset,
                        length: m.length,
                        name: m.name,
                    });
                }
                op::STATISTICS => stats = Some(parse::statistics(body, off, parse::Tail::Lenient)?),
                _ => {}
            }
        }
        // Channels after schemas: a summary may list them in any order.
        for (c, off) in channels {
            if c.schema_id != 0 && !self.schemas.contains_key(&c.schema_id) {
                return Ok(false);
            }
            self.add_channel(c, off)?;
        }
        let Some(st) = stats else {
            return Ok(false);
        };
        self.summary_message_count = Some(st.message_count);
        let complete = chunk_blocks.len() as u64 == u64::from(st.chunk_count)
            && self.schemas.len() == usize::from(st.schema_count)
            && self.channels.len() as u64 == u64::from(st.channel_count)
            && self.metadata.len() as u64 == u64::from(st.metadata_count)
            && attachment_indexes == u64::from(st.attachment_count)
            && (st.message_count == 0 || st.chunk_count > 0);
        if !complete {
            return Ok(false);
        }
        self.chunk_count = chunk_blocks.len() as u64;
        self.blocks.append(&mut chunk_blocks);
        Ok(true)
    }
}
