//! `kneelog fuse`: one session with `-o` (`kneelog_pipeline::fuse`), or an archive with
//! `--out DIR` (`kneelog_pipeline::batch`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use kneelog_fusion::method::Method;
use kneelog_fusion::params::Params;
use kneelog_pipeline::batch::{self, FileResult, Outcome};
use kneelog_pipeline::fuse::{FuseOptions, FuseSummary, fuse_file};

use crate::{exit, progress};

/// Arguments of `kneelog fuse`.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("dest").required(true).args(["output", "out"])))]
pub struct Args {
    /// Input sessions (raw or already fused), or directories of `*.mcap` sessions.
    #[arg(required = true, value_name = "INPUTS")]
    pub inputs: Vec<PathBuf>,
    /// Output session of a single input: every input channel and metadata record plus the
    /// derived channels.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Batch: output directory; each input becomes `DIR/<stem>.fused.mcap`, skipped when that
    /// file already holds this input fused with the same method, parameters and windows.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Batch: files fused in parallel (one file per task).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..))]
    pub jobs: u16,
    /// Batch: also take `*.mcap` files in subdirectories of the input directories.
    #[arg(long)]
    pub recursive: bool,
    /// Fusion parameters (TOML; see docs/fusion.md). Defaults are documented there.
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Static standing window, seconds from the session start, `FROM..TO` (default: the
    /// `static_stand` event window).
    #[arg(long, value_parser = parse_window)]
    pub static_window: Option<(f64, f64)>,
    /// Calibration flexion window, seconds from the session start, `FROM..TO` (default: the
    /// `calibration_flexions` event window).
    #[arg(long, value_parser = parse_window)]
    pub flexion_window: Option<(f64, f64)>,
    /// Continue when an alignment check fails, trusting the accelerometers with the
    /// static-only alignment (the result is flagged in the output).
    #[arg(long)]
    pub force: bool,
    /// Refuse (exit 3) when no calibration windows are found or an alignment check fails,
    /// instead of fusing with what the session holds and flagging what is weak.
    #[arg(long)]
    pub strict: bool,
    /// Fusion method: `kneelog` (default: robust updates, hysteresis-aware goniometer,
    /// offline smoothing) or `tognetti2015` (the paper's filter, unchanged).
    #[arg(long, default_value = "kneelog")]
    pub method: Method,
    /// How the output is written (`--zstd-level` is the derived channels' level).
    #[command(flatten)]
    pub write: super::shared::WriteArgs,
    /// Print what was fused as one JSON object on stdout (a batch: every file's result).
    #[arg(long)]
    pub json: bool,
}

/// Parses `FROM..TO` (seconds) into a window.
pub fn parse_window(s: &str) -> Result<(f64, f64), String> {
    let (a, b) = s
        .split_once("..")
        .ok_or_else(|| format!("`{s}`: expected FROM..TO in seconds, e.g. 2.5..11"))?;
    let a: f64 = a
        .trim()
        .parse()
        .map_err(|_| format!("`{a}` is not a number"))?;
    let b: f64 = b
        .trim()
        .parse()
        .map_err(|_| format!("`{b}` is not a number"))?;
    if !(a.is_finite() && b.is_finite() && a >= 0.0 && b > a) {
        return Err(format!("`{s}`: need 0 <= FROM < TO"));
    }
    Ok((a, b))
}

/// Runs `kneelog fuse`: one input with `-o`, or a batch with `--out DIR`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let params = match &args.params {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("reading parameters {}", p.display()))?;
            Params::from_toml_str(&text).with_context(|| format!("parameters {}", p.display()))?
        }
        None => Params::default(),
    };
    let opts = FuseOptions {
        params,
        static_window: args.static_window,
        flexion_window: args.flexion_window,
        force: args.force,
        strict: args.strict,
        method: args.method,
        direct_io: direct_io(),
        message_indexes: !args.write.no_message_indexes,
        zstd_level: args
            .write
            .zstd_level
            .unwrap_or(kneelog_pipeline::fuse::DERIVED_ZSTD_LEVEL),
    };
    if let Some(out_dir) = &args.out {
        let batch = BatchOptions {
            jobs: usize::from(args.jobs),
            recursive: args.recursive,
            progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
        };
        return run_batch(&args.inputs, out_dir, &opts, &batch, args.json);
    }
    let Some(output) = &args.output else {
        return Err(exit::coded(exit::USAGE, "give -o OUTPUT or --out DIR"));
    };
    let [input] = args.inputs.as_slice() else {
        return Err(exit::coded(
            exit::USAGE,
            format!(
                "-o takes exactly one input ({} given); use --out DIR for several",
                args.inputs.len()
            ),
        ));
    };
    if input.is_dir() {
        return Err(exit::coded(
            exit::USAGE,
            format!(
                "{} is a directory: use --out DIR to fuse every session in it",
                input.display()
            ),
        ));
    }
    let staged = kneelog_pipeline::output::Staged::new(output, &[input])?;
    super::shared::refuse_json_on_stdout(&staged, args.json)?;
    let s = fuse_file(input, staged.path(), &opts)?;
    staged.commit()?;
    print_remarks(input, &s);
    if args.json {
        crate::ui::out_line(&summary_json(output, &s).to_string())?;
    }
    crate::ui::say!(
        "wrote {}: {} frames fused, {} messages copied, {} derived messages replaced, {} updates gated, {} re-alignments",
        output.display(),
        s.frames,
        s.copied,
        s.replaced,
        s.gated,
        s.realignments
    );
    Ok(ExitCode::SUCCESS)
}

