//! End to end: simulate, fuse, re-fuse and evaluate through the `kneelog` binary.

use std::path::Path;

use kneelog_tests::{kneelog, kneelog_ok};

fn sim(subject: u32, out: &Path) {
    kneelog_ok(&[
        "record",
        "sim",
        "--subject",
        &subject.to_string(),
        "-o",
        out.to_str().expect("utf-8 path"),
    ]);
}

fn p(path: &Path) -> &str {
    path.to_str().expect("utf-8 path")
}

#[test]
fn fuse_is_byte_identical_and_refusing_replaces_derived_channels() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("s3.raw.mcap");
    let a = dir.path().join("a.fused.mcap");
    let b = dir.path().join("b.fused.mcap");
    let c = dir.path().join("c.refused.mcap");
    sim(3, &raw);
    kneelog_ok(&["fuse", p(&raw), "-o", p(&a)]);
    kneelog_ok(&["fuse", p(&raw), "-o", p(&b)]);
    let (ab, bb) = (std::fs::read(&a).expect("a"), std::fs::read(&b).expect("b"));
    assert!(ab == bb, "two fuse runs differ");

    // Fusing the fused file: same channels and counts, not doubled.
    kneelog_ok(&["fuse", p(&a), "-o", p(&c)]);
    let info = |f: &Path| -> serde_json::Value {
        serde_json::from_str(&kneelog_ok(&["info", "--json", p(f)])).expect("info json")
    };
    let counts = |v: &serde_json::Value| -> Vec<(String, u64)> {
        let mut c: Vec<(String, u64)> = v["channels"]
            .as_array()
            .expect("channels")
            .iter()
            .map(|ch| {
                (
                    ch["topic"].as_str().expect("topic").to_string(),
                    ch["message_count"].as_u64().expect("count"),
                )
            })
            .collect();
        c.sort();
        c
    };
    let (ia, ic, iraw) = (info(&a), info(&c), info(&raw));
    assert_eq!(counts(&ia), counts(&ic), "re-fusing changed the channels");
    let derived = counts(&ia)
        .into_iter()
        .filter(|(t, _)| t.starts_with("/fusion/") || t == "/reference/theta_r")
        .count();
    assert!(derived >= 8, "expected the derived channels, got {derived}");
    // Every raw channel is copied with its count.
    for (topic, n) in counts(&iraw) {
        assert!(
            counts(&ia).contains(&(topic.clone(), n)),
            "{topic} not copied unchanged"
        );
    }
}

#[test]
fn the_papers_method_runs_and_is_recorded_in_the_metadata() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("s2.raw.mcap");
    let paper = dir.path().join("s2.paper.mcap");
    sim(2, &raw);
    kneelog_ok(&["fuse", "--method", "tognetti2015", p(&raw), "-o", p(&paper)]);
    let v: serde_json::Value =
        serde_json::from_str(&kneelog_ok(&["eval", "--json", p(&paper)])).expect("json");
    assert_eq!(v["sessions"][0]["method"], "tognetti2015");
    // The paper's filter beats the nominal goniometer over the trials on average (S2's
    // goniometer is nearly right, 2.5 deg in the fastest walk, where the paper's filter is
    // pulled by walking accelerations: docs/fusion.md, "Results").
    let trials = v["trials"].as_array().expect("trials");
    assert_eq!(trials.len(), 6);
    let mean = |k: &str| {
        trials
            .iter()
            .map(|t| t["rmse"][k].as_f64().expect("figure"))
            .sum::<f64>()
            / trials.len() as f64
    };
    assert!(
        mean("hy") < mean("g"),
        "hy {} !< g {}",
        mean("hy"),
        mean("g")
    );
    let bad = kneelog(&["fuse", "--method", "magic", p(&raw), "-o", p(&paper)]);
    assert_eq!(bad.status.code(), Some(2));
}

#[test]
fn alignment_failure_names_the_check_and_exits_3() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("s1.raw.mcap");
    let out = dir.path().join("s1.fused.mcap");
    sim(1, &raw);
    // The fast-flexion trial is anything but static.
    let info: serde_json::Value =
        serde_json::from_str(&kneelog_ok(&["info", "--json", p(&raw)])).expect("json");
    assert!(info["message_count"].as_u64().unwrap_or(0) > 0);
    let r = kneelog(&["fuse", p(&raw), "-o", p(&out), "--static-window", "60..200"]);
    assert_eq!(
        r.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&r.stderr)
    );
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(
        err.contains("static"),
        "message does not name the check: {err}"
    );
    assert!(
        err.contains("--static-window"),
        "message gives no way out: {err}"
    );
}
