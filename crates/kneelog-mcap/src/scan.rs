//! A damage-tolerant linear walk over an MCAP file, the common ground of `doctor` and
//! `recover`.
//!
//! Unlike [`SessionReader`](crate::SessionReader), which stops at the first bad record, the
//! [`Scanner`] reports a damaged region and resynchronises on the next record that checks
//! out (known opcode, a length that fits, a body that parses, and the record after it lining
//! up too, or a chunk whose CRC matches), so everything after a bit flip or a hole is still
//! seen. Memory is bounded by [`ScanOptions::max_record_bytes`]: no allocation is ever sized
//! from a length field before that length has been checked against the file size and the
//! cap, and decompression grows its buffer with the real output only (zstd's window is
//! capped too).

use std::fs::File;
use std::path::Path;

use crate::chunk;
use crate::error::{Error, Result};
pub use crate::io::ReadAt;
use crate::parse::{self, MAGIC, Parsed, Tail, op};
use crate::walk::{self, WINDOW, Window};

/// Options of [`Scanner`].
#[derive(Debug, Clone)]
pub struct ScanOptions {
    /// Largest record, or decompressed chunk, that is read into memory (default 64 MiB);
    /// larger records are reported as [`ScanEvent::Oversized`] and skipped unread.
    pub max_record_bytes: u64,
    /// Check chunk CRCs (default true). A chunk whose CRC fails is reported as damaged.
    pub verify_crc: bool,
}

/// Largest decompressed chunk any reader accepts by default (the scanner's record cap too).
pub const DEFAULT_MAX_CHUNK_BYTES: u64 = chunk::DEFAULT_MAX_CHUNK_BYTES;

impl Default for ScanOptions {
    fn default() -> Self {
        Self {
            max_record_bytes: DEFAULT_MAX_CHUNK_BYTES,
            verify_crc: true,
        }
    }
}

pub use crate::parse::ChunkHead;

/// One thing the scanner found, in file order. Borrowed bodies live until the next call.
#[derive(Debug)]
pub enum ScanEvent<'a> {
    /// The leading magic (`ok` false: the file does not start with it; the scan goes on).
    Magic {
        /// Whether the 8 bytes matched.
        ok: bool,
    },
    /// A record other than a chunk (opcode and body as stored).
    Record {
        /// File offset of the record (its opcode byte).
        offset: u64,
        /// Opcode.
        opcode: u8,
        /// Body (after the 9-byte opcode and length prefix).
        body: &'a [u8],
    },
    /// A chunk record whose header parses.
    Chunk {
        /// File offset of the record.
        offset: u64,
        /// Record length, prefix included.
        length: u64,
        /// Its header.
        head: ChunkHead,
        /// The decompressed, CRC-checked records, or why they could not be had.
        records: std::result::Result<&'a [u8], Error>,
        /// Repairs made to read it (a header field that disagreed with the data).
        notes: Vec<String>,
    },
    /// A record too large to read under the cap; skipped without reading.
    Oversized {
        /// File offset of the record.
        offset: u64,
        /// Opcode.
        opcode: u8,
        /// Record length, prefix included.
        length: u64,
    },
    /// Bytes that are not (or not all of) a usable record.
    Damaged {
        /// First damaged byte.
        start: u64,
        /// One past the last damaged byte (where the scan resumed).
        end: u64,
        /// Why.
        reason: String,
    },
    /// The trailing magic, after the footer.
    TrailingMagic {
        /// File offset.
        offset: u64,
    },
}

/// What the scan cost and found, for reports.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct ScanStats {
    /// Largest buffer the scanner held (compressed record + decompressed records), bytes.
    pub max_buffer_bytes: u64,
    /// Records seen (chunks included, not their inner records).
    pub records: u64,
    /// Bytes in damaged regions.
    pub damaged_bytes: u64,
    /// Resynchronisations performed.
    pub resyncs: u64,
}

/// Opcodes a resynchronisation accepts (the header only at its own place).
const KNOWN: [u8; 14] = [
    op::FOOTER,
    op::SCHEMA,
    op::CHANNEL,
    op::MESSAGE,
    op::CHUNK,
    MESSAGE_INDEX,
    op::CHUNK_INDEX,
    op::ATTACHMENT,
    op::ATTACHMENT_INDEX,
    op::STATISTICS,
    op::METADATA,
    op::METADATA_INDEX,
    SUMMARY_OFFSET,
    op::DATA_END,
];

