//! Messages in log-time order: blocks loaded as the merge needs them.

use std::cmp::Reverse;
use std::collections::{BTreeMap, BTreeSet, BinaryHeap};
use std::sync::Arc;

use crate::channel::ChannelSpec;
use crate::error::{Error, Result};
use crate::parse::{self, op};

use super::{Block, BlockKind, MsgRef, SessionReader, decompress_chunk};

/// Which messages to read. `Default` reads everything.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Filter {
    /// Only these topics (`None`: all).
    pub topics: Option<Vec<String>>,
    /// Only log times `>= start_ns` (inclusive).
    pub start_ns: Option<u64>,
    /// Only log times `<= end_ns` (inclusive).
    pub end_ns: Option<u64>,
}

impl Filter {
    /// Everything on the given topics.
    pub fn topics<I: IntoIterator<Item = S>, S: Into<String>>(topics: I) -> Self {
        Self {
            topics: Some(topics.into_iter().map(Into::into).collect()),
            ..Self::default()
        }
    }

    /// Restricts to the inclusive log-time window `[start_ns, end_ns]`.
    pub fn between(mut self, start_ns: u64, end_ns: u64) -> Self {
        self.start_ns = Some(start_ns);
        self.end_ns = Some(end_ns);
        self
    }
}

/// One message as stored: its channel, header fields and payload bytes.
#[derive(Debug, Clone)]
pub struct RawMessage {
    /// The channel it was written on.
    pub channel: Arc<ChannelSpec>,
    /// The channel's id in this file.
    pub channel_id: u16,
    /// MCAP sequence number.
    pub sequence: u32,
    /// Log time, ns.
    pub log_time_ns: u64,
    /// Publish time, ns.
    pub publish_time_ns: u64,
    /// Encoded payload.
    pub data: Vec<u8>,
    /// File offset of the chunk (or un-chunked record run) holding the message, for errors.
    pub offset: u64,
}

impl SessionReader {
    /// Log time of the session's earliest message (what [`SessionReader::info`] calls
    /// `start_ns`), reading only as far as the first message in time order: a fuse needs the
    /// session start without a pass over the whole file.
    pub fn start_ns(&self) -> Result<Option<u64>> {
        match self.messages(&Filter::default())?.next() {
            Some(m) => Ok(Some(m?.log_time_ns)),
            None => Ok(None),
        }
    }

    /// Messages matching `filter`, in log-time order (ties in file order within a block),
    /// holding about one decompressed chunk at a time (more only where chunks overlap in
    /// time).
    pub fn messages(&self, filter: &Filter) -> Result<MessageIter<'_>> {
        let wanted: Option<BTreeSet<u16>> = filter.topics.as_ref().map(|ts| {
            self.channels
                .iter()
                .filter(|(_, c)| ts.iter().any(|t| *t == c.spec.topic))
                .map(|(id, _)| *id)
                .collect()
        });
        let start = filter.start_ns.unwrap_or(0);
        let end = filter.end_ns.unwrap_or(u64::MAX);
        let blocks: Vec<usize> = self
            .blocks
            .iter()
            .enumerate()
            .filter(|(_, b)| b.end_ns >= start && b.start_ns <= end)
            // No channel carries a wanted topic: nothing to read, message indexes or not.
            .filter(|_| wanted.as_ref().is_none_or(|w| !w.is_empty()))
            .filter(|(_, b)| match (&wanted, &b.channels) {
                (Some(w), Some(chs)) => chs.iter().any(|c| w.contains(c)),
                _ => true,
            })
            .map(|(i, _)| i)
            .collect();
        Ok(MessageIter {
            reader: self,
            blocks,
            next_block: 0,
            wanted,
            start,
            end,
            heap: BinaryHeap::new(),
            loaded: BTreeMap::new(),
            comp_buf: Vec::new(),
            pool: Vec::new(),
            failed: false,
        })
    }

    fn load_block(&self, b: &Block, comp: &mut Vec<u8>, out: &mut Vec<u8>) -> Result<()> {
        match b.kind {
            BlockKind::Raw => {
                *out = self.read_at(b.offset, b.length, "message records")?;
            }
            BlockKind::Chunk => {
                if b.length < 9 {
                    return Err(Error::Malformed {
                        offset: b.offset,
                        what: "chunk",
                        detail: "chunk index length shorter than a record header".into(),
                    });
                }
                *comp = self.read_at(b.offset, b.length, "chunk")?;
                if comp[0] != op::CHUNK {
                    return Err(Error::Malformed {
                        offset: b.offset,
                        what: "chunk",
                        detail: format!("chunk index points at opcode {:#04x}", comp[0]),
                    });
                }
                let body = &comp[9..];
                let ch = parse::chunk_header(body, b.offset)?;
                decompress_chunk(self, body, &ch, b.offset, out)?;
            }
        }
        Ok(())
    }
}

