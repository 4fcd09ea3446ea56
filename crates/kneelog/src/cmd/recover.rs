//! `kneelog recover`: every intact chunk and message of a damaged file, also those after the
//! damage, saved into a new valid MCAP; what was lost is reported exactly.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use kneelog_mcap::recover::{RecoverReport, recover};
use kneelog_mcap::scan::ScanOptions;

/// Arguments of `kneelog recover`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Damaged MCAP file.
    pub input: PathBuf,
    /// Output MCAP file (created or truncated; must differ from the input).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Print the report as one JSON object (`kneelog_mcap::recover::RecoverReport`).
    #[arg(long)]
    pub json: bool,
    /// Largest record or decompressed chunk read into memory, MiB.
    #[arg(long, default_value_t = 64)]
    pub max_chunk_mib: u64,
}

/// Runs `kneelog recover`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    // Recover never writes over the damaged file.
    let staged = kneelog_pipeline::output::Staged::new(&args.output, &[&args.input])?;
    super::shared::refuse_json_on_stdout(&staged, args.json)?;
    if !args.input.exists() {
        return Err(crate::exit::coded(
            crate::exit::MISSING_INPUT,
            format!("{} does not exist", args.input.display()),
        ));
    }
    let opts = ScanOptions {
        max_record_bytes: args.max_chunk_mib.max(1) << 20,
        verify_crc: true,
    };
    let r = recover(&args.input, staged.path(), &opts)
        .with_context(|| format!("cannot recover {}", args.input.display()))?;
    let to_stdout = staged.is_stdout();
    staged.commit()?;
    if args.json {
        crate::ui::out_line(&serde_json::to_string(&r)?)?;
    } else if to_stdout {
        // Standard output carries the recovered file.
        eprint!("{}", render(&r));
    } else {
        print!("{}", render(&r));
    }
    Ok(ExitCode::SUCCESS)
}

fn render(r: &RecoverReport) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "saved:   {} messages from {} of {} chunks, {} metadata records, {} attachments",
        r.messages_saved, r.chunks_saved, r.chunks_found, r.metadata_saved, r.attachments_saved
    );
    for (t, n) in &r.messages_saved_by_topic {
        let _ = writeln!(s, "  {t}: {n}");
    }
    let _ = writeln!(
        s,
        "lost:    {} chunks ({} messages known from their indexes), {} bytes, {} damaged regions, {} attachments",
        r.chunks_lost.len(),
        r.messages_lost_known,
        r.bytes_lost,
        r.damaged_regions.len(),
        r.attachments_lost
    );
    if let Some(n) = r.summary_message_count {
        let _ = writeln!(
            s,
            "         the summary counted {n} messages: {} not saved",
            n.saturating_sub(r.messages_saved)
        );
    }
    for c in &r.chunks_lost {
        let t = match (c.start_ns, c.end_ns) {
            (Some(a), Some(b)) => format!("{a}..{b} ns"),
            _ => "time unknown".into(),
        };
        let _ = writeln!(
            s,
            "  chunk @{} ({} bytes, {t}): {}; {}",
            c.offset,
            c.length,
            c.reason,
            c.messages.map_or_else(
                || {
                    if c.topics.is_empty() {
                        "message count unknown".to_string()
                    } else {
                        format!("message count unknown; topics {}", c.topics.join(", "))
                    }
                },
                |n| format!("{n} messages")
            )
        );
    }
    for (a, b, why) in &r.damaged_regions {
        let _ = writeln!(s, "  bytes {a}..{b}: {why}");
    }
    for (o, n) in &r.repairs {
        let _ = writeln!(s, "  repaired chunk @{o}: {n}");
    }
    if r.records_rejected > 0 {
        let why: Vec<String> = r
            .records_rejected_by_reason
            .iter()
            .map(|(w, n)| format!("{n} {w}"))
            .collect();
        let _ = writeln!(
            s,
            "  {} message records in damaged bytes dropped as not genuine: {}",
            r.records_rejected,
            why.join("; ")
        );
    }
    if r.messages_orphaned > 0 {
        let _ = writeln!(
            s,
            "  {} intact messages dropped: their channel is defined nowhere in the file",
            r.messages_orphaned
        );
    }
    s
}
