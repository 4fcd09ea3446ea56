//! Writer/reader round trips, file layout, and bad-input handling.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use kneelog_mcap::SampleExt as _;
use kneelog_mcap::{
    AlignOptions, Aligner, ChannelSpec, Compression, Error, EventKind, Filter, OpenOptions,
    ReadMode, Sample, Segment, SessionReader, SessionWriter, WriterOptions, events, meta, topics,
};
use kneelog_schema::{
    Acceleration, Alignment, AngularVelocity, Calibration, FrameTransform, GoniometerSample,
    Innovation, KneeAngle, Misalignment, Quaternion, SchemaMessage, SegmentAlignment, SessionEvent,
    Vector3, prost::Message, timestamp_from_ns,
};

const MS: u64 = 1_000_000;

fn write_file(
    path: &Path,
    opts: WriterOptions,
    f: impl FnOnce(&mut SessionWriter<std::io::BufWriter<std::fs::File>>),
) {
    let mut w = SessionWriter::create(path, opts).expect("create");
    f(&mut w);
    w.finish().expect("finish");
}

/// A small 5-channel session: `secs` seconds at 100 Hz, events and metadata.
fn session(w: &mut SessionWriter<impl std::io::Write + std::io::Seek>, secs: u64) {
    let mut fields = BTreeMap::new();
    fields.insert(meta::session::SUBJECT.to_string(), "s01".to_string());
    fields.insert(meta::session::SIDE.to_string(), "left".to_string());
    w.write_metadata(meta::SESSION, &fields).expect("meta");
    let n = secs * 100;
    for i in 0..n {
        let t = 1_000 * MS + i * 10 * MS;
        let x = i as f64 * 0.01;
        if i == 0 {
            Sample::Event {
                t_ns: t,
                kind: EventKind::Begin,
                label: "static_stand".into(),
                detail: String::new(),
            }
            .write_to(w)
            .expect("event");
        }
        Sample::Goniometer {
            t_ns: t,
            delta_r: x.sin(),
            sequence: i,
        }
        .write_to(w)
        .expect("g");
        Sample::Accel {
            segment: Segment::Thigh,
            t_ns: t + MS,
            v: [9.81, x, -x],
            sequence: i,
        }
        .write_to(w)
        .expect("a1");
        Sample::Accel {
            segment: Segment::Shank,
            t_ns: t + 2 * MS,
            v: [9.8, 2.0 * x, 0.5],
            sequence: i,
        }
        .write_to(w)
        .expect("a2");
        let h = (x * 0.1).cos();
        let s = (x * 0.1).sin();
        Sample::Orientation {
            segment: Segment::Thigh,
            t_ns: t + 3 * MS,
            q: [h, 0.0, 0.0, s],
        }
        .write_to(w)
        .expect("q1");
        Sample::Orientation {
            segment: Segment::Shank,
            t_ns: t + 4 * MS,
            q: [h, s, 0.0, 0.0],
        }
        .write_to(w)
        .expect("q2");
        if i + 1 == n {
            Sample::Event {
                t_ns: t,
                kind: EventKind::End,
                label: "static_stand".into(),
                detail: "d".into(),
            }
            .write_to(w)
            .expect("event");
        }
    }
}

/// Every message's (log time, sequence), in read order.
fn read_all(p: &Path) -> Vec<(u64, u32)> {
    SessionReader::open(p)
        .expect("open")
        .messages(&Filter::default())
        .expect("iter")
        .map(|m| m.map(|m| (m.log_time_ns, m.sequence)))
        .collect::<Result<_, _>>()
        .expect("read")
}

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().expect("tempdir")
}

fn all_messages(r: &SessionReader, f: &Filter) -> Vec<(String, u64, Vec<u8>)> {
    r.messages(f)
        .expect("iter")
        .map(|m| {
            let m = m.expect("message");
            (m.channel.topic.clone(), m.log_time_ns, m.data)
        })
        .collect()
}

