//! `kneelog fuse`.

use std::process::ExitCode;

/// Arguments of `kneelog fuse`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Input files.
    pub files: Vec<std::path::PathBuf>,
}

/// Runs `kneelog fuse`.
pub fn run(_args: Args) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`kneelog fuse` is not implemented yet")
}
