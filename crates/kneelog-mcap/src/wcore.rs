//! The MCAP writer core every kneelog writer sits on (written from https://mcap.dev/spec).
//!
//! Messages are appended, uncompressed, to an in-memory chunk buffer together with their
//! message-index entries; the chunk is compressed once when it closes (at least every
//! `chunk_duration_ns` of log time, or past `chunk_size` bytes), with a reused zstd context.
//! That is the whole point of this module: the `mcap` crate's writer streams every message
//! through the compressor, which costs about a microsecond per small message.
//!
//! Layout, in file order: magic, Header, then Schema and Channel records (written straight
//! into the data section when registered, outside chunks, so chunks hold messages only and
//! can be copied verbatim between files), Chunk + Message Index records, Metadata,
//! Attachments, Data End (data-section CRC); then the summary: repeated Schemas and
//! Channels (by id), Statistics, Chunk Indexes, Attachment Indexes, Metadata Indexes,
//! Summary Offsets, Footer (summary CRC), magic. No wall clock anywhere: same calls, same
//! bytes.

use std::collections::BTreeMap;
use std::io::Write;
use std::sync::Arc;

use serde::Serialize;

use crate::channel::ChannelSpec;
use crate::error::{Error, Result};
use crate::parse::{MAGIC, MESSAGE_HEADER_LEN, op};
use crate::reader::chunks::Chunk;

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

/// Options of every writer on the core ([`SessionWriter`](crate::SessionWriter),
/// [`CopyWriter`](crate::copy::CopyWriter), [`McapWriter`]).
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// A chunk is closed (and the file flushed) once it spans this much log time, so a crash
    /// loses at most about this much data. Default 1 s.
    pub chunk_duration_ns: u64,
    /// A chunk is also closed once its uncompressed size passes this many bytes. Default 4 MiB.
    pub chunk_size: u64,
    /// zstd level (1..=22; 0 means zstd's default, 3; -7..=-1 are zstd's fast levels, for
    /// data that hardly compresses); also the lz4 level (0..=22 there).
    pub zstd_level: i32,
    /// Chunk compression. Default zstd.
    pub compression: Compression,
    /// MCAP header profile. Default empty (no well-known profile applies).
    pub profile: String,
    /// Compress closed zstd chunks on a second thread while the next chunk fills. A closed
    /// chunk is written when the next one closes (or at a metadata, attachment, flush or
    /// finish), so records written meanwhile (copied chunks, channel definitions) come
    /// before it in the file: the bytes differ from one-thread compression but depend only
    /// on the calls, never on timing. The duration rule then closes chunks without flushing,
    /// so a crash can lose about two chunk durations instead of one. Default off: one
    /// thread.
    pub background_compression: bool,
    /// [`SessionWriter::create_background`](crate::SessionWriter::create_background) writes with `O_DIRECT` where the file system
    /// allows it (bypassing the page cache); off, through the page cache. Default on.
    pub direct_io: bool,
    /// Write a Message Index record per channel after every chunk (16 bytes per message,
    /// uncompressed: about a third of a raw recording). Off, chunk indexes (and so seeking
    /// and time-window reads) stay, with an empty message-index map, as the MCAP
    /// specification allows; Foxglove's indexed reader then refuses the file
    /// (docs/format.md). Default on.
    pub message_indexes: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            chunk_duration_ns: 1_000_000_000,
            chunk_size: 4 * 1024 * 1024,
            zstd_level: 3,
            compression: Compression::Zstd,
            profile: String::new(),
            background_compression: false,
            direct_io: true,
            message_indexes: true,
        }
    }
}

impl WriterOptions {
    /// A recording made faster than real time or after the fact (`record sim`, `record
    /// import`): the defaults. For noisy samples in 1 s chunks every level from 1 to 12
    /// gives the same size within 1.5 % (docs/format.md, "Defaults per kind of file").
    pub fn recording() -> Self {
        Self::default()
    }

    /// A live recorder (`record udp`): 100 Hz of samples leave the CPU idle between chunks,
    /// so each second's chunk is compressed harder than a recording's (8 % smaller for
    /// ~0.6 % of a core).
    pub fn live() -> Self {
        Self {
            zstd_level: LIVE_ZSTD_LEVEL,
            ..Self::default()
        }
    }
}

/// zstd level of [`WriterOptions::live`]: the knee of size against CPU (13 -> 14: -5 %;
/// 14 -> 19: -0.3 % for twice the CPU).
const LIVE_ZSTD_LEVEL: i32 = 14;

/// A schema as registered: name, encoding, data.
#[derive(Debug, Clone, PartialEq, Eq)]
struct SchemaDef {
    name: String,
    encoding: String,
    data: Arc<[u8]>,
}

/// A channel as registered (schema id 0 = schemaless).
#[derive(Debug, Clone, PartialEq, Eq)]
struct ChannelDef {
    schema_id: u16,
    topic: String,
    message_encoding: String,
    metadata: BTreeMap<String, String>,
}

/// One chunk's Chunk Index entry, kept until the summary. Compact, because a day-long
/// fuse holds ~100 k of them: its message-index offsets live in the writer's flat
/// `index_channels` / `index_positions` arrays (`first..first + count`), not in a vector
/// per chunk (which cost ~100 bytes of heap and allocator overhead per chunk).
struct ChunkIndexRec {
    start: u64,
    end: u64,
    offset: u64,
    length: u64,
    index_length: u64,
    compressed_size: u64,
    uncompressed_size: u64,
    first: u32,
    count: u16,
    /// Index into [`COMPRESSIONS`].
    compression: u8,
}

