//! `kneelog info`: channels, counts, rates, gaps, metadata, schemas and attachments of any
//! MCAP file (the `--json` object is documented in docs/format.md).

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use kneelog_mcap::{SessionInfo, SessionReader};

/// Arguments of `kneelog info`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// MCAP file to inspect (any valid MCAP, not only kneelog sessions).
    pub file: PathBuf,
    /// Print one JSON object instead of the human-readable summary.
    #[arg(long)]
    pub json: bool,
}

/// Runs `kneelog info`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let reader = SessionReader::open(&args.file)
        .with_context(|| format!("cannot read {}", args.file.display()))?;
    let info = reader
        .info()
        .with_context(|| format!("cannot read {}", args.file.display()))?;
    if args.json {
        // The text report lists the warnings; beside JSON they go to stderr.
        for w in &info.warnings {
            crate::ui::warning!("{}: {w}", args.file.display());
        }
        let mut json = serde_json::to_value(&info)?;
        // A fused session also gets its daily-life summary (one more pass over the file).
        match kneelog_pipeline::day::day_of_session(&reader) {
            Ok(Some(day)) => {
                if let Some(o) = json.as_object_mut() {
                    o.insert("day".to_string(), serde_json::to_value(day)?);
                }
            }
            Ok(None) => {}
            Err(e) => crate::ui::warning!("{}: no day summary: {e}", args.file.display()),
        }
        crate::ui::out_line(&serde_json::to_string(&json)?)?;
    } else {
        print!("{}", render(&args.file, &info));
    }
    Ok(ExitCode::SUCCESS)
}

fn ns_to_s(ns: Option<u64>) -> String {
    ns.map_or_else(|| "-".to_string(), |n| format!("{:.3}", n as f64 * 1e-9))
}

fn ms(ns: Option<u64>) -> String {
    ns.map_or_else(|| "-".to_string(), |n| format!("{:.1}", n as f64 * 1e-6))
}

/// The human-readable report.
fn render(path: &std::path::Path, info: &SessionInfo) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "file:       {}", path.display());
    let _ = writeln!(
        s,
        "size:       {} bytes, {} chunks, read {}",
        info.file_size,
        info.chunk_count,
        match info.read_mode {
            kneelog_mcap::ReadMode::Indexed => "through the summary",
            kneelog_mcap::ReadMode::Scanned => "by a linear scan (no complete summary)",
        }
    );
    let _ = writeln!(
        s,
        "library:    {:?}  profile: {:?}",
        info.library, info.profile
    );
    let _ = writeln!(s, "messages:   {}", info.message_count);
    if let Some(b) = info.bytes_per_message {
        let _ = writeln!(
            s,
            "bytes:      {b:.1} per message; message indexes {} bytes ({:.1} % of the file)",
            info.message_index_bytes,
            100.0 * info.message_index_bytes as f64 / info.file_size.max(1) as f64
        );
    }
    let _ = writeln!(
        s,
        "time:       {} .. {} s (duration {})",
        ns_to_s(info.start_ns),
        ns_to_s(info.end_ns),
        info.duration_s
            .map_or_else(|| "-".to_string(), |d| format!("{d:.3} s"))
    );
    let _ = writeln!(s, "channels:   {}", info.channels.len());
    let w = info
        .channels
        .iter()
        .map(|c| c.topic.len())
        .max()
        .unwrap_or(5)
        .max(5);
    let _ = writeln!(
        s,
        "  {:>4}  {:<w$}  {:>9}  {:>9}  {:>10}  {:>10}  {:>6}  {:>12}  {:>6}  schema",
        "id", "topic", "messages", "rate Hz", "median ms", "max gap ms", ">3x", "bytes", "B/msg"
    );
    for c in &info.channels {
        let _ = writeln!(
            s,
            "  {:>4}  {:<w$}  {:>9}  {:>9}  {:>10}  {:>10}  {:>6}  {:>12}  {:>6}  {}",
            c.id,
            c.topic,
            c.message_count,
            c.rate_hz
                .map_or_else(|| "-".to_string(), |r| format!("{r:.2}")),
            ms(c.median_interval_ns),
            ms(c.max_interval_ns),
            c.gaps_over_3x_median,
            c.stored_bytes,
            c.bytes_per_message
                .map_or_else(|| "-".to_string(), |b| format!("{b:.1}")),
            c.schema.as_deref().unwrap_or("(schemaless)"),
        );
    }
    let _ = writeln!(s, "schemas:    {}", info.schemas.len());
    for sc in &info.schemas {
        let _ = writeln!(
            s,
            "  {:>4}  {} ({}, {} bytes)",
            sc.id, sc.name, sc.encoding, sc.data_size
        );
    }
    let _ = writeln!(s, "metadata:   {}", info.metadata.len());
    for m in &info.metadata {
        let _ = writeln!(s, "  {}", m.name);
        for (k, v) in &m.fields {
            let _ = writeln!(s, "    {k} = {v}");
        }
    }
    let _ = writeln!(s, "attachments: {}", info.attachments.len());
    for a in &info.attachments {
        let _ = writeln!(
            s,
            "  {} ({}, {} bytes, log time {} s)",
            a.name,
            a.media_type,
            a.size,
            ns_to_s(Some(a.log_time_ns))
        );
    }
    for wmsg in &info.warnings {
        let _ = writeln!(s, "warning: {wmsg}");
    }
    s
}
