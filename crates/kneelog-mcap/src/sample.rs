//! Typed samples of the kneelog input channels.

use std::collections::BTreeMap;

use kneelog_schema::{
    Acceleration, AngularVelocity, FrameTransform, GoniometerSample, KneeAngle, SchemaMessage,
    SessionEvent, session_event, timestamp_to_ns,
};
use serde::Serialize;

use crate::channel::ChannelSpec;
use crate::error::{Error, Result};
use crate::reader::SessionReader;
use crate::reader::messages::{Filter, MessageIter, RawMessage};
use crate::topics;
use crate::wire;

pub use kneelog_types::{EventKind, Sample, Segment};

/// The protobuf encoding of an [`EventKind`] (the kind itself knows nothing of protobuf).
pub trait EventKindProto: Sized {
    /// The protobuf enum value.
    fn to_proto(self) -> session_event::Kind;
    /// From the protobuf enum value; values from a newer schema read as `Mark`.
    fn from_proto(v: i32) -> Self;
}

impl EventKindProto for EventKind {
    fn to_proto(self) -> session_event::Kind {
        match self {
            EventKind::Begin => session_event::Kind::Begin,
            EventKind::End => session_event::Kind::End,
            EventKind::Mark => session_event::Kind::Mark,
        }
    }

    fn from_proto(v: i32) -> Self {
        match session_event::Kind::try_from(v) {
            Ok(session_event::Kind::Begin) => EventKind::Begin,
            Ok(session_event::Kind::End) => EventKind::End,
            _ => EventKind::Mark,
        }
    }
}

/// What kneelog-mcap adds to a [`Sample`]: the refusal of non-finite values as an error and
/// its protobuf message on its topic.
pub trait SampleExt {
    /// `Err(NonFinite)` when a value is NaN or infinite, for callers that refuse such data.
    fn check_finite(&self) -> Result<()>;
    /// Writes the sample as its protobuf message on its topic (timestamp = log time = t_ns).
    fn write_to<W: std::io::Write + std::io::Seek>(
        &self,
        w: &mut crate::SessionWriter<W>,
    ) -> Result<()>;
}

impl SampleExt for Sample {
    fn check_finite(&self) -> Result<()> {
        if self.is_finite() {
            Ok(())
        } else {
            Err(Error::NonFinite {
                topic: self.topic().to_string(),
                t_ns: self.t_ns(),
            })
        }
    }

    fn write_to<W: std::io::Write + std::io::Seek>(
        &self,
        w: &mut crate::SessionWriter<W>,
    ) -> Result<()> {
        let t = self.t_ns();
        let ts = Some(kneelog_schema::timestamp_from_ns(t));
        let topic = self.topic();
        match self {
            Sample::Goniometer {
                delta_r, sequence, ..
            } => w.write(
                topic,
                t,
                &GoniometerSample {
                    timestamp: ts,
                    delta_r: *delta_r,
                    r_a: None,
                    r_b: None,
                    sequence: *sequence,
                },
            ),
            Sample::Accel { v, sequence, .. } => w.write(
                topic,
                t,
                &Acceleration {
                    timestamp: ts,
                    x: v[0],
                    y: v[1],
                    z: v[2],
                    sequence: *sequence,
                },
            ),
            Sample::Gyro { v, sequence, .. } => w.write(
                topic,
                t,
                &AngularVelocity {
                    timestamp: ts,
                    x: v[0],
                    y: v[1],
                    z: v[2],
                    sequence: *sequence,
                },
            ),
            Sample::Orientation { segment, q, .. } => w.write(
                topic,
                t,
                &FrameTransform {
                    timestamp: ts,
                    parent_frame_id: topics::WORLD_FRAME.to_string(),
                    child_frame_id: match segment {
                        Segment::Thigh => topics::THIGH_IMU_FRAME,
                        Segment::Shank => topics::SHANK_IMU_FRAME,
                    }
                    .to_string(),
                    translation: Some(kneelog_schema::Vector3 {
                        x: 0.0,
                        y: 0.0,
                        z: 0.0,
                    }),
                    rotation: Some(kneelog_schema::Quaternion {
                        w: q[0],
                        x: q[1],
                        y: q[2],
                        z: q[3],
                    }),
                },
            ),
            Sample::ReferenceAngle { degrees, .. } | Sample::TruthAngle { degrees, .. } => w.write(
                topic,
                t,
                &KneeAngle {
                    timestamp: ts,
                    degrees: *degrees,
                    valid: true,
                },
            ),
            Sample::Event {
                kind,
                label,
                detail,
                ..
            } => w.write(
                topic,
                t,
                &SessionEvent {
                    timestamp: ts,
                    kind: kind.to_proto() as i32,
                    label: label.clone(),
                    detail: detail.clone(),
                },
            ),
        }
    }
}