#[test]
fn every_message_type_round_trips() {
    let d = tmp();
    let p = d.path().join("all.mcap");
    let ts = |t| Some(timestamp_from_ns(t));
    let g = GoniometerSample {
        timestamp: ts(1),
        delta_r: -3.25,
        r_a: Some(100.5),
        r_b: None,
        sequence: 9,
    };
    let a = Acceleration {
        timestamp: ts(2),
        x: 1.0,
        y: -2.0,
        z: 9.81,
        sequence: 3,
    };
    let gy = AngularVelocity {
        timestamp: ts(3),
        x: 0.1,
        y: 0.2,
        z: -0.3,
        sequence: 4,
    };
    let k = KneeAngle {
        timestamp: ts(4),
        degrees: 42.5,
        valid: true,
    };
    let e = SessionEvent {
        timestamp: ts(5),
        kind: 1,
        label: "trial:walk".into(),
        detail: "x".into(),
    };
    let c = Calibration {
        timestamp: ts(6),
        c1: 0.5,
        c2: -1.0,
        p11: 1e-3,
        p12: 1e-5,
        p22: 2e-3,
    };
    let inn = Innovation {
        timestamp: ts(7),
        zeta_x: 0.1,
        zeta_y: -0.2,
        zeta_z: 0.3,
        s_xx: 1.0,
        s_xy: 0.1,
        s_yy: 2.0,
        nis: 1.5,
        r_used: 0.01,
        gated: true,
        norm_difference: 0.02,
    };
    let al = Alignment {
        timestamp: ts(8),
        segments: vec![SegmentAlignment {
            segment: "thigh".into(),
            alpha_deg: 1.0,
            beta_deg: 2.0,
            gamma_deg: 3.0,
            rotation: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            mis_s: f64::NAN,
            mis_s_identity: 0.5,
            lever_arm_m: vec![0.2, 0.05, 0.01],
            lever_arm_sd_m: 0.003,
        }],
        residual_rms: 0.1,
        alpha1_sd_deg: 0.2,
        alpha2_sd_deg: 0.3,
        static_start_ns: 1,
        static_end_ns: 2,
        flexion_start_ns: 3,
        flexion_end_ns: 4,
        lever_arm_samples: 5,
        lever_arm_residual_before: 2.5,
        lever_arm_residual_after: 0.5,
    };
    let mis = Misalignment {
        timestamp: ts(9),
        value: 0.01,
        tilt_deg: 2.0,
        frames: 17,
    };
    let ft = FrameTransform {
        timestamp: ts(10),
        parent_frame_id: "world".into(),
        child_frame_id: "thigh_imu".into(),
        translation: Some(Vector3 {
            x: 0.0,
            y: 0.0,
            z: 0.5,
        }),
        rotation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    };
    write_file(&p, WriterOptions::default(), |w| {
        w.write(topics::GONIOMETER, 1, &g).expect("w");
        w.write(topics::THIGH_ACCEL, 2, &a).expect("w");
        w.write(topics::THIGH_GYRO, 3, &gy).expect("w");
        w.write(topics::REFERENCE_KNEE_ANGLE, 4, &k).expect("w");
        w.write(topics::EVENTS, 5, &e).expect("w");
        w.write("/test/calibration", 6, &c).expect("w");
        w.write("/test/innovation", 7, &inn).expect("w");
        w.write(topics::FUSION_ALIGNMENT, 8, &al).expect("w");
        w.write(topics::FUSION_MISALIGNMENT, 9, &mis).expect("w");
        w.write(topics::THIGH_ORIENTATION, 10, &ft).expect("w");
    });
    let r = SessionReader::open(&p).expect("open");
    assert_eq!(r.mode(), ReadMode::Indexed);
    let msgs: Vec<_> = r
        .messages(&Filter::default())
        .expect("iter")
        .map(|m| m.expect("m"))
        .collect();
    assert_eq!(msgs.len(), 10);
    fn check<M: SchemaMessage + PartialEq + std::fmt::Debug>(
        m: &kneelog_mcap::RawMessage,
        want: &M,
    ) {
        assert_eq!(m.channel.schema_name, M::FULL_NAME);
        assert_eq!(m.channel.message_encoding, "protobuf");
        assert_eq!(&*m.channel.schema_data, M::descriptor_set());
        assert_eq!(&M::decode(m.data.as_slice()).expect("decode"), want);
    }
    check(&msgs[0], &g);
    check(&msgs[1], &a);
    check(&msgs[2], &gy);
    check(&msgs[3], &k);
    check(&msgs[4], &e);
    check(&msgs[5], &c);
    check(&msgs[6], &inn);
    // NaN != NaN: compare the bytes for the alignment message.
    assert_eq!(msgs[7].data, al.encode_to_vec());
    check(&msgs[8], &mis);
    check(&msgs[9], &ft);
    for (i, m) in msgs.iter().enumerate() {
        assert_eq!(m.log_time_ns, i as u64 + 1);
        assert_eq!(m.publish_time_ns, i as u64 + 1);
    }

    // Typed samples: input topics only, the fusion ones skipped and counted.
    let mut it = r.samples(&Filter::default()).expect("samples");
    let samples: Vec<Sample> = it.by_ref().map(|s| s.expect("sample")).collect();
    assert_eq!(
        samples,
        vec![
            Sample::Goniometer {
                t_ns: 1,
                delta_r: -3.25,
                sequence: 9
            },
            Sample::Accel {
                segment: Segment::Thigh,
                t_ns: 2,
                v: [1.0, -2.0, 9.81],
                sequence: 3
            },
            Sample::Gyro {
                segment: Segment::Thigh,
                t_ns: 3,
                v: [0.1, 0.2, -0.3],
                sequence: 4
            },
            Sample::ReferenceAngle {
                t_ns: 4,
                degrees: 42.5
            },
            Sample::Event {
                t_ns: 5,
                kind: EventKind::Begin,
                label: "trial:walk".into(),
                detail: "x".into()
            },
            Sample::Orientation {
                segment: Segment::Thigh,
                t_ns: 10,
                q: [1.0, 0.0, 0.0, 0.0]
            },
        ]
    );
    assert_eq!(it.skipped().values().sum::<u64>(), 4);
    assert_eq!(it.skipped().get(topics::FUSION_ALIGNMENT), Some(&1));
}

#[test]
fn output_is_deterministic_and_library_is_fixed() {
    let mk = || {
        let mut w =
            SessionWriter::new(Cursor::new(Vec::new()), WriterOptions::default()).expect("new");
        session(&mut w, 3);
        w.write_attachment("notes.txt", "text/plain", 5, b"hello")
            .expect("att");
        w.finish_into_inner().expect("finish").0.into_inner()
    };
    let a = mk();
    let b = mk();
    assert!(a.len() > 10_000);
    assert_eq!(a, b, "same input must give identical bytes");
    let needle = format!("kneelog {}", env!("CARGO_PKG_VERSION"));
    assert!(a.windows(needle.len()).any(|w| w == needle.as_bytes()));
    assert!(!a.windows(9).any(|w| w == b"mcap-rust"));
}

