//! The writer core: files read back identically through our reader (indexed and scanned)
//! and the `mcap` crate's readers; verbatim chunk copies; determinism.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;
use std::sync::Arc;

use kneelog_mcap::copy::CopyWriter;
use kneelog_mcap::{
    ChannelSpec, Compression, Error, Filter, McapWriter, ReadMode, SessionReader, SessionWriter,
    WriterOptions,
};
use kneelog_schema::{Acceleration, GoniometerSample, KneeAngle, SessionEvent};
use proptest::prelude::*;

const MS: u64 = 1_000_000;

/// (topic, channel id, sequence, log time, publish time, data)
type Msg = (String, u16, u32, u64, u64, Vec<u8>);

fn ours(r: &SessionReader) -> Vec<Msg> {
    r.messages(&Filter::default())
        .expect("iter")
        .map(|m| {
            let m = m.expect("msg");
            (
                m.channel.topic.clone(),
                m.channel_id,
                m.sequence,
                m.log_time_ns,
                m.publish_time_ns,
                m.data,
            )
        })
        .collect()
}

/// The `mcap` crate's streamed view (file order), chunk CRCs checked.
fn theirs(bytes: &[u8]) -> Vec<Msg> {
    let opts = mcap::read::Options::ValidateChunkCrcs.into();
    mcap::MessageStream::new_with_options(bytes, opts)
        .expect("stream")
        .map(|m| {
            let m = m.expect("mcap message");
            (
                m.channel.topic.clone(),
                m.channel.id,
                m.sequence,
                m.log_time,
                m.publish_time,
                m.data.into_owned(),
            )
        })
        .collect()
}

/// The messages as a multiset (file order aside).
fn all_sorted(mut v: Vec<Msg>) -> Vec<Msg> {
    v.sort();
    v
}

fn sorted_by_time(mut v: Vec<Msg>) -> Vec<Msg> {
    v.sort_by_key(|m| m.3);
    v
}

fn specs() -> Vec<ChannelSpec> {
    let mut with_md = ChannelSpec::for_message::<KneeAngle>("/angle/with_metadata");
    with_md.metadata.insert("unit".into(), "deg".into());
    vec![
        ChannelSpec::for_message::<GoniometerSample>("/goniometer"),
        ChannelSpec::for_message::<Acceleration>("/thigh/accel"),
        ChannelSpec::for_message::<Acceleration>("/shank/accel"),
        with_md,
        ChannelSpec {
            topic: "/schemaless".into(),
            message_encoding: "json".into(),
            schema_name: String::new(),
            schema_encoding: String::new(),
            schema_data: Arc::from(&[][..]),
            metadata: BTreeMap::new(),
        },
    ]
}

/// A session-like stream: 100 Hz on 3 channels, slower on the others, some events.
fn stream(secs: u64) -> Vec<(usize, u64, Vec<u8>)> {
    let mut v = Vec::new();
    for i in 0..secs * 100 {
        let t = 1_000 * MS + i * 10 * MS;
        for c in 0..3 {
            v.push((c, t, format!("{c}:{i}:{}", i * 7919 % 1000).into_bytes()));
        }
        if i % 10 == 0 {
            v.push((3, t + 3 * MS, vec![i as u8; 40]));
        }
        if i % 37 == 0 {
            v.push((4, t, b"{\"a\":1}".to_vec()));
        }
    }
    v
}

fn write_session(opts: WriterOptions, secs: u64) -> Vec<u8> {
    let specs = specs();
    let mut w = SessionWriter::new(Cursor::new(Vec::new()), opts).expect("writer");
    let mut md = BTreeMap::new();
    md.insert("subject".to_string(), "s01".to_string());
    w.write_metadata("kneelog.session", &md).expect("md");
    for (c, t, d) in stream(secs) {
        w.write_raw(&specs[c], t, t + 1, &d).expect("w");
    }
    let ev = SessionEvent {
        label: "x".into(),
        ..SessionEvent::default()
    };
    w.write("/events", 1_000 * MS + secs * 1_000 * MS, &ev)
        .expect("typed write");
    w.write_attachment("notes.txt", "text/plain", 5, b"hello")
        .expect("att");
    w.write_metadata("kneelog.fusion", &BTreeMap::new())
        .expect("md2");
    w.finish_into_inner().expect("finish").0.into_inner()
}

