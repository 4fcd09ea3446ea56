//! The log tools end to end: `doctor`, `recover`, `cat`, `trim`, `merge`, `export`.
//!
//! - Conformance: for all 416 vectors of the official MCAP suite, the records kneelog's
//!   streamed view yields equal the expected JSON record for record (the official suite's
//!   streamed-reader check, ported), `doctor` finds no error, and the dynamic decoder reads
//!   every message; the built binary's `info`, `doctor` and `cat` accept a sample of them.
//! - A simulated session through every command, checked against what was written.

use std::collections::{BTreeMap, BTreeSet};
use std::io::Cursor;
use std::path::{Path, PathBuf};

use kneelog_mcap::doctor::{DoctorOptions, doctor, doctor_bytes};
use kneelog_mcap::dynamic::DynamicDecoder;
use kneelog_mcap::records::{Field, Record, stream_records};
use kneelog_mcap::{Filter, SessionReader, SessionWriter, WriterOptions, topics};
use kneelog_schema::{Acceleration, GoniometerSample, KneeAngle, timestamp_from_ns};
use kneelog_tests::{kneelog, kneelog_ok};
use serde_json::Value;

fn vectors() -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/mcap-conformance");
    let mut out = Vec::new();
    for case in std::fs::read_dir(dir).expect("conformance dir") {
        let case = case.expect("entry").path();
        if case.is_dir() {
            for f in std::fs::read_dir(&case).expect("case") {
                let f = f.expect("entry").path();
                if f.extension().is_some_and(|e| e == "mcap") {
                    out.push(f);
                }
            }
        }
    }
    out.sort();
    out
}

/// A record as the conformance JSON writes it: type and `[name, value]` fields, numbers as
/// decimal strings, bytes as arrays of decimal strings, maps as objects.
fn to_json(r: &Record) -> Value {
    let fields: Vec<Value> = r
        .fields
        .iter()
        .map(|(k, v)| {
            let v = match v {
                Field::Uint(x) => Value::String(x.to_string()),
                Field::Str(s) => Value::String(s.clone()),
                Field::Bytes(b) => {
                    Value::Array(b.iter().map(|x| Value::String(x.to_string())).collect())
                }
                Field::StrMap(m) => Value::Object(
                    m.iter()
                        .map(|(k, v)| (k.clone(), Value::String(v.clone())))
                        .collect(),
                ),
                Field::UintMap(m) => Value::Object(
                    m.iter()
                        .map(|(k, v)| (k.to_string(), Value::String(v.to_string())))
                        .collect(),
                ),
            };
            Value::Array(vec![Value::String((*k).to_string()), v])
        })
        .collect();
    serde_json::json!({"type": r.kind, "fields": fields})
}

