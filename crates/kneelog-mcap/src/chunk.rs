//! The one chunk decompressor every reader uses (session reader, scanner, and through it
//! doctor, recover and the records view), with one memory policy: the output buffer grows
//! with the real output only, never with what a header claims, and stops one byte past what
//! may be accepted.

use std::io::Read;

use crate::error::{Error, Result};
use crate::parse::{ChunkHead, ChunkHeader};

/// Largest decompressed chunk any reader accepts by default.
pub(crate) const DEFAULT_MAX_CHUNK_BYTES: u64 = 64 << 20;

/// How a chunk is decompressed and checked.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Policy {
    /// Largest decompressed chunk accepted, bytes.
    pub cap: u64,
    /// Check the CRC of the decompressed records (when the header has one).
    pub verify_crc: bool,
    /// Repair, for damaged files: a wrong compression name is worked around when the data
    /// shows what it is, and a wrong uncompressed size is noted when the CRC vouches for the
    /// data. Without it, or without a CRC to vouch, the header is enforced: a chunk claiming
    /// more than `cap` is refused unread and decompression stops one byte past the claim.
    pub repair: bool,
}

/// The compressed records of a chunk body, as its header places them.
pub(crate) fn records<'b>(body: &'b [u8], ch: &ChunkHeader, offset: u64) -> Result<&'b [u8]> {
    let end = (ch.records_pos as u64).checked_add(ch.head.compressed_size);
    let Some(end) = end.filter(|e| *e <= body.len() as u64) else {
        return Err(Error::Malformed {
            offset,
            what: "chunk",
            detail: format!(
                "compressed size {} exceeds the record ({} bytes)",
                ch.head.compressed_size,
                body.len()
            ),
        });
    };
    Ok(&body[ch.records_pos..end as usize])
}

/// Decompresses the chunk records `src` (header `head`, record at `offset`) into `out` and
/// checks their size and CRC against the header; repairs made are pushed to `notes`.
pub(crate) fn decompress(
    src: &[u8],
    head: &ChunkHead,
    p: &Policy,
    offset: u64,
    out: &mut Vec<u8>,
    notes: &mut Vec<String>,
) -> Result<()> {
    out.clear();
    let claim = head.uncompressed_size;
    let compression = if p.repair {
        sniff(src, &head.compression, offset, notes)?
    } else {
        head.compression.as_str()
    };
    // Only a CRC can vouch for data that disagrees with the claimed size: without one,
    // reading past the claim cannot lead to an accepted chunk.
    let vouchable = p.verify_crc && head.uncompressed_crc != 0;
    let limit = if p.repair && vouchable {
        if compression.is_empty() && src.len() as u64 > p.cap {
            return Err(Error::TooLarge {
                offset,
                len: src.len() as u64,
                limit: p.cap,
            });
        }
        p.cap.saturating_add(1)
    } else {
        if claim > p.cap {
            return Err(Error::TooLarge {
                offset,
                len: claim,
                limit: p.cap,
            });
        }
        // One byte past the claim shows a header that understates its data.
        claim.saturating_add(1)
    };
    inflate(src, compression, p.cap, limit, offset, out)?;
    if p.repair && vouchable && out.len() as u64 > p.cap {
        return Err(Error::TooLarge {
            offset,
            len: out.len() as u64,
            limit: p.cap,
        });
    }
    let size_error = || Error::Decompress {
        offset,
        detail: format!(
            "decompressed to {}{} bytes, header says {claim}",
            out.len(),
            if out.len() as u64 == limit {
                " or more"
            } else {
                ""
            },
        ),
    };
    let wrong_size = out.len() as u64 != claim;
    if wrong_size && !p.repair {
        return Err(size_error());
    }
    let crc_checked = p.verify_crc && head.uncompressed_crc != 0;
    if crc_checked {
        let computed = crc32fast::hash(out);
        if computed != head.uncompressed_crc {
            return Err(Error::Crc {
                offset,
                what: "chunk",
                stored: head.uncompressed_crc,
                computed,
            });
        }
    }
    if wrong_size {
        if !crc_checked {
            return Err(size_error());
        }
        notes.push(format!(
            "header says {claim} uncompressed bytes, the CRC-checked data has {}",
            out.len()
        ));
    }
    Ok(())
}

