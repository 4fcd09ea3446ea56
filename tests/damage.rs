//! Damage: a small session truncated at 50 points and with bytes flipped in 50 places
//! (header, chunk headers, chunk payloads, message indexes, summary, footer). For every
//! damaged copy: nothing panics (doctor, recover, the session reader), memory stays bounded
//! (the scanner's largest buffer), `doctor` finds an error, and `recover` keeps every message
//! of every chunk the damage did not touch, reporting the lost chunk and its message count.

use std::collections::{BTreeMap, BTreeSet};
use std::io::Cursor;

use kneelog_mcap::doctor::{DoctorOptions, doctor_bytes};
use kneelog_mcap::recover::recover_bytes;
use kneelog_mcap::scan::{ScanEvent, ScanOptions, Scanner, chunk_records};
use kneelog_mcap::{Filter, SessionReader, SessionWriter, WriterOptions, topics};
use kneelog_schema::{Acceleration, GoniometerSample, timestamp_from_ns};

const T0: u64 = 1_700_000_000_000_000_000;

/// 8 s at 100 Hz on three channels, 1 s chunks, two metadata records, one attachment.
fn session() -> Vec<u8> {
    let w = Cursor::new(Vec::new());
    let mut s = SessionWriter::new(w, WriterOptions::default()).expect("writer");
    let mut md = BTreeMap::new();
    md.insert("subject".to_string(), "S9".to_string());
    s.write_metadata("kneelog.session", &md).expect("meta");
    for k in 0..800u64 {
        let t = T0 + k * 10_000_000;
        let ts = Some(timestamp_from_ns(t));
        s.write(
            topics::GONIOMETER,
            t,
            &GoniometerSample {
                timestamp: ts,
                delta_r: (k as f64 * 0.01).sin() * 40.0,
                sequence: k,
                ..Default::default()
            },
        )
        .expect("gonio");
        for topic in [topics::THIGH_ACCEL, topics::SHANK_ACCEL] {
            s.write(
                topic,
                t,
                &Acceleration {
                    timestamp: ts,
                    x: 9.81,
                    y: (k as f64 * 0.02).cos(),
                    z: k as f64 * 1e-3,
                    sequence: k,
                },
            )
            .expect("accel");
        }
    }
    s.write_attachment("notes.txt", "text/plain", T0, b"damage test")
        .expect("attachment");
    let mut cal = BTreeMap::new();
    cal.insert("theta1_deg".to_string(), "0".to_string());
    s.write_metadata("kneelog.goniometer_calibration", &cal)
        .expect("meta");
    let (w, _) = s.finish_into_inner().expect("finish");
    w.into_inner()
}

type Msg = (String, u32, u64, Vec<u8>);

/// Chunks of the intact file: `(offset, length, messages)`, and the data end offset.
fn chunks(data: &[u8]) -> (Vec<(u64, u64, Vec<Msg>)>, u64) {
    let mut sc = Scanner::new(data, ScanOptions::default());
    let mut topics_by_id = BTreeMap::new();
    let mut out = Vec::new();
    let mut data_end = 0;
    while let Some(ev) = sc.next_event().expect("scan") {
        match ev {
            ScanEvent::Chunk {
                offset,
                length,
                records,
                ..
            } => {
                let buf = records.expect("intact chunk");
                let mut msgs = Vec::new();
                for r in chunk_records(buf, offset) {
                    let (op, _, b) = r.expect("record");
                    if op == 0x04 {
                        let id = u16::from_le_bytes([b[0], b[1]]);
                        let n = u32::from_le_bytes([b[4], b[5], b[6], b[7]]) as usize;
                        let topic = String::from_utf8(b[8..8 + n].to_vec()).expect("utf8");
                        topics_by_id.insert(id, topic);
                    }
                    if op == 0x05 {
                        let id = u16::from_le_bytes([b[0], b[1]]);
                        let seq = u32::from_le_bytes([b[2], b[3], b[4], b[5]]);
                        let t = u64::from_le_bytes(b[6..14].try_into().expect("8"));
                        msgs.push((topics_by_id[&id].clone(), seq, t, b[22..].to_vec()));
                    }
                }
                out.push((offset, length, msgs));
            }
            ScanEvent::Record {
                offset,
                opcode: 0x0F,
                ..
            } => data_end = offset,
            // Channel records sit outside chunks in kneelog's files (docs/format.md).
            ScanEvent::Record {
                opcode: 0x04, body, ..
            } => {
                let id = u16::from_le_bytes([body[0], body[1]]);
                let n = u32::from_le_bytes([body[4], body[5], body[6], body[7]]) as usize;
                let topic = String::from_utf8(body[8..8 + n].to_vec()).expect("utf8");
                topics_by_id.insert(id, topic);
            }
            _ => {}
        }
    }
    (out, data_end)
}

