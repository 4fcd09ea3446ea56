//! `kneelog cat`: messages decoded with the schemas embedded in the file, as text, NDJSON or
//! CSV; `--format none` decodes everything and prints nothing (`kneelog_pipeline::cat`).

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use kneelog_mcap::{Filter, SessionReader};
use kneelog_pipeline::cat::{Cat, CatFormat};

/// Output formats of `kneelog cat`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// One line per message: seconds from the start, topic, compact JSON.
    Text,
    /// One JSON object per line.
    Ndjson,
    /// CSV: `log_time_ns,topic` then the flattened fields of every selected schema.
    Csv,
    /// Decode everything, print nothing.
    None,
}

/// Arguments of `kneelog cat`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// MCAP file to print.
    pub file: PathBuf,
    /// Only these topics (comma separated or repeated).
    #[arg(long, value_delimiter = ',')]
    pub topics: Option<Vec<String>>,
    /// Start of the window: seconds from the session start (`12.5`, `12.5s`) or absolute
    /// log time in ns (`1700000000000000000ns`). Inclusive.
    #[arg(long, value_parser = parse_time)]
    pub from: Option<TimeArg>,
    /// End of the window (same forms as `--from`). Inclusive.
    #[arg(long, value_parser = parse_time)]
    pub to: Option<TimeArg>,
    /// Output format.
    #[arg(long, value_enum, default_value_t = Format::Text)]
    pub format: Format,
}

/// A time given on the command line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TimeArg {
    /// Seconds from the session start (the earliest message log time).
    Relative(f64),
    /// Absolute log time, ns.
    Absolute(u64),
}

/// The time as the user typed it: seconds from the start, or absolute nanoseconds.
impl std::fmt::Display for TimeArg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Relative(s) => write!(f, "{s} s"),
            Self::Absolute(ns) => write!(f, "{ns}ns"),
        }
    }
}

/// Parses `12.5`, `12.5s` (seconds from the start) or `1700000000000000000ns` (absolute).
pub fn parse_time(s: &str) -> Result<TimeArg, String> {
    let s = s.trim();
    if let Some(ns) = s.strip_suffix("ns") {
        return ns
            .trim()
            .parse::<u64>()
            .map(TimeArg::Absolute)
            .map_err(|_| {
                format!("`{s}`: absolute times are whole nanoseconds, e.g. 1700000000000000000ns")
            });
    }
    let num = s.strip_suffix('s').unwrap_or(s);
    match num.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(TimeArg::Relative(v)),
        _ => Err(format!(
            "`{s}` is not a time: seconds from the session start (12.5, 12.5s) or absolute ns (1700000000000000000ns)"
        )),
    }
}

/// The earliest message log time of the file (`None`: no messages).
pub fn session_start_ns(reader: &SessionReader) -> anyhow::Result<Option<u64>> {
    match reader.messages(&Filter::default())?.next() {
        Some(m) => Ok(Some(m?.log_time_ns)),
        None => Ok(None),
    }
}

/// Turns `--from/--to/--topics` into a reader filter.
pub fn make_filter(
    reader: &SessionReader,
    topics: &Option<Vec<String>>,
    from: Option<TimeArg>,
    to: Option<TimeArg>,
) -> anyhow::Result<Filter> {
    let start = if from.is_some_and(|t| matches!(t, TimeArg::Relative(_)))
        || to.is_some_and(|t| matches!(t, TimeArg::Relative(_)))
    {
        session_start_ns(reader)?.unwrap_or(0)
    } else {
        0
    };
    let resolve = |t: TimeArg| match t {
        TimeArg::Absolute(ns) => ns,
        TimeArg::Relative(s) => start.saturating_add((s * 1e9).round() as u64),
    };
    let f = Filter {
        topics: topics.clone(),
        start_ns: from.map(resolve),
        end_ns: to.map(resolve),
    };
    if let (Some(a), Some(b), Some(from), Some(to)) = (f.start_ns, f.end_ns, from, to)
        && a > b
    {
        return Err(crate::exit::coded(
            crate::exit::USAGE,
            format!("--from {from} is after --to {to}"),
        ));
    }
    Ok(f)
}

/// True when the error is a closed pipe (`kneelog cat ... | head`): not a failure.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.downcast_ref::<std::io::Error>()
        .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
}

/// Runs `kneelog cat`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    match cat(&args) {
        Ok(code) => Ok(code),
        Err(e) if is_broken_pipe(&e) => Ok(ExitCode::SUCCESS),
        Err(e) => Err(e),
    }
}

fn cat(args: &Args) -> anyhow::Result<ExitCode> {
    let reader = SessionReader::open(&args.file)
        .with_context(|| format!("cannot read {}", args.file.display()))?;
    super::warn_reader_notes(&args.file, &reader);
    let filter = make_filter(&reader, &args.topics, args.from, args.to)?;
    let start = session_start_ns(&reader)?.unwrap_or(0);
    let format = match args.format {
        Format::Text => CatFormat::Text,
        Format::Ndjson => CatFormat::Ndjson,
        Format::Csv => CatFormat::Csv,
        Format::None => CatFormat::None,
    };
    let mut c = Cat::new(&reader, filter.topics.as_deref(), format, start);
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::with_capacity(1 << 16, stdout.lock());
    if let Some(h) = c.header() {
        writeln!(out, "{h}")?;
    }
    for m in reader.messages(&filter)? {
        let m = m.with_context(|| format!("cannot read {}", args.file.display()))?;
        if let Some(line) = c.line(&m) {
            writeln!(out, "{line}")?;
        }
    }
    out.flush()?;
    drop(out);
    super::warn_reader_skips(&args.file, &reader);
    if args.format == Format::None {
        eprintln!("decoded {} messages", c.count);
    }
    if let Some(f) = &c.first_failure {
        eprintln!(
            "kneelog: {} messages did not decode with their schema; first: {f}",
            c.failures
        );
        return Ok(ExitCode::from(crate::exit::FAILURE));
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_arguments() {
        assert_eq!(parse_time("12.5"), Ok(TimeArg::Relative(12.5)));
        assert_eq!(parse_time("3s"), Ok(TimeArg::Relative(3.0)));
        assert_eq!(parse_time("17ns"), Ok(TimeArg::Absolute(17)));
        assert!(parse_time("-1").is_err());
        assert!(parse_time("nan").is_err());
        assert!(parse_time("1.5ns").is_err());
    }
}