/// The compression to decompress with: the header's when known, else what the data's magic
/// shows (noted).
fn sniff<'h>(src: &[u8], named: &'h str, offset: u64, notes: &mut Vec<String>) -> Result<&'h str> {
    if matches!(named, "" | "zstd" | "lz4") {
        return Ok(named);
    }
    let sniffed = if src.starts_with(&[0x28, 0xB5, 0x2F, 0xFD]) {
        "zstd"
    } else if src.starts_with(&[0x04, 0x22, 0x4D, 0x18]) {
        "lz4"
    } else {
        return Err(Error::UnsupportedCompression {
            offset,
            compression: named.to_string(),
        });
    };
    notes.push(format!(
        "unknown compression {named:?}; the data is {sniffed}"
    ));
    Ok(sniffed)
}

/// Decompresses `src` into `out` (cleared first), at most `limit` bytes of it: the one
/// decompression memory policy of every reader. The buffer grows with the real output only,
/// never with what a header claims, and zstd's window is capped by `cap` (the largest
/// decompressed chunk accepted), so a lying size or a decompression bomb costs at most
/// `limit` bytes. Callers compare the output's length with the claim.
pub(crate) fn inflate(
    src: &[u8],
    compression: &str,
    cap: u64,
    limit: u64,
    offset: u64,
    out: &mut Vec<u8>,
) -> Result<()> {
    out.clear();
    // A typical ratio's worth up front spares the doubling copies; bounded by bytes already
    // held, so a claim alone still reserves nothing.
    let guess = (src.len() as u64).saturating_mul(8).min(limit);
    out.reserve(usize::try_from(guess).unwrap_or(0));
    let dec_err = |e: std::io::Error| Error::Decompress {
        offset,
        detail: e.to_string(),
    };
    match compression {
        "" => {
            let n = usize::try_from(limit).unwrap_or(usize::MAX).min(src.len());
            out.extend_from_slice(&src[..n]);
        }
        "zstd" => {
            let wlog = (64 - cap.max(1 << 10).leading_zeros()).clamp(10, 27);
            if inflate_zstd_reused(src, wlog, limit, out) {
                return Ok(());
            }
            out.clear();
            let mut d = zstd::stream::read::Decoder::with_buffer(src).map_err(dec_err)?;
            d.window_log_max(wlog).map_err(dec_err)?;
            read_capped(d, limit, out).map_err(dec_err)?;
        }
        "lz4" => {
            let d = lz4::Decoder::new(src).map_err(dec_err)?;
            read_capped(d, limit, out).map_err(dec_err)?;
        }
        other => {
            return Err(Error::UnsupportedCompression {
                offset,
                compression: other.to_string(),
            });
        }
    }
    Ok(())
}

thread_local! {
    /// One zstd decompression context per thread, kept between chunks: creating one per
    /// chunk (and the streaming decoder's 64 KiB staging buffer) was ~3 % of a fuse.
    static ZSTD_DCTX: std::cell::RefCell<Option<zstd::bulk::Decompressor<'static>>> =
        const { std::cell::RefCell::new(None) };
}

/// Largest compression ratio the one-shot path reserves room for; data that expands more
/// (or a damaged chunk) takes the streaming path, which grows its buffer as it goes.
const ONE_SHOT_RATIO: u64 = 64;