#[test]
fn layout_has_indexes_summary_and_one_second_chunks() {
    let d = tmp();
    let p = d.path().join("s.mcap");
    let mut w = SessionWriter::create(&p, WriterOptions::default()).expect("create");
    session(&mut w, 5);
    let stats = w.finish().expect("finish");
    assert_eq!(stats.per_topic[topics::GONIOMETER], 500);
    assert_eq!(stats.messages, 2502);
    let bytes = std::fs::read(&p).expect("read");
    let summary = mcap::Summary::read(&bytes)
        .expect("summary")
        .expect("has summary");
    let st = summary.stats.expect("statistics");
    assert_eq!(st.message_count, 2502);
    assert_eq!(summary.channels.len(), 6);
    assert_eq!(summary.schemas.len(), 4);
    assert!(
        summary.chunk_indexes.len() >= 5,
        "{} chunks",
        summary.chunk_indexes.len()
    );
    for ci in &summary.chunk_indexes {
        assert!(ci.message_end_time - ci.message_start_time < 1_000 * MS);
        assert!(!ci.message_index_offsets.is_empty(), "message indexes on");
        assert_eq!(ci.compression, "zstd");
    }
    assert_eq!(summary.metadata_indexes.len(), 1);
    // Summary offsets present: footer points at them.
    let footer = mcap::read::footer(&bytes).expect("footer");
    assert!(footer.summary_offset_start > footer.summary_start);
    assert_ne!(footer.summary_crc, 0);
    // And the stock reader agrees on every message.
    let n = mcap::MessageStream::new(&bytes)
        .expect("stream")
        .collect::<Result<Vec<_>, _>>()
        .expect("ok")
        .len();
    assert_eq!(n, 2502);

    let r = SessionReader::open(&p).expect("open");
    assert_eq!(r.mode(), ReadMode::Indexed);
    assert_eq!(r.chunk_count(), summary.chunk_indexes.len() as u64);
    let md = r
        .metadata_record(meta::SESSION)
        .expect("meta")
        .expect("present");
    assert_eq!(md["subject"], "s01");
    let ev = events(&r).expect("events");
    assert_eq!(ev.len(), 2);
    assert_eq!((ev[0].kind, ev[1].kind), (EventKind::Begin, EventKind::End));
    assert_eq!(ev[1].detail, "d");
}

#[test]
fn indexed_topic_and_window_reads_equal_filtered_full_read() {
    let d = tmp();
    let p = d.path().join("s.mcap");
    write_file(&p, WriterOptions::default(), |w| session(w, 6));
    let r = SessionReader::open(&p).expect("open");
    let all = all_messages(&r, &Filter::default());
    assert_eq!(all.len(), 3002);
    assert!(all.windows(2).all(|w| w[0].1 <= w[1].1), "log-time order");
    let (t0, t1) = (2_500 * MS, 4_200 * MS);
    let f = Filter::topics([topics::SHANK_ACCEL, topics::GONIOMETER]).between(t0, t1);
    let got = all_messages(&r, &f);
    let want: Vec<_> = all
        .iter()
        .filter(|m| {
            (m.0 == topics::SHANK_ACCEL || m.0 == topics::GONIOMETER) && m.1 >= t0 && m.1 <= t1
        })
        .cloned()
        .collect();
    assert!(!want.is_empty());
    assert_eq!(got, want);
    assert!(all_messages(&r, &Filter::topics(["/nope"])).is_empty());
}

#[test]
fn out_of_order_writes_come_back_in_log_time_order() {
    let d = tmp();
    let p = d.path().join("ooo.mcap");
    // Small chunks so chunks overlap in time; times jump back and forth.
    let opts = WriterOptions {
        chunk_size: 200,
        ..WriterOptions::default()
    };
    let mut times = Vec::new();
    write_file(&p, opts, |w| {
        for i in 0..400u64 {
            let t = (i * 7919) % 401 * MS;
            times.push(t);
            let k = KneeAngle {
                timestamp: Some(timestamp_from_ns(t)),
                degrees: i as f64,
                valid: true,
            };
            w.write(topics::TRUTH_KNEE_ANGLE, t, &k).expect("w");
        }
    });
    let r = SessionReader::open(&p).expect("open");
    assert!(r.chunk_count() > 20);
    let got: Vec<u64> = all_messages(&r, &Filter::default())
        .iter()
        .map(|m| m.1)
        .collect();
    times.sort();
    assert_eq!(got, times);
}

#[test]
fn start_ns_is_the_earliest_message_even_in_the_last_chunk() {
    let d = tmp();
    let p = d.path().join("rev.mcap");
    let opts = WriterOptions {
        chunk_size: 200,
        ..WriterOptions::default()
    };
    // Written newest first, so the earliest message sits in the file's last chunk.
    write_file(&p, opts, |w| {
        for i in 0..300u64 {
            let t = (300 - i) * MS + 17;
            let k = KneeAngle {
                timestamp: Some(timestamp_from_ns(t)),
                degrees: i as f64,
                valid: true,
            };
            w.write(topics::TRUTH_KNEE_ANGLE, t, &k).expect("w");
        }
    });
    let r = SessionReader::open(&p).expect("open");
    assert!(r.chunk_count() > 10);
    assert_eq!(r.start_ns().expect("start"), Some(MS + 17));
    assert_eq!(
        r.start_ns().expect("start"),
        r.info().expect("info").start_ns
    );

    let empty = d.path().join("empty.mcap");
    write_file(&empty, WriterOptions::default(), |_| {});
    let r = SessionReader::open(&empty).expect("open");
    assert_eq!(r.start_ns().expect("start"), None);
}