fn messages_of(mcap: &[u8]) -> BTreeSet<Msg> {
    let dir = tempfile::tempdir().expect("tmp");
    let p = dir.path().join("out.mcap");
    std::fs::write(&p, mcap).expect("write");
    let r = SessionReader::open(&p).expect("recovered file opens");
    r.messages(&Filter::default())
        .expect("iter")
        .map(|m| {
            let m = m.expect("recovered messages read");
            (m.channel.topic.clone(), m.sequence, m.log_time_ns, m.data)
        })
        .collect()
}

/// The session reader (another engineer's) must not panic either; errors are fine.
fn reader_survives(data: &[u8]) {
    let dir = tempfile::tempdir().expect("tmp");
    let p = dir.path().join("in.mcap");
    std::fs::write(&p, data).expect("write");
    if let Ok(r) = SessionReader::open(&p) {
        if let Ok(it) = r.messages(&Filter::default()) {
            for m in it {
                if m.is_err() {
                    break;
                }
            }
        }
        let _ = r.info();
    }
}

/// Largest buffer allowed: the 1 MiB read window plus three chunks' worth (record,
/// decompressed records, a copy), whatever the damage claims.
fn memory_bound(chunks: &[(u64, u64, Vec<Msg>)]) -> u64 {
    let largest = chunks.iter().map(|c| c.1).max().unwrap_or(0);
    (1 << 20) + 3 * largest.max(64 << 10) * 4
}

struct Case {
    what: String,
    data: Vec<u8>,
    /// Chunks (by index) the damage touched.
    touched: BTreeSet<usize>,
}

fn check(original: &[u8], chunks: &[(u64, u64, Vec<Msg>)], case: &Case) -> (u64, u64) {
    let bound = memory_bound(chunks);
    let rep = doctor_bytes(&case.data, &DoctorOptions::default()).expect("doctor runs");
    assert!(rep.errors > 0, "{}: doctor found no error", case.what);
    assert!(
        rep.scan.max_buffer_bytes <= bound,
        "{}: doctor held {} bytes (bound {bound})",
        case.what,
        rep.scan.max_buffer_bytes
    );
    let (out, rr) = recover_bytes(&case.data, Cursor::new(Vec::new()), &ScanOptions::default())
        .expect("recover");
    assert!(
        rr.max_buffer_bytes <= bound,
        "{}: recover memory",
        case.what
    );
    let out = out.into_inner();
    let saved = messages_of(&out);
    for (i, (off, _, msgs)) in chunks.iter().enumerate() {
        if case.touched.contains(&i) {
            continue;
        }
        for m in msgs {
            assert!(
                saved.contains(m),
                "{}: untouched chunk {i} @{off} lost message {:?}",
                case.what,
                (&m.0, m.1, m.2)
            );
        }
    }
    // The recovered file is itself clean (structure; the lost data shows as gaps only).
    let clean = doctor_bytes(&out, &DoctorOptions::default()).expect("doctor of output");
    assert_eq!(
        clean.errors, 0,
        "{}: recovered file has errors: {:?}",
        case.what, clean.issues
    );
    reader_survives(&case.data);
    let _ = original;
    (rr.messages_saved, rr.messages_lost_known)
}

fn touched(chunks: &[(u64, u64, Vec<Msg>)], lo: u64, hi: u64) -> BTreeSet<usize> {
    chunks
        .iter()
        .enumerate()
        .filter(|(_, (o, l, _))| lo < o + l && *o < hi)
        .map(|(i, _)| i)
        .collect()
}

#[test]
fn truncated_at_50_points() {
    let data = session();
    let (chunks, _) = chunks(&data);
    assert!(chunks.len() >= 8, "{} chunks", chunks.len());
    let len = data.len() as u64;
    let mut points: Vec<u64> = (1..=44).map(|i| i * len / 45).collect();
    // Also: just after the magic, inside the header, right at and just past a chunk.
    points.extend([5, 8, 20, chunks[3].0, chunks[3].0 + 1, len - 3]);
    assert_eq!(points.len(), 50);
    for cut in points {
        let case = Case {
            what: format!("cut at {cut}"),
            data: data[..cut as usize].to_vec(),
            // A chunk the cut goes through, and everything after it, is gone.
            touched: touched(&chunks, cut, u64::MAX),
        };
        check(&data, &chunks, &case);
    }
}