/// The parts of a message that decoding needs: owned ([`RawMessage`]) and borrowed
/// ([`MessageView`](crate::MessageView)) messages both lend them.
struct Parts<'a> {
    channel: &'a ChannelSpec,
    log_time_ns: u64,
    offset: u64,
    data: &'a [u8],
}

impl<'a> From<&'a RawMessage> for Parts<'a> {
    fn from(m: &'a RawMessage) -> Self {
        Parts {
            channel: &m.channel,
            log_time_ns: m.log_time_ns,
            offset: m.offset,
            data: &m.data,
        }
    }
}

/// Refuses a channel whose schema is not `M`'s.
fn check_schema<M: SchemaMessage>(m: &Parts<'_>) -> Result<()> {
    let ch = &m.channel;
    if ch.schema_name != M::FULL_NAME || ch.message_encoding != kneelog_schema::MESSAGE_ENCODING {
        return Err(Error::UnknownSchema {
            topic: ch.topic.clone(),
            schema: ch.schema_name.clone(),
            encoding: ch.message_encoding.clone(),
            expected: M::FULL_NAME.to_string(),
        });
    }
    Ok(())
}

/// Decodes with `fast` (the [`crate::wire`] fast path) when it understands the bytes, else
/// with prost into `M` and `slow`: the same value either way, and prost's error when the
/// bytes are bad.
fn decode_with<M: SchemaMessage, T>(
    m: &Parts<'_>,
    fast: impl FnOnce(&[u8]) -> Option<T>,
    slow: impl FnOnce(M) -> T,
) -> Result<T> {
    check_schema::<M>(m)?;
    match fast(m.data) {
        Some(v) => Ok(v),
        None => decode::<M>(m).map(slow),
    }
}

fn decode<M: SchemaMessage>(m: &Parts<'_>) -> Result<M> {
    check_schema::<M>(m)?;
    let ch = &m.channel;
    M::decode(m.data).map_err(|source| Error::Decode {
        topic: ch.topic.clone(),
        log_time_ns: m.log_time_ns,
        offset: m.offset,
        source,
    })
}

fn time_of(ts: Option<&kneelog_schema::Timestamp>, log_time: u64) -> u64 {
    ts.and_then(timestamp_to_ns).unwrap_or(log_time)
}

/// Outcome of decoding one raw message.
enum Decoded {
    Sample(Sample),
    /// Not an input topic of the contract.
    UnknownTopic,
    /// A knee angle flagged invalid by its producer.
    Invalid,
}

/// Which input topic a channel carries: what [`decode_inner`] dispatches on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Goniometer,
    Accel(Segment),
    Gyro(Segment),
    Orientation(Segment),
    Reference,
    Truth,
    Events,
}

impl Kind {
    /// The kind of an input topic; `None` for any other topic.
    fn of(topic: &str) -> Option<Self> {
        let seg = |t: &str| {
            if t.starts_with("/thigh/") {
                Segment::Thigh
            } else {
                Segment::Shank
            }
        };
        Some(match topic {
            topics::GONIOMETER => Kind::Goniometer,
            topics::THIGH_ACCEL | topics::SHANK_ACCEL => Kind::Accel(seg(topic)),
            topics::THIGH_GYRO | topics::SHANK_GYRO => Kind::Gyro(seg(topic)),
            topics::THIGH_ORIENTATION | topics::SHANK_ORIENTATION => Kind::Orientation(seg(topic)),
            topics::REFERENCE_KNEE_ANGLE => Kind::Reference,
            topics::TRUTH_KNEE_ANGLE => Kind::Truth,
            topics::EVENTS => Kind::Events,
            _ => return None,
        })
    }

    /// Whether `ch` has the schema and encoding this kind is decoded with.
    fn schema_matches(self, ch: &ChannelSpec) -> bool {
        let name = match self {
            Kind::Goniometer => GoniometerSample::FULL_NAME,
            Kind::Accel(_) => Acceleration::FULL_NAME,
            Kind::Gyro(_) => AngularVelocity::FULL_NAME,
            Kind::Orientation(_) => FrameTransform::FULL_NAME,
            Kind::Reference | Kind::Truth => KneeAngle::FULL_NAME,
            Kind::Events => SessionEvent::FULL_NAME,
        };
        ch.schema_name == name && ch.message_encoding == kneelog_schema::MESSAGE_ENCODING
    }
}

fn decode_inner(m: &Parts<'_>) -> Result<Decoded> {
    match Kind::of(m.channel.topic.as_str()) {
        Some(kind) => decode_kind(kind, Checked::No, m),
        None => Ok(Decoded::UnknownTopic),
    }
}

