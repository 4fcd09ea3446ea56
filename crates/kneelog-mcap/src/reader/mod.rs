//! Session reader: pread over a `File`, memory bounded by about one chunk.
//!
//! Opening reads the header, the footer and the summary. When the summary is complete (its
//! statistics agree with the schema, channel, chunk, metadata and attachment records it
//! lists) the file is read through the chunk indexes; otherwise (no summary, a crashed
//! recording, a summary without repeated channels) one linear scan of the data section
//! builds the same index in memory. Either way messages are read block by block (a block
//! is a chunk, or a run of un-chunked message records of at most 1 MiB), merged in
//! log-time order.
//!
//! Modules by job: `summary` reads the summary section, `fallback` is the linear scan
//! that replaces it, `messages` merges blocks into log-time order, `chunks` hands out
//! whole chunks for verbatim copies.

pub(crate) mod chunks;
mod fallback;
pub(crate) mod messages;
mod summary;

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use serde::Serialize;

use crate::channel::{self, ChannelEntry, ChannelSpec, SchemaEntry};
use crate::chunk;
use crate::error::{Error, Result};
use crate::io::ReadAt;
use crate::parse::{self, MAGIC, op};
use crate::walk;

/// How the reader found the file's structure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ReadMode {
    /// From a complete summary section (chunk indexes, repeated schemas and channels).
    Indexed,
    /// From a linear scan of the data section (no or incomplete summary).
    Scanned,
}

/// Options of [`SessionReader::open_with`].
#[derive(Debug, Clone)]
pub struct OpenOptions {
    /// Fail with [`Error::Truncated`] when the file ends inside a record, and with the
    /// chunk's error when a chunk is damaged. When false (the default) the reader keeps
    /// every complete record before the cut and reports the cut in
    /// [`SessionReader::truncated_at`] (that is how a crashed recording reads), and steps
    /// over a damaged chunk or region with a note ([`SessionReader::notes`]), keeping every
    /// intact chunk.
    pub strict: bool,
    /// Check chunk, attachment and summary CRCs (default true).
    pub verify_crc: bool,
    /// Largest record the reader will allocate (default 1 GiB).
    pub max_record_bytes: u64,
    /// Largest decompressed chunk (default 64 MiB, the scanner's cap): a chunk claiming more
    /// is refused unread, and decompression stops at what the chunk claims, so a lying
    /// header or a decompression bomb cannot make the reader allocate more.
    pub max_chunk_bytes: u64,
}

impl Default for OpenOptions {
    fn default() -> Self {
        Self {
            strict: false,
            verify_crc: true,
            max_record_bytes: 1 << 30,
            max_chunk_bytes: chunk::DEFAULT_MAX_CHUNK_BYTES,
        }
    }
}

/// An attachment's header (the data is read on demand).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct AttachmentInfo {
    /// Attachment name.
    pub name: String,
    /// Media type.
    pub media_type: String,
    /// Log time, ns.
    pub log_time_ns: u64,
    /// Create time, ns.
    pub create_time_ns: u64,
    /// Data size, bytes.
    pub size: u64,
    /// File offset of the attachment record.
    pub offset: u64,
    /// Length of the attachment record, bytes (opcode and length prefix included).
    pub length: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BlockKind {
    Chunk,
    Raw,
}

#[derive(Debug, Clone)]
struct Block {
    start_ns: u64,
    end_ns: u64,
    offset: u64,
    length: u64,
    kind: BlockKind,
    /// Channels present, when known (message indexes or the scan); `None` = unknown.
    channels: Option<Vec<u16>>,
    /// Bytes of Message Index records right after the chunk (0: none known).
    index_len: u64,
    /// Bytes of the chunk's records once decompressed, as its header or index says (a raw
    /// block: its length).
    uncompressed: u64,
}

