//! Every record of a file, in file order, as a streaming reader sees it: chunks are
//! replaced by the records they hold and message indexes are left out. This is the view the
//! official MCAP conformance suite's streamed-reader check compares with each vector's
//! expected JSON (tests/tools_e2e.rs does the same), and what `kneelog doctor --records`
//! could print.

use std::collections::BTreeMap;

use crate::error::{Error, Result};
use crate::parse::{Cur, op};
use crate::scan::{MESSAGE_INDEX, ReadAt, SUMMARY_OFFSET, ScanEvent, ScanOptions, Scanner};

/// One field value of a record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Field {
    /// Any unsigned integer field.
    Uint(u64),
    /// A string.
    Str(String),
    /// Raw bytes (schema data, message data, attachment data).
    Bytes(Vec<u8>),
    /// A string-to-string map.
    StrMap(BTreeMap<String, String>),
    /// An integer-keyed map (channel message counts, message index offsets).
    UintMap(BTreeMap<u64, u64>),
}

/// A record: its type name as the MCAP specification spells it, and its fields sorted by
/// name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Record {
    /// `Header`, `Schema`, `Message`, ...
    pub kind: &'static str,
    /// Fields, sorted by name.
    pub fields: Vec<(&'static str, Field)>,
}

fn u16_map(c: &mut Cur<'_>, key16: bool) -> Result<BTreeMap<u64, u64>> {
    let n = c.u32()? as usize;
    let body = c.take(n)?;
    let mut m = BTreeMap::new();
    let mut k = Cur::new(body, 0, "map");
    while k.pos() < body.len() {
        let key = if key16 {
            u64::from(k.u16()?)
        } else {
            u64::from(k.u32()?)
        };
        m.insert(key, k.u64()?);
    }
    Ok(m)
}