/// The chunk compressions a Chunk Index can name, by [`ChunkIndexRec::compression`].
const COMPRESSIONS: [&str; 3] = ["", "zstd", "lz4"];

/// The [`COMPRESSIONS`] index of `name` (`None`: one this writer cannot copy).
fn compression_code(name: &str) -> Option<u8> {
    COMPRESSIONS
        .iter()
        .position(|c| *c == name)
        .map(|i| i as u8)
}

struct AttachmentIndexRec {
    offset: u64,
    length: u64,
    log_time: u64,
    create_time: u64,
    data_size: u64,
    name: String,
    media_type: String,
}

struct MetadataIndexRec {
    offset: u64,
    length: u64,
    name: String,
}

/// The chunk being filled: uncompressed records plus per-channel index entries.
#[derive(Default)]
struct OpenChunk {
    buf: Vec<u8>,
    /// (channel id, entries (log time, offset in `buf`)), kept sorted by channel id.
    index: Vec<(u16, Vec<(u64, u64)>)>,
    /// Log time of the chunk's first message: the duration rule counts from it.
    first_ns: Option<u64>,
    bounds: Option<(u64, u64)>,
}

impl OpenChunk {
    fn entries(&mut self, channel_id: u16) -> &mut Vec<(u64, u64)> {
        let i = match self.index.binary_search_by_key(&channel_id, |(c, _)| *c) {
            Ok(i) => i,
            Err(i) => {
                self.index.insert(i, (channel_id, Vec::new()));
                i
            }
        };
        &mut self.index[i].1
    }
}

/// A compressed chunk back from the compressing thread: the raw buffer (for reuse), the
/// compressed bytes, the CRC of the raw bytes, and whether zstd succeeded.
type Compressed = (Vec<u8>, Vec<u8>, u32, std::io::Result<()>);

/// A chunk the compressing thread holds: what its Chunk record and indexes need besides
/// the compressed bytes.
struct InFlight {
    bounds: (u64, u64),
    index: Vec<(u16, Vec<(u64, u64)>)>,
}

/// The chunk-compressing thread (`WriterOptions::background_compression`): one job at a
/// time, so memory stays at two chunks. The compressed chunk is written when the next one
/// is handed over (or at metadata, attachments, flush, finish), not at the next write:
/// waiting at the next write (a copied chunk, usually at once) kept the caller idle for
/// every compression, which made the thread useless.
struct Background {
    jobs: Option<std::sync::mpsc::SyncSender<(Vec<u8>, Vec<u8>)>>,
    done: std::sync::mpsc::Receiver<Compressed>,
    handle: Option<std::thread::JoinHandle<()>>,
    in_flight: Option<InFlight>,
    spare_raw: Vec<u8>,
}

impl Background {
    fn start(level: i32) -> Result<Self> {
        let mut z = zstd::bulk::Compressor::new(level)?;
        let (jobs, rx) = std::sync::mpsc::sync_channel::<(Vec<u8>, Vec<u8>)>(1);
        let (tx, done) = std::sync::mpsc::sync_channel::<Compressed>(1);
        let handle = std::thread::Builder::new()
            .name("kneelog-zstd".into())
            .spawn(move || {
                for (raw, mut comp) in rx {
                    comp.clear();
                    comp.reserve(zstd::zstd_safe::compress_bound(raw.len()));
                    let r = z.compress_to_buffer(raw.as_slice(), &mut comp).map(|_| ());
                    let crc = crc32fast::hash(&raw);
                    if tx.send((raw, comp, crc, r)).is_err() {
                        break;
                    }
                }
            })?;
        Ok(Self {
            jobs: Some(jobs),
            done,
            handle: Some(handle),
            in_flight: None,
            spare_raw: Vec::new(),
        })
    }
}