/// What a block costs in the file, for [`SessionReader::info`]'s bytes per channel.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BlockCost {
    /// Bytes of the block's record (a chunk's compressed records and header) in the file.
    pub(crate) stored: u64,
    /// Bytes of its records uncompressed.
    pub(crate) uncompressed: u64,
    /// Message Index records follow it.
    pub(crate) indexed: bool,
}

#[derive(Debug, Clone)]
struct MetadataEntry {
    offset: u64,
    length: u64,
    name: String,
}

/// Reads a session (or any valid MCAP) from a file.
#[derive(Debug)]
pub struct SessionReader {
    file: File,
    len: u64,
    opts: OpenOptions,
    mode: ReadMode,
    profile: String,
    library: String,
    pub(crate) schemas: BTreeMap<u16, SchemaEntry>,
    pub(crate) channels: BTreeMap<u16, ChannelEntry>,
    blocks: Vec<Block>,
    metadata: Vec<MetadataEntry>,
    attachments: Vec<AttachmentInfo>,
    truncated_at: Option<u64>,
    chunk_count: u64,
    summary_message_count: Option<u64>,
    notes: Vec<String>,
    /// Chunks found damaged while reading (by file offset), skipped with a note.
    skipped: std::sync::Mutex<BTreeMap<u64, String>>,
}

const RAW_RUN_LIMIT: u64 = 1 << 20;

impl SessionReader {
    /// Opens `path` with default [`OpenOptions`].
    pub fn open(path: &Path) -> Result<Self> {
        Self::open_with(path, OpenOptions::default())
    }

    /// Opens `path`: reads header, footer and summary, or scans the data section when the
    /// summary is missing or incomplete.
    pub fn open_with(path: &Path, opts: OpenOptions) -> Result<Self> {
        let file = File::open(path).map_err(|source| Error::Open {
            path: path.to_path_buf(),
            source,
        })?;
        let len = file.metadata()?.len();
        let mut r = Self {
            file,
            len,
            opts,
            mode: ReadMode::Scanned,
            profile: String::new(),
            library: String::new(),
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            blocks: Vec::new(),
            metadata: Vec::new(),
            attachments: Vec::new(),
            truncated_at: None,
            chunk_count: 0,
            summary_message_count: None,
            notes: Vec::new(),
            skipped: std::sync::Mutex::new(BTreeMap::new()),
        };
        r.load()?;
        Ok(r)
    }

    fn read_at(&self, offset: u64, len: u64, what: &str) -> Result<Vec<u8>> {
        if len > self.opts.max_record_bytes {
            return Err(Error::TooLarge {
                offset,
                len,
                limit: self.opts.max_record_bytes,
            });
        }
        if offset.checked_add(len).is_none_or(|e| e > self.len) {
            return Err(Error::Truncated {
                offset,
                what: format!(
                    "{what} of {len} bytes runs past the end of the file ({} bytes)",
                    self.len
                ),
            });
        }
        let mut v = Vec::new();
        v.try_reserve_exact(len as usize)
            .map_err(|_| Error::TooLarge {
                offset,
                len,
                limit: self.opts.max_record_bytes,
            })?;
        v.resize(len as usize, 0);
        self.file.read_exact_at(&mut v, offset)?;
        Ok(v)
    }