/// Message index record opcode.
pub const MESSAGE_INDEX: u8 = op::MESSAGE_INDEX;
/// Summary offset record opcode.
pub const SUMMARY_OFFSET: u8 = op::SUMMARY_OFFSET;

/// Bytes read to validate a candidate record during resynchronisation.
const PROBE: u64 = 4096;

/// The damage-tolerant walker; see the module documentation.
pub struct Scanner<R: ReadAt> {
    src: R,
    len: u64,
    /// End of the record area: the file length, less the trailing magic when present.
    end: u64,
    pos: u64,
    started: bool,
    opts: ScanOptions,
    win: Window,
    rec: Vec<u8>,
    out: Vec<u8>,
    stats: ScanStats,
    pending: Option<(u64, u64, String)>,
    /// Repair chunk headers that disagree with their data (doctor, recover); when false the
    /// header is enforced, so a chunk claiming more than the cap is refused unread.
    repair: bool,
}

impl Scanner<File> {
    /// Opens `path` for scanning.
    pub fn open(path: &Path, opts: ScanOptions) -> Result<Self> {
        let f = File::open(path).map_err(|source| Error::Open {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(Self::new(f, opts))
    }
}

impl<R: ReadAt> Scanner<R> {
    /// A scanner over any positioned source.
    pub fn new(src: R, opts: ScanOptions) -> Self {
        let len = src.size();
        let mut s = Self {
            src,
            len,
            end: len,
            pos: 0,
            started: false,
            opts,
            win: Window::default(),
            rec: Vec::new(),
            out: Vec::new(),
            stats: ScanStats::default(),
            pending: None,
            repair: true,
        };
        if len >= 16 {
            let mut tail = [0u8; 8];
            if s.src.read_exact_at(&mut tail, len - 8).is_ok() && &tail == MAGIC {
                s.end = len - 8;
            }
        }
        s
    }

    /// File size, bytes.
    pub fn file_len(&self) -> u64 {
        self.len
    }

    /// Enforces chunk headers instead of repairing them (the session reader's policy): a
    /// chunk claiming more than the cap is refused unread, one whose data disagrees with
    /// its header is damaged.
    pub(crate) fn enforce_headers(mut self) -> Self {
        self.repair = false;
        self
    }

    /// Offset of the next record to be read.
    pub fn position(&self) -> u64 {
        self.pos
    }

    /// Costs and counts so far.
    pub fn stats(&self) -> &ScanStats {
        &self.stats
    }

    /// The chunk header at `offset` and the record length it declares, when a chunk record
    /// starts there whose header parses (also a cut or damaged one).
    pub fn chunk_head_at(&mut self, offset: u64) -> Option<(ChunkHead, u64)> {
        let (o, l) = self.header_at(offset)?;
        if o != op::CHUNK {
            return None;
        }
        let n = l.min(PROBE).min(self.len - offset - 9);
        let h = parse::chunk_header(self.peek(offset + 9, n).ok()?, offset).ok()?;
        Some((h.head, l.saturating_add(9)))
    }

    fn note_buffers(&mut self) {
        let held = (self.win.capacity() + self.rec.capacity() + self.out.capacity()) as u64;
        self.stats.max_buffer_bytes = self.stats.max_buffer_bytes.max(held);
    }

    /// `len` bytes at `off` through the read-ahead window.
    fn peek(&mut self, off: u64, len: u64) -> Result<&[u8]> {
        if self.win.fill(&self.src, self.len, off, len)? {
            self.note_buffers();
        }
        Ok(self.win.slice(off, len))
    }

    /// Opcode and body length at `p`, when a whole header fits before the record area end.
    fn header_at(&mut self, p: u64) -> Option<(u8, u64)> {
        if self.end.saturating_sub(p) < 9 {
            return None;
        }
        let h = self.peek(p, 9).ok()?;
        Some(walk::prefix(h))
    }

    /// True when a record could start at `p`: known opcode (or the end of the area) and a
    /// length that fits.
    fn lines_up(&mut self, p: u64) -> bool {
        if p == self.end {
            return true;
        }
        match self.header_at(p) {
            Some((o, l)) => {
                KNOWN.contains(&o) && l.checked_add(9).is_some_and(|t| t <= self.end - p)
            }
            None => false,
        }
    }

    /// Structural check of a record body (from its first `PROBE` bytes for large records).
    fn body_checks_out(&mut self, p: u64, opcode: u8, l: u64) -> bool {
        let n = l.min(PROBE);
        let Ok(b) = self.peek(p + 9, n) else {
            return false;
        };
        let full = n == l;
        match opcode {
            op::CHUNK => match parse::record(op::CHUNK, b, p, Tail::Lenient) {
                Ok(Parsed::Chunk(h)) => {
                    matches!(h.head.compression.as_str(), "" | "zstd" | "lz4")
                        && (h.records_pos as u64).checked_add(h.head.compressed_size) == Some(l)
                        && h.head.message_start_time <= h.head.message_end_time
                }
                _ => false,
            },
            MESSAGE_INDEX => {
                // The entries may run past the probe: only their declared length is checked.
                let mut c = parse::Cur::new(b, p, "message index");
                c.u16()
                    .and_then(|_| c.u32())
                    .is_ok_and(|n| n.is_multiple_of(16) && u64::from(n) + 6 == l)
            }
            op::MESSAGE => l >= parse::MESSAGE_HEADER_LEN as u64,
            op::DATA_END => l == 4,
            op::FOOTER => l == 20,
            op::ATTACHMENT => parse::attachment_header(b, p).is_ok_and(|h| {
                (h.data_pos as u64)
                    .checked_add(h.data_len)
                    .and_then(|x| x.checked_add(4))
                    == Some(l)
            }),
            _ if !full => false,
            op::SCHEMA
            | op::CHANNEL
            | op::METADATA
            | op::CHUNK_INDEX
            | op::ATTACHMENT_INDEX
            | op::STATISTICS
            | op::METADATA_INDEX => parse::record(opcode, b, p, Tail::Lenient).is_ok(),
            SUMMARY_OFFSET => l >= 17,
            _ => false,
        }
    }

    /// First offset in `(from, limit)` where a record checks out and the next one lines up.
    fn resync(&mut self, from: u64, limit: u64) -> Option<u64> {
        self.stats.resyncs += 1;
        let limit = limit.min(self.end);
        let mut p = from;
        while p < limit {
            // Fast reject on the opcode byte through the window.
            let Ok(b) = self.peek(p, 1) else {
                return None;
            };
            if KNOWN.contains(&b[0])
                && let Some((o, l)) = self.header_at(p)
                && l.checked_add(9).is_some_and(|t| t <= self.end - p)
                && self.body_checks_out(p, o, l)
                && self.lines_up(p + 9 + l)
            {
                return Some(p);
            }
            p += 1;
        }
        None
    }

    /// Reads the whole record at `p` (length `total`, prefix included) into `self.rec`.
    fn load_record(&mut self, p: u64, total: u64) -> Result<()> {
        self.rec.clear();
        self.rec
            .try_reserve_exact(total as usize)
            .map_err(|_| Error::TooLarge {
                offset: p,
                len: total,
                limit: self.opts.max_record_bytes,
            })?;
        self.rec.resize(total as usize, 0);
        self.src.read_exact_at(&mut self.rec, p)?;
        self.note_buffers();
        Ok(())
    }

    /// Emits the damaged region `[start, end)` and continues there.
    fn damaged(&mut self, start: u64, end: u64, reason: String) -> ScanEvent<'_> {
        self.stats.damaged_bytes += end - start;
        self.pos = end;
        ScanEvent::Damaged { start, end, reason }
    }

    /// Skips from `start` to the next record that checks out (or the end).
    fn skip_to_next(&mut self, start: u64, reason: String) -> ScanEvent<'_> {
        let to = self.resync(start + 1, self.end).unwrap_or(self.len);
        self.damaged(start, to, reason)
    }

