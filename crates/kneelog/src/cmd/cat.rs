//! `kneelog cat`: messages decoded with the schemas embedded in the file (any protobuf or JSON
//! MCAP, not only kneelog's), as text, NDJSON or CSV; `--format none` decodes everything and
//! prints nothing (the read-only floor benchmarks use).
//!
//! `--format none` decodes channels whose schema is exactly one of kneelog's (the embedded
//! FileDescriptorSet byte for byte) with the prost-generated types: that is what a real
//! consumer pays, about ten times less than the dynamic decoding into JSON that printing
//! needs. Any other schema is still decoded dynamically.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::Context;
use kneelog_mcap::dynamic::{Decoded, DynamicDecoder, flat_columns, flat_value, is_protobuf};
use kneelog_mcap::{ChannelSpec, Filter, SessionReader};
use kneelog_schema as schema;
use serde_json::{Value, json};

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
    if let (Some(a), Some(b)) = (f.start_ns, f.end_ns)
        && a > b
    {
        return Err(crate::exit::coded(
            crate::exit::USAGE,
            format!("--from ({a} ns) is after --to ({b} ns)"),
        ));
    }
    Ok(f)
}

/// True when the error is a closed pipe (`kneelog cat ... | head`): not a failure.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.downcast_ref::<std::io::Error>()
        .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
}

fn csv_cell(v: Option<&Value>) -> String {
    let s = match v {
        None | Some(Value::Null) => return String::new(),
        Some(Value::String(s)) => s.clone(),
        Some(Value::Number(n)) => n.to_string(),
        Some(Value::Bool(b)) => b.to_string(),
        Some(other) => other.to_string(),
    };
    csv_escape(&s)
}

/// Quotes a CSV cell when it holds a comma, quote or line break.
pub fn csv_escape(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn opaque_json(encoding: &str, len: usize, head_hex: &str) -> Value {
    json!({"encoding": encoding, "bytes": len, "head_hex": head_hex})
}

/// A message type kneelog's schema crate generates, for the fast `--format none` path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Known {
    Goniometer,
    Acceleration,
    AngularVelocity,
    KneeAngle,
    SessionEvent,
    Calibration,
    Innovation,
    Alignment,
    Misalignment,
    FrameTransform,
}

/// The generated type of a channel, when its schema is byte for byte the one kneelog embeds
/// (a same-named but different schema must go through its own descriptor).
fn known_type(ch: &ChannelSpec) -> Option<Known> {
    use kneelog_schema::SchemaMessage as _;
    if ch.message_encoding != kneelog_schema::MESSAGE_ENCODING
        || ch.schema_encoding != kneelog_schema::SCHEMA_ENCODING
    {
        return None;
    }
    let name = ch.schema_name.as_str();
    let k = [
        (schema::GoniometerSample::FULL_NAME, Known::Goniometer),
        (schema::Acceleration::FULL_NAME, Known::Acceleration),
        (schema::AngularVelocity::FULL_NAME, Known::AngularVelocity),
        (schema::KneeAngle::FULL_NAME, Known::KneeAngle),
        (schema::SessionEvent::FULL_NAME, Known::SessionEvent),
        (schema::Calibration::FULL_NAME, Known::Calibration),
        (schema::Innovation::FULL_NAME, Known::Innovation),
        (schema::Alignment::FULL_NAME, Known::Alignment),
        (schema::Misalignment::FULL_NAME, Known::Misalignment),
        (schema::FrameTransform::FULL_NAME, Known::FrameTransform),
    ]
    .into_iter()
    .find(|(n, _)| *n == name)?
    .1;
    let embedded = kneelog_schema::descriptor_set(name)?;
    (ch.schema_data.as_ref() == embedded).then_some(k)
}

fn decode_as<M: prost::Message + Default>(data: &[u8]) -> Result<(), prost::DecodeError> {
    std::hint::black_box(M::decode(data)?);
    Ok(())
}

