//! Whole chunks in file order, for verbatim copies and per-chunk message access.

use std::sync::Arc;

use crate::channel::ChannelSpec;
use crate::error::{Error, Result};
use crate::parse::{self, op};

use super::messages::RawMessage;
use crate::walk;

use super::{Block, BlockKind, MsgRef, SessionReader, decompress_chunk};

/// A chunk's header fields, as stored in the file (the scanner's [`ChunkHead`](crate::scan::ChunkHead)).
pub type ChunkInfo = parse::ChunkHead;

/// Message-index entries per channel id: `(channel id, [(log time, offset in the
/// uncompressed chunk)])`, sorted by channel id, entries in record order.
pub type ChunkMessageIndex = Vec<(u16, Vec<(u64, u64)>)>;

/// One chunk of a file, read whole and decompressed once (CRC checked unless disabled):
/// the raw record for a verbatim copy ([`crate::McapWriter::copy_chunk`]) and its messages.
pub struct Chunk<'r> {
    reader: &'r SessionReader,
    offset: u64,
    record: Vec<u8>,
    info: ChunkInfo,
    /// Where the file's own message indexes are (offset, length; length 0: none), parsed
    /// on first use only: copying never needs them.
    input_index_at: (u64, u64),
    input_index: std::sync::OnceLock<Option<ChunkMessageIndex>>,
    data: Vec<u8>,
    msgs: Vec<MsgRef>,
    index: ChunkMessageIndex,
    bounds: Option<(u64, u64)>,
    /// Schema and Channel records inside the chunk (the `mcap` crate's writer puts them
    /// there): a verbatim copy carries them, so the output must agree with them.
    pub(crate) inner_schemas: Vec<parse::Schema>,
    pub(crate) inner_channels: Vec<parse::Channel>,
}

impl std::fmt::Debug for Chunk<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Chunk")
            .field("offset", &self.offset)
            .field("info", &self.info)
            .field("messages", &self.msgs.len())
            .finish()
    }
}

impl<'r> Chunk<'r> {
    /// File offset of the chunk record in its file.
    pub fn offset(&self) -> u64 {
        self.offset
    }

    /// The whole chunk record (opcode, length and body), exactly as stored.
    pub fn record(&self) -> &[u8] {
        &self.record
    }

    /// The chunk header.
    pub fn header(&self) -> &ChunkInfo {
        &self.info
    }

    /// The records inside the chunk, decompressed.
    pub fn uncompressed(&self) -> &[u8] {
        &self.data
    }

    /// Number of Message records in the chunk.
    pub fn message_count(&self) -> usize {
        self.msgs.len()
    }

    /// Smallest and largest log time of the chunk's messages (`None`: no messages).
    pub fn message_bounds(&self) -> Option<(u64, u64)> {
        self.bounds
    }

    /// The message indexes stored after the chunk in its file, when it has them (and they
    /// parse).
    pub fn input_message_index(&self) -> Option<&ChunkMessageIndex> {
        self.input_index
            .get_or_init(|| {
                let (at, len) = self.input_index_at;
                if len == 0 {
                    return None;
                }
                self.reader
                    .read_at(at, len, "message index")
                    .ok()
                    .and_then(|ib| parse_message_indexes(&ib, at))
            })
            .as_ref()
    }

    /// Message-index entries computed from the decompressed records (what a writer emits).
    pub fn message_index(&self) -> &ChunkMessageIndex {
        &self.index
    }

    pub(crate) fn channel_entry(&self, id: u16) -> Result<(u16, Arc<ChannelSpec>)> {
        self.reader
            .channels
            .get(&id)
            .map(|c| (c.schema_id, c.spec.clone()))
            .ok_or(Error::UnknownChannel {
                offset: self.offset,
                channel_id: id,
            })
    }

