//! kneelog session I/O over MCAP.
//!
//! - [`SessionWriter`]: zstd-chunked MCAP with every index on, chunks closed at least every
//!   second of data, byte-for-byte deterministic output.
//! - [`SessionReader`]: reads any valid MCAP through a `File` (pread), with memory bounded by
//!   about one chunk; indexed (summary chunk indexes) when possible, a linear scan otherwise
//!   (crashed recordings, files without a summary); messages come out in log-time order.
//! - [`Sample`]: typed decoding of the kneelog channels; [`Aligner`]: streaming alignment of
//!   every stream onto the goniometer clock.
//!
//! The file format (channels, metadata keys, evolution rule) is documented in docs/format.md.

mod align;
mod bgfile;
mod channel;
mod chunk;
mod error;
mod info;
mod io;
mod parse;
mod reader;
mod sample;
mod walk;
mod wire;
mod writer;

pub mod copy;
pub mod doctor;
pub mod dynamic;
pub mod records;
pub mod recover;
pub mod scan;

pub use align::{AlignOptions, AlignReport, Aligner, Clock, Frame, StreamReport};
pub use bgfile::BackgroundFile;
pub use channel::ChannelSpec;
pub use error::{Error, Result};
pub use info::{AttachmentSummary, ChannelSummary, MetadataSummary, SchemaSummary, SessionInfo};
pub use reader::messages::{Filter, MessageIter, RawMessage};
pub use reader::{AttachmentInfo, OpenOptions, ReadMode, SessionReader};
pub use sample::{
    Event, EventKind, EventKindProto, Sample, SampleExt, SampleIter, Segment, decode_sample,
    decode_sample_view, events,
};
pub use wcore::{Compression, WriterOptions};
pub use writer::{SessionWriter, WriteStats};

/// The `library` string written into every file's MCAP header (no build or time details, so
/// the output stays deterministic).
pub const LIBRARY: &str = concat!("kneelog ", env!("CARGO_PKG_VERSION"));

/// Topic names of the channel contract (docs/format.md, "Channels") and the protocol's event
/// labels, from kneelog-types.
pub use kneelog_types::{labels, topics};

/// Names and keys of the MCAP Metadata records kneelog writes (docs/format.md, "Metadata").
pub mod meta {
    /// Session description record.
    pub const SESSION: &str = "kneelog.session";
    /// Two-point goniometer calibration (paper Eq. 4).
    pub const GONIOMETER_CALIBRATION: &str = "kneelog.goniometer_calibration";
    /// Sensor-to-segment rotations of the reference IMUs.
    pub const REFERENCE_ALIGNMENT: &str = "kneelog.reference_alignment";
    /// Simulator ground truth parameters (free keys).
    pub const TRUTH: &str = "kneelog.truth";
    /// Parameters and results of `kneelog fuse` (free keys).
    pub const FUSION: &str = "kneelog.fusion";

    /// Keys of [`SESSION`].
    pub mod session {
        /// Subject identifier.
        pub const SUBJECT: &str = "subject";
        /// `left` or `right`.
        pub const SIDE: &str = "side";
        /// Protocol name.
        pub const PROTOCOL: &str = "protocol";
        /// Nominal sampling rate, Hz.
        pub const NOMINAL_RATE_HZ: &str = "nominal_rate_hz";
        /// Version of the software that recorded the session.
        pub const SOFTWARE_VERSION: &str = "software_version";
        /// Where the data came from: `sim`, `udp`, `xsens`, `csv`, ...
        pub const SOURCE: &str = "source";
        /// Subject height, m (optional).
        pub const HEIGHT_M: &str = "height_m";
        /// Thigh length, m (optional).
        pub const THIGH_LENGTH_M: &str = "thigh_length_m";
        /// Shank length, m (optional).
        pub const SHANK_LENGTH_M: &str = "shank_length_m";
        /// `true` when the goniometer channel was synthesised (optional).
        pub const SYNTHETIC_GONIOMETER: &str = "synthetic_goniometer";
    }

