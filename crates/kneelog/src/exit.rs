//! Exit codes of the `kneelog` command (the table in docs/cli.md).

use std::process::ExitCode;

use kneelog_pipeline::ErrorKind;

/// Any failure not listed below (I/O, corrupt input, internal error).
pub const FAILURE: u8 = 1;
/// Bad usage (clap's own code for unknown flags and missing arguments).
pub const USAGE: u8 = 2;
/// The accelerometer alignment could not be established (fuse without `--force`).
pub const ALIGNMENT: u8 = 3;
/// The input lacks a channel or record the command needs.
pub const MISSING_INPUT: u8 = 4;

/// Builds an error with an exit code (the pipeline's error, whose kind is the code).
pub fn coded(code: u8, message: impl Into<String>) -> anyhow::Error {
    let kind = match code {
        USAGE => ErrorKind::Usage,
        ALIGNMENT => ErrorKind::Alignment,
        MISSING_INPUT => ErrorKind::MissingInput,
        _ => ErrorKind::Failure,
    };
    kneelog_pipeline::Error::new(kind, message).into()
}

/// The exit code of a pipeline error's kind.
pub fn code_of(kind: ErrorKind) -> u8 {
    match kind {
        ErrorKind::Failure => FAILURE,
        ErrorKind::Usage => USAGE,
        ErrorKind::Alignment => ALIGNMENT,
        ErrorKind::MissingInput => MISSING_INPUT,
    }
}

/// Prints the error chain to stderr and returns its exit code: that of the first pipeline
/// error in the chain (context added in the binary keeps it), else failure.
pub fn report(e: &anyhow::Error) -> ExitCode {
    let mut said = e.to_string();
    eprintln!("{} {said}", crate::ui::error_prefix());
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        // Error types that put their source's message into their own (`path: os error`)
        // would otherwise say the OS message twice.
        if said.contains(&c) {
            continue;
        }
        eprintln!("  caused by: {c}");
        said = c;
    }
    let code = e
        .chain()
        .find_map(|c| c.downcast_ref::<kneelog_pipeline::Error>())
        .map_or(FAILURE, |p| code_of(p.kind()));
    ExitCode::from(code)
}
