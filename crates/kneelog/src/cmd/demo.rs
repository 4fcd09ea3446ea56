//! `kneelog demo`.

use std::process::ExitCode;

/// Arguments of `kneelog demo`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Input files.
    pub files: Vec<std::path::PathBuf>,
}

/// Runs `kneelog demo`.
pub fn run(_args: Args) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`kneelog demo` is not implemented yet")
}