/// Decodes one record body into its fields (`None` for opcodes the specification does not
/// define, and for chunks and message indexes, which a streamed reader does not show).
pub fn decode_record(opcode: u8, b: &[u8], offset: u64) -> Result<Option<Record>> {
    use Field::{Bytes, Str, StrMap, Uint, UintMap};
    let mut c = Cur::new(b, offset, "record");
    let (kind, mut fields): (&'static str, Vec<(&'static str, Field)>) = match opcode {
        op::HEADER => (
            "Header",
            vec![("profile", Str(c.string()?)), ("library", Str(c.string()?))],
        ),
        op::FOOTER => (
            "Footer",
            vec![
                ("summary_start", Uint(c.u64()?)),
                ("summary_offset_start", Uint(c.u64()?)),
                ("summary_crc", Uint(u64::from(c.u32()?))),
            ],
        ),
        op::SCHEMA => (
            "Schema",
            vec![
                ("id", Uint(u64::from(c.u16()?))),
                ("name", Str(c.string()?)),
                ("encoding", Str(c.string()?)),
                ("data", Bytes(c.bytes32()?.to_vec())),
            ],
        ),
        op::CHANNEL => (
            "Channel",
            vec![
                ("id", Uint(u64::from(c.u16()?))),
                ("schema_id", Uint(u64::from(c.u16()?))),
                ("topic", Str(c.string()?)),
                ("message_encoding", Str(c.string()?)),
                ("metadata", StrMap(c.string_map()?)),
            ],
        ),
        op::MESSAGE => {
            let f = vec![
                ("channel_id", Uint(u64::from(c.u16()?))),
                ("sequence", Uint(u64::from(c.u32()?))),
                ("log_time", Uint(c.u64()?)),
                ("publish_time", Uint(c.u64()?)),
            ];
            let rest = c.take(b.len() - c.pos())?;
            let mut f = f;
            f.push(("data", Bytes(rest.to_vec())));
            ("Message", f)
        }
        op::CHUNK_INDEX => (
            "ChunkIndex",
            vec![
                ("message_start_time", Uint(c.u64()?)),
                ("message_end_time", Uint(c.u64()?)),
                ("chunk_start_offset", Uint(c.u64()?)),
                ("chunk_length", Uint(c.u64()?)),
                ("message_index_offsets", UintMap(u16_map(&mut c, true)?)),
                ("message_index_length", Uint(c.u64()?)),
                ("compression", Str(c.string()?)),
                ("compressed_size", Uint(c.u64()?)),
                ("uncompressed_size", Uint(c.u64()?)),
            ],
        ),
        op::ATTACHMENT => {
            let log_time = c.u64()?;
            let create_time = c.u64()?;
            let name = c.string()?;
            let media_type = c.string()?;
            let n = c.u64()?;
            let n = usize::try_from(n).map_err(|_| Error::Malformed {
                offset,
                what: "attachment",
                detail: "data length overflows".into(),
            })?;
            let data = c.take(n)?.to_vec();
            let _crc = c.u32()?;
            (
                "Attachment",
                vec![
                    ("log_time", Uint(log_time)),
                    ("create_time", Uint(create_time)),
                    ("name", Str(name)),
                    ("media_type", Str(media_type)),
                    ("data", Bytes(data)),
                ],
            )
        }
        op::ATTACHMENT_INDEX => (
            "AttachmentIndex",
            vec![
                ("offset", Uint(c.u64()?)),
                ("length", Uint(c.u64()?)),
                ("log_time", Uint(c.u64()?)),
                ("create_time", Uint(c.u64()?)),
                ("data_size", Uint(c.u64()?)),
                ("name", Str(c.string()?)),
                ("media_type", Str(c.string()?)),
            ],
        ),
        op::STATISTICS => (
            "Statistics",
            vec![
                ("message_count", Uint(c.u64()?)),
                ("schema_count", Uint(u64::from(c.u16()?))),
                ("channel_count", Uint(u64::from(c.u32()?))),
                ("attachment_count", Uint(u64::from(c.u32()?))),
                ("metadata_count", Uint(u64::from(c.u32()?))),
                ("chunk_count", Uint(u64::from(c.u32()?))),
                ("message_start_time", Uint(c.u64()?)),
                ("message_end_time", Uint(c.u64()?)),
                ("channel_message_counts", UintMap(u16_map(&mut c, true)?)),
            ],
        ),
        op::METADATA => (
            "Metadata",
            vec![
                ("name", Str(c.string()?)),
                ("metadata", StrMap(c.string_map()?)),
            ],
        ),
        op::METADATA_INDEX => (
            "MetadataIndex",
            vec![
                ("offset", Uint(c.u64()?)),
                ("length", Uint(c.u64()?)),
                ("name", Str(c.string()?)),
            ],
        ),
        SUMMARY_OFFSET => {
            let opc = c.take(1)?[0];
            (
                "SummaryOffset",
                vec![
                    ("group_opcode", Uint(u64::from(opc))),
                    ("group_start", Uint(c.u64()?)),
                    ("group_length", Uint(c.u64()?)),
                ],
            )
        }
        op::DATA_END => (
            "DataEnd",
            vec![("data_section_crc", Uint(u64::from(c.u32()?)))],
        ),
        op::CHUNK | MESSAGE_INDEX => return Ok(None),
        _ => return Ok(None),
    };
    fields.sort_by_key(|(k, _)| *k);
    Ok(Some(Record { kind, fields }))
}

/// Every record of `src` as a streamed reader sees it (chunks expanded, message indexes
/// and unknown opcodes skipped). Any damage is an error: this is the strict view.
pub fn stream_records<R: ReadAt>(src: R) -> Result<Vec<Record>> {
    let mut sc = Scanner::new(src, ScanOptions::default());
    let mut out = Vec::new();
    while let Some(ev) = sc.next_event()? {
        match ev {
            ScanEvent::Magic { ok: false } => return Err(Error::BadMagic { offset: 0 }),
            ScanEvent::Magic { ok: true } | ScanEvent::TrailingMagic { .. } => {}
            ScanEvent::Record {
                offset,
                opcode,
                body,
            } => {
                if let Some(r) = decode_record(opcode, body, offset)? {
                    out.push(r);
                }
            }
            ScanEvent::Chunk {
                offset, records, ..
            } => {
                let buf = records?;
                for rec in crate::scan::chunk_records(buf, offset) {
                    let (o, _, b) = rec?;
                    if let Some(r) = decode_record(o, b, offset)? {
                        out.push(r);
                    }
                }
            }
            ScanEvent::Oversized { offset, length, .. } => {
                return Err(Error::TooLarge {
                    offset,
                    len: length,
                    limit: ScanOptions::default().max_record_bytes,
                });
            }
            ScanEvent::Damaged { start, reason, .. } => {
                return Err(Error::Malformed {
                    offset: start,
                    what: "file",
                    detail: reason,
                });
            }
        }
    }
    Ok(out)
}
