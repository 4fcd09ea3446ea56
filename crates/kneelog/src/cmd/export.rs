//! `kneelog export`: a session as CSV v1 (docs/format.md, `kneelog_pipeline::export`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use kneelog_mcap::SessionReader;
use kneelog_pipeline::export::export_csv;

/// Arguments of `kneelog export`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Session to export.
    pub file: PathBuf,
    /// Output CSV file (`-`: standard output).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Print what was written as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Runs `kneelog export`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let staged = kneelog_pipeline::output::Staged::new_text(&args.output, &[&args.file])?;
    super::shared::refuse_json_on_stdout(&staged, args.json)?;
    let reader = SessionReader::open(&args.file)
        .with_context(|| format!("cannot read {}", args.file.display()))?;
    super::warn_reader_notes(&args.file, &reader);
    let file = std::fs::File::create(staged.path())
        .with_context(|| format!("cannot create {}", args.output.display()))?;
    let out = std::io::BufWriter::with_capacity(1 << 16, file);
    let s = export_csv(&reader, &args.file, out)?;
    staged.commit()?;
    super::warn_reader_skips(&args.file, &reader);
    crate::ui::say!(
        "wrote {} ({} rows{}{})",
        args.output.display(),
        s.rows,
        if s.fused { ", with fused angles" } else { "" },
        if s.marks_skipped > 0 {
            format!(
                "; {} free marks have no CSV v1 column and were left out",
                s.marks_skipped
            )
        } else {
            String::new()
        }
    );
    for (name, st) in &s.align.streams {
        if st.duplicates + st.non_monotonic + st.non_finite > 0 {
            eprintln!(
                "  {name}: dropped {} duplicate, {} out-of-order, {} non-finite samples",
                st.duplicates, st.non_monotonic, st.non_finite
            );
        }
    }
    if args.json {
        let dropped: serde_json::Map<String, serde_json::Value> = s
            .align
            .streams
            .iter()
            .map(|(name, st)| {
                let v = serde_json::json!({
                    "duplicates": st.duplicates,
                    "non_monotonic": st.non_monotonic,
                    "non_finite": st.non_finite,
                });
                (name.to_string(), v)
            })
            .collect();
        println!(
            "{}",
            serde_json::json!({
                "output": args.output.display().to_string(),
                "rows": s.rows,
                "fused": s.fused,
                "marks_skipped": s.marks_skipped,
                "dropped": dropped,
            })
        );
    }
    Ok(ExitCode::SUCCESS)
}