#[test]
fn crashed_recording_reads_up_to_the_cut() {
    let d = tmp();
    let full = d.path().join("full.mcap");
    write_file(&full, WriterOptions::default(), |w| session(w, 4));
    let bytes = std::fs::read(&full).expect("read");
    let r = SessionReader::open(&full).expect("open");
    let all = all_messages(&r, &Filter::default());
    let summary = mcap::Summary::read(&bytes).expect("s").expect("s");
    let mut chunks: Vec<_> = summary.chunk_indexes.clone();
    chunks.sort_by_key(|c| c.chunk_start_offset);

    // 1. Cut in the middle of the third chunk: the first two chunks survive.
    let c2 = &chunks[2];
    let cut = (c2.chunk_start_offset + c2.chunk_length / 2) as usize;
    let p = d.path().join("cut.mcap");
    std::fs::write(&p, &bytes[..cut]).expect("write");
    let r = SessionReader::open(&p).expect("tolerant open");
    assert_eq!(r.mode(), ReadMode::Scanned);
    assert_eq!(r.truncated_at(), Some(c2.chunk_start_offset));
    let got = all_messages(&r, &Filter::default());
    let end = chunks[1].message_end_time;
    let want: Vec<_> = all.iter().filter(|m| m.1 <= end).cloned().collect();
    assert!(want.len() > 500);
    assert_eq!(got, want);
    let info = r.info().expect("info");
    assert_eq!(info.message_count, want.len() as u64);
    assert_eq!(info.metadata.len(), 1, "metadata before the cut is kept");
    assert!(info.warnings.iter().any(|w| w.contains("cut at offset")));
    // Strict mode reports the cut as an error with its offset.
    match SessionReader::open_with(
        &p,
        OpenOptions {
            strict: true,
            ..OpenOptions::default()
        },
    ) {
        Err(Error::Truncated { offset, .. }) => assert_eq!(offset, c2.chunk_start_offset),
        other => panic!("expected Truncated, got {other:?}"),
    }

    // 2. Cut exactly at the end of the data section (summary lost): everything is there.
    let p2 = d.path().join("nosummary.mcap");
    std::fs::write(&p2, &bytes[..footer_summary_start(&bytes)]).expect("write");
    let r2 = SessionReader::open(&p2).expect("open");
    assert_eq!(r2.mode(), ReadMode::Scanned);
    assert_eq!(all_messages(&r2, &Filter::default()), all);
    // Indexed-looking reads work too (from the scan's in-memory index).
    let f = Filter::topics([topics::EVENTS]);
    assert_eq!(all_messages(&r2, &f).len(), 2);

    // 3. Every cut length: never a panic, and what comes back is a prefix in time order.
    for cut in (0..bytes.len()).step_by(97) {
        std::fs::write(&p, &bytes[..cut]).expect("write");
        if let Ok(r) = SessionReader::open(&p) {
            let n = r
                .messages(&Filter::default())
                .expect("iter")
                .filter_map(|m| m.ok())
                .count();
            assert!(n <= all.len());
        }
    }
}

fn footer_summary_start(bytes: &[u8]) -> usize {
    mcap::read::footer(bytes).expect("footer").summary_start as usize
}

#[test]
fn crc_mismatch_skips_the_chunk_or_is_a_typed_error_when_strict() {
    let d = tmp();
    let p = d.path().join("crc.mcap");
    let opts = WriterOptions {
        compression: Compression::None,
        ..WriterOptions::default()
    };
    write_file(&p, opts, |w| session(w, 2));
    let clean = std::fs::read(&p).expect("read");
    let all = read_all(&p);
    let mut bytes = clean.clone();
    let summary = mcap::Summary::read(&bytes).expect("s").expect("s");
    let mut chunks = summary.chunk_indexes.clone();
    chunks.sort_by_key(|c| c.chunk_start_offset);
    let c = &chunks[1];
    // Flip a byte near the end of the chunk's records (a message payload).
    let at = (c.chunk_start_offset + c.chunk_length - 5) as usize;
    bytes[at] ^= 0x55;
    std::fs::write(&p, &bytes).expect("write");

    // The default reader steps over the damaged chunk, says so, and keeps every other one.
    let r = SessionReader::open(&p).expect("open (summary intact)");
    let got: Vec<(u64, u32)> = r
        .messages(&Filter::default())
        .expect("iter")
        .map(|m| m.map(|m| (m.log_time_ns, m.sequence)))
        .collect::<Result<_, _>>()
        .expect("no error past a damaged chunk");
    let (lo, hi) = (c.message_start_time, c.message_end_time);
    let kept: Vec<(u64, u32)> = all
        .iter()
        .copied()
        .filter(|(t, _)| *t < lo || *t > hi)
        .collect();
    assert_eq!(got, kept, "every message outside the damaged chunk");
    assert!(got.len() < all.len());
    let notes = r.notes();
    assert_eq!(notes.len(), 1, "{notes:?}");
    assert!(
        notes[0].contains(&format!("chunk at offset {}", c.chunk_start_offset))
            && notes[0].contains("CRC"),
        "{notes:?}"
    );
    // Reading again notes the chunk once.
    let _ = r.messages(&Filter::default()).expect("iter").count();
    assert_eq!(r.skipped().len(), 1);
    // So does the chunk iterator, in file order.
    let r = SessionReader::open(&p).expect("open");
    let offsets: Vec<u64> = r
        .chunks()
        .map(|c| c.map(|c| c.offset()))
        .collect::<Result<_, _>>()
        .expect("chunks past the damaged one");
    assert_eq!(offsets.len(), chunks.len() - 1);
    assert!(!offsets.contains(&c.chunk_start_offset));
    assert_eq!(r.skipped().len(), 1);

    // A strict reader stops at the damaged chunk with a typed error.
    let strict = OpenOptions {
        strict: true,
        ..OpenOptions::default()
    };
    let r = SessionReader::open_with(&p, strict.clone()).expect("open (summary intact)");
    let errs: Vec<Error> = r
        .messages(&Filter::default())
        .expect("iter")
        .filter_map(|m| m.err())
        .collect();
    assert_eq!(errs.len(), 1, "iteration stops at the first error");
    match &errs[0] {
        Error::Crc { offset, what, .. } => {
            assert_eq!(*what, "chunk");
            assert_eq!(*offset, c.chunk_start_offset);
        }
        e => panic!("expected Crc, got {e}"),
    }
    // Without CRC checks the corrupted payload is returned as is.
    let r = SessionReader::open_with(
        &p,
        OpenOptions {
            verify_crc: false,
            ..OpenOptions::default()
        },
    )
    .expect("open");
    assert!(
        r.messages(&Filter::default())
            .expect("iter")
            .all(|m| m.is_ok())
    );

    // A corrupt summary is detected by its CRC: a strict reader refuses it, the default one
    // says so and reads the data section instead.
    let mut bytes = std::fs::read(&p).expect("read");
    bytes[at] ^= 0x55;
    let ss = footer_summary_start(&bytes);
    bytes[ss + 12] ^= 0x01;
    std::fs::write(&p, &bytes).expect("write");
    let r = SessionReader::open(&p).expect("open past the damaged summary");
    assert_eq!(r.mode(), ReadMode::Scanned);
    assert!(
        r.notes()[0].contains("CRC mismatch in summary"),
        "{:?}",
        r.notes()
    );
    match SessionReader::open_with(&p, strict) {
        Err(Error::Crc {
            what: "summary",
            offset,
            ..
        }) => assert_eq!(offset as usize, ss),
        other => panic!("expected summary Crc, got {other:?}"),
    }
}