#[test]
fn conformance_streamed_records_doctor_and_decoding() {
    let files = vectors();
    assert_eq!(files.len(), 416);
    let mut failures = Vec::new();
    for f in &files {
        let name = f.file_name().expect("name").to_string_lossy().to_string();
        let want: Value =
            serde_json::from_slice(&std::fs::read(f.with_extension("json")).expect("json"))
                .expect("parse");
        let data = std::fs::read(f).expect("read");
        match stream_records(&data[..]) {
            Ok(recs) => {
                let got: Vec<Value> = recs.iter().map(to_json).collect();
                let want = want["records"].as_array().expect("records");
                if &got != want {
                    let i = got
                        .iter()
                        .zip(want)
                        .position(|(a, b)| a != b)
                        .unwrap_or(got.len().min(want.len()));
                    failures.push(format!(
                        "{name}: records differ at {i} (got {} records, want {}): {:?} vs {:?}",
                        got.len(),
                        want.len(),
                        got.get(i),
                        want.get(i)
                    ));
                }
            }
            Err(e) => failures.push(format!("{name}: stream: {e}")),
        }
        match doctor_bytes(&data, &DoctorOptions::default()) {
            Ok(r) if r.errors == 0 => {}
            Ok(r) => failures.push(format!("{name}: doctor errors {:?}", r.issues)),
            Err(e) => failures.push(format!("{name}: doctor: {e}")),
        }
        // What `cat` does: every message through the dynamic decoder.
        let r = SessionReader::open(f).expect("open");
        let mut dec = DynamicDecoder::new();
        for m in r.messages(&Filter::default()).expect("iter") {
            let m = m.expect("message");
            if let Err(e) = dec.decode(&m.channel, &m.data) {
                failures.push(format!("{name}: decode: {e}"));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "{} failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

#[test]
fn conformance_sample_through_the_binary() {
    // Every 4th vector (all six base cases and every feature combination appear).
    for f in vectors().iter().step_by(4) {
        let p = f.to_str().expect("utf8");
        let info: Value = serde_json::from_str(&kneelog_ok(&["info", "--json", p])).expect("info");
        let doc: Value =
            serde_json::from_str(&kneelog_ok(&["doctor", "--json", p])).expect("doctor");
        assert_eq!(doc["errors"], 0, "{p}");
        let lines = kneelog_ok(&["cat", "--format", "ndjson", p]);
        let n = lines.lines().count() as u64;
        assert_eq!(Some(n), info["message_count"].as_u64(), "{p}");
        for l in lines.lines() {
            let v: Value = serde_json::from_str(l).expect("ndjson line");
            assert!(
                v["log_time_ns"].is_u64() && v["message"].is_object(),
                "{p}: {l}"
            );
        }
        kneelog_ok(&["cat", "--format", "none", p]);
        kneelog_ok(&["cat", "--format", "csv", p]);
    }
}

const T0: u64 = 1_700_000_000_000_000_000;

/// 20 s at 100 Hz: goniometer, two accelerometers, a fused angle on every other goniometer
/// sample, a NaN accelerometer value at sample 500.
fn session(path: &Path) {
    let mut s = SessionWriter::create(path, WriterOptions::default()).expect("writer");
    let mut cal = BTreeMap::new();
    for (k, v) in [
        ("theta1_deg", "0"),
        ("delta_r1", "-20"),
        ("theta2_deg", "90"),
        ("delta_r2", "100"),
    ] {
        cal.insert(k.to_string(), v.to_string());
    }
    s.write_metadata("kneelog.goniometer_calibration", &cal)
        .expect("meta");
    for k in 0..2000u64 {
        let t = T0 + k * 10_000_000;
        let ts = Some(timestamp_from_ns(t));
        s.write(
            topics::GONIOMETER,
            t,
            &GoniometerSample {
                timestamp: ts,
                delta_r: k as f64,
                sequence: k,
                ..Default::default()
            },
        )
        .expect("w");
        for topic in [topics::THIGH_ACCEL, topics::SHANK_ACCEL] {
            let x = if k == 500 && topic == topics::THIGH_ACCEL {
                f64::NAN
            } else {
                9.81
            };
            s.write(
                topic,
                t,
                &Acceleration {
                    timestamp: ts,
                    x,
                    y: 0.5,
                    z: k as f64,
                    sequence: k,
                },
            )
            .expect("w");
        }
        if k % 2 == 0 {
            s.write(
                topics::FUSION_THETA_HY,
                t,
                &KneeAngle {
                    timestamp: ts,
                    degrees: k as f64 * 0.1,
                    valid: k % 4 == 0,
                },
            )
            .expect("w");
        }
    }
    s.finish().expect("finish");
}

fn ndjson(args: &[&str]) -> Vec<Value> {
    kneelog_ok(args)
        .lines()
        .map(|l| serde_json::from_str(l).expect("json line"))
        .collect()
}

/// (topic, log time, payload) of every message.
fn content(p: &Path) -> BTreeSet<(String, u64, Vec<u8>)> {
    let r = SessionReader::open(p).expect("open");
    r.messages(&Filter::default())
        .expect("iter")
        .map(|m| {
            let m = m.expect("m");
            (m.channel.topic.clone(), m.log_time_ns, m.data)
        })
        .collect()
}

#[test]
fn session_through_every_command() {
    let dir = tempfile::tempdir().expect("tmp");
    let f = dir.path().join("s.mcap");
    session(&f);
    let fs = f.to_str().expect("utf8");

    // doctor: clean structure; the NaN is a warning, so exit 0, and 1 with --strict.
    let doc: Value = serde_json::from_str(&kneelog_ok(&["doctor", "--json", fs])).expect("doctor");
    assert_eq!(doc["errors"], 0);
    let thigh = doc["channels"]
        .as_array()
        .expect("channels")
        .iter()
        .find(|c| c["topic"] == topics::THIGH_ACCEL)
        .expect("thigh")
        .clone();
    assert_eq!(thigh["non_finite_values"], 1);
    assert_eq!(thigh["message_count"], 2000);
    assert!((thigh["rate_hz"].as_f64().expect("rate") - 100.0).abs() < 1e-9);
    assert_eq!(kneelog(&["doctor", "--strict", fs]).status.code(), Some(1));
    let shank = doctor(&f, &DoctorOptions::default()).expect("doctor");
    assert!(shank.issues.iter().any(|i| i.code == "non_finite"));

    // cat: a window of one topic, relative and absolute times agree.
    let rel = ndjson(&[
        "cat",
        "--format",
        "ndjson",
        "--topics",
        "/goniometer",
        "--from",
        "5",
        "--to",
        "6s",
        fs,
    ]);
    assert_eq!(rel.len(), 101);
    assert_eq!(rel[0]["log_time_ns"], T0 + 5_000_000_000);
    assert_eq!(rel[0]["message"]["delta_r"], 500.0);
    assert_eq!(rel[0]["schema"], "kneelog.v1.GoniometerSample");
    let from = format!("{}ns", T0 + 5_000_000_000);
    let to = format!("{}ns", T0 + 6_000_000_000);
    let abs = ndjson(&[
        "cat",
        "--format",
        "ndjson",
        "--topics",
        "/goniometer",
        "--from",
        &from,
        "--to",
        &to,
        fs,
    ]);
    assert_eq!(rel, abs);
    let all = ndjson(&["cat", "--format", "ndjson", fs]);
    assert_eq!(all.len(), 2000 * 3 + 1000);
    assert!(
        all.windows(2)
            .all(|w| w[0]["log_time_ns"].as_u64() <= w[1]["log_time_ns"].as_u64())
    );
    let nan = all
        .iter()
        .find(|m| m["topic"] == topics::THIGH_ACCEL && m["message"]["sequence"] == 500)
        .expect("nan sample");
    assert_eq!(nan["message"]["x"], "NaN");
    let text = kneelog_ok(&["cat", "--topics", "/shank/accel", "--to", "0.015", fs]);
    assert_eq!(text.lines().count(), 2);
    assert!(text.starts_with("0.000000000 /shank/accel {"), "{text}");
    let csv = kneelog_ok(&[
        "cat",
        "--format",
        "csv",
        "--topics",
        "/thigh/accel",
        "--to",
        "0.02",
        fs,
    ]);
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("log_time_ns,topic,timestamp.seconds,timestamp.nanos,x,y,z,sequence")
    );
    assert_eq!(
        lines.nth(2),
        Some(
            format!(
                "{},/thigh/accel,1700000000,20000000,9.81,0.5,2.0,2",
                T0 + 20_000_000
            )
            .as_str()
        )
    );
    assert_eq!(kneelog_ok(&["cat", "--format", "none", fs]), "");
    // --from after --to is a usage error.
    assert_eq!(
        kneelog(&["cat", "--from", "5", "--to", "4", fs])
            .status
            .code(),
        Some(2)
    );

    // trim: a window and a topic; ids, sequences and payloads kept.
    let t = dir.path().join("t.mcap");
    let ts = t.to_str().expect("utf8");
    kneelog_ok(&[
        "trim",
        fs,
        "-o",
        ts,
        "--from",
        "2",
        "--to",
        "3.5",
        "--topics",
        "/goniometer,/thigh/accel",
    ]);
    let tc = content(&t);
    assert_eq!(tc.len(), 151 * 2);
    assert!(
        tc.iter()
            .all(|m| m.1 >= T0 + 2_000_000_000 && m.1 <= T0 + 3_500_000_000)
    );
    assert!(tc.is_subset(&content(&f)));
    let tr = SessionReader::open(&t).expect("open");
    assert_eq!(
        tr.metadata_names(),
        vec!["kneelog.goniometer_calibration".to_string()]
    );
    let orig = SessionReader::open(&f).expect("open");
    let seq = |r: &SessionReader| -> Vec<(u16, u32, u64)> {
        r.messages(&Filter::topics(["/goniometer"]).between(T0 + 2_000_000_000, T0 + 3_500_000_000))
            .expect("iter")
            .map(|m| {
                let m = m.expect("m");
                (m.channel_id, m.sequence, m.log_time_ns)
            })
            .collect()
    };
    assert_eq!(seq(&tr), seq(&orig));
    assert_eq!(
        kneelog(&["trim", fs, "-o", ts, "--topics", "/nope"])
            .status
            .code(),
        Some(4)
    );

    // merge: split into a goniometer file and an IMU file, join them again.
    let g = dir.path().join("g.mcap");
    let i = dir.path().join("i.mcap");
    let m = dir.path().join("m.mcap");
    let (gs, is, ms) = (
        g.to_str().expect("u"),
        i.to_str().expect("u"),
        m.to_str().expect("u"),
    );
    kneelog_ok(&[
        "trim",
        fs,
        "-o",
        gs,
        "--topics",
        "/goniometer,/fusion/theta_hy",
    ]);
    kneelog_ok(&[
        "trim",
        fs,
        "-o",
        is,
        "--topics",
        "/thigh/accel,/shank/accel",
    ]);
    let rep: Value =
        serde_json::from_str(&kneelog_ok(&["merge", gs, is, "-o", ms, "--json"])).expect("merge");
    assert_eq!(rep["messages"], 7000);
    assert!((rep["overlap_s"].as_f64().expect("overlap") - 19.99).abs() < 1e-9);
    assert_eq!(content(&m), content(&f));
    // Shifted: B's times move by exactly the offset.
    let m2 = dir.path().join("m2.mcap");
    kneelog_ok(&[
        "merge",
        gs,
        is,
        "-o",
        m2.to_str().expect("u"),
        "--shift-b",
        "-0.5",
    ]);
    let shifted: BTreeSet<_> = content(&m2)
        .into_iter()
        .filter(|c| c.0 == topics::THIGH_ACCEL)
        .map(|c| c.1)
        .collect();
    assert_eq!(shifted.first(), Some(&(T0 - 500_000_000)));
    // Warnings carry the prefix of every other command's, with --json too.
    let m3 = dir.path().join("m3.mcap");
    for json in [false, true] {
        let mut args = vec!["merge", gs, is, "-o", m3.to_str().expect("u")];
        args.extend(["--shift-b", "1000"]);
        if json {
            args.push("--json");
        }
        let o = kneelog(&args);
        assert!(o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.lines()
                .any(|l| l == "kneelog: warning: the two recordings do not overlap in time (clocks differ? see --shift-b)"),
            "{err}"
        );
    }

    // export: one row per goniometer sample, fused column where valid.
    let csv_path = dir.path().join("s.csv");
    kneelog_ok(&["export", fs, "-o", csv_path.to_str().expect("u")]);
    let text = std::fs::read_to_string(&csv_path).expect("csv");
    assert!(
        text.starts_with("# gonio_cal: 0:-20,90:100\n"),
        "{}",
        &text[..80]
    );
    let header_line = text.lines().find(|l| !l.starts_with('#')).expect("header");
    assert_eq!(
        header_line,
        "t_s,gonio_delta_r,thigh_ax,thigh_ay,thigh_az,shank_ax,shank_ay,shank_az,theta_hy_deg,theta_g_deg,theta_acc_deg,theta_r_deg"
    );
    let rows: Vec<Vec<&str>> = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 2000);
    assert_eq!(
        rows[4],
        vec![
            "0.040000000",
            "4.0",
            "9.81",
            "0.5",
            "4.0",
            "9.81",
            "0.5",
            "4.0",
            "0.4",
            "",
            "",
            ""
        ]
    );
    // Sample 2: a fused message that is not valid leaves the cell empty.
    assert_eq!(rows[2][8], "");
    assert_eq!(rows[3][8], "");
    // The NaN accelerometer sample is dropped and interpolated across (10 ms gap < 35 ms).
    assert_eq!(rows[500][2], "9.81");
    // The CSV v1 importer reads the export back: same goniometer values at the same times
    // (`# t0_ns` + t_s).
    let back = Cursor::new(Vec::new());
    let mut w = SessionWriter::new(back, WriterOptions::default()).expect("writer");
    let rep = kneelog_ingest::csv::import(
        std::io::BufReader::new(std::fs::File::open(&csv_path).expect("open")),
        "s.csv",
        &mut w,
        kneelog_ingest::csv::CsvOptions::default(),
    )
    .expect("export imports");
    assert_eq!(rep.rows, 2000);
    assert_eq!(rep.calibration, (0.0, -20.0, 90.0, 100.0));
    let (back, _) = w.finish_into_inner().expect("finish");
    let bp = dir.path().join("back.mcap");
    std::fs::write(&bp, back.into_inner()).expect("write");
    let br = SessionReader::open(&bp).expect("open");
    let gon: Vec<(u64, f64)> = br
        .samples(&Filter::topics([topics::GONIOMETER]))
        .expect("samples")
        .map(|s| match s.expect("sample") {
            kneelog_mcap::Sample::Goniometer { t_ns, delta_r, .. } => (t_ns, delta_r),
            other => panic!("{other:?}"),
        })
        .collect();
    assert_eq!(gon.len(), 2000);
    assert!(
        gon.iter()
            .enumerate()
            .all(|(k, (t, r))| *t == T0 + k as u64 * 10_000_000 && *r == k as f64)
    );
    // Without a goniometer: one row per thigh sample, the goniometer cell empty.
    let no_gonio = dir.path().join("imu.csv");
    kneelog_ok(&["export", is, "-o", no_gonio.to_str().expect("u")]);
    let text = std::fs::read_to_string(&no_gonio).expect("csv");
    let data: Vec<Vec<&str>> = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    // The NaN thigh sample is no frame of the thigh clock.
    assert!((1999..=2000).contains(&data.len()), "{}", data.len());
    assert!(
        data.iter()
            .all(|r| r.len() == 8 && r[1].is_empty() && r[2].parse::<f64>().is_ok())
    );
}

#[test]
fn damaged_file_doctor_fails_recover_saves_the_rest() {
    let dir = tempfile::tempdir().expect("tmp");
    let f = dir.path().join("s.mcap");
    session(&f);
    let mut data = std::fs::read(&f).expect("read");
    // Flip one byte in the middle of the file (inside a compressed chunk).
    let mid = data.len() / 2;
    data[mid] ^= 0x01;
    let bad = dir.path().join("bad.mcap");
    std::fs::write(&bad, &data).expect("write");
    let bs = bad.to_str().expect("u");
    assert_eq!(kneelog(&["doctor", bs]).status.code(), Some(1));
    let out = dir.path().join("rec.mcap");
    let os = out.to_str().expect("u");
    let rep: Value =
        serde_json::from_str(&kneelog_ok(&["recover", bs, "-o", os, "--json"])).expect("json");
    assert_eq!(rep["chunks_lost"].as_array().expect("lost").len(), 1);
    let saved = rep["messages_saved"].as_u64().expect("saved");
    let lost = rep["messages_lost_known"].as_u64().expect("lost");
    assert_eq!(saved + lost, 7000);
    assert!(lost > 0 && lost < 7000 / 10);
    // The recovered file is structurally clean and holds only original messages.
    let doc: Value = serde_json::from_str(&kneelog_ok(&["doctor", "--json", os])).expect("doctor");
    assert_eq!(doc["errors"], 0);
    let rc = content(&out);
    assert_eq!(rc.len() as u64, saved);
    assert!(rc.is_subset(&content(&f)));
    // Recovering onto the input is refused.
    assert_eq!(kneelog(&["recover", bs, "-o", bs]).status.code(), Some(2));
    // A recovered intact file reads back message for message.
    let same = dir.path().join("same.mcap");
    let (_, r) = kneelog_mcap::recover::recover_bytes(
        &std::fs::read(&f).expect("read"),
        Cursor::new(Vec::new()),
        &Default::default(),
    )
    .expect("recover");
    assert_eq!(r.messages_saved, 7000);
    kneelog_ok(&["recover", fs_str(&f), "-o", same.to_str().expect("u")]);
    assert_eq!(content(&same), content(&f));
}

fn fs_str(p: &Path) -> &str {
    p.to_str().expect("utf8")
}

/// A valid MCAP (no summary, so readers scan it) whose one chunk is a zstd frame of RLE
/// blocks: a few kilobytes that inflate to `real` zero bytes. The chunk header claims
/// `claimed` bytes.
fn decompression_bomb(claimed: u64, real: u64) -> Vec<u8> {
    fn string(out: &mut Vec<u8>, s: &str) {
        out.extend_from_slice(&(s.len() as u32).to_le_bytes());
        out.extend_from_slice(s.as_bytes());
    }
    fn record(out: &mut Vec<u8>, opcode: u8, body: &[u8]) {
        out.push(opcode);
        out.extend_from_slice(&(body.len() as u64).to_le_bytes());
        out.extend_from_slice(body);
    }
    // Frame header: no content size, no checksum; a 128 KiB window (log 17).
    let mut frame = vec![0x28, 0xB5, 0x2F, 0xFD, 0x00, (17 - 10) << 3];
    let mut left = real;
    while left > 0 {
        let n = left.min(128 << 10);
        left -= n;
        let last = u32::from(left == 0);
        // Block header: last flag, type 1 (RLE), size; then the repeated byte.
        let h = ((n as u32) << 3) | (1 << 1) | last;
        frame.extend_from_slice(&h.to_le_bytes()[..3]);
        frame.push(0);
    }
    let mut out = b"\x89MCAP0\r\n".to_vec();
    let mut header = Vec::new();
    string(&mut header, "");
    string(&mut header, "bomb");
    record(&mut out, 0x01, &header);
    let mut chunk = Vec::new();
    chunk.extend_from_slice(&0u64.to_le_bytes());
    chunk.extend_from_slice(&1u64.to_le_bytes());
    chunk.extend_from_slice(&claimed.to_le_bytes());
    chunk.extend_from_slice(&0u32.to_le_bytes());
    string(&mut chunk, "zstd");
    chunk.extend_from_slice(&(frame.len() as u64).to_le_bytes());
    chunk.extend_from_slice(&frame);
    record(&mut out, 0x06, &chunk);
    record(&mut out, 0x0F, &0u32.to_le_bytes());
    record(&mut out, 0x02, &[0u8; 20]);
    out.extend_from_slice(b"\x89MCAP0\r\n");
    out
}

/// Every reading command meets a decompression bomb with bounded memory (peak resident set
/// well under 150 MB, measured) and either a clear error or a warning naming the skipped
/// chunk, whether the chunk header admits the huge size or understates it.
#[test]
fn decompression_bomb_is_refused_by_every_reader() {
    let dir = tempfile::tempdir().expect("tmp");
    let mut figures = Vec::new();
    for (name, claimed, real) in [
        ("claims-1e9", 1_000_000_000u64, 1_000_000_000u64),
        ("understates", 1 << 20, 1_000_000_000),
    ] {
        let f = dir.path().join(format!("{name}.mcap"));
        std::fs::write(&f, decompression_bomb(claimed, real)).expect("write");
        let fs = fs_str(&f);
        let fused = dir.path().join(format!("{name}.fused.mcap"));
        let trimmed = dir.path().join(format!("{name}.trimmed.mcap"));
        let recovered = dir.path().join(format!("{name}.recovered.mcap"));
        for args in [
            vec!["info", "--json", fs],
            vec!["cat", fs, "--format", "none"],
            vec!["fuse", fs, "-o", fs_str(&fused)],
            vec!["trim", fs, "-o", fs_str(&trimmed)],
            vec!["recover", fs, "-o", fs_str(&recovered)],
        ] {
            let (code, err, peak_kib) = kneelog_tests::kneelog_peak(&args);
            assert!(
                peak_kib < 150 << 10,
                "{name} {args:?}: peak {peak_kib} KiB: {err}"
            );
            figures.push((name, args[0].to_string(), peak_kib));
            assert_ne!(code, Some(101), "{name} {args:?} panicked: {err}");
            let why = if claimed > 64 << 20 {
                "more than the 67108864-byte limit"
            } else {
                "header says 1048576"
            };
            if args[0] == "fuse" {
                // Nothing of the session is left to fuse: refused, for that reason.
                assert_eq!(code, Some(4), "{name}: {err}");
                assert!(err.contains("no /goniometer channel"), "{name}: {err}");
                continue;
            }
            assert_eq!(code, Some(0), "{name} {args:?}: {err}");
            if args[0] == "recover" {
                // Its report (on stdout) lists the lost chunk; the output holds the rest.
                assert!(recovered.exists(), "{name}: no recovered file");
                continue;
            }
            // The chunk follows the magic and the 21-byte header record.
            let named = err.contains("offset 29") || err.contains("chunk @29");
            assert!(
                named && err.contains(why),
                "{name} {args:?} names the skipped chunk and why: {err}"
            );
        }
    }
    println!("decompression bomb, peak resident set (KiB): {figures:?}");
}

/// One flipped byte anywhere in the summary or the footer's summary fields: the reader
/// falls back to a linear scan, says so in `notes()`, and reads every message.
#[test]
fn damaged_summary_falls_back_to_a_linear_scan() {
    let sample = kneelog_tests::repo_root().join("samples/S1-45s.fused.mcap");
    let data = std::fs::read(&sample).expect("sample");
    let messages = |p: &Path| -> Vec<(String, u32, u64, Vec<u8>)> {
        let r = SessionReader::open(p).expect("opens");
        r.messages(&Filter::default())
            .expect("iter")
            .map(|m| {
                let m = m.expect("message");
                (m.channel.topic.clone(), m.sequence, m.log_time_ns, m.data)
            })
            .collect()
    };
    let want = messages(&sample);
    let footer = data.len() - 8 - 29;
    let summary_start =
        u64::from_le_bytes(data[footer + 9..footer + 17].try_into().expect("8")) as usize;
    let dir = tempfile::tempdir().expect("tmp");
    let f = dir.path().join("flipped.mcap");
    let summary_len = footer - summary_start;
    let mut places: Vec<usize> = (0..12)
        .map(|i| summary_start + i * summary_len / 12)
        .collect();
    // Summary start, summary offset start, summary CRC.
    places.extend([footer + 9 + 2, footer + 9 + 8 + 1, footer + 9 + 16]);
    for p in places {
        let mut d = data.clone();
        d[p] ^= 0x5A;
        std::fs::write(&f, &d).expect("write");
        let r = SessionReader::open(&f).unwrap_or_else(|e| panic!("flip at {p}: {e}"));
        assert_eq!(r.mode(), kneelog_mcap::ReadMode::Scanned, "flip at {p}");
        assert!(
            r.notes().iter().any(|n| n.contains("linear scan")),
            "flip at {p}: {:?}",
            r.notes()
        );
        assert!(messages(&f) == want, "flip at {p}: messages differ");
    }
    // Through the binary: every reading command works and warns.
    let fs = fs_str(&f);
    let out = dir.path().join("out");
    std::fs::create_dir(&out).expect("mkdir");
    for args in [
        vec!["info", fs],
        vec!["cat", fs, "--format", "none"],
        vec!["trim", fs, "-o", fs_str(&out.join("t.mcap"))],
        vec!["export", fs, "-o", fs_str(&out.join("e.csv"))],
    ] {
        let o = kneelog(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{args:?}: {err}");
        let all = format!("{}{err}", String::from_utf8_lossy(&o.stdout));
        assert!(
            all.contains("linear scan of the data section"),
            "{args:?}: {all}"
        );
    }
}