fn save(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).expect("write");
    p
}

fn footer_summary_start(bytes: &[u8]) -> usize {
    mcap::read::footer(bytes).expect("footer").summary_start as usize
}

/// Every structural property a reader may rely on, checked with the `mcap` crate's own
/// parsers plus hand-computed CRCs.
fn check_structure(bytes: &[u8]) {
    let rep = kneelog_mcap::doctor::doctor_bytes(bytes, &Default::default()).expect("doctor");
    // Structure only: the test payloads are not valid protobuf on purpose.
    let structural: Vec<_> = rep
        .issues
        .iter()
        .filter(|i| i.severity == kneelog_mcap::doctor::Severity::Error && i.code != "decode")
        .collect();
    assert!(structural.is_empty(), "doctor: {structural:?}");
    let summary = mcap::Summary::read(bytes)
        .expect("summary")
        .expect("present");
    let st = summary.stats.clone().expect("statistics");
    let msgs = theirs(bytes);
    assert_eq!(st.message_count, msgs.len() as u64);
    let mut counts: BTreeMap<u16, u64> = BTreeMap::new();
    for m in &msgs {
        *counts.entry(m.1).or_insert(0) += 1;
    }
    assert_eq!(st.channel_message_counts, counts);
    assert_eq!(st.chunk_count as usize, summary.chunk_indexes.len());
    assert_eq!(st.channel_count as usize, summary.channels.len());
    assert_eq!(st.schema_count as usize, summary.schemas.len());
    assert_eq!(st.metadata_count as usize, summary.metadata_indexes.len());
    assert_eq!(
        st.attachment_count as usize,
        summary.attachment_indexes.len()
    );
    if let (Some(a), Some(b)) = (
        msgs.iter().map(|m| m.3).min(),
        msgs.iter().map(|m| m.3).max(),
    ) {
        assert_eq!((st.message_start_time, st.message_end_time), (a, b));
    }
    // Chunk indexes and message indexes agree with the chunks' contents.
    let mut indexed = 0u64;
    for ci in &summary.chunk_indexes {
        let in_chunk: Vec<mcap::Message> = summary
            .stream_chunk(bytes, ci)
            .expect("chunk")
            .collect::<Result<_, _>>()
            .expect("chunk messages");
        let tmin = in_chunk
            .iter()
            .map(|m| m.log_time)
            .min()
            .expect("non-empty");
        let tmax = in_chunk
            .iter()
            .map(|m| m.log_time)
            .max()
            .expect("non-empty");
        assert_eq!((ci.message_start_time, ci.message_end_time), (tmin, tmax));
        let idx = summary
            .read_message_indexes(bytes, ci)
            .expect("message indexes");
        let mut n = 0;
        for (ch, entries) in &idx {
            let want: Vec<u64> = in_chunk
                .iter()
                .filter(|m| m.channel.id == ch.id)
                .map(|m| m.log_time)
                .collect();
            let got: Vec<u64> = entries.iter().map(|e| e.log_time).collect();
            assert_eq!(got, want, "message index of channel {}", ch.id);
            n += entries.len();
        }
        assert_eq!(n, in_chunk.len());
        indexed += n as u64;
        // The chunk record's own CRC.
        let rec = &bytes[ci.chunk_start_offset as usize..][..ci.chunk_length as usize];
        match mcap::read::parse_record(rec[0], &rec[9..]) {
            Ok(mcap::records::Record::Chunk { header, data }) => {
                assert_eq!(header.compression, ci.compression);
                assert_eq!(header.compressed_size, ci.compressed_size);
                assert_eq!(header.uncompressed_size, ci.uncompressed_size);
                let raw = match header.compression.as_str() {
                    "zstd" => zstd::decode_all(&data[..]).expect("zstd"),
                    "" => data.to_vec(),
                    "lz4" => {
                        let mut out = Vec::new();
                        std::io::Read::read_to_end(
                            &mut lz4::Decoder::new(&data[..]).expect("lz4"),
                            &mut out,
                        )
                        .expect("lz4");
                        out
                    }
                    other => panic!("compression {other}"),
                };
                assert_eq!(raw.len() as u64, header.uncompressed_size);
                assert_eq!(crc32fast::hash(&raw), header.uncompressed_crc);
            }
            other => panic!("chunk index points at {other:?}"),
        }
    }
    assert_eq!(indexed, st.message_count);
    for ai in &summary.attachment_indexes {
        mcap::read::attachment(bytes, ai).expect("attachment CRC ok");
    }
    for mi in &summary.metadata_indexes {
        assert_eq!(
            mcap::read::metadata(bytes, mi).expect("metadata").name,
            mi.name
        );
    }
    // Data section CRC: everything before Data End.
    let mut data_end = None;
    let mut pos = 8;
    for rec in mcap::read::LinearReader::new(bytes).expect("linear") {
        let rec = rec.expect("record");
        if let mcap::records::Record::DataEnd(d) = rec {
            data_end = Some((pos, d.data_section_crc));
            break;
        }
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().expect("8"));
        pos += 9 + len as usize;
    }
    let (at, crc) = data_end.expect("data end");
    assert_eq!(crc32fast::hash(&bytes[..at]), crc, "data section CRC");
    let footer = mcap::read::footer(bytes).expect("footer");
    assert!(footer.summary_offset_start > footer.summary_start);
    let fend = bytes.len() - 8 - 4;
    assert_eq!(
        crc32fast::hash(&bytes[footer.summary_start as usize..fend]),
        footer.summary_crc
    );
}