    /// The next event, or `None` at the end of the file. Only I/O errors are `Err`.
    pub fn next_event(&mut self) -> Result<Option<ScanEvent<'_>>> {
        if let Some((s, e, r)) = self.pending.take() {
            return Ok(Some(self.damaged(s, e, r)));
        }
        if !self.started {
            self.started = true;
            let ok = self.len >= 8 && self.peek(0, 8)? == MAGIC;
            self.pos = if ok { 8 } else { 0 };
            if !ok {
                // Find the first record instead of trusting the first 8 bytes.
                let to = self.resync(0, self.end).unwrap_or(self.len);
                if to > 0 {
                    self.pending = Some((0, to, "no MCAP magic at the start".into()));
                }
            }
            return Ok(Some(ScanEvent::Magic { ok }));
        }
        let p = self.pos;
        if p >= self.len {
            return Ok(None);
        }
        if p == self.end {
            self.pos = self.len;
            return Ok(Some(ScanEvent::TrailingMagic { offset: p }));
        }
        let Some((opcode, l)) = self.header_at(p) else {
            let end = self.len;
            return Ok(Some(self.damaged(
                p,
                end,
                format!("{} bytes at the end, too few for a record header", end - p),
            )));
        };
        if opcode == 0 && l == 0 {
            return Ok(Some(
                self.skip_to_next(p, "zero bytes where a record should start".into()),
            ));
        }
        let Some(total) = l.checked_add(9).filter(|t| *t <= self.end - p) else {
            return Ok(Some(self.skip_to_next(
                p,
                format!(
                    "record (opcode {opcode:#04x}) declares {l} bytes, only {} left",
                    self.end - p - 9
                ),
            )));
        };
        if total > self.opts.max_record_bytes {
            if self.body_checks_out(p, opcode, l) && self.lines_up(p + total) {
                self.stats.records += 1;
                self.pos = p + total;
                return Ok(Some(ScanEvent::Oversized {
                    offset: p,
                    opcode,
                    length: total,
                }));
            }
            return Ok(Some(self.skip_to_next(
                p,
                format!("record (opcode {opcode:#04x}) of {l} bytes is over the cap and does not check out"),
            )));
        }
        if opcode == op::CHUNK {
            return self.chunk(p, total, None);
        }
        let known = KNOWN.contains(&opcode) || opcode == op::HEADER;
        // An unknown opcode whose body is exactly a chunk: the opcode byte is what is damaged.
        if !known && self.body_checks_out(p, op::CHUNK, l) {
            let note = format!("opcode byte {opcode:#04x} damaged; the record is a chunk");
            return self.chunk(p, total, Some(note));
        }
        let ok = if known {
            if total <= WINDOW {
                let body = self.peek(p + 9, l)?.to_vec();
                body_parses(opcode, &body, p)
            } else {
                self.body_checks_out(p, opcode, l)
            }
        } else {
            // Unknown opcodes are legal MCAP (readers skip them), trusted when the next
            // record lines up.
            true
        };
        if !ok || !self.lines_up(p + total) {
            // Does a good record start inside the claimed extent? Then the length lies.
            if let Some(q) = self.resync(p + 1, p + total) {
                return Ok(Some(self.damaged(
                    p,
                    q,
                    format!("record (opcode {opcode:#04x}) is malformed or its length is wrong"),
                )));
            }
            if !ok {
                return Ok(Some(self.damaged(
                    p,
                    p + total,
                    format!("malformed record (opcode {opcode:#04x}, {l} bytes)"),
                )));
            }
        }
        self.stats.records += 1;
        self.pos = p + total;
        let body: &[u8] = if total <= WINDOW {
            self.peek(p + 9, l)?
        } else {
            self.load_record(p, total)?;
            &self.rec[9..]
        };
        Ok(Some(ScanEvent::Record {
            offset: p,
            opcode,
            body,
        }))
    }

    fn chunk(
        &mut self,
        p: u64,
        mut total: u64,
        note: Option<String>,
    ) -> Result<Option<ScanEvent<'_>>> {
        self.load_record(p, total)?;
        let (head, records_pos) = match parse::chunk_header(&self.rec[9..], p) {
            Ok(h) => (h.head, h.records_pos),
            Err(e) => {
                if let Some(q) = self.resync(p + 1, p + total) {
                    return Ok(Some(self.damaged(p, q, format!("chunk header: {e}"))));
                }
                let reason = format!("chunk header: {e}");
                return Ok(Some(if self.lines_up(p + total) {
                    self.damaged(p, p + total, reason)
                } else {
                    self.skip_to_next(p, reason)
                }));
            }
        };
        let mut notes: Vec<String> = note.into_iter().collect();
        // A wrong record length, when the chunk's own compressed size lines up with the next
        // record: trust the latter.
        let declared = (records_pos as u64).saturating_add(head.compressed_size);
        if declared != total - 9
            && declared <= self.end - p - 9
            && !self.lines_up(p + total)
            && self.lines_up(p + 9 + declared)
        {
            notes.push(format!(
                "record length {} is wrong; the chunk's compressed size lines up with the next record",
                total - 9
            ));
            total = 9 + declared;
            self.load_record(p, total)?;
        }
        let body_len = total - 9;
        let mut src_end = (records_pos as u64).saturating_add(head.compressed_size);
        if src_end != body_len {
            notes.push(format!(
                "compressed size {} disagrees with the record length; using the record",
                head.compressed_size
            ));
            src_end = body_len;
        }
        let policy = chunk::Policy {
            cap: self.opts.max_record_bytes,
            verify_crc: self.opts.verify_crc,
            repair: self.repair,
        };
        let result = chunk::decompress(
            &self.rec[9..][records_pos..src_end as usize],
            &head,
            &policy,
            p,
            &mut self.out,
            &mut notes,
        );
        self.note_buffers();
        let good = result.is_ok();
        let strong = good && head.uncompressed_crc != 0 && self.opts.verify_crc;
        if !strong && !self.lines_up(p + total) {
            if let Some(q) = self.resync(p + 1, p + total) {
                return Ok(Some(self.damaged(
                    p,
                    q,
                    "chunk length does not line up with the next record".into(),
                )));
            }
            if !good {
                let reason = match &result {
                    Err(e) => format!("damaged chunk: {e}"),
                    Ok(()) => String::new(),
                };
                return Ok(Some(self.skip_to_next(p, reason)));
            }
        }
        self.stats.records += 1;
        self.pos = p + total;
        Ok(Some(ScanEvent::Chunk {
            offset: p,
            length: total,
            head,
            records: result.map(|()| self.out.as_slice()),
            notes,
        }))
    }
}

