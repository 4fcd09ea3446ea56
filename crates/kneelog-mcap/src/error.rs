//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong reading or writing a session. Offsets are byte offsets in the
/// file (of the record, or of the chunk that holds the message).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An I/O error from the underlying file or stream.
    #[error("I/O error: {0}")]
    Io(#[from] std::io::Error),
    /// The file could not be opened or created.
    #[error("{path}: {source}")]
    Open {
        /// Path given by the caller.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The file does not start with the MCAP magic.
    #[error("not an MCAP file (bad magic at offset {offset})")]
    BadMagic {
        /// Where the magic was expected.
        offset: u64,
    },
    /// The file ends in the middle of a record.
    #[error("file truncated at offset {offset}: {what}")]
    Truncated {
        /// Start of the incomplete record.
        offset: u64,
        /// What was being read.
        what: String,
    },
    /// A stored CRC does not match the data.
    #[error(
        "CRC mismatch in {what} at offset {offset}: stored {stored:08x}, computed {computed:08x}"
    )]
    Crc {
        /// Start of the record (or section) whose CRC failed.
        offset: u64,
        /// `chunk`, `summary`, `attachment`.
        what: &'static str,
        /// CRC stored in the file.
        stored: u32,
        /// CRC of the bytes read.
        computed: u32,
    },
    /// A record's fields do not fit its length, or hold invalid values.
    #[error("malformed {what} record at offset {offset}: {detail}")]
    Malformed {
        /// Start of the record.
        offset: u64,
        /// Record type.
        what: &'static str,
        /// What is wrong.
        detail: String,
    },
    /// A record or chunk declares a size beyond what the reader accepts to allocate.
    #[error("record at offset {offset} declares {len} bytes, more than the {limit}-byte limit")]
    TooLarge {
        /// Start of the record.
        offset: u64,
        /// Declared size.
        len: u64,
        /// Limit in force.
        limit: u64,
    },
    /// A chunk uses a compression this reader does not know.
    #[error("unsupported chunk compression {compression:?} at offset {offset}")]
    UnsupportedCompression {
        /// Start of the chunk record.
        offset: u64,
        /// Compression name from the file.
        compression: String,
    },
    /// A chunk failed to decompress.
    #[error("chunk at offset {offset} does not decompress: {detail}")]
    Decompress {
        /// Start of the chunk record.
        offset: u64,
        /// Decompressor message.
        detail: String,
    },
    /// A message names a channel id no Channel record defined.
    #[error("message at offset {offset} references unknown channel id {channel_id}")]
    UnknownChannel {
        /// Start of the chunk (or message record).
        offset: u64,
        /// Channel id in the message.
        channel_id: u16,
    },
    /// A known kneelog topic carries a schema other than the contract's.
    #[error(
        "topic {topic}: schema {schema:?} (encoding {encoding:?}) is not the expected {expected}"
    )]
    UnknownSchema {
        /// Topic of the channel.
        topic: String,
        /// Schema name found in the file.
        schema: String,
        /// Message encoding found in the file.
        encoding: String,
        /// Schema name the contract expects.
        expected: String,
    },
    /// A message does not decode as its channel's protobuf type.
    #[error(
        "topic {topic}: message at log time {log_time_ns} ns (record/chunk offset {offset}) does not decode: {source}"
    )]
    Decode {
        /// Topic of the message.
        topic: String,
        /// Log time of the message.
        log_time_ns: u64,
        /// Start of the chunk (or message record) holding it.
        offset: u64,
        /// prost's error.
        source: prost::DecodeError,
    },
    /// A sample holds NaN or infinity.
    #[error("topic {topic}: non-finite value at {t_ns} ns")]
    NonFinite {
        /// Topic of the sample.
        topic: String,
        /// Sample time.
        t_ns: u64,
    },
    /// Time went backwards (or repeated) where it must increase.
    #[error("topic {topic}: time {t_ns} ns does not follow {previous_ns} ns")]
    NonMonotonic {
        /// Topic (or stream) concerned.
        topic: String,
        /// Offending time.
        t_ns: u64,
        /// Time of the previous accepted sample.
        previous_ns: u64,
    },
    /// A topic was written with two different message types.
    #[error("topic {topic} already carries {existing}, cannot also write {requested}")]
    TopicTypeConflict {
        /// Topic.
        topic: String,
        /// Schema of the existing channel.
        existing: String,
        /// Schema of the rejected write.
        requested: String,
    },
    /// A writer was asked to register, or copy a chunk using, a channel or schema id that
    /// already stands for other content.
    #[error("id conflict for {id}: {detail}")]
    ChannelConflict {
        /// The channel (or schema) id.
        id: u16,
        /// What conflicts.
        detail: String,
    },
    /// A writer option is out of range.
    #[error("invalid writer option: {0}")]
    InvalidOption(String),
}

/// Result with the crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;