impl Drop for Background {
    fn drop(&mut self) {
        // Closing the job queue ends the thread's loop.
        self.jobs = None;
        while self.done.try_recv().is_ok() {}
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// What a finished [`McapWriter`] wrote.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CoreSummary {
    /// Messages written (normally or in copied chunks).
    pub messages: u64,
    /// Messages per channel id.
    pub channel_message_counts: BTreeMap<u16, u64>,
    /// Chunks written.
    pub chunks: u64,
    /// Metadata records written.
    pub metadata: u64,
    /// Attachments written.
    pub attachments: u64,
    /// Smallest and largest message log time, ns.
    pub time_range_ns: Option<(u64, u64)>,
}

/// Low-level MCAP writer: registers schemas and channels by id, buffers messages into
/// chunks, copies whole chunks from other files, and writes the summary.
pub struct McapWriter<W: Write> {
    w: W,
    pos: u64,
    data_crc: crc32fast::Hasher,
    opts: WriterOptions,
    schemas: BTreeMap<u16, SchemaDef>,
    channels: BTreeMap<u16, ChannelDef>,
    next_schema_id: u16,
    next_channel_id: u16,
    chunk: OpenChunk,
    zstd: Option<zstd::bulk::Compressor<'static>>,
    comp: Vec<u8>,
    /// The compressing thread and the chunk it holds, with background compression.
    bg: Option<Background>,
    rec: Vec<u8>,
    chunk_indexes: Vec<ChunkIndexRec>,
    /// Channel ids of every chunk's message indexes, in chunk order (see [`ChunkIndexRec`]).
    index_channels: Vec<u16>,
    /// File offsets of those message indexes, parallel to `index_channels`.
    index_positions: Vec<u64>,
    attachment_indexes: Vec<AttachmentIndexRec>,
    metadata_indexes: Vec<MetadataIndexRec>,
    summary: CoreSummary,
    failed: bool,
}

fn put_u16(b: &mut Vec<u8>, v: u16) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn put_u32(b: &mut Vec<u8>, v: u32) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn put_u64(b: &mut Vec<u8>, v: u64) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn len32(n: usize, what: &str) -> Result<u32> {
    u32::try_from(n).map_err(|_| Error::InvalidOption(format!("{what} of {n} bytes exceeds 4 GiB")))
}
fn put_str(b: &mut Vec<u8>, s: &str) -> Result<()> {
    put_u32(b, len32(s.len(), "string")?);
    b.extend_from_slice(s.as_bytes());
    Ok(())
}
fn put_str_map(b: &mut Vec<u8>, m: &BTreeMap<String, String>) -> Result<()> {
    let n: usize = m.iter().map(|(k, v)| 8 + k.len() + v.len()).sum();
    put_u32(b, len32(n, "string map")?);
    for (k, v) in m {
        put_str(b, k)?;
        put_str(b, v)?;
    }
    Ok(())
}
fn put_u16_u64_map<'a>(b: &mut Vec<u8>, m: impl ExactSizeIterator<Item = (&'a u16, &'a u64)>) {
    put_u32(b, (m.len() * 10) as u32);
    for (k, v) in m {
        put_u16(b, *k);
        put_u64(b, *v);
    }
}
/// Starts a record in `b`: opcode and a length placeholder; returns where the body starts.
fn begin(b: &mut Vec<u8>, opcode: u8) -> usize {
    b.push(opcode);
    b.extend_from_slice(&[0; 8]);
    b.len()
}
/// Patches the length of the record whose body starts at `body`.
fn end(b: &mut [u8], body: usize) {
    let n = (b.len() - body) as u64;
    b[body - 8..body].copy_from_slice(&n.to_le_bytes());
}

fn schema_record(b: &mut Vec<u8>, id: u16, s: &SchemaDef) -> Result<()> {
    let at = begin(b, op::SCHEMA);
    put_u16(b, id);
    put_str(b, &s.name)?;
    put_str(b, &s.encoding)?;
    put_u32(b, len32(s.data.len(), "schema data")?);
    b.extend_from_slice(&s.data);
    end(b, at);
    Ok(())
}

fn channel_record(b: &mut Vec<u8>, id: u16, c: &ChannelDef) -> Result<()> {
    let at = begin(b, op::CHANNEL);
    put_u16(b, id);
    put_u16(b, c.schema_id);
    put_str(b, &c.topic)?;
    put_str(b, &c.message_encoding)?;
    put_str_map(b, &c.metadata)?;
    end(b, at);
    Ok(())
}

/// Appends one Message Index record per channel (channel-id order).
fn message_index_records(
    b: &mut Vec<u8>,
    base: u64,
    index: &[(u16, Vec<(u64, u64)>)],
    channels: &mut Vec<u16>,
    positions: &mut Vec<u64>,
) {
    for (ch, entries) in index {
        channels.push(*ch);
        positions.push(base + b.len() as u64);
        let at = begin(b, op::MESSAGE_INDEX);
        put_u16(b, *ch);
        put_u32(b, (entries.len() * 16) as u32);
        for (t, o) in entries {
            put_u64(b, *t);
            put_u64(b, *o);
        }
        end(b, at);
    }
}

/// Bytes of summary [`McapWriter::finish`] builds before writing them out.
const SUMMARY_PIECE: usize = 64 * 1024;

/// The summary section as [`McapWriter::finish`] writes it: the unwritten tail, what went
/// out before it, and the running summary CRC of what went out.
struct SummaryOut {
    buf: Vec<u8>,
    flushed: u64,
    crc: crc32fast::Hasher,
}

impl SummaryOut {
    /// Summary bytes so far, written or not.
    fn len(&self) -> u64 {
        self.flushed + self.buf.len() as u64
    }

    /// Writes the tail out once it is a piece long (whole records only: callers call this
    /// between records).
    fn piece<W: Write>(&mut self, w: &mut McapWriter<W>) -> Result<()> {
        if self.buf.len() >= SUMMARY_PIECE {
            self.crc.update(&self.buf);
            w.emit(&self.buf)?;
            self.flushed += self.buf.len() as u64;
            self.buf.clear();
        }
        Ok(())
    }
}

/// The fastest zstd level accepted (zstd's "fast" levels are negative: less compression,
/// less time).
const ZSTD_FASTEST_LEVEL: i32 = -7;

impl<W: Write> McapWriter<W> {
    /// Starts a file on `w` (magic and Header written at once). Uses the compression, zstd
    /// level, chunk limits and profile of `opts`; the header's library is [`crate::LIBRARY`].
    pub fn new(w: W, opts: &WriterOptions) -> Result<Self> {
        let lowest = if opts.compression == Compression::Zstd {
            ZSTD_FASTEST_LEVEL
        } else {
            0
        };
        if opts.zstd_level < lowest || opts.zstd_level > 22 {
            return Err(Error::InvalidOption(format!(
                "zstd_level {} outside {lowest}..=22",
                opts.zstd_level
            )));
        }
        if opts.chunk_duration_ns == 0 || opts.chunk_size == 0 {
            return Err(Error::InvalidOption(
                "chunk_duration_ns and chunk_size must be positive".into(),
            ));
        }
        let mut me = Self {
            w,
            pos: 0,
            data_crc: crc32fast::Hasher::new(),
            opts: opts.clone(),
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            next_schema_id: 1,
            next_channel_id: 1,
            chunk: OpenChunk::default(),
            zstd: None,
            comp: Vec::new(),
            bg: None,
            rec: Vec::with_capacity(4096),
            chunk_indexes: Vec::new(),
            index_channels: Vec::new(),
            index_positions: Vec::new(),
            attachment_indexes: Vec::new(),
            metadata_indexes: Vec::new(),
            summary: CoreSummary::default(),
            failed: false,
        };
        let mut b = std::mem::take(&mut me.rec);
        b.clear();
        b.extend_from_slice(MAGIC);
        let at = begin(&mut b, op::HEADER);
        put_str(&mut b, &opts.profile)?;
        put_str(&mut b, crate::LIBRARY)?;
        end(&mut b, at);
        me.emit(&b)?;
        me.rec = b;
        Ok(me)
    }