/// Whether the channel's schema was already checked against the kind (once per channel
/// instead of once per message, in [`SampleDecoder`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Checked {
    Yes,
    No,
}

/// Decodes with `fast` when it understands the bytes, else with prost: [`decode_with`]
/// after a schema check made once for the channel.
fn decode_checked<M: SchemaMessage, T>(
    checked: Checked,
    m: &Parts<'_>,
    fast: impl FnOnce(&[u8]) -> Option<T>,
    slow: impl FnOnce(M) -> T,
) -> Result<T> {
    if checked == Checked::No {
        return decode_with(m, fast, slow);
    }
    match fast(m.data) {
        Some(v) => Ok(v),
        None => decode::<M>(m).map(slow),
    }
}

fn decode_kind(kind: Kind, checked: Checked, m: &Parts<'_>) -> Result<Decoded> {
    let s = match kind {
        Kind::Goniometer => {
            let g = decode_checked(checked, m, wire::goniometer, |g: GoniometerSample| {
                wire::Goniometer {
                    timestamp: g.timestamp,
                    delta_r: g.delta_r,
                    sequence: g.sequence,
                }
            })?;
            Sample::Goniometer {
                t_ns: time_of(g.timestamp.as_ref(), m.log_time_ns),
                delta_r: g.delta_r,
                sequence: g.sequence,
            }
        }
        Kind::Accel(segment) => {
            let a = decode_checked(checked, m, wire::vector, |a: Acceleration| wire::Vector {
                timestamp: a.timestamp,
                v: [a.x, a.y, a.z],
                sequence: a.sequence,
            })?;
            Sample::Accel {
                segment,
                t_ns: time_of(a.timestamp.as_ref(), m.log_time_ns),
                v: a.v,
                sequence: a.sequence,
            }
        }
        Kind::Gyro(segment) => {
            let a = decode_checked(checked, m, wire::vector, |a: AngularVelocity| {
                wire::Vector {
                    timestamp: a.timestamp,
                    v: [a.x, a.y, a.z],
                    sequence: a.sequence,
                }
            })?;
            Sample::Gyro {
                segment,
                t_ns: time_of(a.timestamp.as_ref(), m.log_time_ns),
                v: a.v,
                sequence: a.sequence,
            }
        }
        Kind::Orientation(segment) => {
            let f = decode_checked(checked, m, wire::transform, |f: FrameTransform| {
                wire::Transform {
                    timestamp: f.timestamp,
                    rotation: f.rotation.map(|r| [r.w, r.x, r.y, r.z]),
                }
            })?;
            // A missing rotation is the identity in protobuf's default-value sense, but a
            // transform without one carries no orientation: treat it as non-finite data.
            Sample::Orientation {
                segment,
                t_ns: time_of(f.timestamp.as_ref(), m.log_time_ns),
                q: f.rotation.unwrap_or([f64::NAN; 4]),
            }
        }
        Kind::Reference | Kind::Truth => {
            let k = decode_checked(checked, m, wire::angle, |k: KneeAngle| wire::Angle {
                timestamp: k.timestamp,
                degrees: k.degrees,
                valid: k.valid,
            })?;
            if !k.valid {
                return Ok(Decoded::Invalid);
            }
            let t_ns = time_of(k.timestamp.as_ref(), m.log_time_ns);
            if kind == Kind::Reference {
                Sample::ReferenceAngle {
                    t_ns,
                    degrees: k.degrees,
                }
            } else {
                Sample::TruthAngle {
                    t_ns,
                    degrees: k.degrees,
                }
            }
        }
        Kind::Events => {
            let e: SessionEvent = decode(m)?;
            Sample::Event {
                t_ns: time_of(e.timestamp.as_ref(), m.log_time_ns),
                kind: EventKind::from_proto(e.kind),
                label: e.label,
                detail: e.detail,
            }
        }
    };
    Ok(Decoded::Sample(s))
}

/// [`decode_sample_view`] with the topic and schema resolved once for a channel: a reader
/// of many messages of few channels (fuse's) looks each channel up once, not each message.
/// Decodes exactly as [`decode_sample_view`] (values, `None`s and errors).
#[derive(Debug, Clone, Copy)]
pub struct SampleDecoder {
    kind: Option<Kind>,
    checked: Checked,
}

impl SampleDecoder {
    /// The decoder of the messages of `channel`.
    pub fn new(channel: &ChannelSpec) -> Self {
        let kind = Kind::of(&channel.topic);
        let checked = match kind {
            Some(k) if k.schema_matches(channel) => Checked::Yes,
            _ => Checked::No,
        };
        Self { kind, checked }
    }

