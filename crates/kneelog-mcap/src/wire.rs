//! A fast path for decoding the five input messages that make up nearly every message of a
//! session (goniometer, accelerations, angular velocities, orientations, knee angles).
//!
//! Why: with the prost-generated types these decodes were ~8 % of a fuse's CPU, most of it
//! generic merge code and two `String` allocations per orientation (the frame ids, which
//! the fusion never reads). This parser reads the protobuf wire format straight into the
//! few values a [`crate::Sample`] needs.
//!
//! Invariant: it never disagrees with prost. It accepts only what it fully understands (the
//! fields of the schema with their own wire types, scalars in any order and repeated
//! (last one wins, as protobuf says), each sub-message at most once) and answers `None` for
//! anything else: unknown fields, groups, a repeated sub-message, malformed bytes, invalid
//! UTF-8. The caller then decodes with prost, which gives the value or the exact error it
//! always gave. `tests` checks this against prost on random and mutated messages.

use kneelog_schema::Timestamp;

/// A cursor over protobuf wire bytes.
struct Cur<'a> {
    b: &'a [u8],
    pos: usize,
}

/// Wire type of a varint field.
const VARINT: u8 = 0;
/// Wire type of a fixed 64-bit field.
const FIXED64: u8 = 1;
/// Wire type of a length-delimited field.
const LEN: u8 = 2;

impl<'a> Cur<'a> {
    fn new(b: &'a [u8]) -> Self {
        Self { b, pos: 0 }
    }

    fn done(&self) -> bool {
        self.pos >= self.b.len()
    }

    /// A varint of at most 10 bytes whose 10th byte is 0 or 1 (what prost accepts).
    #[inline]
    fn varint(&mut self) -> Option<u64> {
        // Keys and small values are one byte: most varints of a message.
        let first = *self.b.get(self.pos)?;
        if first < 0x80 {
            self.pos += 1;
            return Some(u64::from(first));
        }
        self.varint_long()
    }

    /// [`varint`](Self::varint) past its one-byte case.
    fn varint_long(&mut self) -> Option<u64> {
        let mut v = 0u64;
        for i in 0..10 {
            let byte = *self.b.get(self.pos)?;
            self.pos += 1;
            if i == 9 && byte > 1 {
                return None;
            }
            v |= u64::from(byte & 0x7f) << (7 * i);
            if byte < 0x80 {
                return Some(v);
            }
        }
        None
    }

    /// Field number and wire type; `None` for keys prost would refuse (or that we skip).
    fn key(&mut self) -> Option<(u64, u8)> {
        let k = self.varint()?;
        if k > u64::from(u32::MAX) {
            return None;
        }
        let field = k >> 3;
        if field == 0 {
            return None;
        }
        Some((field, (k & 7) as u8))
    }

    fn fixed64(&mut self) -> Option<f64> {
        let end = self.pos.checked_add(8)?;
        let bytes: [u8; 8] = self.b.get(self.pos..end)?.try_into().ok()?;
        self.pos = end;
        Some(f64::from_le_bytes(bytes))
    }

    fn bytes(&mut self) -> Option<&'a [u8]> {
        let n = usize::try_from(self.varint()?).ok()?;
        let end = self.pos.checked_add(n)?;
        let s = self.b.get(self.pos..end)?;
        self.pos = end;
        Some(s)
    }
}

/// `google.protobuf.Timestamp` (seconds, nanos).
fn timestamp(b: &[u8]) -> Option<Timestamp> {
    let mut c = Cur::new(b);
    let mut t = Timestamp::default();
    while !c.done() {
        match c.key()? {
            (1, VARINT) => t.seconds = c.varint()? as i64,
            (2, VARINT) => t.nanos = c.varint()? as i32,
            _ => return None,
        }
    }
    Some(t)
}

/// Sets a sub-message slot, refusing a second occurrence (prost would merge the two).
fn once<T>(slot: &mut Option<T>, v: Option<T>) -> Option<()> {
    if slot.is_some() {
        return None;
    }
    *slot = Some(v?);
    Some(())
}

/// The fields of `kneelog.v1.GoniometerSample` the samples use.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Goniometer {
    pub timestamp: Option<Timestamp>,
    pub delta_r: f64,
    pub sequence: u64,
}