    /// Writes bytes of the data section (CRC and position tracked).
    fn emit(&mut self, b: &[u8]) -> Result<()> {
        // A chunk still being compressed is not waited for here: it is written at the next
        // `settle` (see `Background`), always at the same point of the call sequence.
        if self.failed {
            return Err(Error::InvalidOption(
                "the writer failed earlier; the file is incomplete".into(),
            ));
        }
        if let Err(e) = self.w.write_all(b) {
            self.failed = true;
            return Err(e.into());
        }
        self.data_crc.update(b);
        self.pos += b.len() as u64;
        Ok(())
    }

    /// Builds a record in the scratch buffer with `f` and writes it.
    fn emit_with(&mut self, f: impl FnOnce(&mut Vec<u8>) -> Result<()>) -> Result<()> {
        let mut b = std::mem::take(&mut self.rec);
        b.clear();
        let r = f(&mut b).and_then(|()| self.emit(&b));
        self.rec = b;
        r
    }

    fn lowest_free<V>(map: &BTreeMap<u16, V>, next: &mut u16, what: &str) -> Result<u16> {
        while map.contains_key(next) {
            if *next == u16::MAX {
                return Err(Error::InvalidOption(format!("no free {what} id left")));
            }
            *next += 1;
        }
        let id = *next;
        *next = next.saturating_add(1);
        Ok(id)
    }

    /// Registers a schema and returns its id: the first id holding identical content, or a
    /// new one (lowest free id from a running counter, as the `mcap` crate allocates).
    pub fn add_schema(&mut self, name: &str, encoding: &str, data: &Arc<[u8]>) -> Result<u16> {
        if let Some((id, _)) = self
            .schemas
            .iter()
            .find(|(_, s)| s.name == name && s.encoding == encoding && *s.data == **data)
        {
            return Ok(*id);
        }
        let id = Self::lowest_free(&self.schemas, &mut self.next_schema_id, "schema")?;
        self.insert_schema(id, name, encoding, data)?;
        Ok(id)
    }

    /// Registers a schema under `id` (not 0). Registering the same content again under the
    /// same id is a no-op; other content under a taken id is [`Error::ChannelConflict`].
    pub fn add_schema_with_id(
        &mut self,
        id: u16,
        name: &str,
        encoding: &str,
        data: &Arc<[u8]>,
    ) -> Result<u16> {
        if id == 0 {
            return Err(Error::InvalidOption("schema id 0 is reserved".into()));
        }
        if let Some(s) = self.schemas.get(&id) {
            if s.name == name && s.encoding == encoding && *s.data == **data {
                return Ok(id);
            }
            return Err(Error::ChannelConflict {
                id,
                detail: format!("schema id {id} already holds {:?}, not {name:?}", s.name),
            });
        }
        self.insert_schema(id, name, encoding, data)?;
        Ok(id)
    }

    fn insert_schema(
        &mut self,
        id: u16,
        name: &str,
        encoding: &str,
        data: &Arc<[u8]>,
    ) -> Result<()> {
        let def = SchemaDef {
            name: name.to_string(),
            encoding: encoding.to_string(),
            data: data.clone(),
        };
        self.emit_with(|b| schema_record(b, id, &def))?;
        self.schemas.insert(id, def);
        Ok(())
    }

