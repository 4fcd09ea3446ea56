//! `kneelog doctor`: checks a file's structure (magic, record lengths, CRCs, indexes,
//! summary) and meaning (per-channel rate, gaps, time order, NaN, messages that do not decode
//! with their schema, channels the fusion needs), in one pass of the damage-tolerant
//! [`Scanner`], so memory stays at about one chunk however damaged the file is.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::sync::Arc;

use serde::Serialize;

use crate::channel::{self, ChannelSpec, SchemaEntry};
use crate::dynamic::{DynamicDecoder, count_non_finite, is_protobuf};
use crate::error::Result;
use crate::info::Intervals;
use crate::parse::{self, ChunkHead, Parsed, Tail, op};
use crate::scan::{
    MESSAGE_INDEX, ReadAt, SUMMARY_OFFSET, ScanEvent, ScanOptions, ScanStats, Scanner,
    chunk_records, parse_message_index,
};
use crate::{meta, topics};

/// How bad a finding is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    /// Damage or a broken promise of the format: `doctor` exits non-zero.
    Error,
    /// Legal but suspicious (gaps, time going backwards, NaN, a channel fusion needs).
    Warning,
}

/// One finding.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Issue {
    /// Error or warning.
    pub severity: Severity,
    /// Stable short code (`crc`, `damaged`, `index`, `decode`, `gap`, ...).
    pub code: &'static str,
    /// File offset concerned, when there is one.
    pub offset: Option<u64>,
    /// Topic concerned, when there is one.
    pub topic: Option<String>,
    /// What is wrong, for people.
    pub message: String,
}

/// Per-channel findings.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ChannelHealth {
    /// Channel id.
    pub id: u16,
    /// Topic.
    pub topic: String,
    /// Schema name (`null`: schemaless).
    pub schema: Option<String>,
    /// Message encoding.
    pub message_encoding: String,
    /// Messages read (from intact chunks and records).
    pub message_count: u64,
    /// First log time, ns.
    pub start_ns: Option<u64>,
    /// Last log time, ns.
    pub end_ns: Option<u64>,
    /// (count - 1) / span, Hz.
    pub rate_hz: Option<f64>,
    /// Median interval, ns (file order).
    pub median_interval_ns: Option<u64>,
    /// Largest interval, ns.
    pub max_interval_ns: Option<u64>,
    /// Intervals over 3x the median.
    pub gaps_over_3x_median: u64,
    /// Messages whose log time is earlier than the previous one on the channel.
    pub non_monotonic: u64,
    /// Messages whose log time repeats the previous one.
    pub duplicates: u64,
    /// NaN or infinite float values (a warning), not counting `absent_values`.
    pub non_finite_values: u64,
    /// NaN values by which kneelog's own derived schemas say "absent" (docs/format.md): every
    /// value of `FusedFrames` and `Alignment`, the angle of a `KneeAngle` marked not valid.
    /// Counted, never a warning: a fresh fused session has thousands.
    pub absent_values: u64,
    /// Messages that do not decode with the channel's schema.
    pub undecodable: u64,
}

/// The structure part of the report.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct Structure {
    /// Leading magic present.
    pub magic: bool,
    /// Trailing magic present.
    pub trailing_magic: bool,
    /// Header record at offset 8.
    pub header: bool,
    /// Header profile.
    pub profile: String,
    /// Header library.
    pub library: String,
    /// Records found (chunks counted once).
    pub records: u64,
    /// Chunks whose header parsed.
    pub chunks: u64,
    /// Chunks that decompressed with a matching CRC.
    pub chunks_ok: u64,
    /// Chunks that could not be read.
    pub chunks_damaged: u64,
    /// Message index records.
    pub message_indexes: u64,
    /// A DataEnd record was found.
    pub data_end: bool,
    /// A summary section (records after DataEnd) was found.
    pub summary: bool,
    /// A footer was found.
    pub footer: bool,
    /// Damaged regions: `[start, end)` and why.
    pub damaged_regions: Vec<(u64, u64, String)>,
}

/// Everything `kneelog doctor --json` prints.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DoctorReport {
    /// File size, bytes.
    pub file_size: u64,
    /// Errors found (all of them, also those past `max_issues`).
    pub errors: u64,
    /// Warnings found.
    pub warnings: u64,
    /// Structure.
    pub structure: Structure,
    /// Channels by id.
    pub channels: Vec<ChannelHealth>,
    /// Metadata record names in file order.
    pub metadata: Vec<String>,
    /// Attachments found.
    pub attachments: u64,
    /// Findings (the first `max_issues`).
    pub issues: Vec<Issue>,
    /// Findings not listed because of `max_issues`.
    pub issues_not_listed: u64,
    /// Scanner costs (largest buffer held: the memory bound in practice).
    pub scan: ScanStats,
}

impl DoctorReport {
    /// True when no error was found.
    pub fn is_ok(&self) -> bool {
        self.errors == 0
    }
}

/// Options of [`doctor`].
#[derive(Debug, Clone)]
pub struct DoctorOptions {
    /// Scanner limits.
    pub scan: ScanOptions,
    /// Decode every protobuf/JSON message with its schema (default true).
    pub decode: bool,
    /// Findings kept in the report (the rest are counted). Default 200.
    pub max_issues: usize,
}