#[test]
fn core_files_read_back_through_every_reader() {
    let d = tempfile::tempdir().expect("tmp");
    for compression in [Compression::Zstd, Compression::Lz4, Compression::None] {
        let opts = WriterOptions {
            compression,
            ..WriterOptions::default()
        };
        let bytes = write_session(opts, 7);
        check_structure(&bytes);
        let p = save(d.path(), "s.mcap", &bytes);
        let r = SessionReader::open(&p).expect("open");
        assert_eq!(r.mode(), ReadMode::Indexed);
        assert!(r.chunk_count() >= 7, "1 s chunks: {}", r.chunk_count());
        let indexed = ours(&r);
        let n = stream(7).len() + 1;
        assert_eq!(indexed.len(), n);
        // Written in time order per chunk, so the stream order is the log-time order.
        assert_eq!(indexed, sorted_by_time(theirs(&bytes)));
        assert_eq!(r.metadata().expect("md").len(), 2);
        let a = &r.attachments()[0];
        assert_eq!(r.attachment_data(a).expect("att"), b"hello");
        // Scanned: the summary cut off.
        let ps = save(
            d.path(),
            "scan.mcap",
            &bytes[..footer_summary_start(&bytes)],
        );
        let rs = SessionReader::open(&ps).expect("open scanned");
        assert_eq!(rs.mode(), ReadMode::Scanned);
        assert_eq!(ours(&rs), indexed);
        assert_eq!(rs.metadata().expect("md"), r.metadata().expect("md"));
        assert_eq!(rs.channel_ids().len(), r.channel_ids().len());
    }
}

#[test]
fn a_summary_of_many_pieces_is_whole_and_verifies() {
    // 10 ms chunks: ~2000 chunk indexes, a summary of ~220 kB, which the writer sends out
    // in 64 KiB pieces with a running CRC (and the chunk indexes' offsets come from its
    // flat arrays).
    let d = tempfile::tempdir().expect("tmp");
    let opts = WriterOptions {
        chunk_duration_ns: 10 * MS,
        ..WriterOptions::default()
    };
    let bytes = write_session(opts, 20);
    let footer = mcap::read::footer(&bytes).expect("footer");
    let summary_len = bytes.len() as u64 - footer.summary_start;
    assert!(summary_len > 2 * 64 * 1024, "summary {summary_len} bytes");
    check_structure(&bytes);
    let p = save(d.path(), "many.mcap", &bytes);
    let r = SessionReader::open(&p).expect("open");
    assert_eq!(r.mode(), ReadMode::Indexed);
    assert!(r.chunk_count() >= 1900, "chunks: {}", r.chunk_count());
    assert_eq!(ours(&r), sorted_by_time(theirs(&bytes)));
}

