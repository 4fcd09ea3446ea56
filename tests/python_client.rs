//! A real client reads what kneelog writes: tests/python/check_session.py decodes a session
//! with the official Python `mcap` + `mcap-protobuf-support` packages, and its counts and
//! first/last values per topic must equal what kneelog wrote. Runs when KNEELOG_PYTHON (a
//! python with those packages) is set or tests/.venv/bin/python exists; prints "skipped"
//! otherwise.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use kneelog_mcap::{
    EventKind, Filter, Sample, SampleExt, Segment, SessionReader, SessionWriter, WriterOptions,
    meta, topics,
};
use kneelog_schema::{
    Alignment, FusedFrames, FusedRow, Misalignment, SegmentAlignment, timestamp_from_ns,
};
use prost_reflect::{DescriptorPool, DynamicMessage, ReflectMessage, Value as PValue};
use serde_json::{Value, json};

const MS: u64 = 1_000_000;

fn python() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("KNEELOG_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    venv.exists().then_some(venv)
}

fn write_session(path: &Path, opts: WriterOptions) -> kneelog_mcap::WriteStats {
    let mut w = SessionWriter::create(path, opts).expect("create");
    let mut fields = BTreeMap::new();
    fields.insert("subject".to_string(), "py01".to_string());
    fields.insert("side".to_string(), "right".to_string());
    w.write_metadata(meta::SESSION, &fields).expect("meta");
    for i in 0..1_250u64 {
        let t = 10 * MS * i + 3;
        let x = i as f64 / 7.0;
        let h = (x * 0.05).cos();
        let s = (x * 0.05).sin();
        let samples = [
            Sample::Goniometer {
                t_ns: t,
                delta_r: -x,
                sequence: i,
            },
            Sample::Accel {
                segment: Segment::Thigh,
                t_ns: t + 1,
                v: [9.81, x, -x / 3.0],
                sequence: i,
            },
            Sample::Accel {
                segment: Segment::Shank,
                t_ns: t + 2,
                v: [9.8, 1e-300 * x, 1e300],
                sequence: i,
            },
            Sample::Gyro {
                segment: Segment::Shank,
                t_ns: t + 3,
                v: [x.sin(), 0.0, -0.0],
                sequence: u64::MAX - i,
            },
            Sample::Orientation {
                segment: Segment::Thigh,
                t_ns: t + 4,
                q: [h, 0.0, 0.0, s],
            },
            Sample::Orientation {
                segment: Segment::Shank,
                t_ns: t + 5,
                q: [h, s, 0.0, 0.0],
            },
            Sample::TruthAngle {
                t_ns: t + 6,
                degrees: 90.0 * x.sin(),
            },
        ];
        for s in &samples {
            s.write_to(&mut w).expect("write");
        }
        if i % 500 == 0 {
            Sample::Event {
                t_ns: t,
                kind: EventKind::Mark,
                label: format!("mark {i}"),
                detail: "ü".into(),
            }
            .write_to(&mut w)
            .expect("event");
        }
        if i % 100 == 0 {
            let ts = Some(timestamp_from_ns(t));
            // Columnar frames: packed repeated doubles, bools and fixed64, NaN included.
            let mut block = FusedFrames::default();
            for k in 0..3u64 {
                block.push(&FusedRow {
                    t_ns: t + k,
                    theta_hy_deg: x + k as f64,
                    c1: x,
                    c2: -x,
                    p: [1.0, 0.0, 2.0],
                    gated: i % 200 == 0 && k == 1,
                    ..FusedRow::default()
                });
            }
            w.write(topics::FUSION_FRAMES, t, &block).expect("frames");
            w.write(
                topics::FUSION_MISALIGNMENT,
                t,
                &Misalignment {
                    timestamp: ts,
                    value: x,
                    tilt_deg: 1.0,
                    frames: i as u32,
                },
            )
            .expect("mis");
        }
    }
    let al = Alignment {
        timestamp: Some(timestamp_from_ns(5)),
        segments: vec![
            SegmentAlignment {
                segment: "thigh".into(),
                alpha_deg: 1.5,
                rotation: vec![1.0; 9],
                mis_s: f64::NAN,
                ..Default::default()
            },
            SegmentAlignment {
                segment: "shank".into(),
                alpha_deg: -2.5,
                rotation: vec![0.5; 9],
                mis_s: f64::INFINITY,
                ..Default::default()
            },
        ],
        static_end_ns: 7,
        ..Default::default()
    };
    w.write(topics::FUSION_ALIGNMENT, 12_500 * MS, &al)
        .expect("align");
    w.write_attachment("notes.txt", "text/plain", 0, b"kneelog")
        .expect("att");
    w.finish().expect("finish")
}