    /// The chunk's messages in log-time order (stable: equal times keep their record
    /// order) without copying payloads: each view borrows the decompressed chunk.
    pub fn message_views(&self) -> Result<Vec<MessageView<'_>>> {
        let mut order: Vec<usize> = (0..self.msgs.len()).collect();
        order.sort_by_key(|i| self.msgs[*i].log_time);
        let reader: &'r SessionReader = self.reader;
        let mut out = Vec::with_capacity(order.len());
        // Channels repeat in runs within a chunk: look each one up once per run.
        let mut last: Option<(u16, &Arc<ChannelSpec>)> = None;
        for i in order {
            let m = &self.msgs[i];
            let channel = match last {
                Some((id, spec)) if id == m.channel_id => spec,
                _ => {
                    let spec = reader.channels.get(&m.channel_id).map(|c| &c.spec).ok_or(
                        Error::UnknownChannel {
                            offset: self.offset,
                            channel_id: m.channel_id,
                        },
                    )?;
                    last = Some((m.channel_id, spec));
                    spec
                }
            };
            out.push(MessageView {
                channel,
                channel_id: m.channel_id,
                sequence: m.sequence,
                log_time_ns: m.log_time,
                publish_time_ns: m.publish_time,
                data: &self.data[m.start..m.end],
            });
        }
        Ok(out)
    }

    /// The chunk's messages in log-time order (stable: equal times keep their record
    /// order), as the message iterator would return them.
    pub fn messages(&self) -> Result<Vec<RawMessage>> {
        let mut order: Vec<usize> = (0..self.msgs.len()).collect();
        order.sort_by_key(|i| self.msgs[*i].log_time);
        let mut last: Option<(u16, Arc<ChannelSpec>)> = None;
        let mut out = Vec::with_capacity(order.len());
        for i in order {
            let m = &self.msgs[i];
            let channel = match &last {
                Some((id, spec)) if *id == m.channel_id => spec.clone(),
                _ => {
                    let (_, spec) = self.channel_entry(m.channel_id)?;
                    last = Some((m.channel_id, spec.clone()));
                    spec
                }
            };
            out.push(RawMessage {
                channel,
                channel_id: m.channel_id,
                sequence: m.sequence,
                log_time_ns: m.log_time,
                publish_time_ns: m.publish_time,
                data: self.data[m.start..m.end].to_vec(),
                offset: self.offset,
            });
        }
        Ok(out)
    }
}

/// A message of a [`Chunk`], borrowing its payload from the decompressed chunk.
#[derive(Debug, Clone, Copy)]
pub struct MessageView<'c> {
    /// The channel it was written on.
    pub channel: &'c Arc<ChannelSpec>,
    /// The channel's id in the file.
    pub channel_id: u16,
    /// MCAP sequence number.
    pub sequence: u32,
    /// Log time, ns.
    pub log_time_ns: u64,
    /// Publish time, ns.
    pub publish_time_ns: u64,
    /// Encoded payload.
    pub data: &'c [u8],
}

/// Parses Message Index records; `None` when they do not parse.
fn parse_message_indexes(b: &[u8], offset: u64) -> Option<ChunkMessageIndex> {
    let mut out: ChunkMessageIndex = Vec::new();
    for rec in parse::Records::new(b, offset, "message index") {
        let (opcode, _, body) = rec.ok()?;
        if opcode != op::MESSAGE_INDEX {
            return None;
        }
        let m = parse::message_index(body, offset).ok()?;
        out.push((m.channel_id, m.entries));
    }
    out.sort_by_key(|(c, _)| *c);
    Some(out)
}

/// Iterator over a file's chunks in file order; see [`SessionReader::chunks`].
pub struct ChunkIter<'r> {
    reader: &'r SessionReader,
    order: Vec<usize>,
    next: usize,
    failed: bool,
}