#[test]
fn chunk_iteration_gives_every_message_once_in_file_order() {
    let d = tempfile::tempdir().expect("tmp");
    let bytes = write_session(WriterOptions::default(), 5);
    let p = save(d.path(), "s.mcap", &bytes);
    let ps = save(
        d.path(),
        "scan.mcap",
        &bytes[..footer_summary_start(&bytes)],
    );
    for p in [p, ps] {
        let r = SessionReader::open(&p).expect("open");
        assert!(r.chunks_in_time_order());
        let mut all = Vec::new();
        let mut last_end = 0;
        for c in r.chunks() {
            let c = c.expect("chunk");
            let (a, b) = c.message_bounds().expect("messages");
            assert_eq!(
                (a, b),
                (c.header().message_start_time, c.header().message_end_time)
            );
            assert!(a >= last_end);
            last_end = b;
            // The file's own message indexes equal the recomputed ones.
            assert_eq!(c.input_message_index(), Some(c.message_index()));
            // Borrowed views and owned messages agree.
            let views = c.message_views().expect("views");
            let owned = c.messages().expect("owned");
            assert_eq!(views.len(), owned.len());
            for (v, o) in views.iter().zip(&owned) {
                assert_eq!(
                    (
                        v.channel_id,
                        v.sequence,
                        v.log_time_ns,
                        v.publish_time_ns,
                        v.data
                    ),
                    (
                        o.channel_id,
                        o.sequence,
                        o.log_time_ns,
                        o.publish_time_ns,
                        &o.data[..]
                    )
                );
                assert_eq!(**v.channel, *o.channel);
            }
            for m in c.messages().expect("messages") {
                all.push((
                    m.channel.topic.clone(),
                    m.channel_id,
                    m.sequence,
                    m.log_time_ns,
                    m.publish_time_ns,
                    m.data,
                ));
            }
        }
        assert_eq!(all, ours(&r));
    }
}

/// Input files from the `mcap` crate's writer: schemas and channels inside chunks, and
/// a second file whose chunks overlap in time.
fn mcap_crate_file(chunk_size: u64, shuffle: bool) -> Vec<u8> {
    let specs = specs();
    let mut w = mcap::WriteOptions::new()
        .chunk_size(Some(chunk_size))
        .compression(Some(mcap::Compression::Zstd))
        .create(Cursor::new(Vec::new()))
        .expect("mcap writer");
    let mut ids = Vec::new();
    for s in &specs {
        let sid = if s.is_schemaless() {
            0
        } else {
            w.add_schema(&s.schema_name, &s.schema_encoding, &s.schema_data)
                .expect("schema")
        };
        ids.push(
            w.add_channel(sid, &s.topic, &s.message_encoding, &s.metadata)
                .expect("channel"),
        );
    }
    let mut st = stream(4);
    if shuffle {
        let n = st.len();
        for i in 0..n {
            st.swap(i, (i * 7919 + 13) % n);
        }
    }
    for (seq, (c, t, d)) in st.into_iter().enumerate() {
        let h = mcap::records::MessageHeader {
            channel_id: ids[c],
            sequence: seq as u32,
            log_time: t,
            publish_time: t,
        };
        w.write_to_known_channel(&h, &d).expect("write");
    }
    w.finish().expect("finish");
    w.into_inner().into_inner()
}

fn verbatim_copy(r: &SessionReader) -> Vec<u8> {
    let mut w = CopyWriter::new(Cursor::new(Vec::new())).expect("w");
    w.adopt_channels(&r.channel_ids()).expect("adopt");
    for c in r.chunks() {
        w.copy_chunk(&c.expect("chunk")).expect("copy");
    }
    for (name, md) in r.metadata().expect("md") {
        w.write_metadata(&name, &md).expect("md");
    }
    for a in r.attachments() {
        let data = r.attachment_data(a).expect("att");
        w.write_attachment(
            &a.name,
            &a.media_type,
            a.log_time_ns,
            a.create_time_ns,
            &data,
        )
        .expect("att");
    }
    let (out, stats) = w.finish().expect("finish");
    assert_eq!(stats.chunks, r.chunk_count());
    out.into_inner()
}

