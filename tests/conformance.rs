//! MCAP conformance: the reader's `info()` (what `kneelog info --json` prints) on all 416
//! vectors of the official suite (tests/data/mcap-conformance, foxglove/mcap, MIT) reports the
//! records each expected JSON lists: message, schema, channel, attachment and metadata counts,
//! and the messages, attachments and metadata themselves.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use kneelog_mcap::{Filter, SessionReader};
use serde_json::Value;

fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("data/mcap-conformance")
}

fn vectors() -> Vec<PathBuf> {
    let mut out = Vec::new();
    for case in std::fs::read_dir(data_dir()).expect("conformance dir") {
        let case = case.expect("entry").path();
        if !case.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&case).expect("case dir") {
            let f = f.expect("entry").path();
            if f.extension().is_some_and(|e| e == "mcap") {
                out.push(f);
            }
        }
    }
    out.sort();
    out
}

fn field<'a>(rec: &'a Value, name: &str) -> &'a Value {
    rec["fields"]
        .as_array()
        .expect("fields")
        .iter()
        .find(|f| f[0] == name)
        .map(|f| &f[1])
        .unwrap_or_else(|| panic!("no field {name} in {rec}"))
}

fn num(v: &Value) -> u64 {
    v.as_str().expect("decimal string").parse().expect("number")
}

fn bytes(v: &Value) -> Vec<u8> {
    v.as_array()
        .expect("byte array")
        .iter()
        .map(|b| num(b) as u8)
        .collect()
}

#[derive(Default, Debug)]
struct Expected {
    messages: Vec<(u16, u32, u64, u64, Vec<u8>)>,
    schemas: BTreeSet<u64>,
    channels: BTreeMap<u64, String>,
    attachments: Vec<(String, String, u64, u64, Vec<u8>)>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
}

fn expected(json: &Path) -> Expected {
    let v: Value = serde_json::from_slice(&std::fs::read(json).expect("json")).expect("parse");
    let mut e = Expected::default();
    for r in v["records"].as_array().expect("records") {
        match r["type"].as_str().expect("type") {
            "Message" => e.messages.push((
                num(field(r, "channel_id")) as u16,
                num(field(r, "sequence")) as u32,
                num(field(r, "log_time")),
                num(field(r, "publish_time")),
                bytes(field(r, "data")),
            )),
            "Schema" => {
                e.schemas.insert(num(field(r, "id")));
            }
            "Channel" => {
                e.channels.insert(
                    num(field(r, "id")),
                    field(r, "topic").as_str().expect("topic").to_string(),
                );
            }
            "Attachment" => e.attachments.push((
                field(r, "name").as_str().expect("name").to_string(),
                field(r, "media_type").as_str().expect("mt").to_string(),
                num(field(r, "log_time")),
                num(field(r, "create_time")),
                bytes(field(r, "data")),
            )),
            "Metadata" => {
                let m = field(r, "metadata")
                    .as_object()
                    .expect("map")
                    .iter()
                    .map(|(k, v)| (k.clone(), v.as_str().expect("str").to_string()))
                    .collect();
                e.metadata
                    .push((field(r, "name").as_str().expect("name").to_string(), m));
            }
            _ => {}
        }
    }
    e
}

#[test]
fn all_416_conformance_vectors_read_with_expected_counts() {
    let files = vectors();
    assert_eq!(files.len(), 416, "vector count");
    let mut failures = Vec::new();
    let mut indexed = 0;
    for f in &files {
        let exp = expected(&f.with_extension("json"));
        let r = match SessionReader::open(f) {
            Ok(r) => r,
            Err(e) => {
                failures.push(format!("{}: open: {e}", f.display()));
                continue;
            }
        };
        if r.mode() == kneelog_mcap::ReadMode::Indexed {
            indexed += 1;
        }
        let info = match r.info() {
            Ok(i) => i,
            Err(e) => {
                failures.push(format!("{}: info: {e}", f.display()));
                continue;
            }
        };
        let name = f.file_name().expect("name").to_string_lossy().to_string();
        let mut check = |what: &str, got: usize, want: usize| {
            if got != want {
                failures.push(format!("{name}: {what} {got} != expected {want}"));
            }
        };
        check("messages", info.message_count as usize, exp.messages.len());
        check("schemas", info.schemas.len(), exp.schemas.len());
        check("channels", info.channels.len(), exp.channels.len());
        check("attachments", info.attachments.len(), exp.attachments.len());
        check("metadata", info.metadata.len(), exp.metadata.len());
        let per_channel: u64 = info.channels.iter().map(|c| c.message_count).sum();
        check("per-channel sum", per_channel as usize, exp.messages.len());
        if !info.warnings.is_empty() {
            failures.push(format!("{name}: warnings {:?}", info.warnings));
        }

        // The messages themselves (the reader gives log-time order; the JSON file order).
        let mut got: Vec<_> = r
            .messages(&Filter::default())
            .expect("iter")
            .map(|m| {
                let m = m.expect("message");
                (
                    m.channel_id,
                    m.sequence,
                    m.log_time_ns,
                    m.publish_time_ns,
                    m.data,
                )
            })
            .collect();
        assert!(
            got.windows(2).all(|w| w[0].2 <= w[1].2),
            "{name}: log-time order"
        );
        let mut want = exp.messages.clone();
        got.sort();
        want.sort();
        if got != want {
            failures.push(format!("{name}: messages differ"));
        }
        for c in &info.channels {
            if exp.channels.get(&u64::from(c.id)) != Some(&c.topic) {
                failures.push(format!("{name}: channel {} {}", c.id, c.topic));
            }
        }
        let atts: Vec<_> = r
            .attachments()
            .iter()
            .map(|a| {
                (
                    a.name.clone(),
                    a.media_type.clone(),
                    a.log_time_ns,
                    a.create_time_ns,
                    r.attachment_data(a).expect("attachment data"),
                )
            })
            .collect();
        if atts != exp.attachments {
            failures.push(format!("{name}: attachments differ"));
        }
        if r.metadata().expect("metadata") != exp.metadata {
            failures.push(format!("{name}: metadata differ"));
        }
    }
    assert!(
        failures.is_empty(),
        "{} failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
    // Both read paths are exercised by the suite.
    assert!(indexed > 0 && indexed < files.len(), "indexed {indexed}");
    println!(
        "{} vectors ok ({indexed} read through the summary)",
        files.len()
    );
}
