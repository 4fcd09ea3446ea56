//! End-to-end: `kneelog view FILE --save OUT.rrd` on a session written here, raw and with
//! fused channels; the .rrd is checked with `rerun rrd verify` (rerun-sdk 0.36.3) when
//! installed (PATH or tests/.venv-rerun/bin/rerun), skipped with a note otherwise.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use kneelog_mcap::{SessionWriter, WriterOptions, topics};
use kneelog_schema::{
    Acceleration, GoniometerSample, KneeAngle, SessionEvent, session_event, timestamp_from_ns,
};
use kneelog_tests::{kneelog, repo_root, rerun_cli};

/// Writes a 20 s, 100 Hz session: flexions 0-60 deg, consistent accelerations, events, and
/// (when `fused`) a /fusion/theta_hy channel.
fn write_session(path: &Path, fused: bool) {
    let mut w = SessionWriter::create(path, WriterOptions::default()).expect("test setup");
    let mut meta = BTreeMap::new();
    meta.insert("subject".to_owned(), "e2e".to_owned());
    meta.insert("height_m".to_owned(), "1.80".to_owned());
    w.write_metadata("kneelog.session", &meta)
        .expect("test setup");
    let t0 = 1_700_000_000_000_000_000_u64;
    for i in 0..2000_u64 {
        let t = t0 + i * 10_000_000;
        let s = i as f64 * 0.01;
        let theta = 30.0 - 30.0 * (std::f64::consts::PI * s).cos();
        let th = theta.to_radians();
        let ts = Some(timestamp_from_ns(t));
        w.write(
            topics::GONIOMETER,
            t,
            &GoniometerSample {
                timestamp: ts,
                delta_r: theta / 0.9,
                ..Default::default()
            },
        )
        .expect("test setup");
        w.write(
            topics::THIGH_ACCEL,
            t,
            &Acceleration {
                timestamp: ts,
                x: 9.81,
                y: 0.0,
                z: 0.0,
                sequence: i,
            },
        )
        .expect("test setup");
        w.write(
            topics::SHANK_ACCEL,
            t,
            &Acceleration {
                timestamp: ts,
                x: 9.81 * th.cos(),
                y: -9.81 * th.sin(),
                z: 0.0,
                sequence: i,
            },
        )
        .expect("test setup");
        if fused {
            w.write(
                topics::FUSION_THETA_HY,
                t,
                &KneeAngle {
                    timestamp: ts,
                    degrees: theta,
                    valid: true,
                },
            )
            .expect("test setup");
        }
    }
    for (s, kind, label) in [
        (2.0, session_event::Kind::Begin, "trial:bend"),
        (12.0, session_event::Kind::End, "trial:bend"),
    ] {
        let t = t0 + (s * 1e9) as u64;
        w.write(
            topics::EVENTS,
            t,
            &SessionEvent {
                timestamp: Some(timestamp_from_ns(t)),
                kind: kind as i32,
                label: label.to_owned(),
                detail: String::new(),
            },
        )
        .expect("test setup");
    }
    w.finish().expect("test setup");
}

fn view_available() -> bool {
    let out = kneelog(&["view", "--help"]);
    if !out.status.success() {
        println!("note: this kneelog binary has no `view` subcommand yet: skipped");
        return false;
    }
    true
}