/// The same generic conversion as check_session.py, from the schema data in the file.
fn plain(msg: &DynamicMessage) -> Value {
    let d = msg.descriptor();
    if d.full_name() == "google.protobuf.Timestamp" {
        let s = msg
            .get_field_by_name("seconds")
            .map_or(0, |v| v.as_i64().unwrap_or(0));
        let n = msg
            .get_field_by_name("nanos")
            .map_or(0, |v| v.as_i32().unwrap_or(0));
        return json!(s as i128 * 1_000_000_000 + n as i128);
    }
    let mut out = serde_json::Map::new();
    for f in d.fields() {
        let v = if !f.is_list() && f.supports_presence() && !msg.has_field(&f) {
            Value::Null
        } else {
            value(&msg.get_field(&f))
        };
        out.insert(f.name().to_string(), v);
    }
    Value::Object(out)
}

fn value(v: &PValue) -> Value {
    match v {
        PValue::Bool(b) => json!(b),
        PValue::I32(x) => json!(x),
        PValue::I64(x) => json!(x),
        PValue::U32(x) => json!(x),
        PValue::U64(x) => json!(x),
        PValue::F32(x) => float(f64::from(*x)),
        PValue::F64(x) => float(*x),
        PValue::String(s) => json!(s),
        PValue::Bytes(b) => json!(b.to_vec()),
        PValue::EnumNumber(n) => json!(n),
        PValue::Message(m) => plain(m),
        PValue::List(l) => Value::Array(l.iter().map(value).collect()),
        PValue::Map(_) => panic!("no map fields in kneelog schemas"),
    }
}

fn float(x: f64) -> Value {
    if x.is_nan() {
        json!("NaN")
    } else if x.is_infinite() {
        json!(if x > 0.0 { "inf" } else { "-inf" })
    } else {
        json!(x)
    }
}

/// Equal, with floats compared to the last bit modulo a decimal round trip.
fn same(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) if x.is_f64() || y.is_f64() => {
            let (x, y) = (
                x.as_f64().unwrap_or(f64::NAN),
                y.as_f64().unwrap_or(f64::NAN),
            );
            x == y || (x - y).abs() <= 1e-15 * x.abs().max(y.abs())
        }
        (Value::Array(x), Value::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(a, b)| same(a, b))
        }
        (Value::Object(x), Value::Object(y)) => {
            x.len() == y.len() && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| same(v, w)))
        }
        _ => a == b,
    }
}

#[test]
fn python_mcap_client_decodes_every_message_kneelog_wrote() {
    check_with_python(WriterOptions::default());
}

#[test]
fn python_mcap_client_reads_a_file_without_message_indexes() {
    let lean = check_with_python(WriterOptions {
        message_indexes: false,
        ..WriterOptions::default()
    });
    // The same messages in fewer bytes: 16 per message fewer, at least.
    if let (Some(lean), Some(with)) = (lean, check_with_python(WriterOptions::default())) {
        assert!(lean + 16 * 8_000 < with, "{lean} vs {with}");
    }
}

/// The window `check_with_python` asks the Python reader for, log time ns (inclusive).
const WINDOW: (u64, u64) = (4_000 * MS, 6_500 * MS);