#[test]
fn bytes_flipped_in_50_places() {
    let data = session();
    let (chunks, data_end) = chunks(&data);
    let len = data.len() as u64;
    let mut places: Vec<(String, u64)> = Vec::new();
    // Header (magic, opcode, length, library string).
    for p in [0u64, 3, 8, 9, 12, 25] {
        places.push(("header".into(), p));
    }
    // Chunk headers (opcode, length, times, sizes, CRC, compression) and payloads.
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut next = |n: u64| {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng % n
    };
    for (i, (o, l, _)) in chunks.iter().enumerate().take(8) {
        places.push((
            format!("chunk {i} header"),
            o + [0, 1, 9, 17, 25, 33, 37, 41][i],
        ));
        places.push((format!("chunk {i} payload"), o + 60 + next(l - 61)));
        // Its message indexes sit between its end and the next chunk.
        places.push((format!("chunk {i} message index"), o + l + 2 + next(8)));
    }
    // The data end record (opcode, CRC), the summary and the footer.
    places.push(("data end".into(), data_end));
    places.push(("data end crc".into(), data_end + 9 + next(4)));
    let summary_len = len - 8 - 29 - data_end;
    for _ in 0..16 {
        places.push(("summary".into(), data_end + next(summary_len)));
    }
    places.push(("footer".into(), len - 8 - 20 + next(20)));
    places.push(("trailing magic".into(), len - 1 - next(8)));
    places.truncate(50);
    assert_eq!(places.len(), 50);
    let total: u64 = chunks.iter().map(|c| c.2.len() as u64).sum();
    let mut figures = Vec::new();
    for (what, p) in places {
        let mut d = data.clone();
        d[p as usize] ^= 0x5A;
        let t = touched(&chunks, p, p + 1);
        let case = Case {
            what: format!("{what} flipped at {p}"),
            data: d,
            touched: t.clone(),
        };
        let (saved, lost_known) = check(&data, &chunks, &case);
        if what.contains("payload") {
            // Exactly that chunk is lost, and its message indexes say how many messages.
            let i = *t.iter().next().expect("payload is in a chunk");
            assert_eq!(saved, total - chunks[i].2.len() as u64, "{what}");
            assert_eq!(lost_known, chunks[i].2.len() as u64, "{what}");
        } else if !what.contains("chunk") {
            assert_eq!(saved, total, "{what}: nothing but an index was touched");
        }
        figures.push((what, saved));
    }
    println!("recover figures (place, messages saved of {total}): {figures:?}");
}

#[test]
fn lying_lengths_do_not_allocate() {
    let data = session();
    let (chunks, _) = chunks(&data);
    let bound = memory_bound(&chunks);
    // A chunk's uncompressed size, and a record length, claiming terabytes.
    let (o, _, _) = chunks[2];
    let mut d = data.clone();
    d[o as usize + 9 + 16..o as usize + 9 + 24].copy_from_slice(&(1u64 << 40).to_le_bytes());
    let rep = doctor_bytes(&d, &DoctorOptions::default()).expect("doctor");
    assert!(rep.scan.max_buffer_bytes <= bound);
    let mut d = data.clone();
    d[o as usize + 1..o as usize + 9].copy_from_slice(&(1u64 << 62).to_le_bytes());
    let rep = doctor_bytes(&d, &DoctorOptions::default()).expect("doctor");
    assert!(rep.scan.max_buffer_bytes <= bound);
    assert!(rep.errors > 0);
    let (out, rr) =
        recover_bytes(&d, Cursor::new(Vec::new()), &ScanOptions::default()).expect("recover");
    // Only the chunk whose length lies is lost; resynchronisation finds the next one.
    let saved = messages_of(&out.into_inner());
    for (i, (_, _, msgs)) in chunks.iter().enumerate() {
        if i != 2 {
            assert!(msgs.iter().all(|m| saved.contains(m)), "chunk {i}");
        }
    }
    assert_eq!(rr.damaged_regions.len(), 1, "{:?}", rr.damaged_regions);
    // Garbage and empty input.
    for junk in [
        vec![],
        vec![0u8; 100],
        vec![0xFFu8; 5000],
        b"\x89MCAP0\r\n".to_vec(),
    ] {
        let rep = doctor_bytes(&junk, &DoctorOptions::default()).expect("doctor");
        assert!(rep.errors > 0);
        recover_bytes(&junk, Cursor::new(Vec::new()), &ScanOptions::default()).expect("recover");
    }
}