fn verify(rrd: &Path) {
    let Some(cli) = rerun_cli() else {
        println!(
            "note: no `rerun` CLI (pip install rerun-sdk==0.36.3): skipped `rerun rrd verify`"
        );
        return;
    };
    let o = Command::new(cli)
        .args(["rrd", "verify"])
        .arg(rrd)
        .env("RERUN_ANALYTICS", "0")
        .output()
        .expect("test setup");
    assert!(
        o.status.success(),
        "rrd verify: {}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn view_saves_raw_and_fused_sessions() {
    if !view_available() {
        return;
    }
    let dir = tempfile::tempdir().expect("test setup");
    for fused in [false, true] {
        let mcap = dir.path().join(format!("s{fused}.mcap"));
        write_session(&mcap, fused);
        for layout in ["clinician", "alignment"] {
            let rrd = dir.path().join(format!("s{fused}-{layout}.rrd"));
            let out = kneelog(&[
                "view",
                mcap.to_str().expect("test setup"),
                "--save",
                rrd.to_str().expect("test setup"),
                "--layout",
                layout,
                "--trial",
                "bend",
            ]);
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(out.status.success(), "{err}");
            assert!(err.contains("rows on"), "{err}");
            assert!(std::fs::metadata(&rrd).expect("test setup").len() > 10_000);
            verify(&rrd);
        }
    }
}

#[test]
fn view_reports_bad_trials_and_windows() {
    if !view_available() {
        return;
    }
    let dir = tempfile::tempdir().expect("test setup");
    let mcap = dir.path().join("s.mcap");
    write_session(&mcap, false);
    let rrd = dir.path().join("x.rrd");
    let out = kneelog(&[
        "view",
        mcap.to_str().expect("test setup"),
        "--save",
        rrd.to_str().expect("test setup"),
        "--trial",
        "nope",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("bend"),
        "lists the trials"
    );
    let out = kneelog(&[
        "view",
        mcap.to_str().expect("test setup"),
        "--save",
        rrd.to_str().expect("test setup"),
        "--from",
        "9",
        "--to",
        "3",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let out = kneelog(&[
        "view",
        dir.path()
            .join("missing.mcap")
            .to_str()
            .expect("test setup"),
        "--save",
        rrd.to_str().expect("test setup"),
    ]);
    assert_eq!(out.status.code(), Some(1));
}

/// The gait-cycle plot of the clinician layout, in the saved .rrd: the real Xsens walk
/// (tests/data/xsens, right leg: a fused session without trials is one bout) imported,
/// fused and viewed; `rerun rrd print` must list the cycle entities.
#[test]
fn view_saves_the_gait_cycles_of_a_walk() {
    if !view_available() {
        return;
    }
    let Some(cli) = rerun_cli() else {
        println!("note: no `rerun` CLI (pip install rerun-sdk==0.36.3): gait entities not checked");
        return;
    };
    let dir = tempfile::tempdir().expect("test setup");
    let x = repo_root().join("tests/data/xsens");
    let (raw, fused, rrd) = (
        dir.path().join("r.raw.mcap"),
        dir.path().join("r.fused.mcap"),
        dir.path().join("r.rrd"),
    );
    let s = |p: &Path| p.to_str().expect("test setup").to_owned();
    for args in [
        vec![
            "record".to_owned(),
            "import".into(),
            "xsens".into(),
            "--thigh".into(),
            s(&x.join("MT_012005D6_009-001_00B4227C.txt")),
            "--shank".into(),
            s(&x.join("MT_012005D6_009-001_00B4227D.txt")),
            "--synth-goniometer".into(),
            "-o".into(),
            s(&raw),
        ],
        vec!["fuse".into(), s(&raw), "-o".into(), s(&fused)],
        vec!["view".into(), s(&fused), "--save".into(), s(&rrd)],
    ] {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = kneelog(&args);
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    verify(&rrd);
    let o = Command::new(cli)
        .args(["rrd", "print"])
        .arg(&rrd)
        .env("RERUN_ANALYTICS", "0")
        .output()
        .expect("test setup");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    for entity in [
        "/gait/session/fused/mean ",
        "/gait/session/fused/strides ",
        "/gait/session/goniometer/mean ",
        "/gait/session/reference/mean ",
        "/gait/session/normative ",
        "/gait/normative_source ",
    ] {
        assert!(
            text.lines()
                .any(|l| l.starts_with("Chunk(") && l.contains(&format!("- {entity}"))),
            "{entity} not in the .rrd"
        );
    }
}
