//! Exit codes of the `kneelog` command (the table in docs/cli.md).

use std::process::ExitCode;

/// Any failure not listed below (I/O, corrupt input, internal error).
pub const FAILURE: u8 = 1;
/// Bad usage (clap's own code for unknown flags and missing arguments).
#[allow(dead_code)]
pub const USAGE: u8 = 2;
/// The accelerometer alignment could not be established (fuse without `--force`).
pub const ALIGNMENT: u8 = 3;
/// The input lacks a channel or record the command needs.
pub const MISSING_INPUT: u8 = 4;

/// An error that carries its own exit code, so commands can say why they stopped.
#[derive(Debug)]
pub struct CodedError {
    /// Process exit code.
    pub code: u8,
    /// Message for the user.
    pub message: String,
}

impl std::fmt::Display for CodedError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for CodedError {}

/// Builds an error with an exit code.
pub fn coded(code: u8, message: impl Into<String>) -> anyhow::Error {
    CodedError {
        code,
        message: message.into(),
    }
    .into()
}

/// Prints the error chain to stderr and returns its exit code.
pub fn report(e: &anyhow::Error) -> ExitCode {
    eprintln!("kneelog: error: {e}");
    for cause in e.chain().skip(1) {
        eprintln!("  caused by: {cause}");
    }
    let code = e.downcast_ref::<CodedError>().map_or(FAILURE, |c| c.code);
    ExitCode::from(code)
}
