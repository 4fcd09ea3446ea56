//! The linear scan that replaces a missing, incomplete or damaged summary: one pass over
//! the data section with the damage-tolerant [`Scanner`], so a damaged record or chunk is
//! stepped over (noted, the walk resynchronised on the next good record) and only a cut at
//! the end stops the walk.

use crate::error::{Error, Result};
use crate::parse::{self, ChunkHead, op};
use crate::scan::{ScanEvent, ScanOptions, Scanner};

use super::{AttachmentInfo, Block, BlockKind, MetadataEntry, RAW_RUN_LIMIT, SessionReader};

/// Whether the scan goes on after an event or stops there.
enum Flow {
    Next,
    Stop,
}

/// The flow for an event at `offset` outside `[start, end)`: skipped before the range,
/// the scan's end after it; `None` inside.
fn outside(offset: u64, start: u64, end: u64) -> Option<Flow> {
    if offset < start {
        Some(Flow::Next)
    } else if offset >= end {
        Some(Flow::Stop)
    } else {
        None
    }
}

impl SessionReader {
    /// Linear scan of `[start, end)`: collects schemas, channels, blocks, metadata and
    /// attachments with the scanner's bounded memory (its window and one chunk).
    pub(super) fn scan(&mut self, start: u64, end: u64) -> Result<()> {
        let opts = ScanOptions {
            max_record_bytes: self.opts.max_chunk_bytes.min(self.opts.max_record_bytes),
            verify_crc: self.opts.verify_crc,
        };
        let file = self.file.try_clone()?;
        let mut sc = Scanner::new(&file, opts).enforce_headers();
        let mut run: Option<Block> = None;
        while let Some(ev) = sc.next_event()? {
            let flow = match ev {
                ScanEvent::Magic { .. } => Flow::Next,
                ScanEvent::TrailingMagic { .. } => Flow::Stop,
                ScanEvent::Damaged {
                    start: s,
                    end: e,
                    reason,
                } => self.scan_damaged(&mut run, (start, end), (s, e), reason)?,
                ScanEvent::Oversized {
                    offset,
                    opcode,
                    length,
                } => match outside(offset, start, end) {
                    Some(flow) => flow,
                    None => {
                        flush_run(&mut run, &mut self.blocks);
                        self.scan_oversized(offset, opcode, length)?;
                        Flow::Next
                    }
                },
                ScanEvent::Chunk {
                    offset,
                    length,
                    head,
                    records,
                    notes,
                } => match outside(offset, start, end) {
                    Some(flow) => flow,
                    None => {
                        flush_run(&mut run, &mut self.blocks);
                        self.scan_chunk(offset, length, &head, records, notes)?;
                        Flow::Next
                    }
                },
                ScanEvent::Record {
                    offset,
                    opcode,
                    body,
                } => match outside(offset, start, end) {
                    Some(flow) => flow,
                    None if matches!(opcode, op::FOOTER | op::DATA_END) => Flow::Stop,
                    None => {
                        self.scan_record(&mut run, offset, opcode, body)?;
                        Flow::Next
                    }
                },
            };
            if let Flow::Stop = flow {
                break;
            }
        }
        flush_run(&mut run, &mut self.blocks);
        Ok(())
    }

    /// Damaged bytes `s..e` met by the scan of `[start, end)`: the file's end when they
    /// reach it (a cut), else an error (strict) or a note and the scan goes on.
    fn scan_damaged(
        &mut self,
        run: &mut Option<Block>,
        (start, end): (u64, u64),
        (s, e): (u64, u64),
        reason: String,
    ) -> Result<Flow> {
        if e <= start {
            return Ok(Flow::Next);
        }
        if s >= end {
            return Ok(Flow::Stop);
        }
        flush_run(run, &mut self.blocks);
        if e >= self.len {
            // Nothing checks out up to the end: the file was cut here.
            self.cut(s, &reason)?;
            return Ok(Flow::Stop);
        }
        if self.opts.strict {
            return Err(Error::Malformed {
                offset: s,
                what: "record",
                detail: reason,
            });
        }
        self.notes.push(format!(
            "bytes {s}..{e} are damaged ({reason}); skipped, the scan resumed after them"
        ));
        Ok(Flow::Next)
    }