    fn load(&mut self) -> Result<()> {
        if self.len < 8 {
            let head = self.read_at(0, self.len, "magic")?;
            return Err(if head.is_empty() || !MAGIC.starts_with(&head) {
                Error::BadMagic { offset: 0 }
            } else {
                Error::Truncated {
                    offset: 0,
                    what: "file shorter than the MCAP magic".into(),
                }
            });
        }
        let magic = self.read_at(0, 8, "magic")?;
        if magic != MAGIC {
            return Err(Error::BadMagic { offset: 0 });
        }
        // Header record.
        if self.len < 17 {
            return self.truncate(8, "header record");
        }
        let hh = self.read_at(8, 9, "header record")?;
        let (_, hlen) = walk::prefix(&hh);
        if hh[0] != op::HEADER {
            return Err(Error::Malformed {
                offset: 8,
                what: "header",
                detail: format!("first record has opcode {:#04x}, not the header", hh[0]),
            });
        }
        if 17u64.saturating_add(hlen) > self.len {
            return self.truncate(8, "header record");
        }
        let hb = self.read_at(17, hlen, "header record")?;
        let h = parse::header(&hb, 8)?;
        self.profile = h.profile;
        self.library = h.library;

        // Footer: 8-byte magic at the end, the 29-byte footer record before it.
        let mut data_end = self.len;
        let mut footer = None;
        let min_len = 8 + 9 + hlen + 29 + 8;
        if self.len >= min_len {
            let tail = self.read_at(self.len - 37, 37, "footer")?;
            if &tail[29..] == MAGIC && walk::prefix(&tail) == (op::FOOTER, 20) {
                let foff = self.len - 37;
                let f = parse::footer(&tail[9..29], foff)?;
                data_end = foff;
                footer = Some((foff, f, tail));
            }
        }
        let mut complete = false;
        if let Some((foff, f, tail)) = &footer
            && f.summary_start != 0
        {
            match self.load_summary(*foff, f, tail, 8 + 9 + hlen) {
                Ok(c) => {
                    complete = c;
                    data_end = f.summary_start;
                }
                // Every record of the data section is still there: a linear scan reads
                // them all, so a damaged index does not cost the file.
                Err(e) if !self.opts.strict => {
                    self.notes.push(format!(
                        "the summary or footer is damaged ({e}); read by a linear scan of the data section"
                    ));
                    self.summary_message_count = None;
                    data_end = *foff;
                }
                Err(e) => return Err(e),
            }
        }
        if complete {
            self.mode = ReadMode::Indexed;
        } else {
            self.reset_index();
            self.scan(8 + 9 + hlen, data_end)?;
            self.mode = ReadMode::Scanned;
        }
        self.blocks.sort_by_key(|b| (b.start_ns, b.offset));
        self.metadata.sort_by_key(|m| m.offset);
        self.attachments.sort_by_key(|a| a.offset);
        Ok(())
    }

    fn truncate(&mut self, offset: u64, what: &str) -> Result<()> {
        Err(Error::Truncated {
            offset,
            what: what.to_string(),
        })
    }

    fn reset_index(&mut self) {
        self.schemas.clear();
        self.channels.clear();
        self.blocks.clear();
        self.metadata.clear();
        self.attachments.clear();
        self.chunk_count = 0;
    }

    fn add_schema(&mut self, s: parse::Schema) {
        self.schemas
            .entry(s.id)
            .or_insert_with(|| SchemaEntry::new(s));
    }

    fn add_channel(&mut self, c: parse::Channel, offset: u64) -> Result<()> {
        if self.channels.contains_key(&c.id) {
            return Ok(());
        }
        let spec = channel::resolve(&c, &self.schemas).ok_or_else(|| Error::Malformed {
            offset,
            what: "channel",
            detail: format!(
                "channel {} ({}) references unknown schema id {}",
                c.id, c.topic, c.schema_id
            ),
        })?;
        self.channels.insert(
            c.id,
            ChannelEntry {
                spec: Arc::new(spec),
                schema_id: c.schema_id,
            },
        );
        Ok(())
    }

    /// Repairs made to open the file (a damaged summary read past by a linear scan, a
    /// damaged region stepped over) and the damaged chunks skipped by the reads so far
    /// ([`skipped`](Self::skipped)), for callers to print as warnings; empty for an
    /// undamaged file.
    pub fn notes(&self) -> Vec<String> {
        let mut v = self.notes.clone();
        v.extend(self.skipped());
        v
    }