    /// Whether the channel is an input topic (its messages may decode to samples).
    pub fn is_input(&self) -> bool {
        self.kind.is_some()
    }

    /// Decodes `v`, a message of the channel this decoder was made for.
    pub fn decode(&self, v: &crate::MessageView<'_>, chunk_offset: u64) -> Result<Option<Sample>> {
        let Some(kind) = self.kind else {
            return Ok(None);
        };
        let parts = Parts {
            channel: v.channel,
            log_time_ns: v.log_time_ns,
            offset: chunk_offset,
            data: v.data,
        };
        Ok(match decode_kind(kind, self.checked, &parts)? {
            Decoded::Sample(s) => Some(s),
            Decoded::UnknownTopic | Decoded::Invalid => None,
        })
    }
}

/// Decodes one raw message of an input topic into a [`Sample`]; `Ok(None)` for topics that
/// are not input channels (derived, foreign) and for knee angles marked invalid. Errors as
/// [`SessionReader::samples`]: `UnknownSchema` for a known topic with another schema,
/// `Decode` for bytes that do not decode.
pub fn decode_sample(m: &RawMessage) -> Result<Option<Sample>> {
    Ok(match decode_inner(&m.into())? {
        Decoded::Sample(s) => Some(s),
        Decoded::UnknownTopic | Decoded::Invalid => None,
    })
}

/// [`decode_sample`] for a message borrowed from a [`Chunk`](crate::Chunk); `chunk_offset`
/// (the chunk's file offset) is what a decode error reports as the position.
pub fn decode_sample_view(v: &crate::MessageView<'_>, chunk_offset: u64) -> Result<Option<Sample>> {
    let parts = Parts {
        channel: v.channel,
        log_time_ns: v.log_time_ns,
        offset: chunk_offset,
        data: v.data,
    };
    Ok(match decode_inner(&parts)? {
        Decoded::Sample(s) => Some(s),
        Decoded::UnknownTopic | Decoded::Invalid => None,
    })
}

/// Iterator over typed [`Sample`]s; see [`SessionReader::samples`].
pub struct SampleIter<'r> {
    inner: MessageIter<'r>,
    skipped: BTreeMap<String, u64>,
    invalid: BTreeMap<String, u64>,
}

impl SampleIter<'_> {
    /// Messages skipped because their topic is not an input channel, per topic.
    pub fn skipped(&self) -> &BTreeMap<String, u64> {
        &self.skipped
    }

    /// Knee-angle messages skipped because their producer marked them invalid, per topic.
    pub fn invalid(&self) -> &BTreeMap<String, u64> {
        &self.invalid
    }
}

impl Iterator for SampleIter<'_> {
    type Item = Result<Sample>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            let m = match self.inner.next()? {
                Ok(m) => m,
                Err(e) => return Some(Err(e)),
            };
            match decode_inner(&(&m).into()) {
                Ok(Decoded::Sample(s)) => return Some(Ok(s)),
                Ok(Decoded::UnknownTopic) => {
                    *self.skipped.entry(m.channel.topic.clone()).or_insert(0) += 1;
                }
                Ok(Decoded::Invalid) => {
                    *self.invalid.entry(m.channel.topic.clone()).or_insert(0) += 1;
                }
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

impl SessionReader {
    /// Typed samples of the input topics matching `filter`, in log-time order. Other
    /// topics are skipped and counted ([`SampleIter::skipped`]). Values are passed on as
    /// stored, NaN included (the [`Aligner`](crate::Aligner) drops and counts those).
    pub fn samples(&self, filter: &Filter) -> Result<SampleIter<'_>> {
        Ok(SampleIter {
            inner: self.messages(filter)?,
            skipped: BTreeMap::new(),
            invalid: BTreeMap::new(),
        })
    }
}

/// One entry of `/events`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Event {
    /// Time, ns.
    pub t_ns: u64,
    /// Begin, end or mark.
    pub kind: EventKind,
    /// Window label (`static_stand`, `calibration_flexions`, `trial:<name>`, ...).
    pub label: String,
    /// Free detail.
    pub detail: String,
}

/// Every `/events` entry in time order (reads only the chunks holding events).
pub fn events(reader: &SessionReader) -> Result<Vec<Event>> {
    let mut out = Vec::new();
    for s in reader.samples(&Filter::topics([topics::EVENTS]))? {
        if let Sample::Event {
            t_ns,
            kind,
            label,
            detail,
        } = s?
        {
            out.push(Event {
                t_ns,
                kind,
                label,
                detail,
            });
        }
    }
    Ok(out)
}
