//! The `kneelog` command: thin subcommands over kneelog-mcap, kneelog-fusion and kneelog-sim.
//!
//! Each subcommand lives in `cmd/<name>.rs` with its clap `Args` and a `run` function; this
//! file only dispatches and maps errors to the exit codes documented in docs/cli.md.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cmd;
mod exit;

/// Wearable knee-band sessions: record, fuse, evaluate and inspect.
#[derive(Debug, Parser)]
#[command(name = "kneelog", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Show a session's channels, counts, rates, gaps and metadata.
    Info(cmd::info::Args),
    /// Record a session (from the simulator, for now).
    #[command(subcommand)]
    Record(cmd::record::RecordCommand),
    /// Fuse goniometer and accelerometers into the knee angle (the paper's Kalman filter).
    Fuse(cmd::fuse::Args),
    /// Evaluate fused sessions per trial against the reference or the truth (Table 1).
    Eval(cmd::eval::Args),
    /// Simulate, fuse and evaluate the five default subjects: the first thing to run.
    Demo(cmd::demo::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Info(a) => cmd::info::run(a),
        Command::Record(c) => cmd::record::run(c),
        Command::Fuse(a) => cmd::fuse::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Demo(a) => cmd::demo::run(a),
    };
    match result {
        Ok(code) => code,
        Err(e) => exit::report(&e),
    }
}
