//! Messages decoded with the schemas embedded in the file (any protobuf or JSON MCAP, not
//! only kneelog's), as text, NDJSON or CSV lines; or decoded and dropped, the read-only
//! floor the benchmarks use.
//!
//! Decoding only (`CatFormat::None`) takes channels whose schema is exactly one of kneelog's
//! (the embedded FileDescriptorSet byte for byte) through the prost-generated types: that is
//! what a real consumer pays, about ten times less than the dynamic decoding into JSON that
//! printing needs. Any other schema is still decoded dynamically.

use std::collections::BTreeMap;
use std::sync::Arc;

use kneelog_mcap::dynamic::{Decoded, DynamicDecoder, flat_columns, flat_value, is_protobuf};
use kneelog_mcap::{ChannelSpec, RawMessage, SessionReader};
use kneelog_schema as schema;
use kneelog_schema::prost;
use serde_json::{Value, json};

/// How messages are shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CatFormat {
    /// One line per message: seconds from the start, topic, compact JSON.
    Text,
    /// One JSON object per line.
    Ndjson,
    /// CSV: `log_time_ns,topic` then the flattened fields of every selected schema.
    Csv,
    /// Decode everything, show nothing.
    None,
}

/// The columnar schema (`/fusion/frames`): each field is a column of one entry per frame, so
/// CSV gets one row per frame instead of JSON arrays in cells.
const COLUMNAR_SCHEMA: &str = "kneelog.v1.FusedFrames";

/// One CSV cell of a decoded value.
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

/// What a payload that cannot be decoded as JSON shows.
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

/// Decodes a payload with a generated type and drops it.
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

/// Formats messages one at a time and counts those that did not decode.
pub struct Cat {
    format: CatFormat,
    start_ns: u64,
    dec: DynamicDecoder,
    /// CSV columns, from the schemas of the selected channels.
    columns: Vec<String>,
    /// Per channel id: the generated type to decode with, or None for the dynamic path.
    fast: BTreeMap<u16, Option<Known>>,
    /// Messages that did not decode with their schema.
    pub failures: u64,
    /// The first of them, as `topic at t ns: error`.
    pub first_failure: Option<String>,
    /// Messages seen.
    pub count: u64,
}

impl Cat {
    /// A formatter for the channels of `reader` that `topics` selects (all with `None`);
    /// text times are relative to `start_ns`.
    pub fn new(
        reader: &SessionReader,
        topics: Option<&[String]>,
        format: CatFormat,
        start_ns: u64,
    ) -> Self {
        let mut dec = DynamicDecoder::new();
        let mut columns: Vec<String> = Vec::new();
        if format == CatFormat::Csv {
            let chans: Vec<Arc<ChannelSpec>> = reader
                .channels()
                .into_iter()
                .filter(|c| topics.is_none_or(|t| t.contains(&c.topic)))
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
        }
        Self {
            format,
            start_ns,
            dec,
            columns,
            fast: BTreeMap::new(),
            failures: 0,
            first_failure: None,
            count: 0,
        }
    }

    /// The CSV header line (None for the other formats).
    pub fn header(&self) -> Option<String> {
        (self.format == CatFormat::Csv).then(|| {
            let mut header = String::from("log_time_ns,topic");
            for c in &self.columns {
                header.push(',');
                header.push_str(&csv_escape(c));
            }
            header
        })
    }

    /// The CSV rows of a columnar block: one per frame, its log time the frame's `t_ns`, each
    /// column's cell that frame's entry (a column with no entry for it is empty).
    fn columnar_rows(&self, m: &RawMessage, value: &Value) -> Option<String> {
        let column = |c: &str| value.get(c).and_then(Value::as_array);
        let n = column("t_ns").map_or(0, Vec::len);
        let topic = csv_escape(&m.channel.topic);
        let mut rows = Vec::with_capacity(n);
        for i in 0..n {
            let t = column("t_ns").and_then(|a| a.get(i));
            let mut line = format!("{},{topic}", csv_cell(t));
            for c in &self.columns {
                line.push(',');
                line.push_str(&csv_cell(column(c).and_then(|a| a.get(i))));
            }
            rows.push(line);
        }
        (n > 0).then(|| rows.join("\n"))
    }

    fn failed(&mut self, m: &RawMessage, e: &dyn std::fmt::Display) {
        self.failures += 1;
        if self.first_failure.is_none() {
            self.first_failure = Some(format!("{} at {} ns: {e}", m.channel.topic, m.log_time_ns));
        }
    }

    /// The line of one message (None when nothing is shown).
    pub fn line(&mut self, m: &RawMessage) -> Option<String> {
        self.count += 1;
        if self.format == CatFormat::None {
            let k = *self
                .fast
                .entry(m.channel_id)
                .or_insert_with(|| known_type(&m.channel));
            if let Some(k) = k {
                if let Err(e) = decode_known(k, &m.data) {
                    self.failed(m, &e);
                }
                return None;
            }
        }
        let decoded = self.dec.decode(&m.channel, &m.data);
        let value = match &decoded {
            Ok(Decoded::Json(v)) => v.clone(),
            Ok(Decoded::Opaque {
                encoding,
                len,
                head_hex,
            }) => opaque_json(encoding, *len, head_hex),
            Err(e) => {
                let v = json!({"error": e.to_string()});
                self.failed(m, e);
                v
            }
        };
        match self.format {
            CatFormat::None => {
                std::hint::black_box(&value);
                None
            }
            CatFormat::Text => {
                let rel = m.log_time_ns.saturating_sub(self.start_ns);
                Some(format!(
                    "{}.{:09} {} {}",
                    rel / 1_000_000_000,
                    rel % 1_000_000_000,
                    m.channel.topic,
                    value
                ))
            }
            CatFormat::Ndjson => {
                let schema = if m.channel.is_schemaless() {
                    Value::Null
                } else {
                    Value::String(m.channel.schema_name.clone())
                };
                Some(
                    json!({
                        "log_time_ns": m.log_time_ns,
                        "publish_time_ns": m.publish_time_ns,
                        "sequence": m.sequence,
                        "channel_id": m.channel_id,
                        "topic": m.channel.topic,
                        "schema": schema,
                        "message": value,
                    })
                    .to_string(),
                )
            }
            CatFormat::Csv
                if m.channel.schema_name == COLUMNAR_SCHEMA
                    && is_protobuf(&m.channel)
                    && decoded.is_ok() =>
            {
                self.columnar_rows(m, &value)
            }
            CatFormat::Csv => {
                let mut line = format!("{},{}", m.log_time_ns, csv_escape(&m.channel.topic));
                let has_fields = is_protobuf(&m.channel) && matches!(decoded, Ok(Decoded::Json(_)));
                for c in &self.columns {
                    line.push(',');
                    if has_fields {
                        line.push_str(&csv_cell(flat_value(&value, c)));
                    } else if c == "data" {
                        line.push_str(&csv_cell(Some(&value)));
                    }
                }
                Some(line)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_escaping() {
        assert_eq!(csv_escape("a"), "a");
        assert_eq!(csv_escape("a,b"), "\"a,b\"");
        assert_eq!(csv_escape("say \"x\""), "\"say \"\"x\"\"\"");
    }
}
