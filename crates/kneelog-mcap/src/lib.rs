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
    Event, EventKind, EventKindProto, Sample, SampleDecoder, SampleExt, SampleIter, Segment,
    decode_sample, decode_sample_view, events,
};
pub use wcore::{Compression, WriterOptions};
pub use writer::{SessionWriter, WriteStats};

/// The `library` string written into every file's MCAP header (no build or time details, so
/// the output stays deterministic).
pub const LIBRARY: &str = concat!("kneelog ", env!("CARGO_PKG_VERSION"));

/// Topic names of the channel contract (docs/format.md, "Channels") and the protocol's event
/// labels, from kneelog-types.
pub use kneelog_types::{labels, topics};

/// Names and keys of the MCAP Metadata records kneelog writes (docs/format.md, "Metadata"),
/// and their typed readers, from kneelog-types.
pub use kneelog_types::meta;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_contract_schema_has_a_descriptor() {
        for (topic, schema) in topics::ALL {
            if [
                topics::JOINT_STATE_SCHEMA,
                topics::FLOAT64_MULTI_ARRAY_SCHEMA,
            ]
            .contains(schema)
            {
                continue; // a ROS 2 message: its schema is text, not a descriptor
            }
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
