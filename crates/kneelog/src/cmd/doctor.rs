//! `kneelog doctor`: structure and meaning checks of any MCAP file, however damaged, with
//! memory bounded by about one chunk. Exits 1 when it finds errors.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use kneelog_mcap::doctor::{DoctorOptions, DoctorReport, Severity, doctor};
use kneelog_mcap::scan::ScanOptions;

/// Arguments of `kneelog doctor`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// MCAP file to check.
    pub file: PathBuf,
    /// Print one JSON object (`kneelog_mcap::doctor::DoctorReport`).
    #[arg(long)]
    pub json: bool,
    /// Also exit 1 on warnings (gaps, time going backwards, NaN, missing fusion channels).
    #[arg(long)]
    pub strict: bool,
    /// Skip decoding messages with their schemas (structure and timing only; faster).
    #[arg(long)]
    pub no_decode: bool,
    /// Largest record or decompressed chunk read into memory, MiB.
    #[arg(long, default_value_t = 64)]
    pub max_chunk_mib: u64,
    /// Findings listed (the rest are counted).
    #[arg(long, default_value_t = 200)]
    pub max_issues: usize,
}

/// Runs `kneelog doctor`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let opts = DoctorOptions {
        scan: ScanOptions {
            max_record_bytes: args.max_chunk_mib.max(1) << 20,
            verify_crc: true,
        },
        decode: !args.no_decode,
        max_issues: args.max_issues,
    };
    let report = doctor(&args.file, &opts)
        .with_context(|| format!("cannot check {}", args.file.display()))?;
    if args.json {
        crate::ui::out_line(&serde_json::to_string(&report)?)?;
    } else {
        print!("{}", render(&args.file, &report));
    }
    let bad = report.errors > 0 || (args.strict && report.warnings > 0);
    Ok(if bad {
        ExitCode::from(crate::exit::FAILURE)
    } else {
        ExitCode::SUCCESS
    })
}

fn opt_ms(ns: Option<u64>) -> String {
    ns.map_or_else(|| "-".into(), |n| format!("{:.1}", n as f64 * 1e-6))
}

fn render(path: &std::path::Path, r: &DoctorReport) -> String {
    let mut s = String::new();
    let st = &r.structure;
    let _ = writeln!(s, "file:      {} ({} bytes)", path.display(), r.file_size);
    let yn = |b: bool| if b { "ok" } else { "MISSING" };
    let _ = writeln!(
        s,
        "structure: magic {}, header {}, data end {}, summary {}, footer {}, trailing magic {}",
        yn(st.magic),
        yn(st.header),
        yn(st.data_end),
        if st.summary { "present" } else { "none" },
        yn(st.footer),
        yn(st.trailing_magic)
    );
    let _ = writeln!(
        s,
        "records:   {} ({} chunks: {} ok, {} damaged; {} message indexes); {} damaged regions",
        st.records,
        st.chunks,
        st.chunks_ok,
        st.chunks_damaged,
        st.message_indexes,
        st.damaged_regions.len()
    );
    let _ = writeln!(s, "library:   {:?}  profile: {:?}", st.library, st.profile);
    let w = r
        .channels
        .iter()
        .map(|c| c.topic.len())
        .max()
        .unwrap_or(5)
        .max(5);
    let _ = writeln!(
        s,
        "  {:>4}  {:<w$}  {:>9}  {:>9}  {:>9}  {:>10}  {:>5}  {:>6}  {:>5}  {:>6}  {:>6}",
        "id",
        "topic",
        "messages",
        "rate Hz",
        "median ms",
        "max gap ms",
        ">3x",
        "back",
        "dup",
        "nan",
        "undec"
    );
    for c in &r.channels {
        let _ = writeln!(
            s,
            "  {:>4}  {:<w$}  {:>9}  {:>9}  {:>9}  {:>10}  {:>5}  {:>6}  {:>5}  {:>6}  {:>6}",
            c.id,
            c.topic,
            c.message_count,
            c.rate_hz.map_or_else(|| "-".into(), |x| format!("{x:.2}")),
            opt_ms(c.median_interval_ns),
            opt_ms(c.max_interval_ns),
            c.gaps_over_3x_median,
            c.non_monotonic,
            c.duplicates,
            c.non_finite_values,
            c.undecodable
        );
    }
    for i in &r.issues {
        let sev = match i.severity {
            Severity::Error => "error",
            Severity::Warning => "warning",
        };
        let _ = write!(s, "{sev}[{}]", i.code);
        if let Some(o) = i.offset {
            let _ = write!(s, " @{o}");
        }
        if let Some(t) = &i.topic {
            let _ = write!(s, " {t}");
        }
        let _ = writeln!(s, ": {}", i.message);
    }
    if r.issues_not_listed > 0 {
        let _ = writeln!(s, "... and {} more findings", r.issues_not_listed);
    }
    let _ = writeln!(
        s,
        "result:    {} errors, {} warnings (largest buffer {} KiB)",
        r.errors,
        r.warnings,
        r.scan.max_buffer_bytes / 1024
    );
    s
}