impl Default for DoctorOptions {
    fn default() -> Self {
        Self {
            scan: ScanOptions::default(),
            decode: true,
            max_issues: 200,
        }
    }
}

#[derive(Default)]
struct Chan {
    count: u64,
    first: Option<u64>,
    last: Option<u64>,
    iv: Option<Intervals>,
    non_monotonic: u64,
    duplicates: u64,
    non_finite: u64,
    absent: u64,
    undecodable: u64,
}

struct ChunkSeen {
    offset: u64,
    length: u64,
    start: u64,
    end: u64,
    compression: String,
    compressed_size: u64,
    uncompressed_size: u64,
}

/// What the checks need of one Chunk Index record, kept compact: a day-long session has
/// ~170 k of them, and keeping the parsed records made doctor's memory grow past 170 MB.
struct ChunkIndexSeen {
    /// Offset of the Chunk Index record itself.
    at: u64,
    chunk_start_offset: u64,
    chunk_length: u64,
    start: u64,
    end: u64,
    compressed_size: u64,
    uncompressed_size: u64,
    compression: String,
    /// Lowest and highest message-index offset (`None` without any).
    message_index_range: Option<(u64, u64)>,
}

impl ChunkIndexSeen {
    fn new(at: u64, r: parse::ChunkIndex) -> Self {
        let range = r
            .message_index_offsets
            .values()
            .copied()
            .fold(None, |acc: Option<(u64, u64)>, v| {
                Some(acc.map_or((v, v), |(a, b)| (a.min(v), b.max(v))))
            });
        Self {
            at,
            chunk_start_offset: r.chunk_start_offset,
            chunk_length: r.chunk_length,
            start: r.message_start_time,
            end: r.message_end_time,
            compressed_size: r.compressed_size,
            uncompressed_size: r.uncompressed_size,
            compression: r.compression,
            message_index_range: range,
        }
    }
}

#[derive(Default)]
struct Summary {
    stats: Option<parse::Statistics>,
    chunk_indexes: Vec<ChunkIndexSeen>,
    metadata_indexes: Vec<(u64, u64, String)>,
    attachment_indexes: Vec<(u64, u64)>,
    groups: BTreeMap<u8, (u64, u64)>,
    offsets: Vec<(u8, u64, u64)>,
    schemas: u64,
    channels: u64,
}

struct Doc {
    opts: DoctorOptions,
    issues: Vec<Issue>,
    errors: u64,
    warnings: u64,
    not_listed: u64,
    st: Structure,
    schemas: BTreeMap<u16, SchemaEntry>,
    channels: BTreeMap<u16, (u16, Arc<ChannelSpec>)>,
    chans: BTreeMap<u16, Chan>,
    unknown_channel_msgs: BTreeMap<u16, u64>,
    decoder: DynamicDecoder,
    chunks: Vec<ChunkSeen>,
    /// Messages of the last chunk: (offset in its records, channel, log time).
    last_chunk_msgs: Vec<(u64, u16, u64)>,
    last_chunk_ok: bool,
    last_chunk_offset: Option<u64>,
    metadata: Vec<(u64, String)>,
    attachments: Vec<u64>,
    data_end_at: Option<(u64, u32)>,
    summary: Summary,
    footer: Option<(u64, u64, u64, u32)>,
    first_summary_record: Option<u64>,
    in_summary: bool,
    total_messages: u64,
    min_t: Option<u64>,
    max_t: Option<u64>,
    /// No record seen yet: the next one must be the header.
    first_record: bool,
}

impl Doc {
    fn issue(
        &mut self,
        severity: Severity,
        code: &'static str,
        offset: Option<u64>,
        topic: Option<&str>,
        message: String,
    ) {
        match severity {
            Severity::Error => self.errors += 1,
            Severity::Warning => self.warnings += 1,
        }
        if self.issues.len() < self.opts.max_issues {
            self.issues.push(Issue {
                severity,
                code,
                offset,
                topic: topic.map(str::to_string),
                message,
            });
        } else {
            self.not_listed += 1;
        }
    }

    fn err(&mut self, code: &'static str, offset: u64, message: String) {
        self.issue(Severity::Error, code, Some(offset), None, message);
    }

    fn schema(&mut self, b: &[u8], off: u64) {
        match parse::schema(b, off) {
            Ok(s) => self.schema_record(s, off),
            Err(e) => self.err("malformed", off, e.to_string()),
        }
    }

    fn schema_record(&mut self, s: parse::Schema, off: u64) {
        {
            {
                let id = s.id;
                let entry = SchemaEntry::new(s);
                match self.schemas.get(&id) {
                    Some(old) if *old != entry => self.err(
                        "conflict",
                        off,
                        format!("schema id {id} redefined with different content"),
                    ),
                    Some(_) => {}
                    None => {
                        if id == 0 {
                            self.err("malformed", off, "schema id 0 is reserved".into());
                        }
                        self.schemas.insert(id, entry);
                    }
                }
            }
        }
    }

    fn channel(&mut self, b: &[u8], off: u64) {
        match parse::channel(b, off) {
            Ok(c) => self.channel_record(c, off),
            Err(e) => self.err("malformed", off, e.to_string()),
        }
    }

