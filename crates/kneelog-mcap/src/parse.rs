//! Hand-written parsing of MCAP record bodies (little-endian, length-prefixed). Every parser
//! ignores trailing bytes (records may grow fields; conformance files pad them) and returns
//! a typed error instead of panicking on short input.

use std::collections::BTreeMap;

use crate::error::{Error, Result};

pub const MAGIC: &[u8; 8] = &[0x89, b'M', b'C', b'A', b'P', 0x30, b'\r', b'\n'];

pub mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const ATTACHMENT: u8 = 0x09;
    pub const ATTACHMENT_INDEX: u8 = 0x0A;
    pub const STATISTICS: u8 = 0x0B;
    pub const METADATA: u8 = 0x0C;
    pub const METADATA_INDEX: u8 = 0x0D;
    pub const DATA_END: u8 = 0x0F;
}

/// A cursor over one record body; `offset` is the record's file offset, for errors.
pub struct Cur<'a> {
    buf: &'a [u8],
    pos: usize,
    offset: u64,
    what: &'static str,
}

impl<'a> Cur<'a> {
    pub fn new(buf: &'a [u8], offset: u64, what: &'static str) -> Self {
        Self {
            buf,
            pos: 0,
            offset,
            what,
        }
    }

    fn err(&self, detail: String) -> Error {
        Error::Malformed {
            offset: self.offset,
            what: self.what,
            detail,
        }
    }

    pub fn pos(&self) -> usize {
        self.pos
    }

    pub fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|e| *e <= self.buf.len());
        match end {
            Some(end) => {
                let s = &self.buf[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => Err(self.err(format!(
                "needs {n} bytes at body position {}, only {} left",
                self.pos,
                self.buf.len() - self.pos
            ))),
        }
    }

    pub fn u16(&mut self) -> Result<u16> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    pub fn u32(&mut self) -> Result<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    pub fn u64(&mut self) -> Result<u64> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    pub fn string(&mut self) -> Result<String> {
        let n = self.u32()? as usize;
        let b = self.take(n)?;
        String::from_utf8(b.to_vec()).map_err(|e| self.err(format!("invalid UTF-8 string: {e}")))
    }

    pub fn bytes32(&mut self) -> Result<&'a [u8]> {
        let n = self.u32()? as usize;
        self.take(n)
    }

    pub fn string_map(&mut self) -> Result<BTreeMap<String, String>> {
        let n = self.u32()? as usize;
        let body = self.take(n)?;
        let mut c = Cur::new(body, self.offset, self.what);
        let mut m = BTreeMap::new();
        while c.pos < body.len() {
            let k = c.string()?;
            let v = c.string()?;
            m.insert(k, v);
        }
        Ok(m)
    }

    pub fn u16_u64_map(&mut self) -> Result<BTreeMap<u16, u64>> {
        let n = self.u32()? as usize;
        let body = self.take(n)?;
        let mut c = Cur::new(body, self.offset, self.what);
        let mut m = BTreeMap::new();
        while c.pos < body.len() {
            let k = c.u16()?;
            let v = c.u64()?;
            m.insert(k, v);
        }
        Ok(m)
    }
}

pub struct Header {
    pub profile: String,
    pub library: String,
}

pub fn header(b: &[u8], off: u64) -> Result<Header> {
    let mut c = Cur::new(b, off, "header");
    Ok(Header {
        profile: c.string()?,
        library: c.string()?,
    })
}

pub struct Footer {
    pub summary_start: u64,
    pub summary_crc: u32,
}

pub fn footer(b: &[u8], off: u64) -> Result<Footer> {
    let mut c = Cur::new(b, off, "footer");
    Ok(Footer {
        summary_start: c.u64()?,
        summary_crc: {
            let _summary_offset_start = c.u64()?;
            c.u32()?
        },
    })
}

pub struct Schema {
    pub id: u16,
    pub name: String,
    pub encoding: String,
    pub data: Vec<u8>,
}

