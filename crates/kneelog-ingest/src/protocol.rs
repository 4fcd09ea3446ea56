//! The kneelog UDP datagram protocol, version 1 (docs/protocol.md): one sample or one
//! session event per datagram, little-endian, CRC-32 trailer.

use kneelog_mcap::{EventKind, Segment};

/// First four bytes of every kneelog datagram; anything else is a foreign packet.
pub const MAGIC: [u8; 4] = *b"KNLG";
/// Protocol version this codec speaks.
pub const VERSION: u8 = 1;
/// Size of the fixed header (magic .. device time), bytes.
pub const HEADER_LEN: usize = 32;
/// Size of the CRC-32 trailer, bytes.
pub const CRC_LEN: usize = 4;
/// Most bytes of label and detail together an event packet carries (the datagram then
/// stays under 1472 bytes, one Ethernet frame).
pub const MAX_EVENT_TEXT: usize = 1200;
/// Largest datagram the protocol produces (an event packet with the longest text), bytes.
pub const MAX_DATAGRAM: usize = HEADER_LEN + 4 + MAX_EVENT_TEXT + CRC_LEN;

/// `kind` byte of a goniometer packet.
pub const KIND_GONIOMETER: u8 = 1;
/// `kind` byte of an IMU packet.
pub const KIND_IMU: u8 = 2;
/// `kind` byte of a session event (begin/end of a window, a free mark).
pub const KIND_EVENT: u8 = 3;
/// IMU `flags` bit: acceleration present.
pub const FLAG_ACCEL: u8 = 1;
/// IMU `flags` bit: angular velocity present.
pub const FLAG_GYRO: u8 = 2;
/// IMU `flags` bit: orientation quaternion present.
pub const FLAG_ORIENTATION: u8 = 4;

/// What a datagram carries.
#[derive(Debug, Clone, PartialEq)]
pub enum Payload {
    /// Goniometer unit: one resistance difference.
    Goniometer {
        /// Resistance difference, ohm.
        delta_r: f64,
    },
    /// IMU bridge: one sample of one sensor; at least one part is present.
    Imu {
        /// Which segment the sensor is on.
        segment: Segment,
        /// Specific force, m/s^2, sensor frame, gravity included.
        accel: Option<[f64; 3]>,
        /// Angular velocity, rad/s, sensor frame.
        gyro: Option<[f64; 3]>,
        /// Unit quaternion `[w, x, y, z]`, sensor to world.
        orientation: Option<[f64; 4]>,
    },
    /// A session event (`/events`): begin or end of a labelled window, or a free mark.
    Event {
        /// Begin, end or mark (`flags` byte 1, 2, 3).
        kind: EventKind,
        /// Window label (`static_stand`, `calibration_flexions`, `trial:<name>`, ...), UTF-8.
        label: String,
        /// Free detail, UTF-8 (may be empty).
        detail: String,
    },
}

/// One decoded datagram.
#[derive(Debug, Clone, PartialEq)]
pub struct Packet {
    /// Sender id; each id is one stream with its own sequence numbers.
    pub device_id: u32,
    /// Clock domain: devices sharing a hardware clock share a domain id.
    pub clock_domain: u32,
    /// Per-device sequence number, +1 per datagram.
    pub sequence: u64,
    /// Sample time on the device's clock, ns.
    pub device_time_ns: u64,
    /// The sample.
    pub payload: Payload,
}

/// Why a datagram was rejected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Does not start with [`MAGIC`]: not a kneelog packet at all.
    #[error("foreign datagram (no KNLG magic)")]
    Foreign,
    /// A version this codec does not speak.
    #[error("unsupported protocol version {0}")]
    Version(u8),
    /// Length does not match the kind and flags.
    #[error("bad length {got} (expected {expected})")]
    Length {
        /// Received length.
        got: usize,
        /// Length the header implies.
        expected: usize,
    },
    /// CRC-32 trailer does not match.
    #[error("CRC mismatch")]
    Crc,
    /// Unknown kind byte.
    #[error("unknown packet kind {0}")]
    Kind(u8),
    /// An event packet with a bad kind byte in `flags`, an empty label, text lengths that
    /// contradict the datagram's, too much text, or text that is not UTF-8.
    #[error("bad event packet ({0})")]
    Event(&'static str),
    /// Unknown segment byte, or IMU flags with no part / unknown bits.
    #[error("bad IMU header (segment {segment}, flags {flags:#x})")]
    ImuHeader {
        /// Segment byte.
        segment: u8,
        /// Flags byte.
        flags: u8,
    },
}