    fn channel_record(&mut self, c: parse::Channel, off: u64) {
        let Some(spec) = channel::resolve(&c, &self.schemas) else {
            return self.err(
                "reference",
                off,
                format!(
                    "channel {} ({}) references schema id {} that no earlier Schema record defines",
                    c.id, c.topic, c.schema_id
                ),
            );
        };
        let spec = Arc::new(spec);
        match self.channels.get(&c.id) {
            Some((sid, old)) if *sid != c.schema_id || **old != *spec => self.err(
                "conflict",
                off,
                format!("channel id {} redefined with different content", c.id),
            ),
            Some(_) => {}
            None => {
                if let Some(expected) = topics::schema_for(&spec.topic)
                    && spec.schema_name != expected
                {
                    self.issue(
                        Severity::Error,
                        "schema",
                        Some(off),
                        Some(&spec.topic.clone()),
                        format!(
                            "kneelog topic carries schema {:?}, the contract says {expected}",
                            spec.schema_name
                        ),
                    );
                }
                self.channels.insert(c.id, (c.schema_id, spec));
            }
        }
    }

    fn message(&mut self, b: &[u8], off: u64) -> Option<(u16, u64)> {
        let h = match parse::message_header(b, off) {
            Ok(h) => h,
            Err(e) => {
                self.err("malformed", off, e.to_string());
                return None;
            }
        };
        self.total_messages += 1;
        let t = h.log_time;
        self.min_t = Some(self.min_t.map_or(t, |m| m.min(t)));
        self.max_t = Some(self.max_t.map_or(t, |m| m.max(t)));
        let Some((_, spec)) = self.channels.get(&h.channel_id).cloned() else {
            *self.unknown_channel_msgs.entry(h.channel_id).or_insert(0) += 1;
            return Some((h.channel_id, t));
        };
        let c = self.chans.entry(h.channel_id).or_default();
        c.count += 1;
        if let Some(prev) = c.last {
            if t < prev {
                c.non_monotonic += 1;
            } else if t == prev {
                c.duplicates += 1;
            } else {
                c.iv.get_or_insert_with(Intervals::new).add(t - prev);
            }
        }
        c.first.get_or_insert(t);
        c.last = Some(c.last.map_or(t, |p| p.max(t)));
        if self.opts.decode {
            let data = &b[parse::MESSAGE_HEADER_LEN..];
            let r = if is_protobuf(&spec) {
                self.decoder.decode_message(&spec, data).map(|m| {
                    let n = count_non_finite(&m);
                    if nan_means_absent(&spec.schema_name, &m) {
                        (0, n)
                    } else {
                        (n, 0)
                    }
                })
            } else {
                self.decoder.decode(&spec, data).map(|_| (0, 0))
            };
            match r {
                Ok((n, absent)) => {
                    if let Some(c) = self.chans.get_mut(&h.channel_id) {
                        c.non_finite += n;
                        c.absent += absent;
                    }
                }
                Err(e) => {
                    let first = self
                        .chans
                        .get_mut(&h.channel_id)
                        .map(|c| {
                            c.undecodable += 1;
                            c.undecodable <= 3
                        })
                        .unwrap_or(false);
                    if first {
                        self.issue(
                            Severity::Error,
                            "decode",
                            Some(off),
                            Some(&spec.topic.clone()),
                            format!("message at log time {t} ns: {e}"),
                        );
                    } else {
                        self.errors += 1;
                    }
                }
            }
        }
        Some((h.channel_id, t))
    }

    fn chunk_body(&mut self, offset: u64, head: &crate::scan::ChunkHead, buf: &[u8]) {
        let mut msgs = Vec::new();
        let (mut lo, mut hi) = (u64::MAX, 0u64);
        for rec in chunk_records(buf, offset) {
            let (o, pos, b) = match rec {
                Ok(r) => r,
                Err(e) => {
                    self.err("malformed", offset, format!("inside chunk: {e}"));
                    break;
                }
            };
            match o {
                op::SCHEMA => self.schema(b, offset),
                op::CHANNEL => self.channel(b, offset),
                op::MESSAGE => {
                    if let Some((ch, t)) = self.message(b, offset) {
                        msgs.push((pos as u64 - 9, ch, t));
                        lo = lo.min(t);
                        hi = hi.max(t);
                    }
                }
                _ => {}
            }
        }
        if !msgs.is_empty() && (lo < head.message_start_time || hi > head.message_end_time) {
            self.err(
                "chunk_times",
                offset,
                format!(
                    "messages span {lo}..{hi} ns, the chunk header claims {}..{}",
                    head.message_start_time, head.message_end_time
                ),
            );
        }
        self.last_chunk_msgs = msgs;
    }

    fn message_index(&mut self, b: &[u8], off: u64) {
        self.st.message_indexes += 1;
        let (ch, entries) = match parse_message_index(b, off) {
            Ok(x) => x,
            Err(e) => return self.err("index", off, e.to_string()),
        };
        if self.last_chunk_offset.is_none() {
            return self.err(
                "index",
                off,
                "message index without a chunk before it".into(),
            );
        }
        if !self.last_chunk_ok {
            return;
        }
        let actual: Vec<(u64, u64)> = self
            .last_chunk_msgs
            .iter()
            .filter(|m| m.1 == ch)
            .map(|m| (m.2, m.0))
            .collect();
        let mut want = entries;
        want.sort();
        let mut got = actual;
        got.sort();
        if want != got {
            self.err("index", off, index_mismatch(ch, &want, &got));
        }
    }

