//! kneelog's channel types: prost structs generated from `schemas/` and the protobuf
//! descriptors that MCAP files embed as schema data, so any protobuf-aware reader
//! (Foxglove, Python `mcap-protobuf-support`, Rerun's importer) decodes kneelog sessions.
//!
//! The `.proto` files are the contract; this crate adds nothing but the glue.

#![allow(missing_docs)] // generated code carries the .proto comments as docs

/// Messages of package `kneelog.v1`.
pub mod kneelog {
    /// Version 1 of kneelog's channel messages (fields are only ever added).
    pub mod v1 {
        include!(concat!(env!("OUT_DIR"), "/kneelog.v1.rs"));
    }
}

/// Foxglove's published schemas that kneelog writes (`schemas/foxglove`, copied verbatim
/// from foxglove-sdk under its MIT licence): transforms, the leg model, the event log.
pub mod foxglove {
    include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
}

pub mod frames;

mod descriptors {
    include!(concat!(env!("OUT_DIR"), "/descriptors.rs"));
}

pub use descriptors::DESCRIPTORS;
pub use foxglove::{
    Color, CubePrimitive, FrameTransform, FrameTransforms, Log, PackedElementField, PointCloud,
    Pose, Quaternion, SceneEntity, SceneUpdate, Vector3,
};
pub use frames::{FusedRow, RaggedBlock};
pub use kneelog::v1::{
    Acceleration, Alignment, AngularVelocity, Calibration, FusedFrames, GoniometerSample,
    Innovation, KneeAngle, Misalignment, SegmentAlignment, SessionEvent, session_event,
};
pub use prost;
pub use prost_types::Timestamp;

/// MCAP schema encoding of every kneelog channel.
pub const SCHEMA_ENCODING: &str = "protobuf";
/// MCAP message encoding of every kneelog channel.
pub const MESSAGE_ENCODING: &str = "protobuf";

/// A message type that can be written to an MCAP channel: its protobuf full name and the
/// FileDescriptorSet to store as schema data.
pub trait SchemaMessage: prost::Message + Default {
    /// Full protobuf name, e.g. `kneelog.v1.GoniometerSample`; also the MCAP schema name.
    const FULL_NAME: &'static str;

    /// The serialized FileDescriptorSet (the message's file and its imports).
    fn descriptor_set() -> &'static [u8] {
        descriptor_set(Self::FULL_NAME).unwrap_or(&[])
    }
}

/// Looks up the serialized FileDescriptorSet of a message by its full name.
pub fn descriptor_set(full_name: &str) -> Option<&'static [u8]> {
    DESCRIPTORS
        .iter()
        .find(|(n, _)| *n == full_name)
        .map(|(_, d)| *d)
}

macro_rules! schema_messages {
    ($($ty:ty => $name:literal),* $(,)?) => {
        $(impl SchemaMessage for $ty { const FULL_NAME: &'static str = $name; })*
    };
}

schema_messages! {
    GoniometerSample => "kneelog.v1.GoniometerSample",
    Acceleration => "kneelog.v1.Acceleration",
    AngularVelocity => "kneelog.v1.AngularVelocity",
    KneeAngle => "kneelog.v1.KneeAngle",
    SessionEvent => "kneelog.v1.SessionEvent",
    Calibration => "kneelog.v1.Calibration",
    Innovation => "kneelog.v1.Innovation",
    Alignment => "kneelog.v1.Alignment",
    Misalignment => "kneelog.v1.Misalignment",
    FrameTransform => "foxglove.FrameTransform",
    FrameTransforms => "foxglove.FrameTransforms",
    Log => "foxglove.Log",
    SceneUpdate => "foxglove.SceneUpdate",
    PointCloud => "foxglove.PointCloud",
    FusedFrames => "kneelog.v1.FusedFrames",
}

/// Converts nanoseconds since the Unix epoch (or session start) to a protobuf Timestamp.
pub fn timestamp_from_ns(ns: u64) -> Timestamp {
    Timestamp {
        seconds: (ns / 1_000_000_000) as i64,
        nanos: (ns % 1_000_000_000) as i32,
    }
}

/// Converts a protobuf Timestamp to nanoseconds; `None` when negative or out of range.
pub fn timestamp_to_ns(ts: &Timestamp) -> Option<u64> {
    if ts.seconds < 0 || !(0..1_000_000_000).contains(&ts.nanos) {
        return None;
    }
    (ts.seconds as u64)
        .checked_mul(1_000_000_000)?
        .checked_add(ts.nanos as u64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    #[test]
    fn every_message_has_a_descriptor_naming_it() {
        for (name, bytes) in DESCRIPTORS {
            let set = prost_types::FileDescriptorSet::decode(*bytes).expect("decodes");
            let last = set.file.last().expect("has files");
            let short = name.rsplit('.').next().expect("name");
            assert!(
                last.message_type.iter().any(|m| m.name() == short),
                "{name} not in its own descriptor's last file"
            );
            // Imports come before their users.
            let mut seen = std::collections::BTreeSet::new();
            for f in &set.file {
                for d in &f.dependency {
                    assert!(seen.contains(d), "{} imported before defined in {name}", d);
                }
                seen.insert(f.name().to_string());
            }
        }
        assert!(descriptor_set(FrameTransform::FULL_NAME).is_some());
        assert!(descriptor_set("kneelog.v1.Nope").is_none());
    }

    #[test]
    fn timestamp_round_trip_and_rejects_negative() {
        for ns in [
            0u64,
            1,
            999_999_999,
            1_000_000_000,
            1_765_000_000_123_456_789,
        ] {
            assert_eq!(timestamp_to_ns(&timestamp_from_ns(ns)), Some(ns));
        }
        assert_eq!(
            timestamp_to_ns(&Timestamp {
                seconds: -1,
                nanos: 0
            }),
            None
        );
        assert_eq!(
            timestamp_to_ns(&Timestamp {
                seconds: 0,
                nanos: -5
            }),
            None
        );
    }

    #[test]
    fn goniometer_round_trip() {
        let s = GoniometerSample {
            timestamp: Some(timestamp_from_ns(42)),
            delta_r: -12.5,
            r_a: Some(100.0),
            r_b: None,
            sequence: 7,
        };
        let back = GoniometerSample::decode(s.encode_to_vec().as_slice()).expect("decode");
        assert_eq!(back, s);
    }
}