    /// A record over the read cap: an attachment is streamed (it need not fit in memory),
    /// anything else is an error (strict) or skipped with a note.
    fn scan_oversized(&mut self, offset: u64, opcode: u8, length: u64) -> Result<()> {
        if opcode == op::ATTACHMENT {
            let info = self.scan_attachment(offset, length - 9)?;
            self.attachments.push(info);
            return Ok(());
        }
        let limit = self.opts.max_chunk_bytes.min(self.opts.max_record_bytes);
        if self.opts.strict {
            return Err(Error::TooLarge {
                offset,
                len: length,
                limit,
            });
        }
        self.notes.push(format!(
            "record at offset {offset} (opcode {opcode:#04x}) of {length} bytes is over the {limit}-byte limit; skipped"
        ));
        Ok(())
    }

    /// A chunk: its contents indexed and its block added, or, when damaged, an error
    /// (strict) or a note and the chunk left out.
    fn scan_chunk(
        &mut self,
        offset: u64,
        length: u64,
        head: &ChunkHead,
        records: std::result::Result<&[u8], Error>,
        notes: Vec<String>,
    ) -> Result<()> {
        let inner = match (records, notes.first()) {
            (Ok(_), Some(n)) if self.opts.strict => Err(Error::Malformed {
                offset,
                what: "chunk",
                detail: n.clone(),
            }),
            (records, _) => records.and_then(|buf| self.chunk_contents(buf, offset)),
        };
        match inner {
            Ok(ids) => {
                for n in notes {
                    self.notes.push(format!("chunk at offset {offset}: {n}"));
                }
                self.chunk_count += 1;
                self.blocks.push(Block {
                    start_ns: head.message_start_time,
                    end_ns: head.message_end_time,
                    offset,
                    length,
                    kind: BlockKind::Chunk,
                    channels: Some(ids),
                    index_len: 0,
                    uncompressed: head.uncompressed_size,
                });
            }
            Err(e) if self.opts.strict => return Err(e),
            Err(e) => self.notes.push(format!(
                "chunk at offset {offset} ({length} bytes) is damaged and skipped: {e}"
            )),
        }
        Ok(())
    }

    /// A record outside any chunk, by opcode: indexed, added to the raw-message run, or
    /// counted into the preceding chunk's message index.
    fn scan_record(
        &mut self,
        run: &mut Option<Block>,
        offset: u64,
        opcode: u8,
        body: &[u8],
    ) -> Result<()> {
        let total = body.len() as u64 + 9;
        match opcode {
            op::SCHEMA | op::CHANNEL => self.add_definition(opcode, body, offset)?,
            op::MESSAGE => {
                let mh = parse::message_header(body, offset)?;
                raw_message(run, &mut self.blocks, &mh, offset, total);
            }
            op::MESSAGE_INDEX => {
                // The index records after a chunk, for verbatim copies.
                if let Some(last) = self.blocks.last_mut()
                    && last.kind == BlockKind::Chunk
                    && last.offset + last.length + last.index_len == offset
                {
                    last.index_len += total;
                }
            }
            op::ATTACHMENT => {
                flush_run(run, &mut self.blocks);
                let info = self.scan_attachment(offset, total - 9)?;
                self.attachments.push(info);
            }
            op::METADATA => {
                let m = parse::metadata(body, offset)?;
                self.metadata.push(MetadataEntry {
                    offset,
                    length: total,
                    name: m.name,
                });
            }
            _ => {}
        }
        Ok(())
    }

    /// A schema or channel record (by `opcode`, in a chunk or not) added to the index;
    /// errors are located at `offset`.
    fn add_definition(&mut self, opcode: u8, body: &[u8], offset: u64) -> Result<()> {
        if opcode == op::SCHEMA {
            let s = parse::schema(body, offset)?;
            self.add_schema(s);
        } else {
            let c = parse::channel(body, offset)?;
            self.add_channel(c, offset)?;
        }
        Ok(())
    }