struct LoadedBlock {
    offset: u64,
    buf: Vec<u8>,
    msgs: Vec<MsgRef>,
    next: usize,
}

/// Iterator over [`RawMessage`]s in log-time order; see [`SessionReader::messages`].
pub struct MessageIter<'r> {
    reader: &'r SessionReader,
    blocks: Vec<usize>,
    next_block: usize,
    wanted: Option<BTreeSet<u16>>,
    start: u64,
    end: u64,
    heap: BinaryHeap<Reverse<(u64, usize)>>,
    loaded: BTreeMap<usize, LoadedBlock>,
    comp_buf: Vec<u8>,
    pool: Vec<Vec<u8>>,
    failed: bool,
}

impl MessageIter<'_> {
    fn load_next(&mut self) -> Result<()> {
        let order = self.next_block;
        self.next_block += 1;
        let b = &self.reader.blocks[self.blocks[order]];
        let mut buf = self.pool.pop().unwrap_or_default();
        let mut msgs = Vec::new();
        let loaded = self
            .reader
            .load_block(b, &mut self.comp_buf, &mut buf)
            .and_then(|()| self.block_messages(&buf, b.offset, &mut msgs));
        if let Err(e) = loaded {
            if !self.reader.skip_damaged(b.offset, &e) {
                return Err(e);
            }
            msgs.clear();
        }
        // Stable: equal log times keep their order in the block.
        msgs.sort_by_key(|m| m.log_time);
        if let Some(first) = msgs.first() {
            self.heap.push(Reverse((first.log_time, order)));
            self.loaded.insert(
                order,
                LoadedBlock {
                    offset: b.offset,
                    buf,
                    msgs,
                    next: 0,
                },
            );
        } else {
            self.pool.push(buf);
        }
        Ok(())
    }

    /// The wanted messages of a loaded block, into `msgs`.
    fn block_messages(&self, buf: &[u8], offset: u64, msgs: &mut Vec<MsgRef>) -> Result<()> {
        for rec in parse::Records::new(buf, offset, "block") {
            let (opcode, pos, body) = rec?;
            if opcode != op::MESSAGE {
                continue;
            }
            let h = parse::message_header(body, offset)?;
            if h.log_time < self.start || h.log_time > self.end {
                continue;
            }
            if let Some(w) = &self.wanted
                && !w.contains(&h.channel_id)
            {
                continue;
            }
            msgs.push(MsgRef::new(&h, pos, body.len()));
        }
        Ok(())
    }

    fn next_inner(&mut self) -> Result<Option<RawMessage>> {
        loop {
            // Load every block that may hold a message at or before the current minimum.
            while self.next_block < self.blocks.len() {
                let b = &self.reader.blocks[self.blocks[self.next_block]];
                match self.heap.peek() {
                    Some(Reverse((t, _))) if b.start_ns > *t => break,
                    _ => self.load_next()?,
                }
            }
            let Some(Reverse((_, order))) = self.heap.pop() else {
                return Ok(None);
            };
            let Some(lb) = self.loaded.get_mut(&order) else {
                continue;
            };
            let m = &lb.msgs[lb.next];
            let channel = self
                .reader
                .channels
                .get(&m.channel_id)
                .ok_or(Error::UnknownChannel {
                    offset: lb.offset,
                    channel_id: m.channel_id,
                })?
                .spec
                .clone();
            let msg = RawMessage {
                channel,
                channel_id: m.channel_id,
                sequence: m.sequence,
                log_time_ns: m.log_time,
                publish_time_ns: m.publish_time,
                data: lb.buf[m.start..m.end].to_vec(),
                offset: lb.offset,
            };
            lb.next += 1;
            if let Some(n) = lb.msgs.get(lb.next) {
                self.heap.push(Reverse((n.log_time, order)));
            } else if let Some(done) = self.loaded.remove(&order) {
                self.pool.push(done.buf);
            }
            return Ok(Some(msg));
        }
    }
}

impl Iterator for MessageIter<'_> {
    type Item = Result<RawMessage>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        match self.next_inner() {
            Ok(m) => m.map(Ok),
            Err(e) => {
                self.failed = true;
                Some(Err(e))
            }
        }
    }
}