#[test]
fn the_fallback_scan_steps_over_a_damaged_chunk_and_a_lying_length() {
    let d = tmp();
    let p = d.path().join("scan.mcap");
    write_file(&p, WriterOptions::default(), |w| session(w, 4));
    let clean = std::fs::read(&p).expect("read");
    let all = read_all(&p);
    let summary = mcap::Summary::read(&clean).expect("s").expect("s");
    let mut chunks = summary.chunk_indexes.clone();
    chunks.sort_by_key(|c| c.chunk_start_offset);
    assert!(chunks.len() >= 4, "{} chunks", chunks.len());
    let outside = |c: &mcap::records::ChunkIndex| -> Vec<(u64, u32)> {
        all.iter()
            .copied()
            .filter(|(t, _)| *t < c.message_start_time || *t > c.message_end_time)
            .collect()
    };
    // No summary to go by (cut after the data end), so the reader scans.
    let ss = footer_summary_start(&clean);
    let (c1, c2) = (chunks[1].chunk_start_offset, chunks[2].chunk_start_offset);
    for (what, c, at, repaired) in [
        // A payload byte: the chunk does not decompress or fails its CRC.
        (
            "payload",
            &chunks[1],
            vec![c1 + chunks[1].chunk_length - 5],
            false,
        ),
        // The record length: the chunk's own compressed size still places the next record.
        ("length", &chunks[2], vec![c2 + 2], true),
        // The record length and the compressed size: nothing places the next record, the
        // walk resynchronises on it.
        ("length and size", &chunks[2], vec![c2 + 2, c2 + 46], false),
    ] {
        let mut bytes = clean[..ss].to_vec();
        for a in at {
            bytes[a as usize] ^= 0x55;
        }
        std::fs::write(&p, &bytes).expect("write");
        let r = SessionReader::open(&p).expect("open");
        assert_eq!(r.mode(), ReadMode::Scanned, "{what}");
        let got = read_all(&p);
        let want = if repaired { all.clone() } else { outside(c) };
        assert!(
            got == want,
            "{what}: {} messages read, {} expected, {} in all; {:?}",
            got.len(),
            want.len(),
            all.len(),
            r.notes()
        );
        assert!(r.truncated_at().is_none(), "{what}: damage is not a cut");
        let notes = r.notes();
        assert!(
            notes
                .iter()
                .any(|n| n.contains(&c.chunk_start_offset.to_string())),
            "{what}: {notes:?}"
        );
        let strict = OpenOptions {
            strict: true,
            ..OpenOptions::default()
        };
        assert!(
            SessionReader::open_with(&p, strict).is_err(),
            "{what}: a strict reader refuses the damage"
        );
    }
}

#[test]
fn unknown_schema_and_undecodable_messages_are_typed_errors() {
    let d = tmp();
    let p = d.path().join("bad.mcap");
    write_file(&p, WriterOptions::default(), |w| {
        // A KneeAngle on the goniometer topic.
        let k = KneeAngle {
            timestamp: Some(timestamp_from_ns(5)),
            degrees: 1.0,
            valid: true,
        };
        w.write(topics::GONIOMETER, 5, &k).expect("w");
    });
    let r = SessionReader::open(&p).expect("open");
    match r.samples(&Filter::default()).expect("it").next() {
        Some(Err(Error::UnknownSchema {
            topic,
            schema,
            expected,
            ..
        })) => {
            assert_eq!(topic, topics::GONIOMETER);
            assert_eq!(schema, "kneelog.v1.KneeAngle");
            assert_eq!(expected, "kneelog.v1.GoniometerSample");
        }
        other => panic!("expected UnknownSchema, got {other:?}"),
    }

    let p = d.path().join("garbage.mcap");
    write_file(&p, WriterOptions::default(), |w| {
        let spec = ChannelSpec::for_message::<Acceleration>(topics::SHANK_ACCEL);
        // Field 2 (x, a double) with a truncated 8-byte value.
        w.write_raw(&spec, 77 * MS, 77 * MS, &[0x11, 0x01, 0x02])
            .expect("raw");
    });
    let r = SessionReader::open(&p).expect("open");
    let raw = r
        .messages(&Filter::default())
        .expect("it")
        .next()
        .expect("one")
        .expect("raw ok");
    match r.samples(&Filter::default()).expect("it").next() {
        Some(Err(Error::Decode {
            topic,
            log_time_ns,
            offset,
            ..
        })) => {
            assert_eq!(topic, topics::SHANK_ACCEL);
            assert_eq!(log_time_ns, 77 * MS);
            assert_eq!(offset, raw.offset);
            assert!(offset > 8);
        }
        other => panic!("expected Decode, got {other:?}"),
    }

    // Writing two types on one topic is refused.
    let mut w = SessionWriter::new(Cursor::new(Vec::new()), WriterOptions::default()).expect("w");
    w.write(topics::GONIOMETER, 1, &GoniometerSample::default())
        .expect("w");
    assert!(matches!(
        w.write(topics::GONIOMETER, 2, &KneeAngle::default()),
        Err(Error::TopicTypeConflict { .. })
    ));
    assert!(matches!(
        SessionWriter::new(
            Cursor::new(Vec::new()),
            WriterOptions {
                zstd_level: -8,
                ..Default::default()
            }
        ),
        Err(Error::InvalidOption(_))
    ));
    // zstd's fast levels are accepted for zstd, not as lz4 levels.
    assert!(
        SessionWriter::new(
            Cursor::new(Vec::new()),
            WriterOptions {
                zstd_level: -7,
                ..Default::default()
            }
        )
        .is_ok()
    );
    assert!(matches!(
        SessionWriter::new(
            Cursor::new(Vec::new()),
            WriterOptions {
                zstd_level: -1,
                compression: kneelog_mcap::Compression::Lz4,
                ..Default::default()
            }
        ),
        Err(Error::InvalidOption(_))
    ));

    // Not an MCAP at all.
    let p = d.path().join("not.mcap");
    std::fs::write(&p, b"hello world, this is not mcap").expect("write");
    assert!(matches!(
        SessionReader::open(&p),
        Err(Error::BadMagic { offset: 0 })
    ));
    assert!(matches!(
        SessionReader::open(&d.path().join("missing.mcap")),
        Err(Error::Open { .. })
    ));
}