/// Full parse of a small record body by opcode (unknown opcodes: true).
fn body_parses(opcode: u8, b: &[u8], p: u64) -> bool {
    parse::record(opcode, b, p, Tail::Lenient).is_ok()
}

/// A message index record: channel id and `(log_time, offset in the chunk's records)`.
pub fn parse_message_index(b: &[u8], p: u64) -> Result<(u16, Vec<(u64, u64)>)> {
    let m = parse::message_index(b, p)?;
    Ok((m.channel_id, m.entries))
}

/// What [`decompress_every_chunk`] read.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ChunkTotals {
    /// Chunk records seen.
    pub chunks: u64,
    /// Compressed record bytes of the chunks.
    pub compressed_bytes: u64,
    /// Bytes after decompression.
    pub decompressed_bytes: u64,
}

/// Decompresses every chunk of the data section at `path` into one reused buffer and parses
/// nothing else: the least any reader must do (`kneelog bench-zstd-floor`). The walk stops
/// at Data End or where no whole record prefix is left; it uses the readers' decompressor
/// (header enforced, at most `max_chunk_bytes` per chunk) without CRC checks.
pub fn decompress_every_chunk(path: &Path, max_chunk_bytes: u64) -> Result<ChunkTotals> {
    let f = File::open(path).map_err(|source| Error::Open {
        path: path.to_path_buf(),
        source,
    })?;
    let len = f.size();
    let mut win = Window::default();
    if len < 8 || win.get(&f, len, 0, 8)? != MAGIC {
        return Err(Error::BadMagic { offset: 0 });
    }
    let policy = chunk::Policy {
        cap: max_chunk_bytes,
        verify_crc: false,
        repair: false,
    };
    let mut out = Vec::new();
    let mut totals = ChunkTotals::default();
    let mut pos = 8u64;
    while len - pos >= 9 {
        let (opcode, rlen) = walk::prefix(win.get(&f, len, pos, 9)?);
        if rlen > len - pos - 9 {
            return Err(Error::Truncated {
                offset: pos,
                what: format!("record declares {rlen} bytes, past the end of the file"),
            });
        }
        match opcode {
            op::DATA_END => break,
            op::CHUNK => {
                let body = win.get(&f, len, pos + 9, rlen)?;
                let ch = parse::chunk_header(body, pos)?;
                let src = chunk::records(body, &ch, pos)?;
                chunk::decompress(src, &ch.head, &policy, pos, &mut out, &mut Vec::new())?;
                totals.chunks += 1;
                totals.compressed_bytes += src.len() as u64;
                totals.decompressed_bytes += out.len() as u64;
            }
            _ => {}
        }
        pos += 9 + rlen;
    }
    Ok(totals)
}

/// Every record inside a decompressed chunk (or an error at the first that does not fit).
pub fn chunk_records(
    buf: &[u8],
    chunk_offset: u64,
) -> impl Iterator<Item = Result<(u8, usize, &[u8])>> + '_ {
    parse::Records::new(buf, chunk_offset, "chunk")
}