    /// The damaged chunks that reads so far skipped (one note each, in file order): a chunk
    /// that does not decompress or fails its CRC costs its own messages only, unless the
    /// reader is [`strict`](OpenOptions::strict).
    pub fn skipped(&self) -> Vec<String> {
        self.skipped
            .lock()
            .map(|m| m.values().cloned().collect())
            .unwrap_or_default()
    }

    /// Whether an error reading the block at `offset` is damage to step over (noted), not
    /// a failure: only in a lenient reader, and never for I/O errors.
    pub(crate) fn skip_damaged(&self, offset: u64, e: &Error) -> bool {
        if self.opts.strict || matches!(e, Error::Io(_) | Error::Open { .. }) {
            return false;
        }
        if let Ok(mut m) = self.skipped.lock() {
            m.entry(offset).or_insert_with(|| {
                format!("chunk at offset {offset} is damaged and skipped (its messages are lost; `kneelog recover` keeps the rest): {e}")
            });
        }
        true
    }

    /// Every block's cost, by file offset (what [`RawMessage::offset`] names).
    ///
    /// [`RawMessage::offset`]: crate::RawMessage::offset
    pub(crate) fn block_costs(&self) -> BTreeMap<u64, BlockCost> {
        self.blocks
            .iter()
            .map(|b| {
                let uncompressed = match b.kind {
                    BlockKind::Chunk => b.uncompressed,
                    BlockKind::Raw => b.length,
                };
                let cost = BlockCost {
                    stored: b.length,
                    uncompressed,
                    indexed: b.index_len > 0,
                };
                (b.offset, cost)
            })
            .collect()
    }

    /// How the structure was found (indexed summary or linear scan).
    pub fn mode(&self) -> ReadMode {
        self.mode
    }

    /// Where the file was cut, when it ends inside a record (a crashed recording); every
    /// complete record before that offset is readable.
    pub fn truncated_at(&self) -> Option<u64> {
        self.truncated_at
    }

    /// The header's `library` string.
    pub fn library(&self) -> &str {
        &self.library
    }

    /// The header's `profile` string.
    pub fn profile(&self) -> &str {
        &self.profile
    }

    /// Number of chunks in the file.
    pub fn chunk_count(&self) -> u64 {
        self.chunk_count
    }

    /// File size, bytes.
    pub fn file_len(&self) -> u64 {
        self.len
    }

    /// First and last log time of the messages, ns, from the chunk index (no chunk is
    /// read): what a reader plans by before it streams the file.
    pub fn log_time_range(&self) -> Option<(u64, u64)> {
        let start = self.blocks.iter().map(|b| b.start_ns).min()?;
        let end = self.blocks.iter().map(|b| b.end_ns).max()?;
        Some((start, end))
    }

    /// Message count the summary's statistics claim, when there is one.
    pub fn summary_message_count(&self) -> Option<u64> {
        self.summary_message_count
    }

    /// Every channel, by channel id.
    pub fn channels(&self) -> Vec<Arc<ChannelSpec>> {
        self.channels.values().map(|c| c.spec.clone()).collect()
    }

    /// Every channel with its id and schema id (0 = schemaless).
    pub fn channel_ids(&self) -> Vec<(u16, u16, Arc<ChannelSpec>)> {
        self.channels
            .iter()
            .map(|(id, c)| (*id, c.schema_id, c.spec.clone()))
            .collect()
    }

    /// The channel carrying `topic` (the first by id when several do).
    pub fn channel(&self, topic: &str) -> Option<Arc<ChannelSpec>> {
        self.channels
            .values()
            .find(|c| c.spec.topic == topic)
            .map(|c| c.spec.clone())
    }

    /// Every attachment's header, in file order.
    pub fn attachments(&self) -> &[AttachmentInfo] {
        &self.attachments
    }

