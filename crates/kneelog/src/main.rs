//! The `kneelog` command: thin subcommands over kneelog-mcap, kneelog-fusion and kneelog-sim.
//!
//! Each subcommand lives in `cmd/<name>.rs` with its clap `Args` and a `run` function; this
//! file only dispatches and maps errors to the exit codes documented in docs/cli.md.

use std::process::ExitCode;

use clap::{CommandFactory as _, FromArgMatches as _, Parser, Subcommand};

mod cmd;
mod exit;
mod progress;
mod ui;

/// The version with the commit it was built from (build.rs: `git rev-parse`, or
/// `KNEELOG_COMMIT`, or `unknown` in a tarball build).
const VERSION: &str = concat!(
    env!("CARGO_PKG_VERSION"),
    " (commit ",
    env!("KNEELOG_COMMIT"),
    ")"
);

/// Wearable knee-band sessions: record, fuse, evaluate and inspect.
#[derive(Debug, Parser)]
#[command(name = "kneelog", version = VERSION, about, long_about = None)]
pub struct Cli {
    /// No progress bars, summary lines or notes on stderr (warnings and errors still print).
    #[arg(long, short, global = true)]
    quiet: bool,
    /// Colour error and warning prefixes and help: auto (stderr a terminal, NO_COLOR unset),
    /// always, never.
    #[arg(long, global = true, value_enum, value_name = "WHEN", default_value_t = ui::ColorWhen::Auto)]
    color: ui::ColorWhen,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Show a session's channels, counts, rates, gaps and metadata.
    Info(cmd::info::Args),
    /// Record a session: simulated, from live UDP devices, or imported from CSV / Xsens files.
    #[command(subcommand)]
    Record(cmd::record::RecordCommand),
    /// Fuse goniometer and accelerometers into the knee angle (the paper's Kalman filter).
    Fuse(cmd::fuse::Args),
    /// Evaluate fused sessions per trial against the reference or the truth (Table 1).
    Eval(cmd::eval::Args),
    /// Simulate, fuse and evaluate the five default subjects: the first thing to run.
    Demo(cmd::demo::Args),
    /// Check a file's structure and meaning; non-zero exit on errors.
    Doctor(cmd::doctor::Args),
    /// Save every intact chunk and message of a damaged file into a valid session.
    Recover(cmd::recover::Args),
    /// Print messages decoded with the embedded schemas.
    Cat(cmd::cat::Args),
    /// Cut a time window (and optionally a subset of topics) out of a session.
    Trim(cmd::trim::Args),
    /// Join two recordings made separately (e.g. goniometer and IMUs) on time.
    Merge(cmd::merge::Args),
    /// Write a session as CSV v1 (docs/format.md), with the fused angles when present.
    Export(cmd::export::Args),
    /// Send a session over UDP as the devices would (docs/protocol.md).
    Replay(cmd::replay::Args),
    /// Show a session in the Rerun viewer (spawn, save an .rrd, or stream to a viewer).
    View(cmd::view::Args),
    /// Write a self-contained HTML report of a fused session for clinicians.
    Report(cmd::report::Args),
    /// Measure record/fuse/read passes on simulated sessions (docs/performance.md).
    Bench(cmd::bench::Args),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell) to stdout.
    Completions(cmd::completions::Args),
    /// Print the man page (roff) of kneelog, or of one command, to stdout.
    Man(cmd::completions::ManArgs),
    /// Internal (bench): run a command, report its wall time and peak RSS.
    #[command(hide = true)]
    BenchExec(cmd::bench::ExecArgs),
    /// Internal (bench): zstd-decompress every chunk of a file, nothing else.
    #[command(hide = true)]
    BenchZstdFloor(cmd::bench::ZstdFloorArgs),
}

fn main() -> ExitCode {
    let color = ui::ColorWhen::from_args(std::env::args_os());
    let matches = Cli::command().color(color.clap()).get_matches();
    let cli = match Cli::from_arg_matches(&matches) {
        Ok(c) => c,
        Err(e) => e.exit(),
    };
    ui::init(cli.quiet, cli.color);
    let result = match cli.command {
        Command::Info(a) => cmd::info::run(a),
        Command::Record(c) => cmd::record::run(c),
        Command::Fuse(a) => cmd::fuse::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Demo(a) => cmd::demo::run(a),
        Command::Doctor(a) => cmd::doctor::run(a),
        Command::Recover(a) => cmd::recover::run(a),
        Command::Cat(a) => cmd::cat::run(a),
        Command::Trim(a) => cmd::trim::run(a),
        Command::Merge(a) => cmd::merge::run(a),
        Command::Export(a) => cmd::export::run(a),
        Command::Replay(a) => cmd::replay::run(a),
        Command::View(a) => cmd::viewer::view(a),
        Command::Report(a) => cmd::report::run(a),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Completions(a) => cmd::completions::run(a, Cli::command()),
        Command::Man(a) => cmd::completions::man(a, Cli::command()),
        Command::BenchExec(a) => cmd::bench::run_exec(a),
        Command::BenchZstdFloor(a) => cmd::bench::run_zstd_floor(a),
    };
    match result {
        Ok(code) => code,
        // The reader of standard output went away (`| head`): what it read is complete.
        Err(e) if cmd::cat::is_broken_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => exit::report(&e),
    }
}
