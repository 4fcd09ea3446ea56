//! One module per subcommand.

pub mod bench;
pub mod cat;
pub mod demo;
pub mod doctor;
pub mod eval;
pub mod export;
pub mod fuse;
pub mod fuse_batch;
pub mod import;
pub mod info;
pub mod merge;
pub mod record;
pub mod record_udp;
pub mod recover;
pub mod replay;
pub mod report;
pub mod trim;
pub mod view;