    /// Reads one attachment's data (CRC checked unless disabled).
    pub fn attachment_data(&self, a: &AttachmentInfo) -> Result<Vec<u8>> {
        let rec = self.read_at(a.offset, a.length, "attachment")?;
        if rec.first() != Some(&op::ATTACHMENT) || rec.len() < 9 {
            return Err(Error::Malformed {
                offset: a.offset,
                what: "attachment",
                detail: "index does not point at an attachment record".into(),
            });
        }
        let body = &rec[9..];
        let h = parse::attachment_header(body, a.offset)?;
        let Some(end) = h.data_end(body.len() as u64) else {
            return Err(Error::Malformed {
                offset: a.offset,
                what: "attachment",
                detail: "data does not fit the record".into(),
            });
        };
        let end = end as usize;
        let stored = parse::crc_at(body, end);
        if self.opts.verify_crc && stored != 0 {
            let computed = crc32fast::hash(&body[..end]);
            if computed != stored {
                return Err(Error::Crc {
                    offset: a.offset,
                    what: "attachment",
                    stored,
                    computed,
                });
            }
        }
        Ok(body[h.data_pos..end].to_vec())
    }

    /// Every Metadata record, in file order.
    pub fn metadata(&self) -> Result<Vec<(String, BTreeMap<String, String>)>> {
        let mut out = Vec::with_capacity(self.metadata.len());
        for m in &self.metadata {
            let rec = self.read_at(m.offset, m.length, "metadata")?;
            if rec.first() != Some(&op::METADATA) || rec.len() < 9 {
                return Err(Error::Malformed {
                    offset: m.offset,
                    what: "metadata",
                    detail: "index does not point at a metadata record".into(),
                });
            }
            let md = parse::metadata(&rec[9..], m.offset)?;
            out.push((md.name, md.metadata));
        }
        Ok(out)
    }

    /// Names of the Metadata records, in file order (no record is read).
    pub fn metadata_names(&self) -> Vec<String> {
        self.metadata.iter().map(|m| m.name.clone()).collect()
    }

    /// The first Metadata record called `name`.
    pub fn metadata_record(&self, name: &str) -> Result<Option<BTreeMap<String, String>>> {
        let Some(m) = self.metadata.iter().find(|m| m.name == name) else {
            return Ok(None);
        };
        let rec = self.read_at(m.offset, m.length, "metadata")?;
        if rec.first() != Some(&op::METADATA) || rec.len() < 9 {
            return Err(Error::Malformed {
                offset: m.offset,
                what: "metadata",
                detail: "index does not point at a metadata record".into(),
            });
        }
        Ok(Some(parse::metadata(&rec[9..], m.offset)?.metadata))
    }
}

/// Decompresses one chunk with the reader's policy: the header is enforced, the chunk cap
/// is the smaller of the chunk and record limits.
fn decompress_chunk(
    r: &SessionReader,
    body: &[u8],
    ch: &parse::ChunkHeader,
    offset: u64,
    out: &mut Vec<u8>,
) -> Result<()> {
    let src = chunk::records(body, ch, offset)?;
    let policy = chunk::Policy {
        cap: r.opts.max_chunk_bytes.min(r.opts.max_record_bytes),
        verify_crc: r.opts.verify_crc,
        repair: false,
    };
    chunk::decompress(src, &ch.head, &policy, offset, out, &mut Vec::new())
}

/// A message inside decompressed chunk records: its header and where its data lies.
struct MsgRef {
    log_time: u64,
    publish_time: u64,
    sequence: u32,
    channel_id: u16,
    start: usize,
    end: usize,
}

impl MsgRef {
    /// The message whose record body (`body_len` bytes) starts at `pos` of the records.
    fn new(h: &parse::MessageHeader, pos: usize, body_len: usize) -> Self {
        Self {
            log_time: h.log_time,
            publish_time: h.publish_time,
            sequence: h.sequence,
            channel_id: h.channel_id,
            start: pos + parse::MESSAGE_HEADER_LEN,
            end: pos + body_len,
        }
    }
}
