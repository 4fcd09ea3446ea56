//! `kneelog trim`: a time window (and optionally a subset of topics) cut out of a session into
//! a new file; messages keep their channel ids and sequence numbers, every metadata record is
//! copied, attachments inside the window are copied.

use std::borrow::Cow;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use kneelog_mcap::copy::CopyWriter;
use kneelog_mcap::{Filter, SessionReader};
use kneelog_pipeline::{derived, frames};

use super::cat::{TimeArg, make_filter, parse_time};

/// Arguments of `kneelog trim`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Input MCAP file.
    pub file: PathBuf,
    /// Output MCAP file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Start: seconds from the session start (`12.5`, `12.5s`) or absolute ns (`...ns`).
    #[arg(long, value_parser = parse_time)]
    pub from: Option<TimeArg>,
    /// End (inclusive), same forms as `--from`.
    #[arg(long, value_parser = parse_time)]
    pub to: Option<TimeArg>,
    /// Only these topics (comma separated or repeated).
    #[arg(long, value_delimiter = ',')]
    pub topics: Option<Vec<String>>,
    /// Print what was written as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `kneelog trim`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let staged = kneelog_pipeline::output::Staged::new(&args.output, &[&args.file])?;
    super::shared::refuse_json_on_stdout(&staged, args.json)?;
    let reader = SessionReader::open(&args.file)
        .with_context(|| format!("cannot read {}", args.file.display()))?;
    super::warn_reader_notes(&args.file, &reader);
    if let Some(ts) = &args.topics {
        let missing: Vec<&String> = ts.iter().filter(|t| reader.channel(t).is_none()).collect();
        if !missing.is_empty() {
            return Err(crate::exit::coded(
                crate::exit::MISSING_INPUT,
                format!("{} has no topic {missing:?}", args.file.display()),
            ));
        }
    }
    let filter = make_filter(&reader, &args.topics, args.from, args.to)?;
    let schema_of: std::collections::BTreeMap<u16, u16> = reader
        .channel_ids()
        .into_iter()
        .map(|(id, sid, _)| (id, sid))
        .collect();
    let mut w = CopyWriter::create(staged.path())?;
    for (name, fields) in reader.metadata()? {
        w.write_metadata(&name, &fields)?;
    }
    let lo = filter.start_ns.unwrap_or(0);
    let hi = filter.end_ns.unwrap_or(u64::MAX);
    for a in reader.attachments() {
        if a.log_time_ns >= lo && a.log_time_ns <= hi {
            let data = reader.attachment_data(a)?;
            w.write_attachment(
                &a.name,
                &a.media_type,
                a.log_time_ns,
                a.create_time_ns,
                &data,
            )?;
        }
    }
    // A `/fusion/frames` block is stamped with its first frame and spans up to a second: the
    // window's first frames may sit in a block that starts before it, its last block may run
    // past it. Blocks are cut to the window, like every other channel.
    let read = Filter {
        start_ns: filter
            .start_ns
            .map(|s| s.saturating_sub(frames::BLOCK_LOOKBACK_NS)),
        ..filter.clone()
    };
    for m in reader.messages(&read)? {
        let m = m.with_context(|| format!("cannot read {}", args.file.display()))?;
        let sid = schema_of.get(&m.channel_id).copied().unwrap_or(0);
        let (log_time, publish_time, data) = if m.channel.topic == derived::FRAMES {
            match frames::cut_block(&m.data, lo, hi)
                .with_context(|| format!("{} at {} ns", derived::FRAMES, m.log_time_ns))?
            {
                None => continue,
                Some((t, data)) => {
                    let publish = if t == m.log_time_ns {
                        m.publish_time_ns
                    } else {
                        t
                    };
                    (t, publish, Cow::Owned(data))
                }
            }
        } else if m.log_time_ns < lo {
            continue;
        } else {
            (m.log_time_ns, m.publish_time_ns, Cow::Borrowed(&m.data[..]))
        };
        w.write(
            &m.channel,
            Some((m.channel_id, sid)),
            m.sequence,
            log_time,
            publish_time,
            &data,
        )?;
    }
    let (_, stats) = w.finish()?;
    super::warn_reader_skips(&args.file, &reader);
    staged.commit()?;
    if args.json {
        crate::ui::out_line(&serde_json::to_string(&stats)?)?;
    } else {
        crate::ui::say!(
            "wrote {} ({} messages, {} metadata records, {} attachments)",
            args.output.display(),
            stats.messages,
            stats.metadata,
            stats.attachments
        );
    }
    Ok(ExitCode::SUCCESS)
}
