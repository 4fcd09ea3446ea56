//! `SessionReader::info`: what `kneelog info --json` prints (docs/format.md, "info").

use std::collections::BTreeMap;

use serde::Serialize;

use crate::error::Result;
use crate::parse::MESSAGE_HEADER_LEN;
use crate::reader::messages::Filter;
use crate::reader::{AttachmentInfo, BlockCost, ReadMode, SessionReader};

/// One channel's line in [`SessionInfo`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ChannelSummary {
    /// Channel id.
    pub id: u16,
    /// Topic.
    pub topic: String,
    /// Schema name; `null` for schemaless channels.
    pub schema: Option<String>,
    /// Schema encoding; `null` for schemaless channels.
    pub schema_encoding: Option<String>,
    /// Message encoding.
    pub message_encoding: String,
    /// Channel metadata.
    pub metadata: BTreeMap<String, String>,
    /// Messages on the channel.
    pub message_count: u64,
    /// First log time, ns.
    pub start_ns: Option<u64>,
    /// Last log time, ns.
    pub end_ns: Option<u64>,
    /// (count - 1) / (end - start); `null` with fewer than two messages or zero span.
    pub rate_hz: Option<f64>,
    /// Median interval between consecutive messages, ns (exact up to 4096 distinct
    /// intervals, otherwise within 1/64 relative).
    pub median_interval_ns: Option<u64>,
    /// Largest interval between consecutive messages, ns.
    pub max_interval_ns: Option<u64>,
    /// Intervals longer than 3x the median.
    pub gaps_over_3x_median: u64,
    /// Bytes of the channel's message payloads, uncompressed.
    pub payload_bytes: u64,
    /// Bytes of the file the channel accounts for: its share of each chunk (the chunk's
    /// stored size times the channel's share of its uncompressed message records, an
    /// estimate: zstd does not say which bytes compressed how well) plus its message
    /// indexes (exact).
    pub stored_bytes: u64,
    /// The part of `stored_bytes` that is message indexes (16 per message, 15 per chunk).
    pub message_index_bytes: u64,
    /// `stored_bytes / message_count`; `null` without messages.
    pub bytes_per_message: Option<f64>,
}

/// One schema in [`SessionInfo`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct SchemaSummary {
    /// Schema id.
    pub id: u16,
    /// Schema name.
    pub name: String,
    /// Schema encoding.
    pub encoding: String,
    /// Schema data size, bytes.
    pub data_size: usize,
}

/// One metadata record in [`SessionInfo`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct MetadataSummary {
    /// Record name.
    pub name: String,
    /// Its key/value pairs.
    pub fields: BTreeMap<String, String>,
}

/// One attachment in [`SessionInfo`].
pub type AttachmentSummary = AttachmentInfo;

/// Everything `kneelog info` reports about a file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionInfo {
    /// File size, bytes.
    pub file_size: u64,
    /// Header library string.
    pub library: String,
    /// Header profile string.
    pub profile: String,
    /// `indexed` (complete summary) or `scanned` (linear scan).
    pub read_mode: ReadMode,
    /// Offset where the file is cut, if it ends inside a record.
    pub truncated_at: Option<u64>,
    /// Total messages.
    pub message_count: u64,
    /// First log time, ns.
    pub start_ns: Option<u64>,
    /// Last log time, ns.
    pub end_ns: Option<u64>,
    /// end - start, seconds.
    pub duration_s: Option<f64>,
    /// Chunks.
    pub chunk_count: u64,
    /// `file_size / message_count`: what a message costs, everything included; `null`
    /// without messages.
    pub bytes_per_message: Option<f64>,
    /// Bytes of Message Index records (0 for a file written without them).
    pub message_index_bytes: u64,
    /// Channels by id.
    pub channels: Vec<ChannelSummary>,
    /// Schemas by id.
    pub schemas: Vec<SchemaSummary>,
    /// Metadata records in file order.
    pub metadata: Vec<MetadataSummary>,
    /// Attachments in file order.
    pub attachments: Vec<AttachmentSummary>,
    /// Problems noticed that did not stop the read (a truncated tail, statistics that
    /// disagree with the messages found).
    pub warnings: Vec<String>,
}

