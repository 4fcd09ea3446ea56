//! `kneelog bench`: the performance figures of docs/performance.md (measured by
//! `kneelog_pipeline::bench`), and the two hidden commands the measurement runs as child
//! processes: `bench-exec` (one timed command) and `bench-zstd-floor`.

use std::ffi::OsString;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use kneelog_pipeline::bench;

/// Arguments of `kneelog bench`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Session lengths in hours, comma separated (`0.01` for a quick run).
    #[arg(long, value_delimiter = ',', default_value = "1,24")]
    pub hours: Vec<f64>,
    /// Runs per figure; the median is reported (with min and max).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
    pub runs: u32,
    /// Python interpreter with `mcap` and `mcap-protobuf-support` (default: $KNEELOG_PYTHON;
    /// without either the Python peer is skipped with a note).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Runs of the Python peer on sessions longer than an hour (it reads ~45 k msgs/s).
    #[arg(long, default_value_t = 1)]
    pub python_long_runs: u32,
    /// Scratch directory for the sessions (default: a new directory next to `--out`).
    #[arg(long)]
    pub dir: Option<PathBuf>,
    /// Keep the sessions and outputs instead of deleting them at the end.
    #[arg(long)]
    pub keep: bool,
    /// JSON results.
    #[arg(long, default_value = "docs/performance.json")]
    pub out: PathBuf,
    /// Measure nothing: render the markdown of an earlier `--out` JSON file.
    #[arg(long, value_name = "JSON")]
    pub render: Option<PathBuf>,
    /// Also write the markdown tables to this file (they are always printed); a file with
    /// the `kneelog bench` begin/end marks (docs/performance.md) gets only that part replaced.
    #[arg(long)]
    pub markdown: Option<PathBuf>,
}

/// Arguments of the hidden `kneelog bench-exec`: runs one command and reports its time and
/// peak RSS.
#[derive(Debug, clap::Args)]
pub struct ExecArgs {
    /// Where to write the JSON report (`wall_s`, `max_rss_kib`, `cpu_s`, `exit_code`).
    #[arg(long)]
    pub report: PathBuf,
    /// File to send the command's stdout to (default: inherited).
    #[arg(long)]
    pub stdout: Option<PathBuf>,
    /// The command and its arguments.
    #[arg(required = true, trailing_var_arg = true, allow_hyphen_values = true)]
    pub command: Vec<OsString>,
}

/// Arguments of the hidden `kneelog bench-zstd-floor`: decompresses every chunk of a file.
#[derive(Debug, clap::Args)]
pub struct ZstdFloorArgs {
    /// MCAP file.
    pub file: PathBuf,
}

/// Runs `kneelog bench-exec`.
pub fn run_exec(args: ExecArgs) -> anyhow::Result<ExitCode> {
    let report = bench::exec_measured(&args.command, args.stdout.as_deref())?;
    std::fs::write(&args.report, serde_json::to_string(&report)?)
        .with_context(|| format!("writing {}", args.report.display()))?;
    Ok(ExitCode::SUCCESS)
}

/// Runs `kneelog bench-zstd-floor`: prints the totals as JSON.
pub fn run_zstd_floor(args: ZstdFloorArgs) -> anyhow::Result<ExitCode> {
    let t = bench::zstd_floor(&args.file)?;
    crate::ui::out_line(&serde_json::to_string(&t)?)?;
    Ok(ExitCode::SUCCESS)
}

/// Runs `kneelog bench`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let results = match &args.render {
        Some(j) => bench::read_results(j)?,
        None => {
            let progress = |line: &str| eprintln!("{line}");
            let opts = bench::Options {
                exe: std::env::current_exe().context("locating the kneelog executable")?,
                cwd: std::env::current_dir().context("current directory")?,
                version: env!("CARGO_PKG_VERSION"),
                hours: args.hours,
                runs: args.runs,
                python: args
                    .python
                    .or_else(|| std::env::var_os("KNEELOG_PYTHON").map(PathBuf::from)),
                python_long_runs: args.python_long_runs,
                dir: args.dir,
                keep: args.keep,
                out: args.out.clone(),
                progress: &progress,
            };
            let results = bench::measure(&opts)?;
            bench::write_results(&args.out, &results)?;
            results
        }
    };
    let md = bench::markdown(&results);
    if let Some(p) = &args.markdown {
        bench::write_markdown(p, &md)?;
    }
    println!("{md}");
    if args.render.is_none() {
        eprintln!("wrote {}", args.out.display());
    }
    Ok(ExitCode::SUCCESS)
}