pub fn schema(b: &[u8], off: u64) -> Result<Schema> {
    let mut c = Cur::new(b, off, "schema");
    Ok(Schema {
        id: c.u16()?,
        name: c.string()?,
        encoding: c.string()?,
        data: c.bytes32()?.to_vec(),
    })
}

pub struct Channel {
    pub id: u16,
    pub schema_id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub metadata: BTreeMap<String, String>,
}

pub fn channel(b: &[u8], off: u64) -> Result<Channel> {
    let mut c = Cur::new(b, off, "channel");
    Ok(Channel {
        id: c.u16()?,
        schema_id: c.u16()?,
        topic: c.string()?,
        message_encoding: c.string()?,
        metadata: c.string_map()?,
    })
}

/// The fixed 22-byte message header; the payload is the rest of the body.
#[derive(Clone, Copy)]
pub struct MessageHeader {
    pub channel_id: u16,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
}

pub const MESSAGE_HEADER_LEN: usize = 22;

pub fn message_header(b: &[u8], off: u64) -> Result<MessageHeader> {
    if b.len() < MESSAGE_HEADER_LEN {
        return Err(Error::Malformed {
            offset: off,
            what: "message",
            detail: format!(
                "body of {} bytes is shorter than the 22-byte header",
                b.len()
            ),
        });
    }
    // Hot path: fixed offsets, no cursor.
    let u64_at = |i: usize| {
        let mut a = [0u8; 8];
        a.copy_from_slice(&b[i..i + 8]);
        u64::from_le_bytes(a)
    };
    Ok(MessageHeader {
        channel_id: u16::from_le_bytes([b[0], b[1]]),
        sequence: u32::from_le_bytes([b[2], b[3], b[4], b[5]]),
        log_time: u64_at(6),
        publish_time: u64_at(14),
    })
}

/// Chunk header fields; `records_pos` is where the compressed records start in the body.
pub struct ChunkHeader {
    pub message_start_time: u64,
    pub message_end_time: u64,
    pub uncompressed_size: u64,
    pub uncompressed_crc: u32,
    pub compression: String,
    pub compressed_size: u64,
    pub records_pos: usize,
}

pub fn chunk_header(b: &[u8], off: u64) -> Result<ChunkHeader> {
    let mut c = Cur::new(b, off, "chunk");
    let message_start_time = c.u64()?;
    let message_end_time = c.u64()?;
    let uncompressed_size = c.u64()?;
    let uncompressed_crc = c.u32()?;
    let compression = c.string()?;
    let compressed_size = c.u64()?;
    Ok(ChunkHeader {
        message_start_time,
        message_end_time,
        uncompressed_size,
        uncompressed_crc,
        compression,
        compressed_size,
        records_pos: c.pos(),
    })
}

#[derive(Clone)]
pub struct ChunkIndex {
    pub message_start_time: u64,
    pub message_end_time: u64,
    pub chunk_start_offset: u64,
    pub chunk_length: u64,
    pub message_index_offsets: BTreeMap<u16, u64>,
    /// 0 when the record stops before this field.
    pub message_index_length: u64,
}

pub fn chunk_index(b: &[u8], off: u64) -> Result<ChunkIndex> {
    let mut c = Cur::new(b, off, "chunk index");
    let message_start_time = c.u64()?;
    let message_end_time = c.u64()?;
    let chunk_start_offset = c.u64()?;
    let chunk_length = c.u64()?;
    let message_index_offsets = c.u16_u64_map()?;
    let message_index_length = c.u64().unwrap_or(0);
    Ok(ChunkIndex {
        message_start_time,
        message_end_time,
        chunk_start_offset,
        chunk_length,
        message_index_offsets,
        message_index_length,
    })
}

/// Attachment header; `data_pos` is where the data starts in the body.
pub struct AttachmentHeader {
    pub log_time: u64,
    pub create_time: u64,
    pub name: String,
    pub media_type: String,
    pub data_len: u64,
    pub data_pos: usize,
}

