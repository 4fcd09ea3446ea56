//! End-to-end: session events over the UDP protocol (`replay` sends `/events` as event
//! packets, `record udp` writes them back), operator marks typed on the recorder's standard
//! input, and the live view's fused angle, which starts once the calibration windows are
//! marked (checked on the saved .rrd with the `rerun` CLI; skipped with a note without it).

#![allow(clippy::unwrap_used)] // tests may unwrap

use std::io::Write;
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::thread::JoinHandle;
use std::time::Duration;

use kneelog_ingest::recorder::{RecordReport, Recorder, RecorderOptions, SUMMARY_LABEL};
use kneelog_ingest::udp::{self, LoopOptions, ReplayOptions};
use kneelog_mcap::{Event, EventKind, SessionReader, SessionWriter, WriterOptions, labels, meta};
use kneelog_tests::{replay_to, rerun_cli, sim_session, spawn_recorder, wait_bounded};

fn events(path: &Path) -> Vec<Event> {
    kneelog_mcap::events(&SessionReader::open(path).unwrap()).unwrap()
}

/// The recorder's own events (its summary) left out.
fn session_events(path: &Path) -> Vec<Event> {
    events(path)
        .into_iter()
        .filter(|e| e.label != SUMMARY_LABEL)
        .collect()
}

/// Replays `src` (at 100x) into an in-process recorder writing `out`.
fn replay_into(src: &Path, out: &Path) -> (udp::ReplayReport, RecordReport) {
    let (socket, _) = udp::bind("127.0.0.1:0".parse().unwrap(), 8 << 20).unwrap();
    let addr = socket.local_addr().unwrap();
    let writer = SessionWriter::create(out, WriterOptions::default()).unwrap();
    let rec = Recorder::new(writer, RecorderOptions::default()).unwrap();
    let handle = std::thread::spawn(move || {
        let opts = LoopOptions {
            idle_stop: Some(Duration::from_millis(800)),
            duration: Some(Duration::from_secs(120)),
            ..LoopOptions::default()
        };
        udp::record(socket, rec, &AtomicBool::new(false), &opts, |_| {}).unwrap()
    });
    let opts = ReplayOptions {
        speed: Some(100.0),
        ..ReplayOptions::default()
    };
    let sent = udp::replay(src, addr, &opts, None).unwrap();
    (sent, handle.join().unwrap())
}

#[test]
fn replay_then_record_reproduces_every_event_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let src = sim_session(dir.path(), 40);
    let out = dir.path().join("rec.mcap");
    let (sent, rep) = replay_into(&src, &out);
    let want = events(&src);
    // The simulated protocol: stand, flexions and at least one trial, begin and end each.
    assert!(want.len() >= 6, "{want:?}");
    for l in [labels::STATIC_STAND, labels::CALIBRATION_FLEXIONS] {
        assert_eq!(want.iter().filter(|e| e.label == l).count(), 2, "{l}");
    }
    assert_eq!(sent.events, want.len() as u64);
    assert_eq!(sent.events_cut, 0);
    assert_eq!(rep.counts.missing(), 0);
    assert_eq!(rep.counts.devices[&4].kind, "event");
    assert_eq!(rep.counts.devices[&4].written, want.len() as u64);
    // Kind, label, detail and time of every one, in order.
    assert_eq!(session_events(&out), want);
    // Recorded again: the same events and one summary, the new recorder's (the earlier
    // recorder's is not sent).
    let again = dir.path().join("again.mcap");
    let (sent, _) = replay_into(&out, &again);
    assert_eq!(
        (sent.events, sent.summaries_skipped),
        (want.len() as u64, 1)
    );
    assert_eq!(session_events(&again), want);
    let summaries = events(&again)
        .into_iter()
        .filter(|e| e.label == SUMMARY_LABEL)
        .count();
    assert_eq!(summaries, 1);
}

/// `kneelog record udp --idle-stop 1s ARGS` (see [`spawn_recorder`]).
fn spawn_idle_stopping(args: &[&str]) -> (Child, SocketAddr, JoinHandle<Vec<String>>) {
    let mut a = vec!["--idle-stop", "1s"];
    a.extend_from_slice(args);
    spawn_recorder(&a, Stdio::null())
}

#[test]
fn lines_on_standard_input_are_operator_marks() {
    let dir = tempfile::tempdir().unwrap();
    let src = sim_session(dir.path(), 5);
    let out = dir.path().join("rec.mcap");
    let (mut child, addr, rest) = spawn_idle_stopping(&["-o", out.to_str().unwrap()]);
    {
        let mut stdin = child.stdin.take().unwrap();
        stdin
            .write_all(b"s\ns\nc\n\nc\nt walking_1\nt\nx\nm heel strike\n?\n")
            .unwrap();
    }
    replay_to(&src, addr, "10");
    let status = wait_bounded(&mut child, Duration::from_secs(60));
    let err = rest.join().unwrap().join("\n");
    assert!(status.success(), "{err}");
    // Echoed on the terminal.
    for l in [
        "kneelog: BEGIN static_stand",
        "kneelog: END trial:walking_1",
        "kneelog: MARK mark (heel strike)",
        "key 'x' is no mark",
        "s = static stand",
    ] {
        assert!(err.contains(l), "{l:?} not in {err}");
    }
    let src_events = events(&src);
    let ops: Vec<(EventKind, String, String, u64)> = session_events(&out)
        .into_iter()
        .filter(|e| {
            !src_events
                .iter()
                .any(|s| s.label == e.label && s.t_ns == e.t_ns)
        })
        .map(|e| (e.kind, e.label, e.detail, e.t_ns))
        .collect();
    let kinds: Vec<(EventKind, &str, &str)> = ops
        .iter()
        .map(|(k, l, d, _)| (*k, l.as_str(), d.as_str()))
        .collect();
    assert_eq!(
        kinds,
        [
            (EventKind::Begin, "static_stand", ""),
            (EventKind::End, "static_stand", ""),
            (EventKind::Begin, "calibration_flexions", ""),
            (EventKind::End, "calibration_flexions", ""),
            (EventKind::Begin, "trial:walking_1", ""),
            (EventKind::End, "trial:walking_1", ""),
            (EventKind::Mark, "mark", "heel strike"),
        ]
    );
    // Stamped on the session clock, within the recording (they came before any packet, so
    // they wait for the first one).
    let first = src_events.first().unwrap().t_ns;
    let last = src_events.last().unwrap().t_ns;
    for (.., t) in &ops {
        assert!((first..=last).contains(t), "{t} outside {first}..{last}");
    }
    let r = SessionReader::open(&out).unwrap();
    let ingest = r
        .metadata_record(kneelog_ingest::recorder::INGEST_RECORD)
        .unwrap()
        .unwrap();
    assert_eq!(ingest["operator_marks"], "7");
}