/// Decodes a `kneelog.v1.GoniometerSample` (`r_a`, `r_b` are checked and dropped).
pub(crate) fn goniometer(b: &[u8]) -> Option<Goniometer> {
    let mut c = Cur::new(b);
    let mut g = Goniometer {
        timestamp: None,
        delta_r: 0.0,
        sequence: 0,
    };
    while !c.done() {
        match c.key()? {
            (1, LEN) => once(&mut g.timestamp, timestamp(c.bytes()?))?,
            (2, FIXED64) => g.delta_r = c.fixed64()?,
            (3 | 4, FIXED64) => {
                c.fixed64()?;
            }
            (5, VARINT) => g.sequence = c.varint()?,
            _ => return None,
        }
    }
    Some(g)
}

/// The fields of `kneelog.v1.Acceleration` or `kneelog.v1.AngularVelocity` (same layout).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Vector {
    pub timestamp: Option<Timestamp>,
    pub v: [f64; 3],
    pub sequence: u64,
}

/// Decodes a `kneelog.v1.Acceleration` or `kneelog.v1.AngularVelocity`.
pub(crate) fn vector(b: &[u8]) -> Option<Vector> {
    let mut c = Cur::new(b);
    let mut a = Vector {
        timestamp: None,
        v: [0.0; 3],
        sequence: 0,
    };
    while !c.done() {
        match c.key()? {
            (1, LEN) => once(&mut a.timestamp, timestamp(c.bytes()?))?,
            (f @ 2..=4, FIXED64) => a.v[(f - 2) as usize] = c.fixed64()?,
            (5, VARINT) => a.sequence = c.varint()?,
            _ => return None,
        }
    }
    Some(a)
}

/// The fields of `foxglove.FrameTransform` the samples use.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Transform {
    pub timestamp: Option<Timestamp>,
    /// `[w, x, y, z]`, `None` when the message has no rotation.
    pub rotation: Option<[f64; 4]>,
}

/// Doubles of fields 1..=N of a message of doubles only (`foxglove.Vector3`, `Quaternion`).
fn doubles<const N: usize>(b: &[u8]) -> Option<[f64; N]> {
    let mut c = Cur::new(b);
    let mut v = [0.0; N];
    while !c.done() {
        match c.key()? {
            (f, FIXED64) if (1..=N as u64).contains(&f) => v[(f - 1) as usize] = c.fixed64()?,
            _ => return None,
        }
    }
    Some(v)
}

/// Decodes a `foxglove.FrameTransform` (frame ids checked as UTF-8, translation checked;
/// both dropped).
pub(crate) fn transform(b: &[u8]) -> Option<Transform> {
    let mut c = Cur::new(b);
    let mut t = Transform {
        timestamp: None,
        rotation: None,
    };
    let mut translation = None;
    while !c.done() {
        match c.key()? {
            (1, LEN) => once(&mut t.timestamp, timestamp(c.bytes()?))?,
            (2 | 3, LEN) => {
                std::str::from_utf8(c.bytes()?).ok()?;
            }
            (4, LEN) => once(&mut translation, doubles::<3>(c.bytes()?))?,
            (5, LEN) => {
                let [x, y, z, w] = doubles::<4>(c.bytes()?)?;
                once(&mut t.rotation, Some([w, x, y, z]))?;
            }
            _ => return None,
        }
    }
    Some(t)
}

/// The fields of `kneelog.v1.KneeAngle`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Angle {
    pub timestamp: Option<Timestamp>,
    pub degrees: f64,
    pub valid: bool,
}

/// Decodes a `kneelog.v1.KneeAngle`.
pub(crate) fn angle(b: &[u8]) -> Option<Angle> {
    let mut c = Cur::new(b);
    let mut k = Angle {
        timestamp: None,
        degrees: 0.0,
        valid: false,
    };
    while !c.done() {
        match c.key()? {
            (1, LEN) => once(&mut k.timestamp, timestamp(c.bytes()?))?,
            (2, FIXED64) => k.degrees = c.fixed64()?,
            (3, VARINT) => k.valid = c.varint()? != 0,
            _ => return None,
        }
    }
    Some(k)
}