    /// Schemas and channels of a decompressed chunk added to the index; the channel ids
    /// of its messages returned.
    fn chunk_contents(&mut self, buf: &[u8], offset: u64) -> Result<Vec<u16>> {
        let mut ids = Vec::new();
        for rec in parse::Records::new(buf, offset, "chunk") {
            let (o, _, b) = rec?;
            match o {
                op::SCHEMA | op::CHANNEL => self.add_definition(o, b, offset)?,
                op::MESSAGE => {
                    let mh = parse::message_header(b, offset)?;
                    if !ids.contains(&mh.channel_id) {
                        ids.push(mh.channel_id);
                    }
                }
                _ => {}
            }
        }
        Ok(ids)
    }

    fn cut(&mut self, pos: u64, what: &str) -> Result<()> {
        if self.opts.strict {
            return Err(Error::Truncated {
                offset: pos,
                what: what.to_string(),
            });
        }
        self.truncated_at = Some(pos);
        Ok(())
    }

    /// Reads an attachment's header and checks its CRC, streaming the data in 1 MiB pieces.
    fn scan_attachment(&self, pos: u64, rlen: u64) -> Result<AttachmentInfo> {
        let body_off = pos + 9;
        let mut head_len = rlen.min(4096);
        let h = loop {
            let b = self.read_at(body_off, head_len, "attachment")?;
            match parse::attachment_header(&b, pos) {
                Ok(h) => break h,
                Err(e) if head_len == rlen => return Err(e),
                Err(_) => head_len = rlen.min(head_len * 16),
            }
        };
        let Some(data_end) = h.data_end(rlen) else {
            return Err(Error::Malformed {
                offset: pos,
                what: "attachment",
                detail: format!("data of {} bytes does not fit the record", h.data_len),
            });
        };
        if self.opts.verify_crc {
            let crc_b = self.read_at(body_off + data_end, 4, "attachment")?;
            let stored = parse::crc_at(&crc_b, 0);
            if stored != 0 {
                let mut hasher = crc32fast::Hasher::new();
                let mut done = 0u64;
                while done < data_end {
                    let n = (data_end - done).min(1 << 20);
                    hasher.update(&self.read_at(body_off + done, n, "attachment")?);
                    done += n;
                }
                let computed = hasher.finalize();
                if computed != stored {
                    return Err(Error::Crc {
                        offset: pos,
                        what: "attachment",
                        stored,
                        computed,
                    });
                }
            }
        }
        Ok(AttachmentInfo {
            name: h.name,
            media_type: h.media_type,
            log_time_ns: h.log_time,
            create_time_ns: h.create_time,
            size: h.data_len,
            offset: pos,
            length: rlen + 9,
        })
    }
}

/// Adds an un-chunked message record to the current run of them (a new run when it does
/// not follow the last one or the run is full).
fn raw_message(
    run: &mut Option<Block>,
    blocks: &mut Vec<Block>,
    mh: &parse::MessageHeader,
    pos: u64,
    total: u64,
) {
    let extend = run
        .as_ref()
        .is_some_and(|r| r.offset + r.length == pos && r.length + total <= RAW_RUN_LIMIT);
    if !extend {
        flush_run(run, blocks);
        *run = Some(Block {
            start_ns: mh.log_time,
            end_ns: mh.log_time,
            offset: pos,
            length: 0,
            kind: BlockKind::Raw,
            channels: Some(Vec::new()),
            index_len: 0,
            uncompressed: 0,
        });
    }
    if let Some(r) = run.as_mut() {
        r.start_ns = r.start_ns.min(mh.log_time);
        r.end_ns = r.end_ns.max(mh.log_time);
        r.length = pos + total - r.offset;
        if let Some(ch) = r.channels.as_mut()
            && !ch.contains(&mh.channel_id)
        {
            ch.push(mh.channel_id);
        }
    }
}

fn flush_run(run: &mut Option<Block>, blocks: &mut Vec<Block>) {
    if let Some(r) = run.take() {
        blocks.push(r);
    }
}
