//! One module per subcommand.

pub mod bench;
pub mod cat;
pub mod completions;
pub mod demo;
pub mod doctor;
pub mod eval;
pub mod export;
pub mod fuse;
pub mod import;
pub mod info;
pub mod merge;
pub mod record;
pub mod record_marks;
pub mod record_udp;
pub mod recover;
pub mod replay;
pub mod report;
pub mod shared;
pub mod trim;
pub mod view;
#[cfg(feature = "viewer")]
pub mod viewer;
// The same items without Rerun (`--no-default-features`).
#[cfg(not(feature = "viewer"))]
#[path = "headless.rs"]
pub mod viewer;

/// Prints the repairs the reader made to open `path` (a damaged summary read past by a
/// linear scan, a damaged region stepped over): the file wants `kneelog recover`.
pub fn warn_reader_notes(path: &std::path::Path, reader: &kneelog_mcap::SessionReader) {
    for n in reader.notes() {
        crate::ui::warning!("{}: {n}", path.display());
    }
}

/// Prints the damaged chunks a pass over `path` skipped (found only when read): the output
/// lacks their messages.
pub fn warn_reader_skips(path: &std::path::Path, reader: &kneelog_mcap::SessionReader) {
    for n in reader.skipped() {
        crate::ui::warning!("{}: {n}", path.display());
    }
}