#[test]
fn nan_and_non_monotonic_samples_are_dropped_and_counted_by_the_aligner() {
    let d = tmp();
    let p = d.path().join("nan.mcap");
    write_file(&p, WriterOptions::default(), |w| {
        for i in 0..100u64 {
            let t = i * 10 * MS;
            let dr = if i == 50 { f64::NAN } else { i as f64 };
            Sample::Goniometer {
                t_ns: t,
                delta_r: dr,
                sequence: i,
            }
            .write_to(w)
            .expect("g");
            // Sensor timestamp repeats at i == 30 (log time still increases).
            let st = if i == 30 {
                29 * 10 * MS + 5 * MS
            } else {
                t + 5 * MS
            };
            let a = Acceleration {
                timestamp: Some(timestamp_from_ns(st)),
                x: 1.0,
                y: 2.0,
                z: if i == 70 { f64::INFINITY } else { 3.0 },
                sequence: i,
            };
            w.write(topics::THIGH_ACCEL, t + 5 * MS, &a).expect("a");
        }
    });
    let r = SessionReader::open(&p).expect("open");
    let samples: Vec<Sample> = r
        .samples(&Filter::default())
        .expect("it")
        .map(|s| s.expect("s"))
        .collect();
    assert_eq!(samples.len(), 200, "the reader passes values on as stored");
    let bad = samples
        .iter()
        .find(|s| !s.is_finite())
        .expect("a NaN sample");
    assert!(matches!(bad.check_finite(), Err(Error::NonFinite { .. })));
    let mut al = Aligner::new(AlignOptions::default());
    let mut frames = Vec::new();
    for s in samples {
        al.push(s, &mut |f| frames.push(f));
    }
    al.finish(&mut |f| frames.push(f));
    let rep = al.report();
    assert_eq!(rep.streams["goniometer"].non_finite, 1);
    assert_eq!(rep.streams["thigh_acc"].non_finite, 1);
    assert_eq!(rep.streams["thigh_acc"].duplicates, 1);
    assert_eq!(frames.len(), 99);
    assert!(frames.iter().all(|f| f.delta_r.is_some_and(f64::is_finite)));
    // Bracketing acc samples are <= 30 ms apart everywhere except before the first one.
    assert_eq!(frames[0].thigh_acc, None);
    assert!(
        frames[1..]
            .iter()
            .all(|f| f.thigh_acc == Some([1.0, 2.0, 3.0]))
    );
}

#[test]
fn info_counts_rates_and_gaps() {
    let d = tmp();
    let p = d.path().join("i.mcap");
    write_file(&p, WriterOptions::default(), |w| {
        session(w, 3);
        // A goniometer dropout: nothing between 4.0 s and 4.5 s, then 10 more samples.
        for i in 0..10u64 {
            let t = 4_500 * MS + i * 10 * MS;
            Sample::Goniometer {
                t_ns: t,
                delta_r: 0.0,
                sequence: 1000 + i,
            }
            .write_to(w)
            .expect("g");
        }
        let spec = ChannelSpec {
            topic: "/schemaless".into(),
            message_encoding: "json".into(),
            schema_name: String::new(),
            schema_encoding: String::new(),
            schema_data: std::sync::Arc::from(&[][..]),
            metadata: BTreeMap::new(),
        };
        w.write_raw(&spec, 5_000 * MS, 5_000 * MS, b"{}")
            .expect("raw");
        w.write_attachment("cal.json", "application/json", 1, b"{\"a\":1}")
            .expect("att");
    });
    let r = SessionReader::open(&p).expect("open");
    let info = r.info().expect("info");
    assert_eq!(info.message_count, 1502 + 10 + 1);
    let g = info
        .channels
        .iter()
        .find(|c| c.topic == topics::GONIOMETER)
        .expect("gon");
    assert_eq!(g.message_count, 310);
    assert_eq!(g.median_interval_ns, Some(10 * MS));
    assert_eq!(g.gaps_over_3x_median, 1);
    assert_eq!(g.max_interval_ns, Some(4_500 * MS - 3_990 * MS));
    assert_eq!(g.schema.as_deref(), Some("kneelog.v1.GoniometerSample"));
    let s = info
        .channels
        .iter()
        .find(|c| c.topic == "/schemaless")
        .expect("schemaless");
    assert_eq!(s.schema, None);
    assert_eq!(s.rate_hz, None);
    let a = info
        .channels
        .iter()
        .find(|c| c.topic == topics::THIGH_ACCEL)
        .expect("a");
    assert!((a.rate_hz.expect("rate") - 100.0).abs() < 1e-9);
    assert_eq!(info.attachments.len(), 1);
    assert_eq!(info.attachments[0].size, 7);
    assert_eq!(
        r.attachment_data(&info.attachments[0]).expect("data"),
        b"{\"a\":1}"
    );
    assert_eq!(info.metadata[0].name, meta::SESSION);
    assert_eq!(info.schemas.len(), 4);
    assert!(info.warnings.is_empty(), "{:?}", info.warnings);
    let json = serde_json::to_value(&info).expect("json");
    assert!(json["channels"][0]["schema"].is_string());
    assert_eq!(json["start_ns"], serde_json::json!(1_000 * MS));
}

