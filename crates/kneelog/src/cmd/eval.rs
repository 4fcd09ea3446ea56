//! `kneelog eval`.

use std::process::ExitCode;

/// Arguments of `kneelog eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Input files.
    pub files: Vec<std::path::PathBuf>,
}

/// Runs `kneelog eval`.
pub fn run(_args: Args) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`kneelog eval` is not implemented yet")
}