/// Writes the session with `opts`, has the Python client decode it (and read a time window)
/// and compares with what kneelog wrote; the file's size, or `None` when skipped.
fn check_with_python(opts: WriterOptions) -> Option<u64> {
    let Some(py) = python() else {
        println!(
            "skipped: set KNEELOG_PYTHON or create tests/.venv (see tests/python/requirements.txt)"
        );
        return None;
    };
    let d = tempfile::tempdir().expect("tmp");
    let p = d.path().join("py.mcap");
    let stats = write_session(&p, opts);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/check_session.py");
    let out = Command::new(&py)
        .arg(&script)
        .arg(&p)
        .arg(WINDOW.0.to_string())
        .arg(WINDOW.1.to_string())
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "check_session.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: Value = serde_json::from_slice(&out.stdout).expect("python JSON");

    // What kneelog wrote, converted the same way from the file's own schema data.
    let r = SessionReader::open(&p).expect("open");
    let mut want_window: BTreeMap<String, u64> = BTreeMap::new();
    for m in r
        .messages(&Filter::default().between(WINDOW.0, WINDOW.1))
        .expect("iter")
    {
        *want_window
            .entry(m.expect("msg").channel.topic.clone())
            .or_insert(0) += 1;
    }
    assert!(want_window.values().sum::<u64>() > 1_000);
    assert_eq!(got["window"], json!(want_window));
    let mut want: BTreeMap<String, Value> = BTreeMap::new();
    let mut pools: BTreeMap<String, DescriptorPool> = BTreeMap::new();
    for m in r.messages(&Filter::default()).expect("iter") {
        let m = m.expect("msg");
        let pool = pools
            .entry(m.channel.schema_name.clone())
            .or_insert_with(|| {
                DescriptorPool::decode(&*m.channel.schema_data).expect("descriptor set")
            });
        let desc = pool
            .get_message_by_name(&m.channel.schema_name)
            .expect("message in its schema");
        let dm = DynamicMessage::decode(desc, m.data.as_slice()).expect("decode");
        let pv = plain(&dm);
        let e = want.entry(m.channel.topic.clone()).or_insert_with(|| {
            json!({"schema": m.channel.schema_name, "count": 0, "first_log_time": m.log_time_ns, "first": pv.clone()})
        });
        e["count"] = json!(e["count"].as_u64().unwrap_or(0) + 1);
        e["last_log_time"] = json!(m.log_time_ns);
        e["last"] = pv;
    }
    let got_topics = got["topics"].as_object().expect("topics");
    assert_eq!(got_topics.len(), want.len());
    for (topic, w) in &want {
        let g = &got_topics[topic];
        assert!(same(g, w), "{topic}:\n python {g}\n kneelog {w}");
        assert_eq!(
            g["count"].as_u64(),
            stats.per_topic.get(topic).copied(),
            "{topic}"
        );
    }
    assert_eq!(got["message_count"].as_u64(), Some(stats.messages));
    assert_eq!(got["summary_message_count"].as_u64(), Some(stats.messages));
    assert_eq!(got["library"], json!(kneelog_mcap::LIBRARY));
    assert_eq!(got["metadata"][meta::SESSION]["subject"], "py01");
    assert_eq!(got["attachments"][0]["size"], 7);

    // Values as written, not only as re-read by kneelog.
    let gon = &got_topics[topics::GONIOMETER];
    assert_eq!(gon["count"], 1250);
    assert_eq!(gon["first"]["delta_r"], json!(-0.0));
    assert!(same(&gon["last"]["delta_r"], &json!(-1249.0 / 7.0)));
    assert_eq!(gon["last"]["timestamp"], json!(12_490 * MS + 3));
    assert_eq!(gon["last"]["r_a"], Value::Null);
    assert_eq!(
        got_topics[topics::SHANK_GYRO]["first"]["sequence"],
        json!(u64::MAX)
    );
    assert_eq!(got_topics[topics::SHANK_ACCEL]["last"]["z"], json!(1e300));
    assert_eq!(
        got_topics[topics::THIGH_ORIENTATION]["last"]["child_frame_id"],
        "thigh_imu"
    );
    assert_eq!(got_topics[topics::EVENTS]["last"]["label"], "mark 1000");
    assert_eq!(got_topics[topics::EVENTS]["last"]["detail"], "ü");
    assert_eq!(
        got_topics[topics::FUSION_ALIGNMENT]["last"]["segments"][1]["mis_s"],
        "inf"
    );
    let frames = &got_topics[topics::FUSION_FRAMES]["first"];
    assert_eq!(frames["nis"], json!(["NaN", "NaN", "NaN"]));
    assert_eq!(frames["t_ns"], json!([3, 4, 5]));
    assert_eq!(frames["gated"], json!([false, true, false]));
    assert_eq!(frames["theta_hy_deg"], json!([0.0, 1.0, 2.0]));
    println!(
        "python client agrees on {} messages over {} topics",
        stats.messages,
        want.len()
    );
    Some(std::fs::metadata(&p).expect("size").len())
}

