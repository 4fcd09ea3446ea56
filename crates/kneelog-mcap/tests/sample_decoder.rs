//! `SampleDecoder` (topic and schema resolved once per channel) decodes every message
//! exactly as `decode_sample_view` does: values, `None`s and errors.

use kneelog_mcap::SampleExt as _;
use kneelog_mcap::{
    ChannelSpec, EventKind, Sample, SampleDecoder, Segment, SessionReader, SessionWriter,
    WriterOptions, decode_sample_view, topics,
};
use kneelog_schema::{Acceleration, KneeAngle};

const MS: u64 = 1_000_000;

/// One sample of every input kind, then the messages a decoder must refuse or skip.
fn write_session(path: &std::path::Path) {
    let mut w = SessionWriter::create(path, WriterOptions::default()).expect("create");
    for i in 0..300u64 {
        let t = 1_000 * MS + i * 10 * MS;
        let x = i as f64 * 0.01;
        let mut samples = vec![
            Sample::Goniometer {
                t_ns: t,
                delta_r: x.sin(),
                sequence: i,
            },
            Sample::TruthAngle {
                t_ns: t,
                degrees: 30.0 * x,
            },
            Sample::ReferenceAngle {
                t_ns: t,
                degrees: 31.0 * x,
            },
        ];
        for segment in [Segment::Thigh, Segment::Shank] {
            samples.push(Sample::Accel {
                segment,
                t_ns: t + MS,
                v: [9.81, x, -x],
                sequence: i,
            });
            samples.push(Sample::Gyro {
                segment,
                t_ns: t + 2 * MS,
                v: [x, 0.5, f64::NAN],
                sequence: i,
            });
            samples.push(Sample::Orientation {
                segment,
                t_ns: t + 3 * MS,
                q: [x.cos(), x.sin(), 0.0, 0.0],
            });
        }
        if i % 100 == 0 {
            samples.push(Sample::Event {
                t_ns: t,
                kind: EventKind::Mark,
                label: "mark".into(),
                detail: format!("{i}"),
            });
        }
        for s in samples {
            s.write_to(&mut w).expect("sample");
        }
        // A known topic under another schema (UnknownSchema), a foreign topic (skipped),
        // bytes that do not decode (Decode) and a knee angle marked invalid (None).
        let wrong = ChannelSpec::for_message::<KneeAngle>("/thigh/accel_wrong");
        w.write_raw(&wrong, t + 4 * MS, t + 4 * MS, b"\x08\x01")
            .expect("foreign");
        if i == 150 {
            let bad_schema = ChannelSpec::for_message::<KneeAngle>(topics::SHANK_GYRO);
            let _ = w.write_raw(&bad_schema, t + 5 * MS, t + 5 * MS, b"");
            let acc = ChannelSpec::for_message::<Acceleration>(topics::THIGH_ACCEL);
            w.write_raw(&acc, t + 6 * MS, t + 6 * MS, b"\x11\x01\x02")
                .expect("bad bytes");
        }
        let invalid = KneeAngle {
            timestamp: None,
            degrees: 1.0,
            valid: false,
        };
        let truth = ChannelSpec::for_message::<KneeAngle>(topics::TRUTH_KNEE_ANGLE);
        w.write_raw(
            &truth,
            t + 7 * MS,
            t + 7 * MS,
            &prost::Message::encode_to_vec(&invalid),
        )
        .expect("invalid");
    }
    w.finish().expect("finish");
}

#[test]
fn sample_decoder_decodes_as_decode_sample_view() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("s.mcap");
    write_session(&path);
    let reader = SessionReader::open(&path).expect("open");
    let (mut samples, mut nones, mut errors) = (0, 0, 0);
    for chunk in reader.chunks() {
        let chunk = chunk.expect("chunk");
        for v in chunk.message_views().expect("views") {
            let want = decode_sample_view(&v, chunk.offset());
            let got = SampleDecoder::new(v.channel).decode(&v, chunk.offset());
            match (&want, &got) {
                (Ok(Some(a)), Ok(Some(b))) => {
                    // NaN != NaN: compare the debug forms, which spell NaN alike.
                    assert_eq!(format!("{a:?}"), format!("{b:?}"));
                    samples += 1;
                }
                (Ok(None), Ok(None)) => nones += 1,
                (Err(a), Err(b)) => {
                    assert_eq!(a.to_string(), b.to_string());
                    errors += 1;
                }
                _ => panic!("{}: {want:?} vs {got:?}", v.channel.topic),
            }
        }
    }
    assert_eq!(samples, 300 * 9 + 3, "every sample kind decoded");
    assert_eq!(nones, 300 * 2, "foreign topic and invalid angles");
    assert!(errors >= 1, "the undecodable bytes are an error for both");
}

#[test]
fn chunks_between_hold_the_messages_of_the_window() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("s.mcap");
    write_session(&path);
    let reader = SessionReader::open(&path).expect("open");
    assert!(reader.chunks_in_time_order());
    let all = reader.chunks().count();
    let (start, end) = (1_500 * MS, 2_000 * MS);
    let mut from_chunks = Vec::new();
    let mut read = 0;
    for chunk in reader.chunks_between(start, end) {
        let chunk = chunk.expect("chunk");
        read += 1;
        for v in chunk.message_views().expect("views") {
            if (start..=end).contains(&v.log_time_ns) {
                from_chunks.push((v.log_time_ns, v.channel_id, v.data.to_vec()));
            }
        }
    }
    let from_messages: Vec<_> = reader
        .messages(&kneelog_mcap::Filter::default().between(start, end))
        .expect("messages")
        .map(|m| {
            let m = m.expect("message");
            (m.log_time_ns, m.channel_id, m.data)
        })
        .collect();
    assert!(!from_messages.is_empty());
    assert_eq!(from_chunks, from_messages);
    assert!(read < all, "{read} of {all} chunks read for half a second");
}