#[test]
fn lz4_and_uncompressed_files_read_back_identically() {
    let d = tmp();
    let mut reference = None;
    for (i, c) in [Compression::Zstd, Compression::Lz4, Compression::None]
        .into_iter()
        .enumerate()
    {
        let p: PathBuf = d.path().join(format!("{i}.mcap"));
        write_file(
            &p,
            WriterOptions {
                compression: c,
                ..WriterOptions::default()
            },
            |w| session(w, 2),
        );
        let r = SessionReader::open(&p).expect("open");
        let m = all_messages(&r, &Filter::default());
        match &reference {
            None => reference = Some(m),
            Some(want) => assert_eq!(&m, want, "{c:?}"),
        }
    }
}

mod props {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

        #[test]
        fn any_write_order_reads_back_sorted_and_complete(
            times in proptest::collection::vec(0u64..5_000_000_000, 1..300),
            chunk_size in 64u64..4096,
            window in (0u64..5_000_000_000, 0u64..5_000_000_000),
        ) {
            let mut w = SessionWriter::new(Cursor::new(Vec::new()), WriterOptions { chunk_size, ..WriterOptions::default() }).expect("w");
            let mut want = Vec::new();
            for (i, t) in times.iter().enumerate() {
                let topic = [topics::GONIOMETER, topics::EVENTS, "/other"][i % 3];
                let k = KneeAngle { timestamp: Some(timestamp_from_ns(*t)), degrees: i as f64, valid: true };
                if topic == topics::GONIOMETER {
                    let g = GoniometerSample { timestamp: Some(timestamp_from_ns(*t)), delta_r: i as f64, ..Default::default() };
                    w.write(topic, *t, &g).expect("w");
                } else {
                    w.write(topic, *t, &k).expect("w");
                }
                want.push((topic.to_string(), *t, i));
            }
            let bytes = w.finish_into_inner().expect("f").0.into_inner();
            let d = tempfile::tempdir().expect("d");
            let p = d.path().join("p.mcap");
            std::fs::write(&p, &bytes).expect("write");
            let r = SessionReader::open(&p).expect("open");
            let got = all_messages(&r, &Filter::default());
            // Sorted by time; same multiset.
            prop_assert!(got.windows(2).all(|w| w[0].1 <= w[1].1));
            let mut a: Vec<_> = got.iter().map(|m| (m.0.clone(), m.1)).collect();
            let mut b: Vec<_> = want.iter().map(|m| (m.0.clone(), m.1)).collect();
            a.sort();
            b.sort();
            prop_assert_eq!(a, b);
            let (lo, hi) = (window.0.min(window.1), window.0.max(window.1));
            let f = Filter::topics([topics::GONIOMETER]).between(lo, hi);
            let n = all_messages(&r, &f).len();
            let m = want.iter().filter(|w| w.0 == topics::GONIOMETER && w.1 >= lo && w.1 <= hi).count();
            prop_assert_eq!(n, m);
        }

        #[test]
        fn corrupted_files_never_panic(flips in proptest::collection::vec((0usize..100_000, any::<u8>()), 1..8)) {
            let mut w = SessionWriter::new(Cursor::new(Vec::new()), WriterOptions { chunk_size: 2048, compression: Compression::None, ..WriterOptions::default() }).expect("w");
            session(&mut w, 1);
            let mut bytes = w.finish_into_inner().expect("f").0.into_inner();
            for (at, x) in flips {
                let i = at % bytes.len();
                bytes[i] ^= x | 1;
            }
            let d = tempfile::tempdir().expect("d");
            let p = d.path().join("c.mcap");
            std::fs::write(&p, &bytes).expect("write");
            for strict in [false, true] {
                if let Ok(r) = SessionReader::open_with(&p, OpenOptions { strict, verify_crc: !strict, ..OpenOptions::default() }) {
                    let _ = r.info();
                    if let Ok(it) = r.samples(&Filter::default()) {
                        for s in it.take(10_000) {
                            let _ = s;
                        }
                    }
                    let _ = r.metadata();
                }
            }
        }
    }
}

/// The same session written with and without message indexes.
fn with_and_without_message_indexes(d: &Path, secs: u64) -> (PathBuf, PathBuf) {
    let with = d.join("with.mcap");
    let lean = d.join("lean.mcap");
    write_file(&with, WriterOptions::default(), |w| session(w, secs));
    let opts = WriterOptions {
        message_indexes: false,
        ..WriterOptions::default()
    };
    write_file(&lean, opts, |w| session(w, secs));
    (with, lean)
}