    /// Keys of [`FUSION`], written by `kneelog fuse` and read by batch fuse's up-to-date
    /// check, `eval` and `report`: one spelling for writer and readers.
    pub mod fusion {
        /// Version of the software that fused.
        pub const SOFTWARE_VERSION: &str = "software_version";
        /// Fusion method (`kneelog`, `tognetti2015`).
        pub const METHOD: &str = "method";
        /// The parameters as TOML.
        pub const PARAMS: &str = "params";
        /// Static window used, `START..END` ns.
        pub const STATIC_WINDOW_NS: &str = "static_window_ns";
        /// Flexion window used, `START..END` ns.
        pub const FLEXION_WINDOW_NS: &str = "flexion_window_ns";
        /// Thigh sensor-to-segment rotation, 9 numbers row-major.
        pub const THIGH_ROTATION: &str = "thigh_rotation";
        /// Shank sensor-to-segment rotation, 9 numbers row-major.
        pub const SHANK_ROTATION: &str = "shank_rotation";
        /// `true` when a failed alignment was passed with `--force`.
        pub const FORCED: &str = "forced";
        /// `degraded` or `goniometer_only`; absent when nothing is weak.
        pub const QUALITY: &str = "quality";
        /// What is weak, one line each; absent when nothing is.
        pub const WARNINGS: &str = "warnings";
        /// Where the windows came from: `flags`, `events`, `detected`.
        pub const WINDOWS_SOURCE: &str = "windows_source";
        /// Estimated gyro clock offset, ms (kneelog method with gyros).
        pub const GYRO_LAG_MS: &str = "gyro_lag_ms";
        /// SHA-256 of the input file, hex.
        pub const INPUT_SHA256: &str = "input_sha256";
    }

    /// Keys of [`GONIOMETER_CALIBRATION`].
    pub mod goniometer_calibration {
        /// First calibration angle, degrees.
        pub const THETA1_DEG: &str = "theta1_deg";
        /// Resistance difference at the first angle, ohm.
        pub const DELTA_R1: &str = "delta_r1";
        /// Second calibration angle, degrees.
        pub const THETA2_DEG: &str = "theta2_deg";
        /// Resistance difference at the second angle, ohm.
        pub const DELTA_R2: &str = "delta_r2";
    }

    /// Keys of [`REFERENCE_ALIGNMENT`].
    pub mod reference_alignment {
        /// Thigh IMU sensor-to-segment rotation, 9 comma-separated numbers, row-major.
        pub const THIGH_S: &str = "thigh_s";
        /// Shank IMU sensor-to-segment rotation, 9 comma-separated numbers, row-major.
        pub const SHANK_S: &str = "shank_s";
    }

    /// Formats a 3x3 matrix as the 9 comma-separated row-major numbers the metadata uses
    /// (shortest round-trip representation, so parse(format(m)) == m).
    pub fn format_matrix(m: &[[f64; 3]; 3]) -> String {
        m.iter()
            .flatten()
            .map(|v| format!("{v:?}"))
            .collect::<Vec<_>>()
            .join(",")
    }

    /// Parses 9 comma-separated row-major numbers; `None` unless exactly 9 finite numbers.
    pub fn parse_matrix(s: &str) -> Option<[[f64; 3]; 3]> {
        let v: Vec<f64> = s
            .split(',')
            .map(|p| p.trim().parse::<f64>().ok().filter(|x| x.is_finite()))
            .collect::<Option<Vec<_>>>()?;
        if v.len() != 9 {
            return None;
        }
        Some([[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrix_metadata_round_trip() {
        let m = [[1.0, 0.1, -0.2], [0.0, 1.0 / 3.0, 2.5e-9], [7.0, 8.0, 9.0]];
        assert_eq!(meta::parse_matrix(&meta::format_matrix(&m)), Some(m));
        assert_eq!(meta::parse_matrix("1,2,3"), None);
        assert_eq!(meta::parse_matrix("1,2,3,4,5,6,7,8,nan"), None);
    }

    #[test]
    fn every_contract_schema_has_a_descriptor() {
        for (topic, schema) in topics::ALL {
            assert!(
                kneelog_schema::descriptor_set(schema).is_some(),
                "{topic}: {schema}"
            );
        }
    }
}

// The writer core and verbatim chunk copy (fast write path).
mod wcore;
pub use reader::chunks::{Chunk, ChunkInfo, ChunkIter, ChunkMessageIndex, MessageView};
pub use wcore::{CoreSummary, McapWriter};
