//! End-to-end: the live view of `kneelog record sim --view-save` and `kneelog record udp
//! --view-save` (fed by `kneelog replay`). The saved .rrd must carry the file view's entity
//! paths, with as many rows as the recorded file has samples; it is read back with the
//! `rerun` CLI of rerun-sdk 0.36.3 (PATH or tests/.venv-rerun/bin/rerun), skipped with a note
//! when that is not installed.

#![allow(clippy::unwrap_used)] // tests may unwrap

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use kneelog_mcap::{Filter, Sample, Segment, SessionReader};
use kneelog_tests::{
    kneelog, kneelog_ok, replay_to, rerun_cli, sim_session, spawn_recorder, wait_bounded,
};

/// Temporal rows per entity of an .rrd (`rerun rrd print`: one line per chunk), after
/// `rerun rrd verify`; `None` without the CLI.
fn rrd_rows(rrd: &Path) -> Option<BTreeMap<String, usize>> {
    let Some(cli) = rerun_cli() else {
        println!("note: no `rerun` CLI (pip install rerun-sdk==0.36.3): .rrd contents not checked");
        return None;
    };
    let v = Command::new(&cli)
        .args(["rrd", "verify"])
        .arg(rrd)
        .env("RERUN_ANALYTICS", "0")
        .output()
        .unwrap();
    assert!(
        v.status.success(),
        "rrd verify: {}{}",
        String::from_utf8_lossy(&v.stdout),
        String::from_utf8_lossy(&v.stderr)
    );
    let o = Command::new(&cli)
        .args(["rrd", "print"])
        .arg(rrd)
        .env("RERUN_ANALYTICS", "0")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    // "Chunk(id) with 500 rows (17.6 KiB) - /raw/goniometer/delta_r - data columns: [Scalars:scalars]"
    let temporal = [
        "Scalars:scalars",
        "Transform3D:quaternion",
        "Arrows3D:vectors",
        "TextLog:text",
    ];
    let mut rows = BTreeMap::new();
    for line in text.lines().filter(|l| l.starts_with("Chunk(")) {
        let n: usize = line
            .split(" with ")
            .nth(1)
            .and_then(|r| r.split_whitespace().next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("no row count in {line:?}"));
        let mut parts = line.split(" - ");
        let path = parts.nth(1).unwrap().trim_start_matches('/').to_owned();
        let cols = parts.next().unwrap_or("");
        if path.starts_with("__") || path.starts_with("view/") || path.starts_with("container/") {
            continue;
        }
        // Static scene chunks hold one row of geometry/style; the 3D gravity arrow is static.
        if temporal.iter().any(|c| cols.contains(c)) && path != "world/gravity" {
            *rows.entry(path).or_insert(0) += n;
        }
    }
    Some(rows)
}

/// Per-channel sample counts of a recorded session.
#[derive(Debug, Default)]
struct Counts {
    goniometer: usize,
    thigh_accel: usize,
    shank_accel: usize,
    events: usize,
    windows: BTreeMap<String, usize>,
    duration_s: f64,
}

fn counts(path: &Path) -> Counts {
    let r = SessionReader::open(path).unwrap();
    let mut c = Counts::default();
    let (mut first, mut last) = (u64::MAX, 0);
    for s in r.samples(&Filter::default()).unwrap() {
        let s = s.unwrap();
        first = first.min(s.t_ns());
        last = last.max(s.t_ns());
        match &s {
            Sample::Goniometer { .. } => c.goniometer += 1,
            Sample::Accel {
                segment: Segment::Thigh,
                ..
            } => c.thigh_accel += 1,
            Sample::Accel { .. } => c.shank_accel += 1,
            Sample::Event { kind, label, .. } => {
                c.events += 1;
                if *kind != kneelog_mcap::EventKind::Mark {
                    let name: String = label
                        .chars()
                        .map(|ch| if ch.is_ascii_alphanumeric() { ch } else { '_' })
                        .collect();
                    *c.windows.entry(format!("windows/{name}")).or_insert(0) += 2;
                }
            }
            _ => {}
        }
    }
    c.duration_s = last.saturating_sub(first) as f64 * 1e-9;
    c
}