#[cfg(test)]
mod tests {
    use super::*;
    use kneelog_schema::{
        Acceleration, AngularVelocity, FrameTransform, GoniometerSample, KneeAngle, Quaternion,
        Vector3,
    };
    use proptest::prelude::*;
    use prost::Message;

    fn same(a: f64, b: f64) -> bool {
        a.to_bits() == b.to_bits()
    }

    fn any_f64() -> impl Strategy<Value = f64> {
        prop_oneof![
            any::<f64>(),
            Just(0.0),
            Just(-0.0),
            Just(f64::NAN),
            -1e3..1e3f64
        ]
    }

    fn any_ts() -> impl Strategy<Value = Option<Timestamp>> {
        proptest::option::of(
            (any::<i64>(), any::<i32>()).prop_map(|(seconds, nanos)| Timestamp { seconds, nanos }),
        )
    }

    fn any_str() -> impl Strategy<Value = String> {
        prop_oneof![Just(String::new()), "[a-z_/]{0,12}", any::<String>()]
    }

    /// Byte-level changes prost must judge: truncation, a flipped byte, an inserted or
    /// duplicated span, an appended unknown or repeated field.
    fn mutate(bytes: Vec<u8>, op: u8, at: usize, v: u8) -> Vec<u8> {
        let mut b = bytes;
        let n = b.len();
        let at = if n == 0 { 0 } else { at % n };
        match op % 7 {
            0 => b.truncate(at),
            1 if n > 0 => b[at] ^= v | 1,
            2 => b.insert(at, v),
            3 => {
                let dup = b[at..].to_vec();
                b.extend_from_slice(&dup);
            }
            4 => b.extend_from_slice(&[((v % 15) + 1) << 3, v]),
            5 => b.extend_from_slice(&[0x0a, 0x02, 0x08, v & 0x7f]),
            _ => b.extend_from_slice(&[v, v, v]),
        }
        b
    }

    fn check_gonio(b: &[u8]) {
        let want = GoniometerSample::decode(b);
        match (goniometer(b), want) {
            (Some(g), Ok(w)) => {
                assert_eq!(g.timestamp, w.timestamp);
                assert!(same(g.delta_r, w.delta_r));
                assert_eq!(g.sequence, w.sequence);
            }
            (Some(g), Err(e)) => panic!("fast path accepted {b:?} as {g:?}; prost: {e}"),
            (None, _) => {}
        }
    }

    fn check_vector(b: &[u8]) {
        for (fast, want) in [
            (
                vector(b),
                Acceleration::decode(b).map(|a| (a.timestamp, [a.x, a.y, a.z], a.sequence)),
            ),
            (
                vector(b),
                AngularVelocity::decode(b).map(|a| (a.timestamp, [a.x, a.y, a.z], a.sequence)),
            ),
        ] {
            match (fast, want) {
                (Some(g), Ok((ts, v, seq))) => {
                    assert_eq!(g.timestamp, ts);
                    assert!(g.v.iter().zip(v).all(|(a, b)| same(*a, b)));
                    assert_eq!(g.sequence, seq);
                }
                (Some(g), Err(e)) => panic!("fast path accepted {b:?} as {g:?}; prost: {e}"),
                (None, _) => {}
            }
        }
    }

    fn check_transform(b: &[u8]) {
        match (transform(b), FrameTransform::decode(b)) {
            (Some(g), Ok(w)) => {
                assert_eq!(g.timestamp, w.timestamp);
                let want = w.rotation.map(|r| [r.w, r.x, r.y, r.z]);
                match (g.rotation, want) {
                    (Some(a), Some(b)) => {
                        assert!(a.iter().zip(b).all(|(x, y)| same(*x, y)), "{a:?} {b:?}")
                    }
                    (a, b) => assert_eq!(a.is_some(), b.is_some()),
                }
            }
            (Some(g), Err(e)) => panic!("fast path accepted {b:?} as {g:?}; prost: {e}"),
            (None, _) => {}
        }
    }

