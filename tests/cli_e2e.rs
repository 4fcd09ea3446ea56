//! The command line's promises end to end (docs/cli.md): fused outputs end where the input
//! ends, `trim` cuts every channel to its window, `doctor --strict` passes on kneelog's own
//! outputs, errors are said once, times are quoted as typed, one time origin, `-` is
//! standard output.

use std::path::{Path, PathBuf};

use kneelog_mcap::{Filter, SessionReader};
use kneelog_schema::FusedFrames;
use kneelog_schema::prost::Message as _;
use kneelog_tests::{kneelog, kneelog_ok, repo_root};
use serde_json::Value;

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// The golden sample's raw session (45 s, tognetti2015) fused afresh into `dir`.
fn fused(dir: &Path) -> PathBuf {
    let out = dir.join("s.fused.mcap");
    let raw = repo_root().join("samples/S1-45s.raw.mcap");
    kneelog_ok(&["fuse", s(&raw), "-o", s(&out)]);
    out
}

/// (topic, log time) of every message.
fn times(p: &Path) -> Vec<(String, u64)> {
    let r = SessionReader::open(p).expect("open");
    r.messages(&Filter::default())
        .expect("messages")
        .map(|m| {
            let m = m.expect("message");
            (m.channel.topic.clone(), m.log_time_ns)
        })
        .collect()
}

/// Frame times of every `/fusion/frames` block, in order.
fn frame_times(p: &Path) -> Vec<u64> {
    let r = SessionReader::open(p).expect("open");
    let mut out = Vec::new();
    for m in r
        .messages(&Filter::topics(["/fusion/frames"]))
        .expect("messages")
    {
        let m = m.expect("message");
        let b = FusedFrames::decode(m.data.as_slice()).expect("block");
        assert_eq!(b.t_ns.first(), Some(&m.log_time_ns), "block log time");
        out.extend(b.rows().expect("rows").map(|r| r.t_ns));
    }
    out
}

#[test]
fn no_derived_message_lies_after_the_last_input_sample() {
    let dir = tempfile::tempdir().expect("tempdir");
    let f = fused(dir.path());
    let all = times(&f);
    let last = |derived: bool| {
        all.iter()
            .filter(|(t, _)| t.starts_with("/fusion/") == derived)
            .map(|(_, t)| *t)
            .max()
            .expect("messages")
    };
    let misalignment: Vec<u64> = all
        .iter()
        .filter(|(t, _)| t == "/fusion/misalignment")
        .map(|(_, t)| *t)
        .collect();
    assert_eq!(
        misalignment.len(),
        5,
        "one per 10 s window, the last partial"
    );
    let last_sample = all
        .iter()
        .filter(|(t, _)| t == "/goniometer")
        .map(|(_, t)| *t)
        .max();
    assert_eq!(
        misalignment.last().copied(),
        last_sample,
        "the last window ends there"
    );
    assert!(
        last(true) <= last(false),
        "{} > {}",
        last(true),
        last(false)
    );
    let info: Value = serde_json::from_str(&kneelog_ok(&["info", "--json", s(&f)])).expect("info");
    let raw = repo_root().join("samples/S1-45s.raw.mcap");
    let raw_info: Value =
        serde_json::from_str(&kneelog_ok(&["info", "--json", s(&raw)])).expect("info");
    assert_eq!(
        info["end_ns"], raw_info["end_ns"],
        "fusing keeps the session's end"
    );
}

#[test]
fn trim_cuts_the_frames_blocks_to_the_window() {
    let dir = tempfile::tempdir().expect("tempdir");
    let f = fused(dir.path());
    let t = dir.path().join("t.mcap");
    kneelog_ok(&[
        "trim",
        s(&f),
        "-o",
        s(&t),
        "--from",
        "10.5",
        "--to",
        "44.32",
    ]);
    let theta: Vec<u64> = times(&t)
        .into_iter()
        .filter(|(topic, _)| topic == "/fusion/theta_hy")
        .map(|(_, t)| t)
        .collect();
    let frames = frame_times(&t);
    assert_eq!(frames, theta, "one frame per fused angle, the same window");
    assert!(frames.len() > 3000, "{}", frames.len());
    // The untrimmed file's frames inside the window are all there.
    let lo = theta[0];
    let hi = *theta.last().expect("last");
    let inside: Vec<u64> = frame_times(&f)
        .into_iter()
        .filter(|t| (lo..=hi).contains(t))
        .collect();
    assert_eq!(frames, inside);
    assert_eq!(
        kneelog(&["doctor", "--strict", s(&t)]).status.code(),
        Some(0)
    );
}

#[test]
fn doctor_strict_passes_on_fresh_outputs() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("d.raw.mcap");
    let fused = dir.path().join("d.fused.mcap");
    // The daily protocol: sparse events (a 35 s interval, 10 s median) and trial ends at the
    // next trial's begin.
    kneelog_ok(&[
        "record",
        "sim",
        "--protocol",
        "daily",
        "--duration",
        "90s",
        "-o",
        s(&raw),
    ]);
    kneelog_ok(&["fuse", s(&raw), "-o", s(&fused)]);
    for p in [&raw, &fused] {
        let out = kneelog(&["doctor", "--strict", s(p)]);
        assert_eq!(
            out.status.code(),
            Some(0),
            "{}: {}",
            p.display(),
            String::from_utf8_lossy(&out.stdout)
        );
    }
    let doc: Value =
        serde_json::from_str(&kneelog_ok(&["doctor", "--json", s(&fused)])).expect("doctor");
    let ch = |topic: &str| {
        doc["channels"]
            .as_array()
            .expect("channels")
            .iter()
            .find(|c| c["topic"] == topic)
            .expect("channel")
            .clone()
    };
    let frames = ch("/fusion/frames");
    assert_eq!(frames["non_finite_values"], 0);
    assert!(frames["absent_values"].as_u64().expect("absent") > 0);
    let events = ch("/events");
    assert!(events["gaps_over_3x_median"].as_u64().expect("gaps") > 0);
    assert_eq!(doc["warnings"], 0);
}