/// The live .rrd against the recorded file: every sample is a row, the 3D model runs at
/// ~20 Hz, and every temporal entity of `kneelog view FILE` is there too.
fn check_live_rrd(mcap: &Path, live: &Path, dir: &Path) {
    let c = counts(mcap);
    assert!(c.goniometer > 1000 && c.thigh_accel > 1000, "{c:?}");
    let Some(rows) = rrd_rows(live) else {
        assert!(std::fs::metadata(live).unwrap().len() > 10_000);
        return;
    };
    assert_eq!(rows.get("raw/goniometer/delta_r"), Some(&c.goniometer));
    assert_eq!(rows.get("angles/goniometer"), Some(&c.goniometer));
    assert_eq!(rows.get("raw/thigh/accel"), Some(&c.thigh_accel));
    assert_eq!(rows.get("raw/shank/accel"), Some(&c.shank_accel));
    assert_eq!(rows.get("events"), Some(&c.events));
    assert_eq!(rows.get("angles/events"), Some(&c.events));
    for (w, n) in &c.windows {
        assert_eq!(rows.get(w), Some(n), "{w}");
    }
    let poses = c.duration_s * 20.0;
    for p in [
        "world/leg/thigh",
        "world/leg/thigh/shank",
        "world/leg/thigh/thigh_accel/sensor_frame/measured",
        "world/leg/thigh/shank/shank_accel/sensor_frame/measured",
    ] {
        let n = *rows.get(p).unwrap_or(&0) as f64;
        assert!((n - poses).abs() <= 3.0, "{p}: {n} poses for {poses:.0}");
    }
    // The file view of the same recording: the same entities (its poses at full rate).
    let file_rrd = dir.join("file.rrd");
    kneelog_ok(&[
        "view",
        mcap.to_str().unwrap(),
        "--save",
        file_rrd.to_str().unwrap(),
    ]);
    let file_rows = rrd_rows(&file_rrd).unwrap();
    for (p, n) in &file_rows {
        if p.ends_with("sensor_frame") {
            continue; // identity until an alignment; static in the live view
        }
        let live_n = rows
            .get(p)
            .unwrap_or_else(|| panic!("{p} not in the live view"));
        if p.starts_with("raw/") || p.starts_with("windows/") || p.contains("events") {
            assert_eq!(live_n, n, "{p}");
        }
    }
}

fn live_line(stderr: &str) -> &str {
    stderr
        .lines()
        .find(|l| l.contains("live view:"))
        .unwrap_or_else(|| panic!("no live view summary in {stderr}"))
}

#[test]
fn record_sim_view_save_streams_every_sample() {
    let dir = tempfile::tempdir().unwrap();
    let mcap = dir.path().join("sim.mcap");
    let rrd = dir.path().join("live.rrd");
    let out = kneelog(&[
        "record",
        "sim",
        "--duration",
        "20s",
        "-o",
        mcap.to_str().unwrap(),
        "--view-save",
        rrd.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let line = live_line(&err);
    assert!(!line.contains("stopped"), "{line}");
    // 20 s in 100 ms batches.
    let batches: usize = line
        .split(" in ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{line}"));
    assert!((195..=205).contains(&batches), "{line}");
    check_live_rrd(&mcap, &rrd, dir.path());

    // The same seed without the view writes the same session (the view is only a tap).
    let plain = dir.path().join("plain.mcap");
    kneelog_ok(&[
        "record",
        "sim",
        "--duration",
        "20s",
        "-o",
        plain.to_str().unwrap(),
    ]);
    assert!(std::fs::read(&plain).unwrap() == std::fs::read(&mcap).unwrap());
}

#[test]
fn view_flags_are_exclusive_and_a_bad_address_stops_before_recording() {
    let dir = tempfile::tempdir().unwrap();
    let mcap = dir.path().join("x.mcap");
    let out = kneelog(&[
        "record",
        "sim",
        "--duration",
        "2s",
        "-o",
        mcap.to_str().unwrap(),
        "--view-save",
        "a.rrd",
        "--view-connect",
        "rerun+http://127.0.0.1:9/proxy",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let out = kneelog(&[
        "record",
        "sim",
        "--duration",
        "2s",
        "-o",
        mcap.to_str().unwrap(),
        "--view-connect",
        "not a url",
    ]);
    assert!(!out.status.success());
    assert!(
        !mcap.exists(),
        "nothing is recorded when the view cannot open"
    );
}

#[test]
fn record_udp_view_save_streams_what_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let src = sim_session(dir.path(), 20);
    let out = dir.path().join("rec.mcap");
    let rrd = dir.path().join("live.rrd");
    let (mut child, addr, rest) = spawn_recorder(
        &[
            "--idle-stop",
            "1s",
            "--gonio-cal",
            "0:10,90:-30",
            "-o",
            out.to_str().unwrap(),
            "--view-save",
            rrd.to_str().unwrap(),
        ],
        Stdio::null(),
    );
    replay_to(&src, addr, "20");
    let status = wait_bounded(&mut child, Duration::from_secs(30));
    let err = rest.join().unwrap().join("\n");
    assert!(status.success(), "{err}");
    let line = live_line(&err);
    assert!(!line.contains("stopped"), "{line}");
    check_live_rrd(&out, &rrd, dir.path());
}