fn segment_byte(s: Segment) -> u8 {
    match s {
        Segment::Thigh => 1,
        Segment::Shank => 2,
    }
}

fn payload_len(kind: u8, flags: u8) -> usize {
    match kind {
        KIND_GONIOMETER => 8,
        _ => {
            let mut n = 0;
            if flags & FLAG_ACCEL != 0 {
                n += 24;
            }
            if flags & FLAG_GYRO != 0 {
                n += 24;
            }
            if flags & FLAG_ORIENTATION != 0 {
                n += 32;
            }
            n
        }
    }
}

impl Packet {
    /// Appends the datagram bytes to `out` (cleared first).
    pub fn encode(&self, out: &mut Vec<u8>) {
        out.clear();
        out.extend_from_slice(&MAGIC);
        out.push(VERSION);
        let (kind, flags, segment) = match &self.payload {
            Payload::Goniometer { .. } => (KIND_GONIOMETER, 0, 0),
            Payload::Event { kind, .. } => (KIND_EVENT, event_flag(*kind), 0),
            Payload::Imu {
                segment,
                accel,
                gyro,
                orientation,
            } => {
                let mut f = 0;
                if accel.is_some() {
                    f |= FLAG_ACCEL;
                }
                if gyro.is_some() {
                    f |= FLAG_GYRO;
                }
                if orientation.is_some() {
                    f |= FLAG_ORIENTATION;
                }
                (KIND_IMU, f, segment_byte(*segment))
            }
        };
        out.push(kind);
        out.push(flags);
        out.push(segment);
        out.extend_from_slice(&self.device_id.to_le_bytes());
        out.extend_from_slice(&self.clock_domain.to_le_bytes());
        out.extend_from_slice(&self.sequence.to_le_bytes());
        out.extend_from_slice(&self.device_time_ns.to_le_bytes());
        let mut put = |v: &[f64]| {
            for x in v {
                out.extend_from_slice(&x.to_le_bytes());
            }
        };
        match &self.payload {
            Payload::Goniometer { delta_r } => put(&[*delta_r]),
            Payload::Imu {
                accel,
                gyro,
                orientation,
                ..
            } => {
                if let Some(a) = accel {
                    put(a);
                }
                if let Some(g) = gyro {
                    put(g);
                }
                if let Some(q) = orientation {
                    put(q);
                }
            }
            Payload::Event { label, detail, .. } => {
                let (label, detail) = event_text(label, detail);
                out.extend_from_slice(&(label.len() as u16).to_le_bytes());
                out.extend_from_slice(&(detail.len() as u16).to_le_bytes());
                out.extend_from_slice(label.as_bytes());
                out.extend_from_slice(detail.as_bytes());
            }
        }
        let crc = crc32fast::hash(out);
        out.extend_from_slice(&crc.to_le_bytes());
    }

    /// Decodes one datagram; never panics, whatever the bytes.
    pub fn decode(b: &[u8]) -> Result<Packet, DecodeError> {
        if b.len() < MAGIC.len() || b[..4] != MAGIC {
            return Err(DecodeError::Foreign);
        }
        if b.len() < HEADER_LEN + CRC_LEN {
            return Err(DecodeError::Length {
                got: b.len(),
                expected: HEADER_LEN + CRC_LEN,
            });
        }
        if b[4] != VERSION {
            return Err(DecodeError::Version(b[4]));
        }
        let (kind, flags, seg) = (b[5], b[6], b[7]);
        if kind != KIND_GONIOMETER && kind != KIND_IMU && kind != KIND_EVENT {
            return Err(DecodeError::Kind(kind));
        }
        if kind == KIND_EVENT {
            return decode_event(b);
        }
        let expected = HEADER_LEN + payload_len(kind, flags) + CRC_LEN;
        if b.len() != expected {
            return Err(DecodeError::Length {
                got: b.len(),
                expected,
            });
        }
        let body = &b[..b.len() - CRC_LEN];
        let crc = u32::from_le_bytes(le(&b[b.len() - CRC_LEN..]));
        if crc32fast::hash(body) != crc {
            return Err(DecodeError::Crc);
        }
        let device_id = u32::from_le_bytes(le(&b[8..12]));
        let clock_domain = u32::from_le_bytes(le(&b[12..16]));
        let sequence = u64::from_le_bytes(le(&b[16..24]));
        let device_time_ns = u64::from_le_bytes(le(&b[24..32]));
        let mut pos = HEADER_LEN;
        let mut f = || {
            let v = f64::from_le_bytes(le(&b[pos..pos + 8]));
            pos += 8;
            v
        };
        let payload = if kind == KIND_GONIOMETER {
            if flags != 0 || seg != 0 {
                return Err(DecodeError::ImuHeader {
                    segment: seg,
                    flags,
                });
            }
            Payload::Goniometer { delta_r: f() }
        } else {
            let segment = match seg {
                1 => Segment::Thigh,
                2 => Segment::Shank,
                _ => {
                    return Err(DecodeError::ImuHeader {
                        segment: seg,
                        flags,
                    });
                }
            };
            if flags == 0 || flags & !(FLAG_ACCEL | FLAG_GYRO | FLAG_ORIENTATION) != 0 {
                return Err(DecodeError::ImuHeader {
                    segment: seg,
                    flags,
                });
            }
            let accel = (flags & FLAG_ACCEL != 0).then(|| [f(), f(), f()]);
            let gyro = (flags & FLAG_GYRO != 0).then(|| [f(), f(), f()]);
            let orientation = (flags & FLAG_ORIENTATION != 0).then(|| [f(), f(), f(), f()]);
            Payload::Imu {
                segment,
                accel,
                gyro,
                orientation,
            }
        };
        Ok(Packet {
            device_id,
            clock_domain,
            sequence,
            device_time_ns,
            payload,
        })
    }
}