/// Interval histogram: exact values until too many distinct ones, then ~1.5% buckets.
#[derive(Default)]
pub(crate) struct Intervals {
    exact: bool,
    hist: BTreeMap<u64, u64>,
    count: u64,
    pub(crate) max: u64,
}

const EXACT_LIMIT: usize = 4096;

fn bucket(v: u64) -> u64 {
    if v < 128 {
        return v;
    }
    let e = 63 - u64::from(v.leading_zeros());
    let shift = e - 6;
    (v >> shift) << shift
}

impl Intervals {
    pub(crate) fn new() -> Self {
        Self {
            exact: true,
            ..Self::default()
        }
    }

    pub(crate) fn add(&mut self, dt: u64) {
        self.count += 1;
        self.max = self.max.max(dt);
        let key = if self.exact { dt } else { bucket(dt) };
        *self.hist.entry(key).or_insert(0) += 1;
        if self.exact && self.hist.len() > EXACT_LIMIT {
            self.exact = false;
            let old = std::mem::take(&mut self.hist);
            for (k, n) in old {
                *self.hist.entry(bucket(k)).or_insert(0) += n;
            }
        }
    }

    pub(crate) fn median(&self) -> Option<u64> {
        if self.count == 0 {
            return None;
        }
        let half = self.count.div_ceil(2);
        let mut acc = 0;
        for (k, n) in &self.hist {
            acc += n;
            if acc >= half {
                return Some(*k);
            }
        }
        None
    }

    pub(crate) fn over(&self, limit: u64) -> u64 {
        self.hist
            .range(limit.saturating_add(1)..)
            .map(|(_, n)| *n)
            .sum()
    }
}

#[derive(Default)]
struct ChanAcc {
    count: u64,
    first: Option<u64>,
    last: Option<u64>,
    iv: Option<Intervals>,
    payload: u64,
    stored: f64,
    index_bytes: u64,
    /// The block of the channel's previous message: a new one starts a Message Index record.
    last_block: Option<u64>,
}

/// Bytes of a Message Index record's opcode, length, channel id and array length.
const MESSAGE_INDEX_RECORD_HEAD: u64 = 15;
/// Bytes of one message-index entry (log time, offset).
const MESSAGE_INDEX_ENTRY: u64 = 16;

impl ChanAcc {
    /// Counts the bytes of a message of `len` payload bytes in the block at `offset`.
    fn add_bytes(&mut self, len: u64, offset: u64, cost: Option<&BlockCost>) {
        self.payload += len;
        let Some(c) = cost else {
            return;
        };
        let record = (9 + MESSAGE_HEADER_LEN) as u64 + len;
        if c.uncompressed > 0 {
            self.stored += record as f64 * c.stored as f64 / c.uncompressed as f64;
        }
        if c.indexed {
            self.index_bytes += MESSAGE_INDEX_ENTRY;
            if self.last_block != Some(offset) {
                self.index_bytes += MESSAGE_INDEX_RECORD_HEAD;
            }
        }
        self.last_block = Some(offset);
    }
}

