//! The command line's promises end to end (docs/cli.md): fused outputs end where the input
//! ends, `trim` cuts every channel to its window, `doctor --strict` passes on kneelog's own
//! outputs, errors are said once, times are quoted as typed, one time origin, `-` is
//! standard output.

use std::path::{Path, PathBuf};
use std::process::Command;

use kneelog_mcap::{Filter, SessionReader};
use kneelog_schema::FusedFrames;
use kneelog_schema::prost::Message as _;
use kneelog_tests::{kneelog, kneelog_bin, kneelog_ok, record_sim, repo_root};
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
    record_sim(&raw, &["--protocol", "daily", "--duration", "90s"]);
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

#[test]
fn errors_are_said_once_and_times_as_typed() {
    let out = kneelog(&["info", "/nonexistent/kneelog-cli.mcap"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.matches("No such file or directory").count(), 1, "{err}");

    let raw = repo_root().join("samples/S1-45s.raw.mcap");
    let dir = tempfile::tempdir().expect("tempdir");
    let o = dir.path().join("t.mcap");
    let out = kneelog(&[
        "trim",
        s(&raw),
        "-o",
        s(&o),
        "--from",
        "20",
        "--to",
        "10.5s",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--from 20 s is after --to 10.5 s"), "{err}");
}

#[test]
fn export_counts_t_s_from_the_session_start_as_cat_does() {
    let raw = repo_root().join("samples/S1-45s.raw.mcap");
    let csv = kneelog_ok(&["export", s(&raw), "-o", "-"]);
    let start = times(&raw).first().expect("messages").1;
    assert!(csv.contains(&format!("# t0_ns: {start}\n")));
    let first_row = csv
        .lines()
        .filter(|l| !l.starts_with('#'))
        .nth(1)
        .expect("row");
    let cat = kneelog_ok(&["cat", "--topics", "/goniometer", "--to", "0.005", s(&raw)]);
    let cat_t = cat.split(' ').next().expect("time");
    assert_eq!(first_row.split(',').next(), Some(cat_t));
    assert_ne!(
        cat_t, "0.000000000",
        "the goniometer starts after the session"
    );
}

#[test]
fn dash_is_standard_output_and_never_a_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let raw = repo_root().join("samples/S1-45s.raw.mcap");
    let run = |args: &[&str]| {
        let out = Command::new(kneelog_bin())
            .args(args)
            .current_dir(d)
            .output()
            .expect("spawn");
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        out.stdout
    };
    let file = d.join("t.mcap");
    run(&["trim", s(&raw), "--to", "5", "-o", s(&file)]);
    let piped = run(&["trim", s(&raw), "--to", "5", "-o", "-"]);
    assert_eq!(piped, std::fs::read(&file).expect("read"));
    let csv = d.join("e.csv");
    run(&["export", s(&file), "-o", s(&csv)]);
    assert_eq!(
        run(&["export", s(&file), "-o", "-"]),
        std::fs::read(&csv).expect("read")
    );
    assert!(!d.join("-").exists(), "`-` is standard output, not a file");
    let leftovers: Vec<_> = std::fs::read_dir(d)
        .expect("dir")
        .flatten()
        .map(|e| e.file_name())
        .collect();
    assert_eq!(leftovers.len(), 2, "{leftovers:?}");
    let out = kneelog(&["trim", s(&raw), "-o", "-", "--json"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(out.stdout.is_empty());
}

#[test]
fn cat_csv_gives_one_row_per_fused_frame() {
    let csv = kneelog_ok(&[
        "cat",
        "--format",
        "csv",
        "--topics",
        "/fusion/frames",
        s(&repo_root().join("samples/S1-45s.fused.mcap")),
    ]);
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let t_col = header
        .iter()
        .position(|c| *c == "t_ns")
        .expect("t_ns column");
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 4500);
    assert!(!csv.contains('['), "no JSON arrays in cells");
    for r in &rows {
        assert_eq!(r.len(), header.len());
        assert_eq!(r[0], r[t_col], "log_time_ns is the frame's time");
    }
}

#[test]
fn version_names_the_commit() {
    let v = kneelog_ok(&["--version"]);
    let commit = v
        .trim()
        .strip_prefix(&format!("kneelog {} (commit ", env!("CARGO_PKG_VERSION")))
        .and_then(|r| r.strip_suffix(')'))
        .unwrap_or_else(|| panic!("{v}"));
    assert!(
        commit == "unknown"
            || (commit.len() == 12 && commit.chars().all(|c| c.is_ascii_hexdigit())),
        "{v}"
    );
}

#[test]
fn quiet_and_color_are_global_flags() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = repo_root().join("samples/S1-45s.raw.mcap");
    let o = dir.path().join("t.mcap");
    let loud = kneelog(&["trim", s(&raw), "--to", "2", "-o", s(&o)]);
    assert!(String::from_utf8_lossy(&loud.stderr).contains("wrote"));
    let quiet = kneelog(&["trim", s(&raw), "--to", "2", "-o", s(&o), "--quiet"]);
    assert!(quiet.status.success());
    assert!(
        quiet.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&quiet.stderr)
    );
    let red = "\x1b[1;31merror";
    let always = kneelog(&["--color", "always", "info", "/nonexistent/x.mcap"]);
    assert!(String::from_utf8_lossy(&always.stderr).contains(red));
    assert_eq!(always.status.code(), Some(1));
    for plain in [
        kneelog(&["--color=never", "info", "/nonexistent/x.mcap"]),
        // The helper sets NO_COLOR and pipes stderr: auto means no colour.
        kneelog(&["info", "/nonexistent/x.mcap"]),
    ] {
        assert!(!String::from_utf8_lossy(&plain.stderr).contains('\x1b'));
    }
    assert_eq!(
        kneelog(&["--color", "sometimes", "info", "x"])
            .status
            .code(),
        Some(2)
    );
}

#[test]
fn json_on_every_command_that_reports_results() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let json = |args: &[&str]| -> Value {
        serde_json::from_str(&kneelog_ok(args)).unwrap_or_else(|e| panic!("{args:?}: {e}"))
    };
    let raw = d.join("r.mcap");
    let rec = json(&[
        "record",
        "sim",
        "--duration",
        "20s",
        "-o",
        s(&raw),
        "--json",
    ]);
    assert_eq!(rec["duration_s"], 20.0);
    assert!(rec["messages"].as_u64().expect("messages") > 10_000);
    let fused = d.join("f.mcap");
    let fuse = json(&["fuse", s(&raw), "-o", s(&fused), "--json"]);
    assert_eq!(fuse["frames"], 2000);
    assert!(fuse["warnings"].is_array());
    let batch = json(&["fuse", s(&raw), "--out", s(&d.join("batch")), "--json"]);
    assert_eq!(batch["fused"], 1);
    assert_eq!(batch["files"][0]["status"], "fused");
    let csv = d.join("e.csv");
    let export = json(&["export", s(&fused), "-o", s(&csv), "--json"]);
    assert_eq!(export["rows"], 2000);
    assert_eq!(export["fused"], true);
    let html = d.join("r.html");
    let report = json(&["report", s(&fused), "-o", s(&html), "--json"]);
    let bytes = std::fs::metadata(&html).expect("html").len();
    assert_eq!(report["bytes"], bytes);
}