    fn summary_record(&mut self, opcode: u8, b: &[u8], off: u64, total: u64) {
        self.st.summary = true;
        self.first_summary_record.get_or_insert(off);
        let g = self.summary.groups.entry(opcode).or_insert((off, off));
        g.1 = off + total;
        // A streamed reader does not show these; their checks are the data section's.
        if matches!(opcode, op::CHUNK | op::MESSAGE_INDEX) {
            return;
        }
        let rec = match parse::record(opcode, b, off, Tail::Strict) {
            Ok(r) => r,
            Err(e) => return self.err("malformed", off, format!("summary: {e}")),
        };
        match rec {
            Parsed::Schema(s) => {
                self.summary.schemas += 1;
                self.schema_record(s, off);
            }
            Parsed::Channel(c) => {
                self.summary.channels += 1;
                self.channel_record(c, off);
            }
            Parsed::Statistics(s) => self.summary.stats = Some(s),
            Parsed::ChunkIndex(r) => self.summary.chunk_indexes.push(ChunkIndexSeen::new(off, r)),
            Parsed::MetadataIndex(m) => {
                self.summary
                    .metadata_indexes
                    .push((m.offset, m.length, m.name));
            }
            Parsed::AttachmentIndex(a) => {
                self.summary.attachment_indexes.push((a.offset, a.length));
            }
            Parsed::SummaryOffset(s) => {
                self.summary
                    .offsets
                    .push((s.group_opcode, s.group_start, s.group_length));
            }
            _ => {}
        }
    }
}

/// What differs between a channel's message index entries and the chunk's messages (both
/// `(log time, offset)`, sorted): the counts, how many entries on each side have no match,
/// and the first mismatch, told as the field that differs.
fn index_mismatch(ch: u16, index: &[IndexEntry], chunk: &[IndexEntry]) -> String {
    let (only_index, only_chunk) = sorted_difference(index, chunk);
    let mut s = format!(
        "message index of channel {ch} lists {} messages, the chunk has {}: {} index entries match no message, {} messages have no index entry",
        index.len(),
        chunk.len(),
        only_index.len(),
        only_chunk.len()
    );
    let first = match (only_index.first(), only_chunk.first()) {
        (Some((ti, oi)), Some((tc, oc))) if ti == tc => {
            format!("at log time {ti} ns the index says offset {oi}, the message is at {oc}")
        }
        (Some((ti, oi)), Some((tc, oc))) if oi == oc => {
            format!("at offset {oi} the index says log time {ti} ns, the message has {tc} ns")
        }
        (Some((ti, oi)), Some((tc, oc))) => format!(
            "the index lists log time {ti} ns at offset {oi}, the chunk has log time {tc} ns at offset {oc}"
        ),
        (Some((ti, oi)), None) => format!("no message at offset {oi} with log time {ti} ns"),
        (None, Some((tc, oc))) => {
            format!("the message at offset {oc} (log time {tc} ns) is not indexed")
        }
        (None, None) => return s,
    };
    s.push_str("; first: ");
    s.push_str(&first);
    s
}

/// A message index entry: log time, offset in the chunk's records.
type IndexEntry = (u64, u64);

/// Entries only in `a` and only in `b`, of two sorted lists (as multisets).
fn sorted_difference(a: &[IndexEntry], b: &[IndexEntry]) -> (Vec<IndexEntry>, Vec<IndexEntry>) {
    let (mut i, mut j) = (0, 0);
    let (mut only_a, mut only_b) = (Vec::new(), Vec::new());
    while i < a.len() || j < b.len() {
        match (a.get(i), b.get(j)) {
            (Some(x), Some(y)) if x == y => {
                i += 1;
                j += 1;
            }
            (Some(x), Some(y)) if x < y => {
                only_a.push(*x);
                i += 1;
            }
            (Some(_), Some(y)) => {
                only_b.push(*y);
                j += 1;
            }
            (Some(x), None) => {
                only_a.push(*x);
                i += 1;
            }
            (None, Some(y)) => {
                only_b.push(*y);
                j += 1;
            }
            (None, None) => break,
        }
    }
    (only_a, only_b)
}

/// Checks the file at `path`.
pub fn doctor(path: &Path, opts: &DoctorOptions) -> Result<DoctorReport> {
    let sc = Scanner::open(path, opts.scan.clone())?;
    let f = std::fs::File::open(path).map_err(|source| crate::Error::Open {
        path: path.to_path_buf(),
        source,
    })?;
    doctor_scan(sc, &f, opts)
}

/// Checks bytes in memory (fuzzing, tests).
pub fn doctor_bytes(data: &[u8], opts: &DoctorOptions) -> Result<DoctorReport> {
    doctor_scan(Scanner::new(data, opts.scan.clone()), data, opts)
}

fn crc_range<R: ReadAt + ?Sized>(src: &R, start: u64, end: u64) -> Result<u32> {
    let mut h = crc32fast::Hasher::new();
    let mut buf = vec![0u8; end.saturating_sub(start).min(1 << 20) as usize];
    let mut p = start;
    while p < end {
        let n = (end - p).min(buf.len() as u64) as usize;
        src.read_exact_at(&mut buf[..n], p)?;
        h.update(&buf[..n]);
        p += n as u64;
    }
    Ok(h.finalize())
}