    fn check_angle(b: &[u8]) {
        match (angle(b), KneeAngle::decode(b)) {
            (Some(g), Ok(w)) => {
                assert_eq!(g.timestamp, w.timestamp);
                assert!(same(g.degrees, w.degrees));
                assert_eq!(g.valid, w.valid);
            }
            (Some(g), Err(e)) => panic!("fast path accepted {b:?} as {g:?}; prost: {e}"),
            (None, _) => {}
        }
    }

    #[test]
    fn canonical_messages_take_the_fast_path() {
        let ts = Some(Timestamp {
            seconds: 1_700_000_000,
            nanos: 10_000_000,
        });
        let g = GoniometerSample {
            timestamp: ts,
            delta_r: 12.5,
            r_a: Some(1.0),
            r_b: None,
            sequence: 7,
        };
        let fast = goniometer(&g.encode_to_vec()).expect("fast");
        assert_eq!((fast.timestamp, fast.delta_r, fast.sequence), (ts, 12.5, 7));
        let t = FrameTransform {
            timestamp: ts,
            parent_frame_id: "world".into(),
            child_frame_id: "thigh".into(),
            translation: Some(Vector3 {
                x: 1.0,
                y: 2.0,
                z: 3.0,
            }),
            rotation: Some(Quaternion {
                x: 0.1,
                y: 0.2,
                z: 0.3,
                w: 0.9,
            }),
        };
        let fast = transform(&t.encode_to_vec()).expect("fast");
        assert_eq!(fast.rotation, Some([0.9, 0.1, 0.2, 0.3]));
        // Not understood, so left to prost: an unknown field, a repeated sub-message.
        let mut b = g.encode_to_vec();
        b.extend_from_slice(&[0x30, 0x01]);
        assert!(goniometer(&b).is_none());
        assert!(GoniometerSample::decode(&b[..]).is_ok());
        let mut b = t.encode_to_vec();
        b.extend_from_slice(&[0x2a, 0x00]);
        assert!(transform(&b).is_none());
        // Invalid UTF-8 in a frame id: prost's error, not ours.
        let bad = [0x12, 0x01, 0xff];
        assert!(transform(&bad).is_none());
        assert!(FrameTransform::decode(&bad[..]).is_err());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        #[test]
        fn the_fast_path_agrees_with_prost(
            ts in any_ts(),
            d in proptest::array::uniform4(any_f64()),
            opt in proptest::option::of(any_f64()),
            seq in any::<u64>(),
            valid in any::<bool>(),
            names in (any_str(), any_str()),
            rot in proptest::option::of(Just(())),
            muts in proptest::collection::vec((any::<u8>(), any::<usize>(), any::<u8>()), 0..3),
        ) {
            let g = GoniometerSample { timestamp: ts, delta_r: d[0], r_a: opt, r_b: Some(d[1]), sequence: seq }
                .encode_to_vec();
            let a = Acceleration { timestamp: ts, x: d[0], y: d[1], z: d[2], sequence: seq }.encode_to_vec();
            let t = FrameTransform {
                timestamp: ts,
                parent_frame_id: names.0,
                child_frame_id: names.1,
                translation: opt.map(|x| Vector3 { x, y: d[1], z: d[2] }),
                rotation: rot.map(|()| Quaternion { x: d[0], y: d[1], z: d[2], w: d[3] }),
            }
            .encode_to_vec();
            let k = KneeAngle { timestamp: ts, degrees: d[3], valid }.encode_to_vec();
            // Unmutated, canonical encodings always take the fast path.
            prop_assert!(goniometer(&g).is_some());
            prop_assert!(vector(&a).is_some());
            prop_assert!(transform(&t).is_some());
            prop_assert!(angle(&k).is_some());
            for (bytes, check) in [
                (g, check_gonio as fn(&[u8])),
                (a, check_vector),
                (t, check_transform),
                (k, check_angle),
            ] {
                let mut b = bytes;
                check(&b);
                for (op, at, v) in &muts {
                    b = mutate(b, *op, *at, *v);
                    check(&b);
                }
            }
        }

        #[test]
        fn random_bytes_never_make_the_fast_path_disagree(b in proptest::collection::vec(any::<u8>(), 0..64)) {
            check_gonio(&b);
            check_vector(&b);
            check_transform(&b);
            check_angle(&b);
        }
    }
}