impl<'r> ChunkIter<'r> {
    fn load(&mut self, b: &Block) -> Result<Chunk<'r>> {
        let r = self.reader;
        if b.length < 9 {
            return Err(Error::Malformed {
                offset: b.offset,
                what: "chunk",
                detail: "chunk length shorter than a record header".into(),
            });
        }
        let record = r.read_at(b.offset, b.length, "chunk")?;
        let (opcode, len) = walk::prefix(&record);
        if opcode != op::CHUNK || len != b.length - 9 {
            return Err(Error::Malformed {
                offset: b.offset,
                what: "chunk",
                detail: format!(
                    "index points at opcode {opcode:#04x} with length {len}, not a chunk of {} bytes",
                    b.length
                ),
            });
        }
        let body = &record[9..];
        let ch = parse::chunk_header(body, b.offset)?;
        let mut data = Vec::new();
        decompress_chunk(r, body, &ch, b.offset, &mut data)?;
        // The chunk's message index holds 16 bytes per message (plus a small header per
        // channel): room for that many, so the list is not regrown while filling; never more
        // than the records the data could hold (an index length can be wrong).
        let expected = (b.index_len / 16) as usize;
        let mut msgs =
            Vec::with_capacity(expected.min(data.len() / (9 + parse::MESSAGE_HEADER_LEN)));
        let mut index: ChunkMessageIndex = Vec::new();
        let mut bounds: Option<(u64, u64)> = None;
        let mut inner_schemas = Vec::new();
        let mut inner_channels = Vec::new();
        for rec in parse::Records::new(&data, b.offset, "chunk") {
            let (opcode, pos, body) = rec?;
            match opcode {
                op::MESSAGE => {}
                op::SCHEMA => {
                    inner_schemas.push(parse::schema(body, b.offset)?);
                    continue;
                }
                op::CHANNEL => {
                    inner_channels.push(parse::channel(body, b.offset)?);
                    continue;
                }
                _ => continue,
            }
            let h = parse::message_header(body, b.offset)?;
            msgs.push(MsgRef::new(&h, pos, body.len()));
            let i = match index.binary_search_by_key(&h.channel_id, |(c, _)| *c) {
                Ok(i) => i,
                Err(i) => {
                    // A chunk usually holds a run of each channel (about a second of it).
                    index.insert(i, (h.channel_id, Vec::with_capacity(64)));
                    i
                }
            };
            index[i].1.push((h.log_time, (pos - 9) as u64));
            bounds = Some(match bounds {
                None => (h.log_time, h.log_time),
                Some((a, z)) => (a.min(h.log_time), z.max(h.log_time)),
            });
        }
        Ok(Chunk {
            reader: r,
            offset: b.offset,
            info: ch.head,
            record,
            input_index_at: (b.offset + b.length, b.index_len),
            input_index: std::sync::OnceLock::new(),
            data,
            msgs,
            index,
            bounds,
            inner_schemas,
            inner_channels,
        })
    }
}

impl<'r> Iterator for ChunkIter<'r> {
    type Item = Result<Chunk<'r>>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed || self.next >= self.order.len() {
            return None;
        }
        let reader = self.reader;
        loop {
            let b = &reader.blocks[*self.order.get(self.next)?];
            self.next += 1;
            match self.load(b) {
                Err(e) if reader.skip_damaged(b.offset, &e) => continue,
                Err(e) => {
                    self.failed = true;
                    return Some(Err(e));
                }
                ok => return Some(ok),
            }
        }
    }
}

impl SessionReader {
    fn chunk_blocks_in_file_order(&self) -> Vec<usize> {
        let mut v: Vec<usize> = (0..self.blocks.len())
            .filter(|i| self.blocks[*i].kind == BlockKind::Chunk)
            .collect();
        v.sort_by_key(|i| self.blocks[*i].offset);
        v
    }

    /// Every chunk of the file in file order, each read and decompressed once; memory is
    /// about one chunk. Messages outside chunks are not visited (see
    /// [`chunks_in_time_order`](Self::chunks_in_time_order)).
    pub fn chunks(&self) -> ChunkIter<'_> {
        ChunkIter {
            reader: self,
            order: self.chunk_blocks_in_file_order(),
            next: 0,
            failed: false,
        }
    }

    /// The chunks of [`chunks`](Self::chunks) whose log-time range meets the inclusive
    /// window `[start_ns, end_ns]` (the blocks [`messages`](Self::messages) would read for
    /// that window), in file order; the others are not read.
    pub fn chunks_between(&self, start_ns: u64, end_ns: u64) -> ChunkIter<'_> {
        let mut order = self.chunk_blocks_in_file_order();
        order.retain(|i| {
            let b = &self.blocks[*i];
            b.end_ns >= start_ns && b.start_ns <= end_ns
        });
        ChunkIter {
            reader: self,
            order,
            next: 0,
            failed: false,
        }
    }

    /// True when every message is in a chunk and the chunks, in file order, cover disjoint,
    /// increasing log-time ranges (touching ends allowed): then reading
    /// [`chunks`](Self::chunks) one after the other yields the messages in the same order
    /// as [`messages`](Self::messages). Chunks known to hold no message are ignored.
    pub fn chunks_in_time_order(&self) -> bool {
        if self.blocks.iter().any(|b| b.kind == BlockKind::Raw) {
            return false;
        }
        let order: Vec<&Block> = self
            .chunk_blocks_in_file_order()
            .into_iter()
            .map(|i| &self.blocks[i])
            .filter(|b| b.channels.as_ref().is_none_or(|c| !c.is_empty()))
            .collect();
        order.iter().all(|b| b.start_ns <= b.end_ns)
            && order.windows(2).all(|w| w[0].end_ns <= w[1].start_ns)
    }
}