impl Doc {
    fn new(opts: &DoctorOptions) -> Self {
        Self {
            opts: opts.clone(),
            issues: Vec::new(),
            errors: 0,
            warnings: 0,
            not_listed: 0,
            st: Structure::default(),
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            chans: BTreeMap::new(),
            unknown_channel_msgs: BTreeMap::new(),
            decoder: DynamicDecoder::new(),
            chunks: Vec::new(),
            last_chunk_msgs: Vec::new(),
            last_chunk_ok: false,
            last_chunk_offset: None,
            metadata: Vec::new(),
            attachments: Vec::new(),
            data_end_at: None,
            summary: Summary::default(),
            footer: None,
            first_summary_record: None,
            in_summary: false,
            total_messages: 0,
            min_t: None,
            max_t: None,
            first_record: true,
        }
    }

    fn event(&mut self, ev: ScanEvent<'_>) {
        match ev {
            ScanEvent::Magic { ok } => {
                self.st.magic = ok;
                if !ok {
                    self.err(
                        "magic",
                        0,
                        "the file does not start with the MCAP magic".into(),
                    );
                }
            }
            ScanEvent::TrailingMagic { .. } => self.st.trailing_magic = true,
            ScanEvent::Damaged { start, end, reason } => {
                self.err(
                    "damaged",
                    start,
                    format!("bytes {start}..{end} ({} bytes): {reason}", end - start),
                );
                if self.st.damaged_regions.len() < 1000 {
                    self.st.damaged_regions.push((start, end, reason));
                }
                self.first_record = false;
            }
            ScanEvent::Oversized {
                offset,
                opcode,
                length,
            } => {
                self.st.records += 1;
                self.err(
                "too_large",
                offset,
                format!(
                    "record (opcode {opcode:#04x}) of {length} bytes is over the {}-byte cap; not checked",
                    self.opts.scan.max_record_bytes
                ),
            );
            }
            ScanEvent::Chunk {
                offset,
                length,
                head,
                records,
                notes,
            } => self.chunk_event(offset, length, head, records, notes),
            ScanEvent::Record {
                offset,
                opcode,
                body,
            } => self.record_event(offset, opcode, body),
        }
    }

    fn chunk_event(
        &mut self,
        offset: u64,
        length: u64,
        head: ChunkHead,
        records: std::result::Result<&[u8], crate::Error>,
        notes: Vec<String>,
    ) {
        self.st.records += 1;
        self.st.chunks += 1;
        self.first_record = false;
        if self.in_summary {
            self.err("layout", offset, "chunk after the data end record".into());
        }
        for n in notes {
            self.err("chunk_header", offset, n);
        }
        self.last_chunk_offset = Some(offset);
        self.chunks.push(ChunkSeen {
            offset,
            length,
            start: head.message_start_time,
            end: head.message_end_time,
            compression: head.compression.clone(),
            compressed_size: head.compressed_size,
            uncompressed_size: head.uncompressed_size,
        });
        match records {
            Ok(buf) => {
                self.st.chunks_ok += 1;
                self.last_chunk_ok = true;
                self.chunk_body(offset, &head, buf);
            }
            Err(e) => {
                self.st.chunks_damaged += 1;
                self.last_chunk_ok = false;
                self.last_chunk_msgs.clear();
                self.err("chunk", offset, e.to_string());
            }
        }
    }

    fn record_event(&mut self, offset: u64, opcode: u8, body: &[u8]) {
        self.st.records += 1;
        let total = body.len() as u64 + 9;
        if self.first_record {
            self.first_record = false;
            if opcode == op::HEADER && offset == 8 {
                self.st.header = true;
                if let Ok(h) = parse::header(body, offset) {
                    self.st.profile = h.profile;
                    self.st.library = h.library;
                }
                return;
            }
            self.err("header", offset, "the first record is not a header".into());
        }
        if opcode == op::FOOTER {
            self.st.footer = true;
            if let Ok(f) = parse::footer(body, offset) {
                self.footer = Some((
                    offset,
                    f.summary_start,
                    f.summary_offset_start,
                    f.summary_crc,
                ));
            }
            return;
        }
        if opcode == op::DATA_END {
            self.st.data_end = true;
            self.in_summary = true;
            let crc = parse::data_end(body, offset).unwrap_or(0);
            self.data_end_at = Some((offset, crc));
            return;
        }
        if self.in_summary {
            self.summary_record(opcode, body, offset, total);
            return;
        }
        match opcode {
            op::HEADER => self.err("layout", offset, "a second header record".into()),
            op::SCHEMA => self.schema(body, offset),
            op::CHANNEL => self.channel(body, offset),
            op::MESSAGE => {
                self.message(body, offset);
            }
            MESSAGE_INDEX => self.message_index(body, offset),
            op::METADATA => match parse::metadata(body, offset) {
                Ok(m) => self.metadata.push((offset, m.name)),
                Err(e) => self.err("malformed", offset, e.to_string()),
            },
            op::ATTACHMENT => {
                self.attachments.push(offset);
                if let Err(e) = check_attachment(body, offset) {
                    self.err("crc", offset, e);
                }
            }
            op::CHUNK_INDEX
            | op::ATTACHMENT_INDEX
            | op::STATISTICS
            | op::METADATA_INDEX
            | SUMMARY_OFFSET => self.err(
                "layout",
                offset,
                format!("summary record (opcode {opcode:#04x}) in the data section"),
            ),
            o if !op::DEFINED.contains(&o) => self.issue(
                Severity::Warning,
                "unknown_record",
                Some(offset),
                None,
                format!("record with unknown opcode {o:#04x} ({total} bytes) skipped"),
            ),
            _ => {}
        }
    }
}