/// Decodes a payload with the generated type and drops it.
fn decode_known(k: Known, data: &[u8]) -> Result<(), prost::DecodeError> {
    match k {
        Known::Goniometer => decode_as::<schema::GoniometerSample>(data),
        Known::Acceleration => decode_as::<schema::Acceleration>(data),
        Known::AngularVelocity => decode_as::<schema::AngularVelocity>(data),
        Known::KneeAngle => decode_as::<schema::KneeAngle>(data),
        Known::SessionEvent => decode_as::<schema::SessionEvent>(data),
        Known::Calibration => decode_as::<schema::Calibration>(data),
        Known::Innovation => decode_as::<schema::Innovation>(data),
        Known::Alignment => decode_as::<schema::Alignment>(data),
        Known::Misalignment => decode_as::<schema::Misalignment>(data),
        Known::FrameTransform => decode_as::<schema::FrameTransform>(data),
    }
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
    let mut dec = DynamicDecoder::new();
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::with_capacity(1 << 16, stdout.lock());

    // CSV columns: known up front from the schemas of the selected channels.
    let mut columns: Vec<String> = Vec::new();
    if args.format == Format::Csv {
        let chans: Vec<Arc<ChannelSpec>> = reader
            .channels()
            .into_iter()
            .filter(|c| filter.topics.as_ref().is_none_or(|t| t.contains(&c.topic)))
            .collect();
        for c in &chans {
            let cols = if is_protobuf(c) {
                match dec.descriptor(c) {
                    Ok(d) => flat_columns(&d),
                    Err(_) => vec!["data".to_string()],
                }
            } else {
                vec!["data".to_string()]
            };
            for col in cols {
                if !columns.contains(&col) {
                    columns.push(col);
                }
            }
        }
        let mut header = String::from("log_time_ns,topic");
        for c in &columns {
            header.push(',');
            header.push_str(&csv_escape(c));
        }
        writeln!(out, "{header}")?;
    }

    let mut failures = 0u64;
    let mut first_failure = None;
    let mut count = 0u64;
    // Per channel id: the generated type to decode with, or None for the dynamic path.
    let mut fast: BTreeMap<u16, Option<Known>> = BTreeMap::new();
    for m in reader.messages(&filter)? {
        let m = m.with_context(|| format!("cannot read {}", args.file.display()))?;
        count += 1;
        if args.format == Format::None {
            let k = *fast
                .entry(m.channel_id)
                .or_insert_with(|| known_type(&m.channel));
            if let Some(k) = k {
                if let Err(e) = decode_known(k, &m.data) {
                    failures += 1;
                    if first_failure.is_none() {
                        first_failure =
                            Some(format!("{} at {} ns: {e}", m.channel.topic, m.log_time_ns));
                    }
                }
                continue;
            }
        }
        let decoded = dec.decode(&m.channel, &m.data);
        let value = match &decoded {
            Ok(Decoded::Json(v)) => v.clone(),
            Ok(Decoded::Opaque {
                encoding,
                len,
                head_hex,
            }) => opaque_json(encoding, *len, head_hex),
            Err(e) => {
                failures += 1;
                if first_failure.is_none() {
                    first_failure =
                        Some(format!("{} at {} ns: {e}", m.channel.topic, m.log_time_ns));
                }
                json!({"error": e.to_string()})
            }
        };
        match args.format {
            Format::None => {
                std::hint::black_box(&value);
            }
            Format::Text => {
                let rel = m.log_time_ns.saturating_sub(start);
                writeln!(
                    out,
                    "{}.{:09} {} {}",
                    rel / 1_000_000_000,
                    rel % 1_000_000_000,
                    m.channel.topic,
                    value
                )?;
            }
            Format::Ndjson => {
                let line = json!({
                    "log_time_ns": m.log_time_ns,
                    "publish_time_ns": m.publish_time_ns,
                    "sequence": m.sequence,
                    "channel_id": m.channel_id,
                    "topic": m.channel.topic,
                    "schema": if m.channel.is_schemaless() { Value::Null } else { Value::String(m.channel.schema_name.clone()) },
                    "message": value,
                });
                writeln!(out, "{line}")?;
            }
            Format::Csv => {
                let mut line = format!("{},{}", m.log_time_ns, csv_escape(&m.channel.topic));
                let has_fields = is_protobuf(&m.channel) && matches!(decoded, Ok(Decoded::Json(_)));
                for c in &columns {
                    line.push(',');
                    if has_fields {
                        line.push_str(&csv_cell(flat_value(&value, c)));
                    } else if c == "data" {
                        line.push_str(&csv_cell(Some(&value)));
                    }
                }
                writeln!(out, "{line}")?;
            }
        }
    }
    out.flush()?;
    drop(out);
    if args.format == Format::None {
        eprintln!("decoded {count} messages");
    }
    if let Some(f) = first_failure {
        eprintln!("kneelog: {failures} messages did not decode with their schema; first: {f}");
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

    #[test]
    fn csv_escaping() {
        assert_eq!(csv_escape("a"), "a");
        assert_eq!(csv_escape("a,b"), "\"a,b\"");
        assert_eq!(csv_escape("say \"x\""), "\"say \"\"x\"\"\"");
    }
}