#[test]
fn completions_and_man_pages_come_from_the_parser() {
    let bash = kneelog_ok(&["completions", "bash"]);
    assert!(bash.contains("_kneelog()") && bash.contains("--static-window"));
    assert!(kneelog_ok(&["completions", "zsh"]).starts_with("#compdef kneelog"));
    assert!(kneelog_ok(&["completions", "fish"]).contains("complete -c kneelog"));
    let man = kneelog_ok(&["man"]);
    assert!(man.contains(".TH kneelog 1"), "{}", &man[..200]);
    assert!(man.contains("completions"));
    let fuse = kneelog_ok(&["man", "fuse"]);
    assert!(
        fuse.contains(".TH kneelog\\-fuse 1") || fuse.contains(".TH kneelog-fuse 1"),
        "{}",
        &fuse[..200]
    );
    assert!(fuse.contains("static\\-window"));
    assert!(kneelog_ok(&["man", "record", "sim"]).contains("protocol"));
    assert_eq!(kneelog(&["man", "nope"]).status.code(), Some(2));
    assert_eq!(kneelog(&["completions", "nosh"]).status.code(), Some(2));
}

#[test]
fn record_import_reports_json_and_record_udp_refuses_standard_output() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let x = repo_root().join("tests/data/xsens");
    let out = d.join("x.mcap");
    let v: Value = serde_json::from_str(&kneelog_ok(&[
        "record",
        "import",
        "xsens",
        "--thigh",
        s(&x.join("MT_012005D6_009-001_00B4227C.txt")),
        "--shank",
        s(&x.join("MT_012005D6_009-001_00B4227D.txt")),
        "--synth-goniometer",
        "-o",
        s(&out),
        "--json",
    ]))
    .expect("json");
    assert_eq!(v["output"], s(&out));
    assert!(v["samples"].as_u64().expect("samples") > 1000, "{v}");
    assert_eq!(v["goniometer_samples"], v["reference_angles"], "{v}");
    // The recorder writes straight into its output: `-` is refused, and no file `-` appears.
    let r = Command::new(kneelog_bin())
        .current_dir(d)
        .args(["record", "udp", "--bind", "127.0.0.1:0", "-o", "-"])
        .output()
        .expect("run kneelog");
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("standard output"));
    assert!(!d.join("-").exists());
}

#[test]
fn a_reader_that_closes_the_pipe_early_is_not_a_failure() {
    // The read end is closed before the command writes (it first reads and evaluates the
    // session), so its first write to stdout meets a closed pipe: `kneelog eval --json | head`.
    let sample = repo_root().join("samples/S1-45s.fused.mcap");
    for args in [
        vec!["eval", s(&sample), "--json"],
        vec!["eval", s(&sample)],
        vec!["info", s(&sample), "--json"],
    ] {
        let mut child = Command::new(kneelog_bin())
            .args(&args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("spawn kneelog");
        drop(child.stdout.take());
        let out = child.wait_with_output().expect("wait");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
        assert!(out.status.success(), "{args:?}: {:?} {err}", out.status);
    }
}