fn doctor_scan<R: ReadAt, S: ReadAt + ?Sized>(
    mut sc: Scanner<R>,
    src: &S,
    opts: &DoctorOptions,
) -> Result<DoctorReport> {
    let mut d = Doc::new(opts);
    let file_size = sc.file_len();
    while let Some(ev) = sc.next_event()? {
        d.event(ev);
    }
    finish_structure(&mut d, src, file_size)?;
    let channels = finish_meaning(&mut d);
    Ok(DoctorReport {
        file_size,
        errors: d.errors,
        warnings: d.warnings,
        structure: d.st,
        channels,
        metadata: d.metadata.into_iter().map(|(_, n)| n).collect(),
        attachments: d.attachments.len() as u64,
        issues: d.issues,
        issues_not_listed: d.not_listed,
        scan: sc.stats().clone(),
    })
}

fn check_attachment(b: &[u8], off: u64) -> std::result::Result<(), String> {
    let h = parse::attachment_header(b, off).map_err(|e| e.to_string())?;
    let end = h
        .data_end(b.len() as u64)
        .ok_or("attachment data does not fit its record")? as usize;
    let stored = parse::crc_at(b, end);
    let computed = crc32fast::hash(&b[..end]);
    if stored != 0 && stored != computed {
        return Err(format!(
            "attachment {:?}: CRC stored {stored:08x}, computed {computed:08x}",
            h.name
        ));
    }
    Ok(())
}

fn finish_structure<S: ReadAt + ?Sized>(d: &mut Doc, src: &S, file_size: u64) -> Result<()> {
    check_ends(d, src, file_size)?;
    check_footer(d, src)?;
    check_summary_offsets(d);
    check_chunk_indexes(d, file_size);
    check_record_indexes(d);
    check_statistics(d);
    Ok(())
}

/// Header, data end (and the data section CRC), footer and trailing magic.
fn check_ends<S: ReadAt + ?Sized>(d: &mut Doc, src: &S, file_size: u64) -> Result<()> {
    if !d.st.header {
        // Already reported when the first record was something else; report absence too.
        if d.st.records == 0 {
            d.err("header", 8, "no header record".into());
        }
    }
    match d.data_end_at {
        None => d.err(
            "truncated",
            file_size,
            "no data end record: the file was cut or never finished".into(),
        ),
        Some((off, crc)) => {
            if crc != 0 && d.st.damaged_regions.is_empty() {
                let computed = crc_range(src, 0, off)?;
                if computed != crc {
                    d.err(
                        "crc",
                        off,
                        format!("data section CRC stored {crc:08x}, computed {computed:08x}"),
                    );
                }
            }
        }
    }
    if !d.st.footer {
        d.err("truncated", file_size, "no footer record".into());
    }
    if !d.st.trailing_magic {
        d.err("magic", file_size, "no MCAP magic at the end".into());
    }
    Ok(())
}

/// The footer's pointers and the summary CRC.
fn check_footer<S: ReadAt + ?Sized>(d: &mut Doc, src: &S) -> Result<()> {
    if let Some((foff, summary_start, summary_offset_start, crc)) = d.footer {
        if summary_start != 0 && Some(summary_start) != d.first_summary_record {
            d.err(
                "footer",
                foff,
                format!(
                    "footer summary start {summary_start} is not where the summary begins ({:?})",
                    d.first_summary_record
                ),
            );
        } else if summary_start == 0 && d.first_summary_record.is_some() {
            d.issue(
                Severity::Warning,
                "footer",
                Some(foff),
                None,
                "a summary section exists but the footer does not point at it".into(),
            );
        }
        if summary_offset_start != 0
            && d.summary
                .groups
                .get(&SUMMARY_OFFSET)
                .is_none_or(|g| g.0 != summary_offset_start)
        {
            d.err(
                "footer",
                foff,
                format!("summary offset start {summary_offset_start} does not point at the summary offsets"),
            );
        }
        if crc != 0 && summary_start != 0 && summary_start <= foff {
            let mut h = crc32fast::Hasher::new();
            let body = crc_range_bytes(src, summary_start, foff + 25)?;
            h.update(&body);
            let computed = h.finalize();
            if computed != crc {
                d.err(
                    "crc",
                    summary_start,
                    format!("summary CRC stored {crc:08x}, computed {computed:08x}"),
                );
            }
        }
    }
    Ok(())
}

/// Summary offsets point at their groups.
fn check_summary_offsets(d: &mut Doc) {
    for (g, s, l) in d.summary.offsets.clone() {
        match d.summary.groups.get(&g) {
            Some((gs, ge)) if *gs == s && ge - gs == l => {}
            _ => d.err(
                "index",
                s,
                format!(
                    "summary offset for opcode {g:#04x} ({s}, {l} bytes) does not match its group"
                ),
            ),
        }
    }
}

