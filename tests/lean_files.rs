//! Files written without message indexes (`--no-message-indexes`) and at other zstd levels:
//! the command line reads, fuses, trims and reports them as it does the default files, and
//! `rerun mcap convert` imports them to the same recording (when KNEELOG_RERUN_CLI, or
//! tests/.venv-rerun, or a `rerun` on PATH is there; "skipped" otherwise).

use std::path::{Path, PathBuf};
use std::process::Command;

use kneelog_tests::{kneelog, kneelog_ok, rerun_cli};
use serde_json::Value;

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

fn record(dir: &Path, name: &str, extra: &[&str]) -> PathBuf {
    let p = dir.join(name);
    let mut args = vec!["record", "sim", "-o", s(&p)];
    if !extra.contains(&"--duration") {
        args.extend_from_slice(&["--duration", "12s"]);
    }
    args.extend_from_slice(extra);
    kneelog_ok(&args);
    p
}

fn info(p: &Path) -> Value {
    serde_json::from_str(&kneelog_ok(&["info", "--json", s(p)])).expect("info JSON")
}

fn u(v: &Value) -> u64 {
    v.as_u64().expect("integer")
}

fn cat(p: &Path, extra: &[&str]) -> String {
    let mut args = vec!["cat", "--format", "ndjson", s(p)];
    args.extend_from_slice(extra);
    kneelog_ok(&args)
}

#[test]
fn the_cli_reads_fuses_and_trims_files_without_message_indexes() {
    let d = tempfile::tempdir().expect("tmp");
    let with = record(d.path(), "with.mcap", &[]);
    let lean = record(d.path(), "lean.mcap", &["--no-message-indexes"]);
    let (iw, il) = (info(&with), info(&lean));
    assert_eq!(iw["message_count"], il["message_count"]);
    let msgs = u(&iw["message_count"]);
    let index = u(&iw["message_index_bytes"]);
    assert_eq!(u(&il["message_index_bytes"]), 0);
    // Message Index records are 15 bytes per (chunk, channel) plus 16 per message; the
    // summary's chunk indexes also lose their 10-byte map entry per (chunk, channel).
    let pairs = (index - 16 * msgs) / 15;
    assert_eq!((index - 16 * msgs) % 15, 0);
    assert_eq!(
        u(&iw["file_size"]) - u(&il["file_size"]),
        index + 10 * pairs,
        "the files differ by their message indexes only"
    );
    for c in il["channels"].as_array().expect("channels") {
        assert_eq!(u(&c["message_index_bytes"]), 0);
        assert!(c["bytes_per_message"].as_f64().expect("bytes") > 0.0, "{c}");
    }
    let text = kneelog_ok(&["info", s(&lean)]);
    assert!(text.contains("message indexes 0 bytes"), "{text}");
    assert!(text.contains("B/msg"), "{text}");

    // Reads: everything, a topic, a window, a topic in a window, an absent topic.
    for extra in [
        &[][..],
        &["--topics", "/goniometer"],
        &["--from", "3.5", "--to", "7.25"],
        &[
            "--topics",
            "/thigh/accel,/events",
            "--from",
            "1",
            "--to",
            "2",
        ],
        &["--topics", "/nope"],
    ] {
        assert_eq!(cat(&lean, extra), cat(&with, extra), "cat {extra:?}");
    }
    assert_eq!(kneelog(&["doctor", s(&lean)]).status.code(), Some(0));

    // fuse: the same derived messages from either input; the output keeps its indexes
    // unless told not to.
    let fw = d.path().join("with.fused.mcap");
    let fl = d.path().join("lean.fused.mcap");
    let fll = d.path().join("lean-lean.fused.mcap");
    kneelog_ok(&["fuse", s(&with), "-o", s(&fw)]);
    kneelog_ok(&["fuse", s(&lean), "-o", s(&fl)]);
    kneelog_ok(&["fuse", s(&lean), "--no-message-indexes", "-o", s(&fll)]);
    assert_eq!(cat(&fl, &[]), cat(&fw, &[]));
    assert_eq!(
        cat(&fll, &["--topics", "/fusion/frames"]),
        cat(&fw, &["--topics", "/fusion/frames"])
    );
    assert_eq!(
        u(&info(&fl)["message_index_bytes"]),
        u(&info(&fw)["message_index_bytes"])
    );
    assert_eq!(u(&info(&fll)["message_index_bytes"]), 0);

    // trim without a window writes the indexes back (for readers that need them).
    let back = d.path().join("back.mcap");
    kneelog_ok(&["trim", s(&lean), "-o", s(&back)]);
    assert!(u(&info(&back)["message_index_bytes"]) > 16 * msgs);
    assert_eq!(cat(&back, &[]), cat(&with, &[]));
}

#[test]
fn zstd_level_changes_the_bytes_not_the_messages() {
    let d = tempfile::tempdir().expect("tmp");
    let dflt = record(d.path(), "default.mcap", &[]);
    let three = record(d.path(), "three.mcap", &["--zstd-level", "3"]);
    let fast = record(d.path(), "fast.mcap", &["--zstd-level", "-3"]);
    let high = record(d.path(), "high.mcap", &["--zstd-level", "14"]);
    // Recordings default to level 3.
    assert_eq!(
        std::fs::read(&dflt).expect("read"),
        std::fs::read(&three).expect("read")
    );
    let size = |p: &Path| std::fs::metadata(p).expect("size").len();
    assert!(size(&high) < size(&three) && size(&three) < size(&fast));
    assert_eq!(cat(&high, &[]), cat(&fast, &[]));
    let bad = kneelog(&[
        "record",
        "sim",
        "--zstd-level",
        "23",
        "-o",
        s(&d.path().join("x.mcap")),
    ]);
    assert_eq!(bad.status.code(), Some(2));
}

fn rerun_ok(cli: &Path, args: &[&str]) {
    let out = Command::new(cli).args(args).output().expect("run rerun");
    assert!(
        out.status.success(),
        "rerun {args:?} failed ({}):\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn rerun_mcap_convert_imports_a_file_without_message_indexes_like_one_with() {
    let Some(cli) = rerun_cli() else {
        println!(
            "skipped: set KNEELOG_RERUN_CLI (the rerun CLI, tests/python/requirements-rerun.txt)"
        );
        return;
    };
    let d = tempfile::tempdir().expect("tmp");
    let with = record(d.path(), "with.mcap", &[]);
    let lean = record(d.path(), "lean.mcap", &["--no-message-indexes"]);
    let short = record(d.path(), "short.mcap", &["--duration", "11s"]);
    let mut rrds = Vec::new();
    for f in [&with, &lean, &short] {
        let rrd = f.with_extension("rrd");
        // Fixed ids: the comparison below is of the data, not of random recording ids.
        rerun_ok(
            &cli,
            &[
                "mcap",
                "convert",
                s(f),
                "--recording-id",
                "r",
                "--application-id",
                "a",
                "-o",
                s(&rrd),
            ],
        );
        assert!(std::fs::metadata(&rrd).expect("rrd").len() > 100_000);
        rrds.push(rrd);
    }
    rerun_ok(
        &cli,
        &["rrd", "compare", "--unordered", s(&rrds[0]), s(&rrds[1])],
    );
    // The comparison can fail: a shorter session is another recording.
    let differs = Command::new(&cli)
        .args(["rrd", "compare", "--unordered", s(&rrds[0]), s(&rrds[2])])
        .output()
        .expect("run rerun");
    assert!(!differs.status.success());
}
