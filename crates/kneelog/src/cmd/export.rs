//! `kneelog export`: a session as CSV v1 or Parquet (docs/format.md,
//! `kneelog_pipeline::export`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use kneelog_mcap::SessionReader;
use kneelog_pipeline::export::{ColumnSet, ExportFormat, ExportOptions, export};

/// Arguments of `kneelog export`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Session to export.
    pub file: PathBuf,
    /// Output file (`-`: standard output).
    #[arg(short, long)]
    pub output: PathBuf,
    /// File format: `csv` (CSV v1 text) or `parquet` (one typed table for pandas, Arrow).
    #[arg(long, value_enum, default_value_t = Format::Csv)]
    pub format: Format,
    /// Columns: `v1` (the CSV v1 columns, which `record import csv` reads back) or `all`
    /// (also `t_ns`, the truth, the trial label and every `/fusion/frames` column).
    #[arg(long, value_enum, default_value_t = Columns::V1)]
    pub columns: Columns,
    /// Print what was written as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `--format`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum Format {
    /// CSV v1 text.
    Csv,
    /// Apache Parquet.
    Parquet,
}

/// `--columns`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum Columns {
    /// The CSV v1 columns.
    V1,
    /// Every column the session has.
    All,
}

/// Runs `kneelog export`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let opts = ExportOptions {
        format: match args.format {
            Format::Csv => ExportFormat::Csv,
            Format::Parquet => ExportFormat::Parquet,
        },
        columns: match args.columns {
            Columns::V1 => ColumnSet::V1,
            Columns::All => ColumnSet::All,
        },
    };
    let inputs: [&std::path::Path; 1] = [&args.file];
    let staged = match opts.format {
        ExportFormat::Csv => kneelog_pipeline::output::Staged::new_text(&args.output, &inputs)?,
        ExportFormat::Parquet => kneelog_pipeline::output::Staged::new(&args.output, &inputs)?,
    };
    super::shared::refuse_json_on_stdout(&staged, args.json)?;
    let reader = SessionReader::open(&args.file)
        .with_context(|| format!("cannot read {}", args.file.display()))?;
    super::warn_reader_notes(&args.file, &reader);
    let file = std::fs::File::create(staged.path())
        .with_context(|| format!("cannot create {}", args.output.display()))?;
    let out = std::io::BufWriter::with_capacity(1 << 16, file);
    let s = export(&reader, &args.file, out, &opts)?;
    staged.commit()?;
    super::warn_reader_skips(&args.file, &reader);
    crate::ui::say!(
        "wrote {} ({} rows{}{})",
        args.output.display(),
        s.rows,
        if s.fused { ", with fused angles" } else { "" },
        if s.marks_skipped > 0 {
            format!(
                "; {} free marks have no CSV v1 column and were left out (`--columns all` keeps them)",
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
                "format": match opts.format {
                    ExportFormat::Csv => "csv",
                    ExportFormat::Parquet => "parquet",
                },
                "columns": s.columns,
            })
        );
    }
    Ok(ExitCode::SUCCESS)
}