/// `flags` byte of an event packet.
fn event_flag(kind: EventKind) -> u8 {
    match kind {
        EventKind::Begin => 1,
        EventKind::End => 2,
        EventKind::Mark => 3,
    }
}

/// The longest prefixes of `label` and `detail` (cut at character boundaries) that fit
/// [`MAX_EVENT_TEXT`] together, the label first: what [`Packet::encode`] sends.
pub fn event_text<'a>(label: &'a str, detail: &'a str) -> (&'a str, &'a str) {
    let cut = |s: &'a str, n: usize| {
        let mut n = n.min(s.len());
        while !s.is_char_boundary(n) {
            n -= 1;
        }
        &s[..n]
    };
    let label = cut(label, MAX_EVENT_TEXT);
    (label, cut(detail, MAX_EVENT_TEXT - label.len()))
}

/// Decodes an event packet (magic, version and kind already checked).
fn decode_event(b: &[u8]) -> Result<Packet, DecodeError> {
    let min = HEADER_LEN + 4 + CRC_LEN;
    if b.len() < min {
        return Err(DecodeError::Length {
            got: b.len(),
            expected: min,
        });
    }
    let label_len = u16::from_le_bytes(le(&b[32..34])) as usize;
    let detail_len = u16::from_le_bytes(le(&b[34..36])) as usize;
    let expected = min + label_len + detail_len;
    if b.len() != expected {
        return Err(DecodeError::Length {
            got: b.len(),
            expected,
        });
    }
    let crc = u32::from_le_bytes(le(&b[b.len() - CRC_LEN..]));
    if crc32fast::hash(&b[..b.len() - CRC_LEN]) != crc {
        return Err(DecodeError::Crc);
    }
    let kind = match b[6] {
        1 => EventKind::Begin,
        2 => EventKind::End,
        3 => EventKind::Mark,
        _ => return Err(DecodeError::Event("event kind must be 1, 2 or 3")),
    };
    if b[7] != 0 {
        return Err(DecodeError::Event("segment byte must be 0"));
    }
    if label_len + detail_len > MAX_EVENT_TEXT {
        return Err(DecodeError::Event(
            "label and detail longer than 1200 bytes",
        ));
    }
    if label_len == 0 {
        return Err(DecodeError::Event("empty label"));
    }
    let text = |r: std::ops::Range<usize>| {
        std::str::from_utf8(&b[r])
            .map(str::to_owned)
            .map_err(|_| DecodeError::Event("text is not UTF-8"))
    };
    let label = text(36..36 + label_len)?;
    let detail = text(36 + label_len..36 + label_len + detail_len)?;
    Ok(Packet {
        device_id: u32::from_le_bytes(le(&b[8..12])),
        clock_domain: u32::from_le_bytes(le(&b[12..16])),
        sequence: u64::from_le_bytes(le(&b[16..24])),
        device_time_ns: u64::from_le_bytes(le(&b[24..32])),
        payload: Payload::Event {
            kind,
            label,
            detail,
        },
    })
}