/// The Python block of docs/format.md's "All columns and Parquet" section, as it is there.
fn docs_parquet_example() -> String {
    let doc = std::fs::read_to_string(kneelog_tests::repo_root().join("docs/format.md"))
        .expect("docs/format.md");
    let section = doc
        .split("## All columns and Parquet")
        .nth(1)
        .expect("the Parquet section");
    let code = section.split("```python\n").nth(1).expect("a python block");
    code.split("```").next().expect("its end").to_string()
}

#[test]
fn pandas_reads_the_parquet_export_as_one_row_per_frame_with_every_column() {
    let Some(py) = python() else {
        println!(
            "skipped: set KNEELOG_PYTHON or create tests/.venv (see tests/python/requirements.txt)"
        );
        return;
    };
    let d = tempfile::tempdir().expect("tmp");
    let fused = crate::export_e2e::sample();
    let pq = d.path().join("s.parquet");
    let summary = kneelog_tests::kneelog_ok(&[
        "export",
        fused.to_str().expect("utf-8"),
        "--format",
        "parquet",
        "--columns",
        "all",
        "-o",
        pq.to_str().expect("utf-8"),
        "--json",
    ]);
    let summary: Value = serde_json::from_str(&summary).expect("export --json");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/check_parquet.py");
    let out = Command::new(&py)
        .arg(&script)
        .arg(&pq)
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "check_parquet.py failed (pandas and pyarrow are pinned in tests/python/requirements.txt):\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: Value = serde_json::from_slice(&out.stdout).expect("python JSON");
    let frames = crate::export_e2e::frame_rows(&fused);
    // One row per frame, in frame order, every column kneelog wrote, typed.
    assert_eq!(got["rows"].as_u64(), Some(frames.len() as u64));
    let t: Vec<u64> = frames.iter().map(|f| f.t_ns).collect();
    assert_eq!(got["t_ns"], json!(t));
    assert_eq!(got["columns"], summary["columns"]);
    let dtype = |c: &str| got["dtypes"][c].as_str().unwrap_or("").to_string();
    assert_eq!(dtype("t_ns"), "int64");
    for c in [
        "t_s",
        "theta_hy_deg",
        "nis",
        "c1",
        "truth_knee_deg",
        "thigh_segment_qw",
    ] {
        assert_eq!(dtype(c), "float64", "{c}");
    }
    // Booleans with nulls are objects in pandas; labels are strings.
    assert!(["bool", "object", "boolean"].contains(&dtype("gated").as_str()));
    assert!(["object", "str", "string"].contains(&dtype("trial").as_str()));
    // Values as kneelog wrote them (NaN as null; serde_json's default float parsing may be
    // one unit in the last place off, hence the tolerance).
    let nis = got["values"]["nis"].as_array().expect("nis");
    assert_eq!(nis.len(), frames.len());
    for (i, (v, f)) in nis.iter().zip(&frames).enumerate() {
        match v.as_f64() {
            Some(x) => assert!(
                (x - f.nis).abs() <= 1e-12 * f.nis.abs(),
                "nis row {i}: {x} vs {}",
                f.nis
            ),
            None => assert!(
                v.is_null() && !f.nis.is_finite(),
                "nis row {i}: {v} vs {}",
                f.nis
            ),
        }
    }
    let gated: Vec<Value> = frames.iter().map(|f| json!(f.gated)).collect();
    assert!(got["values"]["gated"] == json!(gated), "gated differs");
    let trials: Vec<&str> = got["values"]["trial"]
        .as_array()
        .expect("trial")
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert!(trials.iter().any(|t| t.starts_with("trial:")));
    assert!(got["metadata"]["t0_ns"].as_str().is_some());
    assert!(got["metadata"]["gonio_cal"].as_str().is_some());

    // The documented example runs as it is, beside a file named as it expects.
    let out = Command::new(&py)
        .arg("-c")
        .arg(docs_parquet_example())
        .current_dir(d.path())
        .output()
        .expect("run the docs example");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "the docs/format.md example failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("trial:"),
        "RMSE per trial printed:\n{stdout}"
    );
}