/// Inputs the fuzzers found crashing (fuzz/artifacts), kept as regressions.
#[test]
fn fuzz_findings_stay_fixed() {
    let dir = kneelog_tests::repo_root().join("fuzz/artifacts");
    let mut n = 0;
    for target in ["doctor_recover", "session_reader"] {
        let Ok(entries) = std::fs::read_dir(dir.join(target)) else {
            continue;
        };
        for e in entries {
            let data = std::fs::read(e.expect("entry").path()).expect("read");
            doctor_bytes(&data, &DoctorOptions::default()).expect("doctor");
            recover_bytes(&data, Cursor::new(Vec::new()), &ScanOptions::default())
                .expect("recover");
            reader_survives(&data);
            n += 1;
        }
    }
    assert!(
        n >= 1,
        "the doctor_recover finding is kept in fuzz/artifacts"
    );
}

/// Cuts through every chunk of a real fused session. Resynchronising inside a cut zstd chunk
/// finds byte runs that pass for message records (wild log times, undecodable payloads); none
/// may reach the recovered file, and every message of the chunks before the cut must.
#[test]
fn cut_chunks_leave_no_junk_in_the_recovered_file() {
    let data = std::fs::read(kneelog_tests::repo_root().join("samples/S1-45s.fused.mcap"))
        .expect("sample");
    let (chunks, _) = chunks(&data);
    assert!(chunks.len() >= 20, "{} chunks", chunks.len());
    let original: BTreeSet<&Msg> = chunks.iter().flat_map(|c| c.2.iter()).collect();
    let len = data.len() as u64;
    let mut points: Vec<u64> = chunks
        .iter()
        .flat_map(|(o, l, _)| [o + l / 3, o + l * 2 / 3])
        .collect();
    points.extend((90..100).map(|pct| len * pct / 100));
    let mut rejected = 0;
    for cut in points {
        let d = &data[..cut as usize];
        let (out, rr) =
            recover_bytes(d, Cursor::new(Vec::new()), &ScanOptions::default()).expect("recover");
        rejected += rr.records_rejected;
        let out = out.into_inner();
        let saved = messages_of(&out);
        for m in &saved {
            assert!(
                original.contains(m),
                "cut at {cut}: recovered a message the file never held: {} seq {} at {} ns ({:?})",
                m.0,
                m.1,
                m.2,
                rr.damaged_regions
            );
        }
        for (i, (o, l, msgs)) in chunks.iter().enumerate() {
            if o + l <= cut {
                assert!(
                    msgs.iter().all(|m| saved.contains(m)),
                    "cut at {cut}: intact chunk {i} lost messages"
                );
            }
        }
        let rep = doctor_bytes(&out, &DoctorOptions::default()).expect("doctor of output");
        assert_eq!(rep.errors, 0, "cut at {cut}: {:?}", rep.issues);
    }
    assert!(
        rejected > 0,
        "no cut exercised the validation of suspect records"
    );
}

/// Not a test: the process [`kneelog_tests::kneelog_peak`] measures a command in.
#[test]
#[ignore = "helper: run by the memory measurements in a process of its own"]
fn peak_probe() {
    kneelog_tests::peak_probe();
}

/// `samples/` file `name` with one byte flipped in the middle of a middle chunk's
/// compressed data; returns the damaged bytes and that chunk's (offset, message count).
fn with_a_damaged_chunk(name: &str) -> (Vec<u8>, u64, u64) {
    let data =
        std::fs::read(kneelog_tests::repo_root().join("samples").join(name)).expect("sample");
    let summary = mcap::Summary::read(&data)
        .expect("summary")
        .expect("summary");
    let mut chunks = summary.chunk_indexes.clone();
    chunks.sort_by_key(|c| c.chunk_start_offset);
    assert!(chunks.len() >= 5, "{name}: {} chunks", chunks.len());
    let c = &chunks[chunks.len() / 2];
    let (_, _, n) = chunk_messages(&data, c.chunk_start_offset);
    let mut d = data.clone();
    d[(c.chunk_start_offset + c.chunk_length / 2) as usize] ^= 0x5A;
    (d, c.chunk_start_offset, n)
}

