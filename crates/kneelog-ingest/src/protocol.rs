//! The kneelog UDP datagram protocol, version 1 (docs/protocol.md): one sample per datagram,
//! little-endian, CRC-32 trailer.

use kneelog_mcap::Segment;

/// First four bytes of every kneelog datagram; anything else is a foreign packet.
pub const MAGIC: [u8; 4] = *b"KNLG";
/// Protocol version this codec speaks.
pub const VERSION: u8 = 1;
/// Size of the fixed header (magic .. device time), bytes.
pub const HEADER_LEN: usize = 32;
/// Size of the CRC-32 trailer, bytes.
pub const CRC_LEN: usize = 4;
/// Largest datagram the protocol produces (an IMU packet with every part), bytes.
pub const MAX_DATAGRAM: usize = HEADER_LEN + 8 * 10 + CRC_LEN;

/// `kind` byte of a goniometer packet.
pub const KIND_GONIOMETER: u8 = 1;
/// `kind` byte of an IMU packet.
pub const KIND_IMU: u8 = 2;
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
        if kind != KIND_GONIOMETER && kind != KIND_IMU {
            return Err(DecodeError::Kind(kind));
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