/// Chunk indexes against the chunks found.
fn check_chunk_indexes(d: &mut Doc, file_size: u64) {
    let by_off: BTreeMap<u64, usize> = d
        .chunks
        .iter()
        .enumerate()
        .map(|(i, c)| (c.offset, i))
        .collect();
    let mut indexed = BTreeSet::new();
    for r in std::mem::take(&mut d.summary.chunk_indexes) {
        let ioff = r.at;
        let off = r.chunk_start_offset;
        indexed.insert(off);
        let Some(&i) = by_off.get(&off) else {
            d.err(
                "index",
                ioff,
                format!("chunk index points at offset {off}, where no chunk was found"),
            );
            continue;
        };
        let c = &d.chunks[i];
        let c_length = c.length;
        let same = r.chunk_length == c.length
            && r.start == c.start
            && r.end == c.end
            && r.compressed_size == c.compressed_size
            && r.uncompressed_size == c.uncompressed_size
            && r.compression == c.compression;
        if !same {
            d.err(
                "index",
                ioff,
                format!("chunk index for the chunk at {off} disagrees with its header"),
            );
        }
        if let Some((lo, hi)) = r.message_index_range {
            // The lowest offset below the chunk's end, or the highest past the file, is the
            // first one out of place.
            let bad = if lo < off + c_length {
                Some(lo)
            } else if hi >= file_size {
                Some(hi)
            } else {
                None
            };
            if let Some(mi) = bad {
                d.err(
                    "index",
                    ioff,
                    format!("message index offset {mi} of the chunk at {off} is outside the file's message indexes"),
                );
            }
        }
    }
    // Chunk indexes are optional; when there are some, they must list every chunk.
    if !indexed.is_empty() {
        let missing: Vec<u64> = d
            .chunks
            .iter()
            .map(|c| c.offset)
            .filter(|o| !indexed.contains(o))
            .collect();
        if !missing.is_empty() {
            d.err(
                "index",
                missing[0],
                format!(
                    "{} chunks are not in the summary's chunk indexes",
                    missing.len()
                ),
            );
        }
    }
}

/// Metadata and attachment indexes point at records found.
fn check_record_indexes(d: &mut Doc) {
    let md: BTreeSet<u64> = d.metadata.iter().map(|m| m.0).collect();
    for (o, _, name) in std::mem::take(&mut d.summary.metadata_indexes) {
        if !md.contains(&o) {
            d.err(
                "index",
                o,
                format!(
                    "metadata index {name:?} points at {o}, where no metadata record was found"
                ),
            );
        }
    }
    let at: BTreeSet<u64> = d.attachments.iter().copied().collect();
    for (o, _) in std::mem::take(&mut d.summary.attachment_indexes) {
        if !at.contains(&o) {
            d.err(
                "index",
                o,
                format!("attachment index points at {o}, where no attachment was found"),
            );
        }
    }
}

/// Statistics against what the file holds (only when nothing was damaged).
fn check_statistics(d: &mut Doc) {
    if let Some(s) = d.summary.stats.clone()
        && d.st.damaged_regions.is_empty()
        && d.st.chunks_damaged == 0
    {
        let check = |d: &mut Doc, what: &str, stored: Option<u64>, found: u64| {
            if stored != Some(found) {
                d.err(
                    "statistics",
                    d.footer.map_or(0, |f| f.1),
                    format!("statistics say {what} = {stored:?}, the file has {found}"),
                );
            }
        };
        let total = d.total_messages;
        check(d, "message_count", Some(s.message_count), total);
        check(
            d,
            "schema_count",
            Some(u64::from(s.schema_count)),
            d.schemas.len() as u64,
        );
        check(
            d,
            "channel_count",
            Some(u64::from(s.channel_count)),
            d.channels.len() as u64,
        );
        check(
            d,
            "chunk_count",
            Some(u64::from(s.chunk_count)),
            d.chunks.len() as u64,
        );
        check(
            d,
            "metadata_count",
            Some(u64::from(s.metadata_count)),
            d.metadata.len() as u64,
        );
        check(
            d,
            "attachment_count",
            Some(u64::from(s.attachment_count)),
            d.attachments.len() as u64,
        );
        if total > 0 {
            check(
                d,
                "message_start_time",
                Some(s.message_start_time),
                d.min_t.unwrap_or(0),
            );
            check(
                d,
                "message_end_time",
                Some(s.message_end_time),
                d.max_t.unwrap_or(0),
            );
        }
        let counts: BTreeMap<u64, u64> = s
            .channel_message_counts
            .iter()
            .map(|(k, v)| (u64::from(*k), *v))
            .collect();
        if !counts.is_empty() {
            let found: BTreeMap<u64, u64> = d
                .chans
                .iter()
                .filter(|(_, c)| c.count > 0)
                .map(|(id, c)| (u64::from(*id), c.count))
                .collect();
            let stored: BTreeMap<u64, u64> = counts.into_iter().filter(|(_, n)| *n > 0).collect();
            if stored != found {
                d.err(
                    "statistics",
                    0,
                    "statistics' per-channel message counts disagree with the messages".into(),
                );
            }
        }
    }
}

fn crc_range_bytes<S: ReadAt + ?Sized>(src: &S, start: u64, end: u64) -> Result<Vec<u8>> {
    let len = end
        .saturating_sub(start)
        .min(src.size().saturating_sub(start));
    // The summary is small next to a chunk; still, read it in pieces under the scan cap.
    let mut out = Vec::new();
    let mut p = start;
    let mut buf = vec![0u8; 1 << 16];
    while p < start + len {
        let n = (start + len - p).min(buf.len() as u64) as usize;
        src.read_exact_at(&mut buf[..n], p)?;
        out.extend_from_slice(&buf[..n]);
        p += n as u64;
    }
    Ok(out)
}