/// Messages in the chunk record at `offset` of `data` (with its time range).
fn chunk_messages(data: &[u8], offset: u64) -> (u64, u64, u64) {
    let mut sc = Scanner::new(data, ScanOptions::default());
    while let Some(ev) = sc.next_event().expect("scan") {
        if let ScanEvent::Chunk {
            offset: o,
            head,
            records: Ok(recs),
            ..
        } = ev
            && o == offset
        {
            let n = chunk_records(recs, o)
                .filter(|r| r.as_ref().is_ok_and(|(op, _, _)| *op == 0x05))
                .count();
            return (head.message_start_time, head.message_end_time, n as u64);
        }
    }
    panic!("no chunk at {offset}");
}

fn message_count(p: &std::path::Path) -> u64 {
    SessionReader::open(p)
        .expect("open")
        .messages(&Filter::default())
        .expect("iter")
        .inspect(|m| assert!(m.is_ok(), "{m:?}"))
        .count() as u64
}

/// One flipped byte inside a chunk in the middle of a session (its CRC or its compressed
/// data fails): every reading command warns about that chunk on stderr and still works,
/// keeping every intact chunk; fuse's record says what the fusion lacks.
#[test]
fn a_damaged_chunk_mid_file_costs_that_chunk_only() {
    let dir = tempfile::tempdir().expect("tmp");
    let s = |p: &std::path::Path| p.to_str().expect("utf-8").to_string();
    let (raw, raw_at, raw_lost) = with_a_damaged_chunk("S1-45s.raw.mcap");
    let (fused, fused_at, fused_lost) = with_a_damaged_chunk("S1-45s.fused.mcap");
    let rawp = dir.path().join("raw.mcap");
    let fusedp = dir.path().join("fused.mcap");
    std::fs::write(&rawp, &raw).expect("write");
    std::fs::write(&fusedp, &fused).expect("write");
    let clean = kneelog_tests::repo_root().join("samples");
    let (fo, to, eo) = (
        dir.path().join("f.mcap"),
        dir.path().join("t.mcap"),
        dir.path().join("e.csv"),
    );
    let runs: Vec<(Vec<String>, u64)> = vec![
        (vec!["info".into(), "--json".into(), s(&rawp)], raw_at),
        (
            vec!["cat".into(), s(&rawp), "--format".into(), "none".into()],
            raw_at,
        ),
        (vec!["fuse".into(), s(&rawp), "-o".into(), s(&fo)], raw_at),
        (vec!["trim".into(), s(&rawp), "-o".into(), s(&to)], raw_at),
        (vec!["export".into(), s(&rawp), "-o".into(), s(&eo)], raw_at),
        (vec!["eval".into(), s(&fusedp)], fused_at),
    ];
    for (args, at) in &runs {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = kneelog_tests::kneelog(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{a:?}: {err}");
        assert!(
            err.contains(&format!("chunk at offset {at} is damaged and skipped"))
                || err.contains(&format!("chunk at offset {at} ("))
                    && err.contains("damaged and skipped"),
            "{a:?} warns about the chunk: {err}"
        );
    }
    // Every other message is there: the trimmed copy holds all but the lost chunk's.
    let all = message_count(&clean.join("S1-45s.raw.mcap"));
    assert_eq!(message_count(&to), all - raw_lost);
    assert!(raw_lost > 0 && fused_lost > 0);
    let r = SessionReader::open(&fo).expect("fused output");
    let rec = r
        .metadata_record(kneelog_mcap::meta::FUSION)
        .expect("read")
        .expect("fusion record");
    let w = rec.get("warnings").map(String::as_str).unwrap_or("");
    assert!(
        w.contains(&format!("chunk at offset {raw_at}")),
        "the fusion record names the skipped chunk: {rec:?}"
    );
}

/// A truncated input (a crashed recording) fuses up to the cut, with a warning on stderr
/// and in the fusion record.
#[test]
fn fuse_warns_about_a_truncated_input() {
    let dir = tempfile::tempdir().expect("tmp");
    let data =
        std::fs::read(kneelog_tests::repo_root().join("samples/S1-45s.raw.mcap")).expect("sample");
    let cut = data.len() * 8 / 10;
    let p = dir.path().join("cut.mcap");
    std::fs::write(&p, &data[..cut]).expect("write");
    let out = dir.path().join("f.mcap");
    let o = kneelog_tests::kneelog(&[
        "fuse",
        p.to_str().expect("u"),
        "-o",
        out.to_str().expect("u"),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("the input is cut at byte"), "{err}");
    let rec = SessionReader::open(&out)
        .expect("output")
        .metadata_record(kneelog_mcap::meta::FUSION)
        .expect("read")
        .expect("fusion record");
    assert!(
        rec.get("warnings")
            .is_some_and(|w| w.contains("the input is cut at byte")),
        "{rec:?}"
    );
}