/// Copies a slice of known length into an array (the caller has checked the bounds).
fn le<const N: usize>(s: &[u8]) -> [u8; N] {
    let mut a = [0u8; N];
    a.copy_from_slice(&s[..N]);
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    fn imu() -> Packet {
        Packet {
            device_id: 7,
            clock_domain: 3,
            sequence: 123_456_789_012,
            device_time_ns: 1_767_225_600_000_000_001,
            payload: Payload::Imu {
                segment: Segment::Shank,
                accel: Some([9.81, -0.1, 1e-300]),
                gyro: None,
                orientation: Some([1.0, 0.0, -0.0, f64::MIN_POSITIVE]),
            },
        }
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let mut buf = Vec::new();
        for p in [
            imu(),
            Packet {
                device_id: 1,
                clock_domain: 0,
                sequence: 0,
                device_time_ns: 0,
                payload: Payload::Goniometer { delta_r: -1234.5 },
            },
        ] {
            p.encode(&mut buf);
            assert!(buf.len() <= MAX_DATAGRAM);
            assert_eq!(Packet::decode(&buf).unwrap(), p);
        }
    }

    fn event(kind: EventKind, label: &str, detail: &str) -> Packet {
        Packet {
            device_id: 4,
            clock_domain: 0,
            sequence: 9,
            device_time_ns: 1_500_000_000,
            payload: Payload::Event {
                kind,
                label: label.into(),
                detail: detail.into(),
            },
        }
    }

    #[test]
    fn event_packets_round_trip_and_bad_ones_are_rejected() {
        let mut buf = Vec::new();
        for p in [
            event(EventKind::Begin, "static_stand", ""),
            event(EventKind::End, "trial:walking_1", "speed=1.2 m/s"),
            event(EventKind::Mark, "mark", "genou gauche \u{e9}"),
        ] {
            p.encode(&mut buf);
            assert_eq!(buf[5], KIND_EVENT);
            assert_eq!(Packet::decode(&buf).unwrap(), p);
            for i in 0..buf.len() {
                for bit in 0..8 {
                    let mut b = buf.clone();
                    b[i] ^= 1 << bit;
                    assert!(Packet::decode(&b).is_err(), "flip byte {i} bit {bit}");
                }
            }
            for n in 0..buf.len() {
                assert!(Packet::decode(&buf[..n]).is_err(), "truncated to {n}");
            }
        }
        // Valid CRC but wrong contents: every one is an error, none a panic.
        let reseal = |mut b: Vec<u8>| {
            let n = b.len() - CRC_LEN;
            let crc = crc32fast::hash(&b[..n]);
            b[n..].copy_from_slice(&crc.to_le_bytes());
            b
        };
        event(EventKind::Mark, "m", "ab").encode(&mut buf);
        let mut bad_kind = buf.clone();
        bad_kind[6] = 7;
        let mut bad_seg = buf.clone();
        bad_seg[7] = 1;
        let mut bad_utf8 = buf.clone();
        bad_utf8[37] = 0xff;
        let mut no_label = buf.clone();
        no_label[32..34].copy_from_slice(&0u16.to_le_bytes());
        no_label[34..36].copy_from_slice(&3u16.to_le_bytes());
        for b in [bad_kind, bad_seg, bad_utf8, no_label] {
            assert!(matches!(
                Packet::decode(&reseal(b)),
                Err(DecodeError::Event(_))
            ));
        }
        let mut lying = buf.clone();
        lying[34..36].copy_from_slice(&u16::MAX.to_le_bytes());
        assert!(matches!(
            Packet::decode(&reseal(lying)),
            Err(DecodeError::Length { .. })
        ));
    }

    #[test]
    fn long_event_text_is_cut_at_a_character_boundary() {
        let label = "é".repeat(700);
        let mut buf = Vec::new();
        event(EventKind::Mark, &label, "detail").encode(&mut buf);
        assert!(buf.len() <= MAX_DATAGRAM);
        let Payload::Event {
            label: l, detail, ..
        } = Packet::decode(&buf).unwrap().payload
        else {
            panic!("not an event");
        };
        assert_eq!(l, "é".repeat(600));
        assert_eq!(detail, "");
    }

    #[test]
    fn every_single_byte_flip_and_truncation_is_rejected() {
        let mut buf = Vec::new();
        imu().encode(&mut buf);
        for i in 0..buf.len() {
            for bit in 0..8 {
                let mut b = buf.clone();
                b[i] ^= 1 << bit;
                assert!(Packet::decode(&b).is_err(), "flip byte {i} bit {bit}");
            }
        }
        for n in 0..buf.len() {
            assert!(Packet::decode(&buf[..n]).is_err(), "truncated to {n}");
        }
        assert_eq!(Packet::decode(b"hello world"), Err(DecodeError::Foreign));
        assert_eq!(Packet::decode(b""), Err(DecodeError::Foreign));
        let mut b = buf.clone();
        b.push(0);
        assert!(matches!(
            Packet::decode(&b),
            Err(DecodeError::Length { .. })
        ));
    }
}