impl SessionReader {
    /// Reads every message once (bounded memory) and summarises the file.
    pub fn info(&self) -> Result<SessionInfo> {
        let mut acc: BTreeMap<u16, ChanAcc> = BTreeMap::new();
        let costs = self.block_costs();
        let mut total = 0u64;
        let (mut start, mut end) = (None::<u64>, None::<u64>);
        for m in self.messages(&Filter::default())? {
            let m = m?;
            total += 1;
            let t = m.log_time_ns;
            start = Some(start.map_or(t, |s| s.min(t)));
            end = Some(end.map_or(t, |e| e.max(t)));
            let a = acc.entry(m.channel_id).or_default();
            a.count += 1;
            if let Some(prev) = a.last {
                a.iv.get_or_insert_with(Intervals::new)
                    .add(t.saturating_sub(prev));
            }
            a.first.get_or_insert(t);
            a.last = Some(t);
            a.add_bytes(m.data.len() as u64, m.offset, costs.get(&m.offset));
        }
        let mut channels = Vec::new();
        for (id, schema_id, spec) in self.channel_ids() {
            let a = acc.remove(&id).unwrap_or_default();
            let schemaless = schema_id == 0;
            let rate_hz = match (a.first, a.last) {
                (Some(f), Some(l)) if l > f && a.count >= 2 => {
                    Some((a.count - 1) as f64 / ((l - f) as f64 * 1e-9))
                }
                _ => None,
            };
            let median = a.iv.as_ref().and_then(Intervals::median);
            channels.push(ChannelSummary {
                id,
                topic: spec.topic.clone(),
                schema: (!schemaless).then(|| spec.schema_name.clone()),
                schema_encoding: (!schemaless).then(|| spec.schema_encoding.clone()),
                message_encoding: spec.message_encoding.clone(),
                metadata: spec.metadata.clone(),
                message_count: a.count,
                start_ns: a.first,
                end_ns: a.last,
                rate_hz,
                median_interval_ns: median,
                max_interval_ns: a.iv.as_ref().map(|i| i.max),
                gaps_over_3x_median: match (&a.iv, median) {
                    (Some(iv), Some(m)) => iv.over(m.saturating_mul(3)),
                    _ => 0,
                },
                payload_bytes: a.payload,
                stored_bytes: a.stored.round() as u64 + a.index_bytes,
                message_index_bytes: a.index_bytes,
                bytes_per_message: (a.count > 0)
                    .then(|| (a.stored + a.index_bytes as f64) / a.count as f64),
            });
        }
        let schemas = self
            .schemas
            .iter()
            .map(|(id, s)| SchemaSummary {
                id: *id,
                name: s.name.clone(),
                encoding: s.encoding.clone(),
                data_size: s.data.len(),
            })
            .collect();
        let metadata = self
            .metadata()?
            .into_iter()
            .map(|(name, fields)| MetadataSummary { name, fields })
            .collect();
        let mut warnings: Vec<String> = self.notes().to_vec();
        if let Some(off) = self.truncated_at() {
            warnings.push(format!(
                "file is cut at offset {off} ({} trailing bytes ignored); no summary",
                self.file_len() - off
            ));
        }
        if let Some(n) = self.summary_message_count()
            && n != total
        {
            warnings.push(format!(
                "summary statistics count {n} messages, {total} were read"
            ));
        }
        Ok(SessionInfo {
            file_size: self.file_len(),
            library: self.library().to_string(),
            profile: self.profile().to_string(),
            read_mode: self.mode(),
            truncated_at: self.truncated_at(),
            message_count: total,
            start_ns: start,
            end_ns: end,
            duration_s: start.zip(end).map(|(s, e)| (e - s) as f64 * 1e-9),
            chunk_count: self.chunk_count(),
            bytes_per_message: (total > 0).then(|| self.file_len() as f64 / total as f64),
            message_index_bytes: channels.iter().map(|c| c.message_index_bytes).sum(),
            channels,
            schemas,
            metadata,
            attachments: self.attachments().to_vec(),
            warnings,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interval_median_exact_then_bucketed() {
        let mut iv = Intervals::new();
        for _ in 0..99 {
            iv.add(10_000_000);
        }
        iv.add(50_000_000);
        assert_eq!(iv.median(), Some(10_000_000));
        assert_eq!(iv.over(30_000_000), 1);
        assert_eq!(iv.max, 50_000_000);
        // Many distinct jittered values switch to buckets; the median stays within 1/64.
        let mut iv = Intervals::new();
        for i in 0..10_000u64 {
            iv.add(10_000_000 + (i * 7919) % 20_000);
        }
        let m = iv.median().expect("median");
        assert!((m as f64 - 10_010_000.0).abs() / 1e7 < 1.0 / 64.0, "{m}");
        assert!(!iv.exact);
    }
}