/// `(sensor time ns, value)` of every row of a scalar entity of an .rrd, from
/// `rerun rrd print -vvv`: per chunk a header line, a column header row (`RowId ┆ sensor ┆
/// session ┆ Scalars:scalars`; chunks without those columns, e.g. the style, are skipped),
/// then one table row per line (`row_... ┆ PT<sensor s>S ┆ PT<session s>S ┆ [value]`).
fn rrd_scalar_rows(cli: &Path, rrd: &Path, entity: &str) -> Vec<(u64, f64)> {
    let o = Command::new(cli)
        .args(["rrd", "print", "-vvv"])
        .arg(rrd)
        .env("RERUN_ANALYTICS", "0")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    let header = format!(" - {entity} - ");
    let mut inside = false;
    let mut cols: Option<(usize, usize)> = None;
    let mut rows = Vec::new();
    let cells = |line: &str| -> Vec<String> {
        line.split('┆')
            .map(|c| {
                c.trim_matches(|ch: char| ch == '│' || ch.is_whitespace())
                    .to_owned()
            })
            .collect()
    };
    for line in text.lines() {
        if line.starts_with("Chunk(") {
            inside = line.contains(&header);
            cols = None;
            continue;
        }
        if !inside {
            continue;
        }
        let c = cells(line);
        if c.first().is_some_and(|c| c == "RowId") {
            let at = |name: &str| c.iter().position(|x| x == name);
            cols = at("sensor").zip(at("Scalars:scalars"));
            continue;
        }
        let Some((ti, vi)) = cols else { continue };
        if !c.first().is_some_and(|c| c.starts_with("row_")) {
            continue;
        }
        let secs = c[ti].trim_start_matches("PT").trim_end_matches('S');
        let value = c[vi].trim_start_matches('[').trim_end_matches(']');
        // Seconds with up to 9 decimals: exact in integer ns.
        let (whole, frac) = secs.split_once('.').unwrap_or((secs, ""));
        let ns = whole.parse::<u64>().unwrap() * 1_000_000_000
            + format!("{frac:0<9}").parse::<u64>().unwrap();
        rows.push((ns, value.parse::<f64>().unwrap()));
    }
    rows
}

#[test]
fn live_view_shows_the_fused_angle_once_the_windows_are_marked() {
    let dir = tempfile::tempdir().unwrap();
    let src = sim_session(dir.path(), 40);
    let cal = SessionReader::open(&src)
        .unwrap()
        .metadata_record(meta::GONIOMETER_CALIBRATION)
        .unwrap()
        .unwrap();
    let gonio_cal = format!(
        "{}:{},{}:{}",
        cal["theta1_deg"], cal["delta_r1"], cal["theta2_deg"], cal["delta_r2"]
    );
    let out = dir.path().join("rec.mcap");
    let rrd = dir.path().join("live.rrd");
    let (mut child, addr, rest) = spawn_idle_stopping(&[
        "--no-marks",
        "--gonio-cal",
        &gonio_cal,
        "-o",
        out.to_str().unwrap(),
        "--view-save",
        rrd.to_str().unwrap(),
    ]);
    replay_to(&src, addr, "20");
    let status = wait_bounded(&mut child, Duration::from_secs(60));
    let err = rest.join().unwrap().join("\n");
    assert!(status.success(), "{err}");
    assert!(
        err.contains("fused angle (tognetti2015) from here"),
        "{err}"
    );
    let ev = events(&out);
    let end_of = |label: &str| {
        ev.iter()
            .find(|e| e.label == label && e.kind == EventKind::End)
            .map(|e| e.t_ns)
            .unwrap()
    };
    let marked = end_of(labels::STATIC_STAND).max(end_of(labels::CALIBRATION_FLEXIONS));
    let Some(cli) = rerun_cli() else {
        println!("note: no `rerun` CLI (pip install rerun-sdk==0.36.3): .rrd contents not checked");
        return;
    };
    let fused = rrd_scalar_rows(&cli, &rrd, "/angles/fused");
    let gonio = rrd_scalar_rows(&cli, &rrd, "/angles/goniometer");
    assert!(!gonio.is_empty() && gonio[0].0 < marked);
    // Nothing before the marks; then every goniometer frame has its fused angle.
    let first = fused.iter().map(|r| r.0).min().unwrap();
    assert!(first >= marked, "fused from {first}, marks end at {marked}");
    let after = gonio.iter().filter(|r| r.0 >= marked).count();
    assert!(
        fused.len() + 5 >= after && fused.len() <= after,
        "{} fused rows for {after} goniometer frames after the marks",
        fused.len()
    );
    assert!(fused.iter().all(|r| r.1.is_finite() && r.1.abs() < 180.0));
}