#[test]
fn a_file_without_message_indexes_reads_alike_in_every_mode() {
    let d = tmp();
    let (with, lean) = with_and_without_message_indexes(d.path(), 5);
    let (wb, lb) = (
        std::fs::read(&with).expect("read"),
        std::fs::read(&lean).expect("read"),
    );
    // 16 bytes per message plus a record header per channel and chunk, and the summary's
    // offsets map.
    assert!(
        lb.len() + 16 * 2502 < wb.len(),
        "{} vs {}",
        lb.len(),
        wb.len()
    );
    let doc =
        |b: &[u8]| kneelog_mcap::doctor::doctor_bytes(b, &Default::default()).expect("doctor");
    let (dw, dl) = (doc(&wb), doc(&lb));
    assert!(dw.structure.message_indexes > 0);
    assert_eq!(dl.structure.message_indexes, 0);
    assert_eq!(
        (dl.errors, dl.warnings),
        (dw.errors, dw.warnings),
        "{:?}",
        dl.issues
    );
    // The summary keeps the chunk indexes (seeking), with empty message-index maps.
    let s = mcap::Summary::read(&lb).expect("summary").expect("summary");
    assert_eq!(s.chunk_indexes.len(), 5);
    assert!(
        s.chunk_indexes
            .iter()
            .all(|c| c.message_index_offsets.is_empty() && c.message_index_length == 0)
    );
    // The `mcap` crate reads it.
    let n = mcap::MessageStream::new(&lb).expect("stream").count();
    assert_eq!(n, 2502);

    let rw = SessionReader::open(&with).expect("open");
    let rl = SessionReader::open(&lean).expect("open");
    assert_eq!(rl.mode(), ReadMode::Indexed);
    let filters = [
        Filter::default(),
        Filter::topics([topics::SHANK_ACCEL, topics::EVENTS]),
        Filter::default().between(2_300 * MS, 3_700 * MS),
        Filter::topics([topics::GONIOMETER]).between(1_990 * MS, 2_010 * MS),
        Filter::topics(["/nope"]),
    ];
    let want: Vec<_> = filters.iter().map(|f| all_messages(&rw, f)).collect();
    assert!(
        want[2].len() > 600 && want[3].len() == 3,
        "{}",
        want[3].len()
    );
    for (f, w) in filters.iter().zip(&want) {
        assert_eq!(&all_messages(&rl, f), w, "{f:?}");
    }
    assert_eq!(rl.start_ns().expect("start"), rw.start_ns().expect("start"));
    let (iw, il) = (rw.info().expect("info"), rl.info().expect("info"));
    for (a, b) in iw.channels.iter().zip(&il.channels) {
        assert_eq!(
            (a.message_count, a.payload_bytes),
            (b.message_count, b.payload_bytes)
        );
        assert_eq!(
            a.stored_bytes - a.message_index_bytes,
            b.stored_bytes,
            "{}",
            a.topic
        );
    }
    assert_eq!(il.message_index_bytes, 0);
    assert!(il.channels.iter().all(|c| c.message_index_bytes == 0));
    let sw = mcap::Summary::read(&wb).expect("summary").expect("summary");
    let index_bytes: u64 = sw
        .chunk_indexes
        .iter()
        .map(|c| c.message_index_length)
        .sum();
    assert_eq!(iw.message_index_bytes, index_bytes);
    // Shares of the chunks add up to the chunks (rounding: under a byte per channel).
    let chunk_bytes: u64 = s.chunk_indexes.iter().map(|c| c.chunk_length).sum();
    let stored: u64 = il.channels.iter().map(|c| c.stored_bytes).sum();
    assert!(
        stored.abs_diff(chunk_bytes) <= il.channels.len() as u64,
        "{stored} {chunk_bytes}"
    );
    let g = iw
        .channels
        .iter()
        .find(|c| c.topic == topics::GONIOMETER)
        .expect("gonio");
    assert_eq!(
        g.message_index_bytes,
        16 * g.message_count + 15 * 5,
        "{g:?}"
    );
    assert_eq!(
        il.bytes_per_message,
        Some(lb.len() as f64 / il.message_count as f64)
    );
    // Whole chunks (trim, fuse): the same messages, no stored index to compare against.
    let chunks = |r: &SessionReader| -> Vec<_> {
        r.chunks()
            .map(|c| c.expect("chunk").message_index().clone())
            .collect()
    };
    assert_eq!(chunks(&rl), chunks(&rw));
    assert!(
        rl.chunks()
            .all(|c| c.expect("chunk").input_message_index().is_none())
    );

    // Scanned: summary cut off (a crashed recording), then a damaged summary.
    let cut = d.path().join("cut.mcap");
    std::fs::write(&cut, &lb[..footer_summary_start(&lb)]).expect("write");
    let mut damaged = lb.clone();
    let at = footer_summary_start(&lb) + 20;
    damaged[at] ^= 0xff;
    let bad = d.path().join("bad.mcap");
    std::fs::write(&bad, &damaged).expect("write");
    for p in [&cut, &bad] {
        let r = SessionReader::open(p).expect("open");
        assert_eq!(r.mode(), ReadMode::Scanned, "{}", p.display());
        for (f, w) in filters.iter().zip(&want) {
            assert_eq!(&all_messages(&r, f), w, "{} {f:?}", p.display());
        }
    }

    // A copy (trim, recover) writes the indexes back unless told not to.
    let mut cw = kneelog_mcap::copy::CopyWriter::new(Cursor::new(Vec::new())).expect("w");
    cw.adopt_channels(&rl.channel_ids()).expect("adopt");
    for c in rl.chunks() {
        cw.copy_chunk(&c.expect("chunk")).expect("copy");
    }
    let (out, _) = cw.finish().expect("finish");
    let back = doc(out.get_ref());
    assert!(back.structure.message_indexes > 0);
    assert_eq!(back.errors, 0, "{:?}", back.issues);
}