/// The `--json` object of one fused file.
fn summary_json(output: &Path, s: &FuseSummary) -> serde_json::Value {
    serde_json::json!({
        "output": output.display().to_string(),
        "frames": s.frames,
        "copied": s.copied,
        "replaced": s.replaced,
        "gated": s.gated,
        "realignments": s.realignments,
        "warnings": s.warnings,
        "notes": s.notes,
        "reader_notes": s.reader_notes,
    })
}

/// The `--json` object of one batch file: `status` fused, skipped or failed.
fn result_json(r: &FileResult) -> serde_json::Value {
    let (status, detail) = match &r.outcome {
        Outcome::Fused(s) => ("fused", summary_json(&r.output, s)),
        Outcome::Skipped => ("skipped", serde_json::Value::Null),
        Outcome::Failed(m) => ("failed", serde_json::Value::String(m.clone())),
    };
    serde_json::json!({
        "input": r.input.display().to_string(),
        "output": r.output.display().to_string(),
        "status": status,
        "result": detail,
    })
}

/// What a batch prints about one file: its result, then what is weak about its fusion.
fn lines(r: &FileResult) -> Vec<String> {
    let mut v = vec![batch::describe(r)];
    if let Outcome::Fused(s) = &r.outcome {
        v.extend(s.warnings.iter().map(|w| format!("  warning: {w}")));
    }
    v
}

/// Whether outputs are written with direct I/O: `KNEELOG_NO_DIRECT_IO` is the one switch
/// for file systems where direct writes are slow or refused (same bytes either way).
pub fn direct_io() -> bool {
    std::env::var_os("KNEELOG_NO_DIRECT_IO").is_none()
}

/// Prints what a fuse job wants the user to know: the reader's repairs, what is weak, notes.
fn print_remarks(input: &Path, s: &FuseSummary) {
    for n in &s.reader_notes {
        crate::ui::warning!("{}: {n}", input.display());
    }
    for w in &s.warnings {
        crate::ui::warning!("{w}");
    }
    for n in &s.notes {
        crate::ui::say!("kneelog: note: {n}");
    }
}

/// How a batch runs (the batch-only flags of `kneelog fuse`).
#[derive(Debug, Clone)]
pub struct BatchOptions {
    /// Files fused at the same time (rayon threads), at least 1.
    pub jobs: usize,
    /// Descend into subdirectories of the input directories.
    pub recursive: bool,
    /// Show a progress bar (stderr is a terminal).
    pub progress: bool,
}

/// Runs a batch from the command line: prints one line per file (sorted by input), a
/// summary, the failures again at the end; exit 1 when any file failed.
pub fn run_batch(
    inputs: &[PathBuf],
    out_dir: &Path,
    opts: &FuseOptions,
    batch: &BatchOptions,
    json: bool,
) -> anyhow::Result<ExitCode> {
    if out_dir.exists() && !out_dir.is_dir() {
        return Err(exit::coded(
            exit::USAGE,
            format!("--out {} is not a directory", out_dir.display()),
        ));
    }
    let files = batch::expand_inputs(inputs, out_dir, batch.recursive)?;
    if files.is_empty() {
        return Err(exit::coded(
            exit::MISSING_INPUT,
            "no input sessions: the directories given hold no *.mcap files",
        ));
    }
    let bar = progress::bar(batch.progress, files.len() as u64, "fuse");
    let on_done = |r: &FileResult| {
        for line in lines(r) {
            bar.println(line);
        }
        bar.inc(1);
    };
    let results = batch::fuse_batch(&files, out_dir, opts, batch.jobs, &on_done)?;
    bar.finish_and_clear();
    if !batch.progress {
        // Without a bar the lines were not shown: print them once, in input order.
        for line in results.iter().flat_map(lines) {
            eprintln!("{line}");
        }
    }
    let count = |f: fn(&Outcome) -> bool| results.iter().filter(|r| f(&r.outcome)).count();
    let fused = count(|o| matches!(o, Outcome::Fused(_)));
    let skipped = count(|o| matches!(o, Outcome::Skipped));
    let failed = count(|o| matches!(o, Outcome::Failed(_)));
    crate::ui::say!(
        "{} files: {fused} fused, {skipped} skipped (up to date), {failed} failed",
        results.len()
    );
    if json {
        let files: Vec<serde_json::Value> = results.iter().map(result_json).collect();
        println!(
            "{}",
            serde_json::json!({"files": files, "fused": fused, "skipped": skipped, "failed": failed})
        );
    }
    if failed > 0 {
        eprintln!("failed:");
        for r in &results {
            if let Outcome::Failed(m) = &r.outcome {
                eprintln!("  {}: {m}", r.input.display());
            }
        }
        return Ok(ExitCode::from(exit::FAILURE));
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_parse_and_reject_nonsense() {
        assert_eq!(parse_window("2.5..11"), Ok((2.5, 11.0)));
        assert!(parse_window("11..2").is_err());
        assert!(parse_window("a..b").is_err());
        assert!(parse_window("5").is_err());
    }
}