#[test]
fn verbatim_copy_equals_the_input_message_for_message() {
    let d = tempfile::tempdir().expect("tmp");
    let inputs = [
        ("ours", write_session(WriterOptions::default(), 6)),
        (
            "ours-background",
            write_session(
                WriterOptions {
                    background_compression: true,
                    ..WriterOptions::default()
                },
                6,
            ),
        ),
        ("mcap-crate", mcap_crate_file(3000, false)),
        ("mcap-crate-overlapping", mcap_crate_file(3000, true)),
    ];
    for (name, bytes) in &inputs {
        let (name, bytes) = (*name, bytes.clone());
        let p = save(d.path(), "in.mcap", &bytes);
        let r = SessionReader::open(&p).expect("open");
        assert_eq!(
            r.chunks_in_time_order(),
            name != "mcap-crate-overlapping",
            "{name}"
        );
        if name == "ours-background" {
            // Chunks placed later, the same messages (see `interleave` below).
            assert_eq!(all_sorted(theirs(&bytes)), all_sorted(theirs(&inputs[0].1)));
        }
        let out = verbatim_copy(&r);
        check_structure(&out);
        let po = save(d.path(), "out.mcap", &out);
        let ro = SessionReader::open(&po).expect("open out");
        assert_eq!(ro.mode(), ReadMode::Indexed);
        assert_eq!(ours(&ro), ours(&r), "{name}: our reader");
        assert_eq!(theirs(&out), theirs(&bytes), "{name}: mcap stream");
        assert_eq!(ro.channel_ids(), r.channel_ids(), "{name}: ids kept");
        assert_eq!(ro.metadata().expect("md"), r.metadata().expect("md"));
        // Chunk records byte for byte.
        let a: Vec<Vec<u8>> = r
            .chunks()
            .map(|c| c.expect("c").record().to_vec())
            .collect();
        let b: Vec<Vec<u8>> = ro
            .chunks()
            .map(|c| c.expect("c").record().to_vec())
            .collect();
        assert!(a == b, "{name}: chunk bytes");
        // Deterministic.
        assert!(verbatim_copy(&r) == out, "{name}: same input, same bytes");
    }
}

#[test]
fn copies_interleave_with_new_messages() {
    let d = tempfile::tempdir().expect("tmp");
    let bytes = write_session(WriterOptions::default(), 5);
    let r = SessionReader::open(&save(d.path(), "in.mcap", &bytes)).expect("open");
    let new_spec = ChannelSpec::for_message::<KneeAngle>("/fusion/theta_hy");
    let interleave = |opts: WriterOptions| {
        let mut w = SessionWriter::new(Cursor::new(Vec::new()), opts).expect("w");
        w.adopt_channels(&r.channel_ids()).expect("adopt");
        let mut added = Vec::new();
        for (k, c) in r.chunks().enumerate() {
            let c = c.expect("chunk");
            // New messages derived from the chunk's, some written before the copy and some
            // after, so chunks overlap in time.
            let msgs = c.messages().expect("messages");
            if k % 2 == 0 {
                w.copy_chunk(&c).expect("copy");
            }
            for m in msgs.iter().filter(|m| m.channel.topic == "/goniometer") {
                let k = KneeAngle {
                    timestamp: None,
                    degrees: m.log_time_ns as f64,
                    valid: true,
                };
                w.write("/fusion/theta_hy", m.log_time_ns, &k).expect("w");
                added.push(m.log_time_ns);
            }
            if k % 2 == 1 {
                w.copy_chunk(&c).expect("copy");
            }
        }
        let stats = w.stats().clone();
        let (out, fin) = w.finish_into_inner().expect("finish");
        (out.into_inner(), fin, stats, added)
    };
    let (out, fin, stats, added) = interleave(WriterOptions {
        chunk_size: 2000,
        ..WriterOptions::default()
    });
    // Compressing on a second thread places chunks later (written when the next one is
    // handed over), never by timing: the same bytes every time, the same messages, a valid
    // file.
    let bg_opts = WriterOptions {
        chunk_size: 2000,
        background_compression: true,
        ..WriterOptions::default()
    };
    let (bg, bg_fin, ..) = interleave(bg_opts.clone());
    assert!(
        bg == interleave(bg_opts).0,
        "background compression is not deterministic"
    );
    check_structure(&bg);
    assert_eq!(all_sorted(theirs(&bg)), all_sorted(theirs(&out)));
    assert_eq!(bg_fin.messages, fin.messages);
    check_structure(&out);
    let input = ours(&r);
    assert_eq!(fin.messages, (input.len() + added.len()) as u64);
    assert_eq!(stats.per_topic["/fusion/theta_hy"], added.len() as u64);
    assert_eq!(fin.per_topic["/goniometer"], 500);
    let ro = SessionReader::open(&save(d.path(), "out.mcap", &out)).expect("open");
    let got = ours(&ro);
    assert!(
        got.windows(2).all(|w| w[0].3 <= w[1].3),
        "merged in time order"
    );
    let (new, old): (Vec<Msg>, Vec<Msg>) = got.into_iter().partition(|m| m.0 == "/fusion/theta_hy");
    assert_eq!(old, input);
    assert_eq!(new.iter().map(|m| m.3).collect::<Vec<_>>(), added);
    // The new channel got a fresh id.
    let ids: Vec<u16> = r.channel_ids().iter().map(|c| c.0).collect();
    assert!(!ids.contains(&new[0].1));
    assert_eq!(
        ro.channel("/fusion/theta_hy").expect("ch").schema_name,
        "kneelog.v1.KneeAngle"
    );
    let mut all_theirs = theirs(&out);
    all_theirs.sort_by(|a, b| (a.3, &a.0, a.2).cmp(&(b.3, &b.0, b.2)));
    let mut all_ours = ours(&ro);
    all_ours.sort_by(|a, b| (a.3, &a.0, a.2).cmp(&(b.3, &b.0, b.2)));
    assert_eq!(all_theirs, all_ours);
    let _ = new_spec;
}

