//! `kneelog merge`: two recordings joined on log time into one session
//! (`kneelog_pipeline::merge` says how).

use std::path::PathBuf;
use std::process::ExitCode;

use kneelog_pipeline::merge::merge_sessions;

/// Arguments of `kneelog merge`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// First recording (its metadata wins on conflicts).
    pub a: PathBuf,
    /// Second recording.
    pub b: PathBuf,
    /// Output MCAP file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Shift B's log and publish times by this many seconds (may be negative) before merging,
    /// for recorders whose clocks differ by a known offset.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub shift_b: f64,
    /// Print what was written as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `kneelog merge`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    if !args.shift_b.is_finite() {
        return Err(crate::exit::coded(
            crate::exit::USAGE,
            "--shift-b must be finite",
        ));
    }
    let by_ns = (args.shift_b * 1e9).round() as i128;
    let staged = kneelog_pipeline::output::Staged::new(&args.output, &[&args.a, &args.b])?;
    super::shared::refuse_json_on_stdout(&staged, args.json)?;
    let report = merge_sessions(&args.a, &args.b, staged.path(), by_ns)?;
    staged.commit()?;
    if args.json {
        crate::ui::out_line(&serde_json::to_string(&report)?)?;
    } else {
        crate::ui::say!(
            "wrote {} ({} messages: {} from A, {} from B; overlap {})",
            args.output.display(),
            report.messages,
            report.messages_a,
            report.messages_b,
            report
                .overlap_s
                .map_or_else(|| "-".into(), |s| format!("{s:.3} s"))
        );
    }
    // On stderr beside the JSON too (it also lists them), as the other commands do.
    for wmsg in &report.warnings {
        crate::ui::warning!("{wmsg}");
    }
    Ok(ExitCode::SUCCESS)
}
