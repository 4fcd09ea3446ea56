//! `kneelog record ...`: the ways a session comes into being.

use std::process::ExitCode;

/// Sources a session can be recorded from.
#[derive(Debug, clap::Subcommand)]
pub enum RecordCommand {
    /// Simulate a subject wearing the knee band (no hardware needed).
    Sim(SimArgs),
}

/// Arguments of `kneelog record sim`.
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Output MCAP file.
    #[arg(short, long)]
    pub output: std::path::PathBuf,
}

/// Runs `kneelog record ...`.
pub fn run(cmd: RecordCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        RecordCommand::Sim(_) => anyhow::bail!("`kneelog record sim` is not implemented yet"),
    }
}