/// The schemas of marks, irregular by nature: `/events` and `/fusion/events`, and the same
/// marks as Foxglove log lines (`/fusion/log`).
const MARK_SCHEMAS: &[&str] = &["kneelog.v1.SessionEvent", "foxglove.Log"];

/// Whether the non-finite values of `m` are kneelog's documented "absent" marker
/// (docs/format.md): the columns of `FusedFrames`, the figures of `Alignment` (no reference
/// IMUs), the angle of a `KneeAngle` whose `valid` is false.
fn nan_means_absent(schema: &str, m: &prost_reflect::DynamicMessage) -> bool {
    match schema {
        "kneelog.v1.FusedFrames" | "kneelog.v1.Alignment" => true,
        "kneelog.v1.KneeAngle" => m
            .get_field_by_name("valid")
            .is_some_and(|v| v.as_bool() == Some(false)),
        _ => false,
    }
}

fn finish_meaning(d: &mut Doc) -> Vec<ChannelHealth> {
    for (id, n) in std::mem::take(&mut d.unknown_channel_msgs) {
        d.err(
            "reference",
            0,
            format!("{n} messages reference channel id {id}, which no Channel record defines"),
        );
    }
    let mut out = Vec::new();
    let channels: Vec<(u16, Arc<ChannelSpec>, bool)> = d
        .channels
        .iter()
        .map(|(id, (sid, s))| (*id, s.clone(), *sid == 0))
        .collect();
    for (id, spec, schemaless) in channels {
        let c = d.chans.remove(&id).unwrap_or_default();
        let median = c.iv.as_ref().and_then(Intervals::median);
        let gaps = match (&c.iv, median) {
            (Some(iv), Some(m)) => iv.over(m.saturating_mul(3)),
            _ => 0,
        };
        let topic = Some(spec.topic.as_str());
        if c.non_monotonic > 0 {
            d.issue(
                Severity::Warning,
                "time_order",
                None,
                topic,
                format!("{} messages go back in log time", c.non_monotonic),
            );
        }
        // Event marks come when something happens, not at a rate: long intervals are normal,
        // and so is a trial's end at the next one's begin.
        let marks = MARK_SCHEMAS.contains(&spec.schema_name.as_str());
        if c.duplicates > 0 && !marks {
            d.issue(
                Severity::Warning,
                "duplicate_time",
                None,
                topic,
                format!("{} messages repeat the previous log time", c.duplicates),
            );
        }
        if gaps > 0 && !marks {
            d.issue(
                Severity::Warning,
                "gap",
                None,
                topic,
                format!(
                    "{gaps} intervals over 3x the median ({:.1} ms); longest {:.1} ms",
                    median.unwrap_or(0) as f64 * 1e-6,
                    c.iv.as_ref().map_or(0, |i| i.max) as f64 * 1e-6
                ),
            );
        }
        if c.non_finite > 0 {
            d.issue(
                Severity::Warning,
                "non_finite",
                None,
                topic,
                format!("{} NaN or infinite values", c.non_finite),
            );
        }
        let rate_hz = match (c.first, c.last) {
            (Some(f), Some(l)) if l > f && c.count >= 2 => {
                Some((c.count - 1) as f64 / ((l - f) as f64 * 1e-9))
            }
            _ => None,
        };
        out.push(ChannelHealth {
            id,
            topic: spec.topic.clone(),
            schema: (!schemaless).then(|| spec.schema_name.clone()),
            message_encoding: spec.message_encoding.clone(),
            message_count: c.count,
            start_ns: c.first,
            end_ns: c.last,
            rate_hz,
            median_interval_ns: median,
            max_interval_ns: c.iv.as_ref().map(|i| i.max),
            gaps_over_3x_median: gaps,
            non_monotonic: c.non_monotonic,
            duplicates: c.duplicates,
            non_finite_values: c.non_finite,
            absent_values: c.absent,
            undecodable: c.undecodable,
        });
    }
    // A kneelog session (by its metadata or its topics) must carry what fusion needs.
    let is_session = d.metadata.iter().any(|(_, n)| n.starts_with("kneelog."))
        || out.iter().any(|c| {
            c.schema
                .as_deref()
                .is_some_and(|s| s.starts_with("kneelog.v1."))
        });
    if is_session {
        for t in [topics::GONIOMETER, topics::THIGH_ACCEL, topics::SHANK_ACCEL] {
            if !out.iter().any(|c| c.topic == t && c.message_count > 0) {
                d.issue(
                    Severity::Warning,
                    "missing_channel",
                    None,
                    Some(t),
                    "fusion needs this channel and the file has no messages on it".into(),
                );
            }
        }
        if !d
            .metadata
            .iter()
            .any(|(_, n)| n == meta::GONIOMETER_CALIBRATION)
        {
            d.issue(
                Severity::Warning,
                "missing_metadata",
                None,
                None,
                format!(
                    "no {} record: fusion needs the goniometer calibration",
                    meta::GONIOMETER_CALIBRATION
                ),
            );
        }
    }
    out
}