#[test]
fn id_conflicts_and_unadopted_chunks_are_typed_errors() {
    let d = tempfile::tempdir().expect("tmp");
    let bytes = write_session(WriterOptions::default(), 2);
    let r = SessionReader::open(&save(d.path(), "in.mcap", &bytes)).expect("open");
    let chunk = r.chunks().next().expect("one").expect("chunk");
    // Not adopted.
    let mut w = CopyWriter::new(Cursor::new(Vec::new())).expect("w");
    assert!(matches!(
        w.copy_chunk(&chunk),
        Err(Error::ChannelConflict { .. })
    ));
    // Ids taken by other content before adopting.
    let mut w = SessionWriter::new(Cursor::new(Vec::new()), WriterOptions::default()).expect("w");
    w.write("/other", 1, &KneeAngle::default()).expect("w");
    assert!(matches!(
        w.adopt_channels(&r.channel_ids()),
        Err(Error::ChannelConflict { .. })
    ));
    // The core refuses unknown channels and bad options.
    let mut c = McapWriter::new(Vec::new(), &WriterOptions::default()).expect("core");
    assert!(matches!(
        c.write_message(7, 0, 0, 0, b""),
        Err(Error::UnknownChannel { channel_id: 7, .. })
    ));
    assert!(
        McapWriter::new(
            Vec::new(),
            &WriterOptions {
                zstd_level: 30,
                ..Default::default()
            }
        )
        .is_err()
    );
    assert!(
        McapWriter::new(
            Vec::new(),
            &WriterOptions {
                chunk_size: 0,
                ..Default::default()
            }
        )
        .is_err()
    );
}

#[test]
fn empty_file_is_valid() {
    let (w, st) = McapWriter::new(Vec::new(), &WriterOptions::default())
        .expect("core")
        .finish()
        .expect("finish");
    assert_eq!(st.messages, 0);
    check_structure(&w);
    let d = tempfile::tempdir().expect("tmp");
    let r = SessionReader::open(&save(d.path(), "e.mcap", &w)).expect("open");
    assert_eq!(r.mode(), ReadMode::Indexed);
    assert!(ours(&r).is_empty());
    assert!(r.chunks_in_time_order());
}