    /// Registers a channel and returns its id: the first id with identical content, or a
    /// new one. `schema_id` must be 0 or a registered schema.
    pub fn add_channel(
        &mut self,
        schema_id: u16,
        topic: &str,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<u16> {
        if let Some((id, _)) = self.channels.iter().find(|(_, c)| {
            c.schema_id == schema_id
                && c.topic == topic
                && c.message_encoding == message_encoding
                && c.metadata == *metadata
        }) {
            return Ok(*id);
        }
        self.check_schema(schema_id, topic)?;
        let id = Self::lowest_free(&self.channels, &mut self.next_channel_id, "channel")?;
        self.insert_channel(id, schema_id, topic, message_encoding, metadata)?;
        Ok(id)
    }

    /// Registers a channel under `id` (0 allowed). The same content again is a no-op; other
    /// content under a taken id is [`Error::ChannelConflict`].
    pub fn add_channel_with_id(
        &mut self,
        id: u16,
        schema_id: u16,
        topic: &str,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<u16> {
        self.check_schema(schema_id, topic)?;
        if let Some(c) = self.channels.get(&id) {
            if c.schema_id == schema_id
                && c.topic == topic
                && c.message_encoding == message_encoding
                && c.metadata == *metadata
            {
                return Ok(id);
            }
            return Err(Error::ChannelConflict {
                id,
                detail: format!(
                    "channel id {id} already carries {:?}, not {topic:?}",
                    c.topic
                ),
            });
        }
        self.insert_channel(id, schema_id, topic, message_encoding, metadata)?;
        Ok(id)
    }

    fn check_schema(&self, schema_id: u16, topic: &str) -> Result<()> {
        if schema_id != 0 && !self.schemas.contains_key(&schema_id) {
            return Err(Error::InvalidOption(format!(
                "channel {topic}: schema id {schema_id} is not registered"
            )));
        }
        Ok(())
    }

    fn insert_channel(
        &mut self,
        id: u16,
        schema_id: u16,
        topic: &str,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<()> {
        let def = ChannelDef {
            schema_id,
            topic: topic.to_string(),
            message_encoding: message_encoding.to_string(),
            metadata: metadata.clone(),
        };
        // Written now, into the data section: it precedes the open chunk (still in memory)
        // and so every message that references it.
        self.emit_with(|b| channel_record(b, id, &def))?;
        self.channels.insert(id, def);
        Ok(())
    }

    /// Registers a channel (and its schema) described by `spec` under `id` / `schema_id`
    /// (schema id ignored when `spec` is schemaless).
    pub fn add_spec_with_ids(
        &mut self,
        id: u16,
        schema_id: u16,
        spec: &ChannelSpec,
    ) -> Result<u16> {
        let sid = if spec.is_schemaless() {
            0
        } else {
            self.add_schema_with_id(
                schema_id,
                &spec.schema_name,
                &spec.schema_encoding,
                &spec.schema_data,
            )?
        };
        self.add_channel_with_id(id, sid, &spec.topic, &spec.message_encoding, &spec.metadata)
    }

    /// Registers another file's channels and schemas under their ORIGINAL ids (the
    /// `(channel id, schema id, spec)` triples of [`crate::SessionReader::channel_ids`]), so
    /// that file's chunks can be copied verbatim with [`copy_chunk`](Self::copy_chunk).
    /// Channels registered later get fresh ids. Call it before registering anything else:
    /// an id already taken by other content is [`Error::ChannelConflict`].
    pub fn adopt_channels(&mut self, channels: &[(u16, u16, Arc<ChannelSpec>)]) -> Result<()> {
        for (id, schema_id, spec) in channels {
            self.add_spec_with_ids(*id, *schema_id, spec)?;
        }
        Ok(())
    }

    /// True when channel `id` is registered.
    pub fn has_channel(&self, id: u16) -> bool {
        self.channels.contains_key(&id)
    }

    /// Appends a message to the open chunk (closing it first when it spans
    /// `chunk_duration_ns`, either direction, and then also flushing the stream; or when it
    /// holds more than `chunk_size` bytes).
    pub fn write_message(
        &mut self,
        channel_id: u16,
        sequence: u32,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        if !self.channels.contains_key(&channel_id) {
            return Err(Error::UnknownChannel {
                offset: self.pos,
                channel_id,
            });
        }
        if let Some(t0) = self.chunk.first_ns {
            // Either direction: a clock jump backwards cannot keep one chunk open forever.
            if log_time_ns.abs_diff(t0) >= self.opts.chunk_duration_ns {
                // Flushed too, so a crash loses at most about one chunk duration of data;
                // except with background compression, whose point is not to wait.
                if self.opts.background_compression && self.opts.compression == Compression::Zstd {
                    self.close_chunk()?;
                } else {
                    self.flush()?;
                }
            } else if self.chunk.buf.len() as u64 > self.opts.chunk_size {
                self.close_chunk()?;
            }
        }
        let c = &mut self.chunk;
        if c.first_ns.is_none() {
            c.first_ns = Some(log_time_ns);
        }
        c.bounds = Some(match c.bounds {
            None => (log_time_ns, log_time_ns),
            Some((a, b)) => (a.min(log_time_ns), b.max(log_time_ns)),
        });
        let offset = c.buf.len() as u64;
        let b = &mut c.buf;
        b.reserve(9 + MESSAGE_HEADER_LEN + data.len());
        b.push(op::MESSAGE);
        put_u64(b, (MESSAGE_HEADER_LEN + data.len()) as u64);
        put_u16(b, channel_id);
        put_u32(b, sequence);
        put_u64(b, log_time_ns);
        put_u64(b, publish_time_ns);
        b.extend_from_slice(data);
        c.entries(channel_id).push((log_time_ns, offset));
        Ok(())
    }

    fn note_messages(&mut self, index: &[(u16, Vec<(u64, u64)>)], bounds: (u64, u64)) {
        for (ch, e) in index {
            *self.summary.channel_message_counts.entry(*ch).or_insert(0) += e.len() as u64;
            self.summary.messages += e.len() as u64;
        }
        self.summary.time_range_ns = Some(match self.summary.time_range_ns {
            None => bounds,
            Some((a, b)) => (a.min(bounds.0), b.max(bounds.1)),
        });
    }

    /// Compresses and writes the open chunk and its message indexes (nothing when empty).
    pub fn close_chunk(&mut self) -> Result<()> {
        self.settle()?;
        let Some(bounds) = self.chunk.bounds else {
            return Ok(());
        };
        if self.opts.background_compression && self.opts.compression == Compression::Zstd {
            return self.hand_off(bounds);
        }
        let mut chunk = std::mem::take(&mut self.chunk);
        let r = self.write_chunk(&chunk, bounds);
        // Keep the allocations for the next chunk.
        chunk.buf.clear();
        chunk.index.clear();
        chunk.first_ns = None;
        chunk.bounds = None;
        self.chunk = chunk;
        r
    }

    fn write_chunk(&mut self, chunk: &OpenChunk, bounds: (u64, u64)) -> Result<()> {
        let raw = &chunk.buf;
        let crc = crc32fast::hash(raw);
        let mut comp = std::mem::take(&mut self.comp);
        comp.clear();
        let name = match self.opts.compression {
            Compression::Zstd => {
                if self.zstd.is_none() {
                    self.zstd = Some(zstd::bulk::Compressor::new(self.opts.zstd_level)?);
                }
                comp.reserve(zstd::zstd_safe::compress_bound(raw.len()));
                if let Some(z) = self.zstd.as_mut() {
                    z.compress_to_buffer(raw.as_slice(), &mut comp)?;
                }
                "zstd"
            }
            Compression::Lz4 => {
                let mut enc = lz4::EncoderBuilder::new()
                    .level(self.opts.zstd_level as u32)
                    // MCAP has its own CRC; some tools mis-check lz4 block checksums.
                    .block_checksum(lz4::liblz4::BlockChecksum::NoBlockChecksum)
                    .build(comp)?;
                enc.write_all(raw)?;
                let (c, r) = enc.finish();
                r?;
                comp = c;
                "lz4"
            }
            Compression::None => "",
        };
        let payload: &[u8] = if name.is_empty() { raw } else { &comp };
        let r = self.emit_chunk(bounds, raw.len() as u64, crc, name, payload, &chunk.index);
        self.comp = comp;
        r
    }

    /// Writes a Chunk record around an already compressed payload, then its message
    /// indexes and index entry.
    fn emit_chunk(
        &mut self,
        bounds: (u64, u64),
        raw_len: u64,
        crc: u32,
        name: &'static str,
        payload: &[u8],
        index: &[(u16, Vec<(u64, u64)>)],
    ) -> Result<()> {
        let chunk_offset = self.pos;
        let mut head = Vec::with_capacity(64);
        let at = begin(&mut head, op::CHUNK);
        put_u64(&mut head, bounds.0);
        put_u64(&mut head, bounds.1);
        put_u64(&mut head, raw_len);
        put_u32(&mut head, crc);
        put_str(&mut head, name)?;
        put_u64(&mut head, payload.len() as u64);
        let body_len = (head.len() - at + payload.len()) as u64;
        head[at - 8..at].copy_from_slice(&body_len.to_le_bytes());
        self.emit(&head)?;
        self.emit(payload)?;
        let chunk_length = self.pos - chunk_offset;
        self.finish_chunk_entry(
            chunk_offset,
            chunk_length,
            bounds,
            index,
            compression_code(name).unwrap_or(0),
            payload.len() as u64,
            raw_len,
        )
    }

    /// Sends the open chunk to the compressing thread (started on first use) and starts an
    /// empty one; [`settle`](Self::settle) writes it.
    fn hand_off(&mut self, bounds: (u64, u64)) -> Result<()> {
        if self.bg.is_none() {
            self.bg = Some(Background::start(self.opts.zstd_level)?);
        }
        let Some(bg) = self.bg.as_mut() else {
            return Ok(());
        };
        let raw = std::mem::replace(&mut self.chunk.buf, std::mem::take(&mut bg.spare_raw));
        let comp = std::mem::take(&mut self.comp);
        let index = std::mem::take(&mut self.chunk.index);
        self.chunk.first_ns = None;
        self.chunk.bounds = None;
        let sent = bg
            .jobs
            .as_ref()
            .is_some_and(|j| j.send((raw, comp)).is_ok());
        if !sent {
            self.failed = true;
            return Err(Error::Io(std::io::Error::other(
                "the chunk-compressing thread stopped",
            )));
        }
        bg.in_flight = Some(InFlight { bounds, index });
        Ok(())
    }

    /// Writes the chunk the compressing thread holds, if any (waits for it).
    fn settle(&mut self) -> Result<()> {
        let Some(bg) = self.bg.as_mut() else {
            return Ok(());
        };
        let Some(f) = bg.in_flight.take() else {
            return Ok(());
        };
        let Ok(done) = bg.done.recv() else {
            self.failed = true;
            return Err(Error::Io(std::io::Error::other(
                "the chunk-compressing thread stopped",
            )));
        };
        let (raw, comp, crc, r) = done;
        if let Err(e) = r {
            self.failed = true;
            return Err(Error::Io(e));
        }
        let raw_len = raw.len() as u64;
        let mut raw = raw;
        raw.clear();
        bg.spare_raw = raw;
        let out = self.emit_chunk(f.bounds, raw_len, crc, "zstd", &comp, &f.index);
        self.comp = comp;
        out
    }

    /// Writes the message indexes of the chunk just written and records its index entry.
    #[allow(clippy::too_many_arguments)]
    fn finish_chunk_entry(
        &mut self,
        chunk_offset: u64,
        chunk_length: u64,
        bounds: (u64, u64),
        index: &[(u16, Vec<(u64, u64)>)],
        compression: u8,
        compressed_size: u64,
        uncompressed_size: u64,
    ) -> Result<()> {
        let base = self.pos;
        let first = self.index_channels.len();
        let (Ok(first32), Ok(count)) = (u32::try_from(first), u16::try_from(index.len())) else {
            return Err(Error::InvalidOption(
                "too many message indexes for one file (over 4 G)".into(),
            ));
        };
        let (index_length, count) = if self.opts.message_indexes {
            let mut b = std::mem::take(&mut self.rec);
            b.clear();
            message_index_records(
                &mut b,
                base,
                index,
                &mut self.index_channels,
                &mut self.index_positions,
            );
            let r = self.emit(&b);
            let index_length = b.len() as u64;
            self.rec = b;
            if let Err(e) = r {
                self.index_channels.truncate(first);
                self.index_positions.truncate(first);
                return Err(e);
            }
            (index_length, count)
        } else {
            // The chunk index's map stays empty: "no message indexing is available".
            (0, 0)
        };
        self.chunk_indexes.push(ChunkIndexRec {
            start: bounds.0,
            end: bounds.1,
            offset: chunk_offset,
            length: chunk_length,
            index_length,
            compressed_size,
            uncompressed_size,
            first: first32,
            count,
            compression,
        });
        self.summary.chunks += 1;
        self.note_messages(index, bounds);
        Ok(())
    }

    /// Writes `chunk` (read from another file with [`crate::SessionReader::chunks`]) as is,
    /// followed by message indexes computed from its decompressed messages (when
    /// [`WriterOptions::message_indexes`] is on, whatever the input had); statistics are
    /// updated from them. Every channel the chunk uses must be registered here under the
    /// same id with the same content ([`adopt_channels`](Self::adopt_channels)), else
    /// [`Error::ChannelConflict`]. The open chunk is left open: copies and normal writes may
    /// interleave (chunks may then overlap in time, which MCAP allows). Schema and Channel
    /// records inside the chunk are registered under their ids when new, and a conflicting
    /// one is [`Error::ChannelConflict`]. A chunk without messages is skipped.
    pub fn copy_chunk(&mut self, chunk: &Chunk<'_>) -> Result<()> {
        // Definitions inside the chunk reach every reader of the output: register them
        // (before the chunk, in the data section) or refuse a conflicting one.
        for sc in &chunk.inner_schemas {
            let data: Arc<[u8]> = Arc::from(sc.data.as_slice());
            self.add_schema_with_id(sc.id, &sc.name, &sc.encoding, &data)?;
        }
        for c in &chunk.inner_channels {
            self.add_channel_with_id(
                c.id,
                c.schema_id,
                &c.topic,
                &c.message_encoding,
                &c.metadata,
            )?;
        }
        let index = chunk.message_index();
        let Some(bounds) = chunk.message_bounds() else {
            return Ok(());
        };
        for (id, _) in index {
            let theirs = chunk.channel_entry(*id)?;
            let mine = self
                .channels
                .get(id)
                .ok_or_else(|| Error::ChannelConflict {
                    id: *id,
                    detail: format!(
                        "copied chunk uses channel id {id} ({}), not registered in the output",
                        theirs.1.topic
                    ),
                })?;
            let same_schema = if theirs.1.is_schemaless() {
                mine.schema_id == 0
            } else {
                self.schemas.get(&mine.schema_id).is_some_and(|s| {
                    s.name == theirs.1.schema_name
                        && s.encoding == theirs.1.schema_encoding
                        && s.data == theirs.1.schema_data
                })
            };
            if !same_schema
                || mine.topic != theirs.1.topic
                || mine.message_encoding != theirs.1.message_encoding
                || mine.metadata != theirs.1.metadata
            {
                return Err(Error::ChannelConflict {
                    id: *id,
                    detail: format!(
                        "copied chunk's channel id {id} ({}) differs from the output's ({})",
                        theirs.1.topic, mine.topic
                    ),
                });
            }
        }
        let h = chunk.header();
        let Some(compression) = compression_code(&h.compression) else {
            return Err(Error::UnsupportedCompression {
                offset: chunk.offset(),
                compression: h.compression.clone(),
            });
        };
        let offset = self.pos;
        self.emit(chunk.record())?;
        self.finish_chunk_entry(
            offset,
            chunk.record().len() as u64,
            bounds,
            index,
            compression,
            h.compressed_size,
            h.uncompressed_size,
        )
    }

    /// Writes a Metadata record (closes the open chunk first).
    pub fn write_metadata(&mut self, name: &str, fields: &BTreeMap<String, String>) -> Result<()> {
        self.close_chunk()?;
        self.settle()?;
        let offset = self.pos;
        self.emit_with(|b| {
            let at = begin(b, op::METADATA);
            put_str(b, name)?;
            put_str_map(b, fields)?;
            end(b, at);
            Ok(())
        })?;
        self.metadata_indexes.push(MetadataIndexRec {
            offset,
            length: self.pos - offset,
            name: name.to_string(),
        });
        self.summary.metadata += 1;
        Ok(())
    }

    /// Writes an Attachment record with its CRC (closes the open chunk first).
    pub fn write_attachment(
        &mut self,
        name: &str,
        media_type: &str,
        log_time_ns: u64,
        create_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        self.close_chunk()?;
        self.settle()?;
        let offset = self.pos;
        let mut head = Vec::with_capacity(64 + name.len() + media_type.len());
        let at = begin(&mut head, op::ATTACHMENT);
        put_u64(&mut head, log_time_ns);
        put_u64(&mut head, create_time_ns);
        put_str(&mut head, name)?;
        put_str(&mut head, media_type)?;
        put_u64(&mut head, data.len() as u64);
        let body_len = (head.len() - at + data.len() + 4) as u64;
        head[at - 8..at].copy_from_slice(&body_len.to_le_bytes());
        let mut h = crc32fast::Hasher::new();
        h.update(&head[at..]);
        h.update(data);
        let crc = h.finalize().to_le_bytes();
        self.emit(&head)?;
        self.emit(data)?;
        self.emit(&crc)?;
        self.attachment_indexes.push(AttachmentIndexRec {
            offset,
            length: self.pos - offset,
            log_time: log_time_ns,
            create_time: create_time_ns,
            data_size: data.len() as u64,
            name: name.to_string(),
            media_type: media_type.to_string(),
        });
        self.summary.attachments += 1;
        Ok(())
    }

    /// Closes the open chunk and flushes the stream: everything so far is readable by a
    /// scanning reader even if the process dies now.
    pub fn flush(&mut self) -> Result<()> {
        self.close_chunk()?;
        self.settle()?;
        self.w.flush()?;
        Ok(())
    }

    /// What has been written so far (the open chunk's messages not yet counted).
    pub fn summary(&self) -> &CoreSummary {
        &self.summary
    }

    /// Closes the open chunk, writes Data End, the summary, the footer and the closing
    /// magic, flushes, and returns the stream with what was written.
    pub fn finish(mut self) -> Result<(W, CoreSummary)> {
        self.close_chunk()?;
        // Before the data-section CRC is taken.
        self.settle()?;
        let data_crc = std::mem::take(&mut self.data_crc).finalize();
        let mut b = Vec::new();
        let at = begin(&mut b, op::DATA_END);
        put_u32(&mut b, data_crc);
        end(&mut b, at);
        self.emit(&b)?;
        let start = self.pos;
        // The summary goes out in pieces of ~64 KiB (its CRC taken as it goes): a day-long
        // fuse's chunk indexes alone are ~16 MB, which built whole (and grown by doubling)
        // was the largest allocation of the run.
        let mut out = SummaryOut {
            buf: Vec::with_capacity(SUMMARY_PIECE + 4096),
            flushed: 0,
            crc: crc32fast::Hasher::new(),
        };
        let mut groups: Vec<(u8, u64, u64)> = Vec::new();
        let group = |groups: &mut Vec<(u8, u64, u64)>, out: &SummaryOut, opcode: u8, from: u64| {
            if out.len() > from {
                groups.push((opcode, start + from, out.len() - from));
            }
        };
        let g = out.len();
        for (id, sc) in &self.schemas {
            schema_record(&mut out.buf, *id, sc)?;
        }
        group(&mut groups, &out, op::SCHEMA, g);
        let g = out.len();
        for (id, c) in &self.channels {
            channel_record(&mut out.buf, *id, c)?;
        }
        group(&mut groups, &out, op::CHANNEL, g);
        let g = out.len();
        {
            let s = &mut out.buf;
            let st = &self.summary;
            let (t0, t1) = st.time_range_ns.unwrap_or((0, 0));
            let at = begin(s, op::STATISTICS);
            put_u64(s, st.messages);
            put_u16(s, self.schemas.len() as u16);
            put_u32(s, self.channels.len() as u32);
            put_u32(s, st.attachments as u32);
            put_u32(s, st.metadata as u32);
            put_u32(s, st.chunks as u32);
            put_u64(s, t0);
            put_u64(s, t1);
            put_u16_u64_map(s, st.channel_message_counts.iter());
            end(s, at);
        }
        out.piece(&mut self)?;
        group(&mut groups, &out, op::STATISTICS, g);
        let g = out.len();
        for i in 0..self.chunk_indexes.len() {
            let ci = &self.chunk_indexes[i];
            let s = &mut out.buf;
            let at = begin(s, op::CHUNK_INDEX);
            put_u64(s, ci.start);
            put_u64(s, ci.end);
            put_u64(s, ci.offset);
            put_u64(s, ci.length);
            let range = ci.first as usize..ci.first as usize + usize::from(ci.count);
            put_u16_u64_map(
                s,
                self.index_channels[range.clone()]
                    .iter()
                    .zip(&self.index_positions[range]),
            );
            put_u64(s, ci.index_length);
            put_str(s, COMPRESSIONS[usize::from(ci.compression)])?;
            put_u64(s, ci.compressed_size);
            put_u64(s, ci.uncompressed_size);
            end(s, at);
            out.piece(&mut self)?;
        }
        group(&mut groups, &out, op::CHUNK_INDEX, g);
        let g = out.len();
        for ai in &self.attachment_indexes {
            let s = &mut out.buf;
            let at = begin(s, op::ATTACHMENT_INDEX);
            put_u64(s, ai.offset);
            put_u64(s, ai.length);
            put_u64(s, ai.log_time);
            put_u64(s, ai.create_time);
            put_u64(s, ai.data_size);
            put_str(s, &ai.name)?;
            put_str(s, &ai.media_type)?;
            end(s, at);
        }
        group(&mut groups, &out, op::ATTACHMENT_INDEX, g);
        let g = out.len();
        for mi in &self.metadata_indexes {
            let s = &mut out.buf;
            let at = begin(s, op::METADATA_INDEX);
            put_u64(s, mi.offset);
            put_u64(s, mi.length);
            put_str(s, &mi.name)?;
            end(s, at);
        }
        group(&mut groups, &out, op::METADATA_INDEX, g);
        let summary_offset_start = start + out.len();
        let s = &mut out.buf;
        for (opcode, gs, gl) in groups {
            let at = begin(s, op::SUMMARY_OFFSET);
            s.push(opcode);
            put_u64(s, gs);
            put_u64(s, gl);
            end(s, at);
        }
        // The summary CRC covers the footer's opcode, length and both offsets.
        s.push(op::FOOTER);
        put_u64(s, 20);
        put_u64(s, start);
        put_u64(s, summary_offset_start);
        out.crc.update(&out.buf);
        let summary_crc = out.crc.finalize();
        put_u32(&mut out.buf, summary_crc);
        out.buf.extend_from_slice(MAGIC);
        self.emit(&out.buf)?;
        self.w.flush()?;
        Ok((self.w, self.summary))
    }
}