/// The fast path of zstd inflation: the whole chunk in one call into `out`, on this
/// thread's reused context. Returns false (leaving `out` to be cleared) when that does not
/// work (an error, damaged data, or more than the room reserved), so the streaming path
/// then gives exactly its own result, errors and partial data included. On success `out`
/// holds what the streaming path would: the data, cut at `limit` bytes.
fn inflate_zstd_reused(src: &[u8], wlog: u32, limit: u64, out: &mut Vec<u8>) -> bool {
    let room = (src.len() as u64).saturating_mul(ONE_SHOT_RATIO).min(limit);
    let Ok(room) = usize::try_from(room) else {
        return false;
    };
    out.clear();
    out.reserve(room);
    ZSTD_DCTX.with(|cell| {
        let mut cell = cell.borrow_mut();
        if cell.is_none() {
            *cell = zstd::bulk::Decompressor::new().ok();
        }
        let Some(d) = cell.as_mut() else {
            return false;
        };
        if d.set_parameter(zstd::zstd_safe::DParameter::WindowLogMax(wlog))
            .is_err()
        {
            return false;
        }
        match d.decompress_to_buffer(src, out) {
            Ok(_) => {
                out.truncate(usize::try_from(limit).unwrap_or(usize::MAX));
                true
            }
            Err(_) => false,
        }
    })
}

/// Reads `r` to its end or to `limit` bytes into `out`, growing `out` by doubling but never
/// past `limit` (`read_to_end` may double past it: twice the cap for a bomb).
fn read_capped<R: Read>(mut r: R, limit: u64, out: &mut Vec<u8>) -> std::io::Result<()> {
    let limit = usize::try_from(limit).unwrap_or(usize::MAX);
    let mut piece = vec![0u8; 64 << 10];
    while out.len() < limit {
        let want = piece.len().min(limit - out.len());
        let n = match r.read(&mut piece[..want]) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
        if out.capacity() - out.len() < n {
            let grow = out.capacity().max(n).min(limit - out.len());
            out.reserve_exact(grow.max(n));
        }
        out.extend_from_slice(&piece[..n]);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Inflates `src` through the streaming decoder alone (the path before the reused
    /// context), for comparison.
    fn streamed(src: &[u8], cap: u64, limit: u64) -> std::io::Result<Vec<u8>> {
        let wlog = (64 - cap.max(1 << 10).leading_zeros()).clamp(10, 27);
        let mut d = zstd::stream::read::Decoder::with_buffer(src)?;
        d.window_log_max(wlog)?;
        let mut out = Vec::new();
        read_capped(d, limit, &mut out)?;
        Ok(out)
    }

    #[test]
    fn reused_context_inflates_like_the_streaming_decoder() {
        // Noise-like bytes (6 bits of an LCG): about the ratio of a recording's chunks.
        let mut x = 12345u64;
        let data: Vec<u8> = (0..800_000)
            .map(|_| {
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (x >> 58) as u8
            })
            .collect();
        let z = zstd::bulk::compress(&data, 3).expect("compress");
        let cap: u64 = 1 << 26;
        let wlog = (64 - cap.leading_zeros()).clamp(10, 27);
        for limit in [data.len() as u64 + 1, data.len() as u64, 1000] {
            let mut out = Vec::new();
            // A limit below the data (a header that understates it) leaves no room.
            let fits = limit >= data.len() as u64;
            assert_eq!(inflate_zstd_reused(&z, wlog, limit, &mut out), fits);
            let mut via = Vec::new();
            inflate(&z, "zstd", cap, limit, 0, &mut via).expect("inflates");
            assert_eq!(
                via,
                streamed(&z, cap, limit).expect("streams"),
                "limit {limit}"
            );
            if fits {
                assert_eq!(out, via);
            }
        }
        // Damaged data and expansion past the reserved room are left to the streaming path.
        let mut bad = z.clone();
        bad.truncate(z.len() / 2);
        assert!(!inflate_zstd_reused(&bad, wlog, cap, &mut Vec::new()));
        let zeros = zstd::bulk::compress(&vec![0u8; 1 << 20], 3).expect("compress");
        assert!((1u64 << 20) > zeros.len() as u64 * ONE_SHOT_RATIO);
        assert!(!inflate_zstd_reused(
            &zeros,
            wlog,
            cap,
            &mut Vec::with_capacity(0)
        ));
        let mut out = Vec::new();
        inflate(&zeros, "zstd", cap, cap, 0, &mut out).expect("inflates");
        assert_eq!(out.len(), 1 << 20);
    }
}