#[test]
fn out_of_order_writes_make_overlapping_chunks() {
    let d = tempfile::tempdir().expect("tmp");
    let spec = ChannelSpec::for_message::<KneeAngle>("/a");
    let opts = WriterOptions {
        chunk_size: 300,
        ..WriterOptions::default()
    };
    let mut w = SessionWriter::new(Cursor::new(Vec::new()), opts).expect("w");
    for i in 0..300u64 {
        let t = (i * 7919) % 301 * MS;
        w.write_raw(&spec, t, t, &i.to_le_bytes()).expect("w");
    }
    let bytes = w.finish_into_inner().expect("f").0.into_inner();
    check_structure(&bytes);
    let r = SessionReader::open(&save(d.path(), "o.mcap", &bytes)).expect("open");
    assert!(!r.chunks_in_time_order());
    assert_eq!(ours(&r), sorted_by_time(theirs(&bytes)));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]
    #[test]
    fn random_streams_round_trip(
        msgs in proptest::collection::vec((0usize..5, 0u64..3_000, proptest::collection::vec(any::<u8>(), 0..40)), 0..300),
        chunk_size in 32u64..4096,
        dur_ms in 1u64..2_000,
        comp in 0usize..3,
        scale in prop_oneof![Just(1u64), Just(MS)],
    ) {
        let compression = [Compression::Zstd, Compression::Lz4, Compression::None][comp];
        let opts = WriterOptions { chunk_size, chunk_duration_ns: dur_ms * MS, compression, ..WriterOptions::default() };
        let specs = specs();
        let mk = || {
            let mut w = SessionWriter::new(Cursor::new(Vec::new()), opts.clone()).expect("w");
            for (c, t, d) in &msgs {
                w.write_raw(&specs[*c], t * scale, t * scale + 1, d).expect("w");
            }
            w.finish_into_inner().expect("f").0.into_inner()
        };
        let bytes = mk();
        prop_assert!(bytes == mk());
        // Background compression: deterministic, valid, the same messages in the same
        // order per channel (its chunks may come later than the channel definitions).
        let bg_opts = WriterOptions { background_compression: true, ..opts.clone() };
        let mk_bg = || {
            let mut w = SessionWriter::new(Cursor::new(Vec::new()), bg_opts.clone()).expect("w");
            for (c, t, d) in &msgs {
                w.write_raw(&specs[*c], t * scale, t * scale + 1, d).expect("w");
            }
            w.finish_into_inner().expect("f").0.into_inner()
        };
        let bg = mk_bg();
        prop_assert!(bg == mk_bg(), "background compression is not deterministic");
        check_structure(&bg);
        prop_assert_eq!(all_sorted(theirs(&bg)), all_sorted(theirs(&bytes)));
        check_structure(&bytes);
        // The stock reader sees exactly what was written, in write order.
        let st = theirs(&bytes);
        prop_assert_eq!(st.len(), msgs.len());
        for (m, (c, t, d)) in st.iter().zip(&msgs) {
            prop_assert_eq!(&m.0, &specs[*c].topic);
            prop_assert_eq!(m.3, t * scale);
            prop_assert_eq!(&m.5, d);
        }
        let d = tempfile::tempdir().expect("tmp");
        let r = SessionReader::open(&save(d.path(), "p.mcap", &bytes)).expect("open");
        let got = ours(&r);
        prop_assert!(got.windows(2).all(|w| w[0].3 <= w[1].3));
        let key = |m: &Msg| (m.3, m.0.clone(), m.2);
        let mut a = got.clone();
        a.sort_by_key(key);
        let mut b = st.clone();
        b.sort_by_key(key);
        prop_assert_eq!(&a, &b);
        let rs = SessionReader::open(&save(d.path(), "s.mcap", &bytes[..footer_summary_start(&bytes)])).expect("scan");
        prop_assert_eq!(ours(&rs), got.clone());
        // And a verbatim copy reads back the same.
        let out = verbatim_copy(&r);
        check_structure(&out);
        prop_assert_eq!(theirs(&out), st);
        let ro = SessionReader::open(&save(d.path(), "c.mcap", &out)).expect("copy");
        prop_assert_eq!(ours(&ro), got);
    }
}

