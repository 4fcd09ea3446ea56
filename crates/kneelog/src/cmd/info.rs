//! `kneelog info`.

use std::process::ExitCode;

/// Arguments of `kneelog info`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Input files.
    pub files: Vec<std::path::PathBuf>,
}

/// Runs `kneelog info`.
pub fn run(_args: Args) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`kneelog info` is not implemented yet")
}