pub fn attachment_header(b: &[u8], off: u64) -> Result<AttachmentHeader> {
    let mut c = Cur::new(b, off, "attachment");
    let log_time = c.u64()?;
    let create_time = c.u64()?;
    let name = c.string()?;
    let media_type = c.string()?;
    let data_len = c.u64()?;
    Ok(AttachmentHeader {
        log_time,
        create_time,
        name,
        media_type,
        data_len,
        data_pos: c.pos(),
    })
}

pub struct AttachmentIndex {
    pub offset: u64,
    pub length: u64,
    pub log_time: u64,
    pub create_time: u64,
    pub data_size: u64,
    pub name: String,
    pub media_type: String,
}

pub fn attachment_index(b: &[u8], off: u64) -> Result<AttachmentIndex> {
    let mut c = Cur::new(b, off, "attachment index");
    Ok(AttachmentIndex {
        offset: c.u64()?,
        length: c.u64()?,
        log_time: c.u64()?,
        create_time: c.u64()?,
        data_size: c.u64()?,
        name: c.string()?,
        media_type: c.string()?,
    })
}

#[derive(Clone, Default)]
pub struct Statistics {
    pub message_count: u64,
    pub schema_count: u16,
    pub channel_count: u32,
    pub attachment_count: u32,
    pub metadata_count: u32,
    pub chunk_count: u32,
}

pub fn statistics(b: &[u8], off: u64) -> Result<Statistics> {
    let mut c = Cur::new(b, off, "statistics");
    Ok(Statistics {
        message_count: c.u64()?,
        schema_count: c.u16()?,
        channel_count: c.u32()?,
        attachment_count: c.u32()?,
        metadata_count: c.u32()?,
        chunk_count: c.u32()?,
    })
}

pub struct Metadata {
    pub name: String,
    pub metadata: BTreeMap<String, String>,
}

pub fn metadata(b: &[u8], off: u64) -> Result<Metadata> {
    let mut c = Cur::new(b, off, "metadata");
    Ok(Metadata {
        name: c.string()?,
        metadata: c.string_map()?,
    })
}

pub struct MetadataIndex {
    pub offset: u64,
    pub length: u64,
    pub name: String,
}

pub fn metadata_index(b: &[u8], off: u64) -> Result<MetadataIndex> {
    let mut c = Cur::new(b, off, "metadata index");
    Ok(MetadataIndex {
        offset: c.u64()?,
        length: c.u64()?,
        name: c.string()?,
    })
}

/// Splits a buffer of concatenated records (`op u8, len u64, body`) into
/// `(opcode, body_start, body)`; `base` is the buffer's file offset (or chunk offset) for
/// errors.
pub struct Records<'a> {
    buf: &'a [u8],
    pos: usize,
    base: u64,
    what: &'static str,
}

impl<'a> Records<'a> {
    pub fn new(buf: &'a [u8], base: u64, what: &'static str) -> Self {
        Self {
            buf,
            pos: 0,
            base,
            what,
        }
    }
}

impl<'a> Iterator for Records<'a> {
    type Item = Result<(u8, usize, &'a [u8])>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.pos >= self.buf.len() {
            return None;
        }
        let rest = &self.buf[self.pos..];
        if rest.len() < 9 {
            self.pos = self.buf.len();
            return Some(Err(Error::Malformed {
                offset: self.base,
                what: self.what,
                detail: format!("record header cut at position {}", self.pos),
            }));
        }
        let opcode = rest[0];
        let mut a = [0u8; 8];
        a.copy_from_slice(&rest[1..9]);
        let len = u64::from_le_bytes(a);
        let avail = (rest.len() - 9) as u64;
        if len > avail {
            let at = self.pos;
            self.pos = self.buf.len();
            return Some(Err(Error::Malformed {
                offset: self.base,
                what: self.what,
                detail: format!(
                    "record (opcode {opcode:#04x}) at position {at} declares {len} bytes, {avail} left"
                ),
            }));
        }
        let start = self.pos + 9;
        let end = start + len as usize;
        self.pos = end;
        Some(Ok((opcode, start, &self.buf[start..end])))
    }
}