/// Every official conformance vector (tests/data/mcap-conformance: chunked or not, with or
/// without message indexes, lz4/zstd/none, padded records) that opens: walking it by chunks
/// never panics, and when its chunks are in time order the walk and a verbatim copy give
/// exactly the messages the message iterator gives.
#[test]
fn conformance_vectors_walk_and_copy_by_chunks() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/mcap-conformance");
    let d = tempfile::tempdir().expect("tmp");
    let (mut seen, mut copied) = (0, 0);
    for case in std::fs::read_dir(&dir).expect("conformance dir") {
        let case = case.expect("entry").path();
        if !case.is_dir() {
            continue;
        }
        let mut files: Vec<_> = std::fs::read_dir(&case)
            .expect("case")
            .map(|f| f.expect("entry").path())
            .filter(|f| f.extension().is_some_and(|e| e == "mcap"))
            .collect();
        files.sort();
        for f in files {
            let Ok(r) = SessionReader::open(&f) else {
                continue;
            };
            seen += 1;
            let walked: Result<Vec<Msg>, Error> = r
                .chunks()
                .map(|c| {
                    c.and_then(|c| c.messages()).map(|v| {
                        v.into_iter()
                            .map(|m| {
                                (
                                    m.channel.topic.clone(),
                                    m.channel_id,
                                    m.sequence,
                                    m.log_time_ns,
                                    m.publish_time_ns,
                                    m.data,
                                )
                            })
                            .collect::<Vec<_>>()
                    })
                })
                .collect::<Result<Vec<_>, _>>()
                .map(|v| v.concat());
            if !r.chunks_in_time_order() {
                continue;
            }
            let walked = walked.unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            let all = ours(&r);
            assert_eq!(walked, all, "{}", f.display());
            let out = verbatim_copy(&r);
            let ro = SessionReader::open(&save(d.path(), "c.mcap", &out)).expect("copy opens");
            assert_eq!(ours(&ro), all, "{}: copy", f.display());
            let input = std::fs::read(&f).expect("read");
            assert_eq!(
                theirs(&out),
                theirs(&input),
                "{}: copy via mcap",
                f.display()
            );
            copied += 1;
        }
    }
    assert!(seen > 300, "{seen} vectors opened");
    assert!(copied > 300, "{copied} vectors copied");
}

/// A sink whose bytes stay visible to the test while the writer owns it.
#[derive(Clone, Default)]
struct Shared(std::rc::Rc<std::cell::RefCell<Vec<u8>>>);

impl std::io::Write for Shared {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.borrow_mut().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[test]
fn a_crash_loses_at_most_about_one_chunk_duration() {
    let sink = Shared::default();
    // A buffer far larger than the data: only the writer's own flushes reach the sink.
    let buffered = std::io::BufWriter::with_capacity(64 << 20, sink.clone());
    let mut w = SessionWriter::new(buffered, WriterOptions::default()).expect("w");
    let spec = ChannelSpec::for_message::<KneeAngle>("/a");
    for i in 0..=350u64 {
        w.write_raw(&spec, i * 10 * MS, i * 10 * MS, &i.to_le_bytes())
            .expect("w");
    }
    // "Crash" now: no finish, the BufWriter's content lost.
    let bytes = sink.0.borrow().clone();
    std::mem::forget(w);
    let d = tempfile::tempdir().expect("tmp");
    let r = SessionReader::open(&save(d.path(), "crash.mcap", &bytes)).expect("open");
    assert_eq!(r.mode(), ReadMode::Scanned);
    let got = ours(&r);
    // Chunks [0, 1 s), [1, 2 s), [2, 3 s) were closed and flushed; [3, 3.5 s] is lost.
    assert_eq!(got.len(), 300);
    assert_eq!(got.last().map(|m| m.3), Some(2_990 * MS));
}

#[test]
fn definitions_inside_copied_chunks_are_registered_or_refused() {
    let d = tempfile::tempdir().expect("tmp");
    let bytes = mcap_crate_file(1 << 20, false);
    let r = SessionReader::open(&save(d.path(), "in.mcap", &bytes)).expect("open");
    // No adopt_channels: the first chunk carries every Schema and Channel record.
    let mut w = CopyWriter::new(Cursor::new(Vec::new())).expect("w");
    for c in r.chunks() {
        w.copy_chunk(&c.expect("chunk")).expect("copy");
    }
    let out = w.finish().expect("finish").0.into_inner();
    check_structure(&out);
    let ro = SessionReader::open(&save(d.path(), "out.mcap", &out)).expect("open");
    assert_eq!(ours(&ro), ours(&r));
    assert_eq!(ro.channel_ids(), r.channel_ids());
    // Ids already taken by other content: refused.
    let mut w = SessionWriter::new(Cursor::new(Vec::new()), WriterOptions::default()).expect("w");
    w.write("/other", 1, &KneeAngle::default()).expect("w");
    let first = r.chunks().next().expect("one").expect("chunk");
    assert!(matches!(
        w.copy_chunk(&first),
        Err(Error::ChannelConflict { .. })
    ));
}
