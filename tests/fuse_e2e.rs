//! End to end: simulate, fuse, re-fuse and evaluate through the `kneelog` binary.

use std::path::Path;

use kneelog_tests::{arg as p, eval_json, kneelog, kneelog_ok, record_sim};

fn sim(subject: u32, out: &Path) {
    record_sim(out, &["--subject", &subject.to_string()]);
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
    // The second run through the page cache (the first writes with O_DIRECT where the
    // temporary directory's file system allows it): the same bytes either way.
    let out = std::process::Command::new(kneelog_tests::kneelog_bin())
        .args(["fuse", p(&raw), "-o", p(&b)])
        .env("KNEELOG_NO_DIRECT_IO", "1")
        .output()
        .expect("spawn kneelog");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (ab, bb) = (std::fs::read(&a).expect("a"), std::fs::read(&b).expect("b"));
    assert!(ab == bb, "two fuse runs differ");
    // Over an existing, longer file (truncated first).
    std::fs::write(&b, vec![7u8; ab.len() + 12345]).expect("junk");
    kneelog_ok(&["fuse", p(&raw), "-o", p(&b)]);
    assert!(
        std::fs::read(&b).expect("b") == ab,
        "fusing over a longer file differs"
    );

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
        .filter(|(t, _)| t.starts_with("/fusion/"))
        .map(|(t, _)| t)
        .collect::<Vec<_>>();
    // theta_hy per frame, the columnar frames, the alignment and the health windows (a
    // session with its operator's windows has no /fusion/events), and the channels other
    // tools draw: JointState angles and filter, the log, the leg's transforms and model.
    assert_eq!(
        derived,
        [
            "/fusion/alignment",
            "/fusion/angles",
            "/fusion/filter",
            "/fusion/frames",
            "/fusion/log",
            "/fusion/misalignment",
            "/fusion/model/reference_shank",
            "/fusion/model/reference_thigh",
            "/fusion/model/shank",
            "/fusion/model/thigh",
            "/fusion/scene",
            "/fusion/tf",
            "/fusion/tf_static",
            "/fusion/theta_hy"
        ],
        "derived channels"
    );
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
    let v: serde_json::Value = eval_json(&paper);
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
fn alignment_failure_degrades_to_the_goniometer_or_exits_3_with_strict() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("s1.raw.mcap");
    let out = dir.path().join("s1.fused.mcap");
    sim(1, &raw);
    // The fast-flexion trial is anything but static.
    let info: serde_json::Value =
        serde_json::from_str(&kneelog_ok(&["info", "--json", p(&raw)])).expect("json");
    assert!(info["message_count"].as_u64().unwrap_or(0) > 0);

    // By default: a result, flagged, with the accelerometers left out.
    let r = kneelog(&["fuse", p(&raw), "-o", p(&out), "--static-window", "60..200"]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(r.status.success(), "{err}");
    assert!(
        err.contains("warning") && err.contains("not static"),
        "{err}"
    );
    let reader = kneelog_mcap::SessionReader::open(&out).expect("open");
    let m = reader
        .metadata_record("kneelog.fusion")
        .expect("metadata")
        .expect("kneelog.fusion");
    assert_eq!(m["quality"], "goniometer_only");
    assert!(m["warnings"].contains("not static"), "{}", m["warnings"]);
    let events: Vec<_> = fusion_events(&out)
        .into_iter()
        .filter(|(_, e)| e.label == "fusion_warning")
        .collect();
    assert_eq!(events.len(), 1, "{events:?}");
    // Never worse than the goniometer it is left with; eval and report say what is weak.
    let v: serde_json::Value = eval_json(&out);
    assert_eq!(v["sessions"][0]["quality"], "goniometer_only");
    assert!(
        v["sessions"][0]["warnings"][0]
            .as_str()
            .is_some_and(|w| w.contains("not static")),
        "{}",
        v["sessions"][0]
    );
    assert!(kneelog_ok(&["eval", p(&out)]).contains("fused with quality goniometer_only"));
    let html = dir.path().join("r.html");
    kneelog_ok(&["report", p(&out), "-o", p(&html)]);
    let page = std::fs::read_to_string(&html).expect("report");
    assert!(
        page.contains("flagged this fusion <b>goniometer_only</b>"),
        "report has no warning"
    );
    for t in v["trials"].as_array().expect("trials") {
        let (hy, g) = (
            t["rmse"]["hy"].as_f64().expect("hy"),
            t["rmse"]["g"].as_f64().expect("g"),
        );
        assert!(hy <= g + 0.1, "{}: hy {hy} vs g {g}", t["name"]);
    }

    // --strict: today's refusal.
    let r = kneelog(&[
        "fuse",
        p(&raw),
        "-o",
        p(&out),
        "--static-window",
        "60..200",
        "--strict",
    ]);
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

#[test]
fn without_events_fuse_finds_the_windows_itself() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("s1.raw.mcap");
    let bare = dir.path().join("s1.noevents.mcap");
    let with = dir.path().join("with.fused.mcap");
    let auto = dir.path().join("auto.fused.mcap");
    sim(1, &raw);
    // The same recording without the operator's marks: every channel but /events.
    {
        let r = kneelog_mcap::SessionReader::open(&raw).expect("open");
        let mut w = kneelog_mcap::SessionWriter::create(&bare, Default::default()).expect("w");
        for (name, fields) in r.metadata().expect("metadata") {
            w.write_metadata(&name, &fields).expect("meta");
        }
        for m in r.messages(&kneelog_mcap::Filter::default()).expect("iter") {
            let m = m.expect("message");
            if m.channel.topic != kneelog_mcap::topics::EVENTS {
                w.write_raw(&m.channel, m.log_time_ns, m.publish_time_ns, &m.data)
                    .expect("copy");
            }
        }
        w.finish().expect("finish");
    }
    kneelog_ok(&["fuse", p(&raw), "-o", p(&with)]);
    kneelog_ok(&["fuse", p(&bare), "-o", p(&auto)]);

    let r = kneelog_mcap::SessionReader::open(&auto).expect("open");
    let fusion = r
        .metadata_record(kneelog_mcap::meta::FUSION)
        .expect("read")
        .expect("fusion record");
    assert_eq!(fusion["windows_source"], "detected");
    let marks: Vec<kneelog_schema::SessionEvent> =
        fusion_events(&auto).into_iter().map(|(_, e)| e).collect();
    assert_eq!(marks.len(), 1, "one auto_windows mark: {marks:?}");
    assert_eq!(marks[0].label, "auto_windows");
    assert!(marks[0].detail.contains("static"), "{}", marks[0].detail);
    // The detected windows are as good as the operator's: the angles agree closely.
    let hy = kneelog_mcap::topics::FUSION_THETA_HY;
    let (a, b) = (angles(&with, hy), angles(&auto, hy));
    assert_eq!(a.len(), b.len());
    let rms = (a
        .iter()
        .zip(&b)
        .map(|((ta, x), (tb, y))| {
            assert_eq!(ta, tb);
            (x - y).powi(2)
        })
        .sum::<f64>()
        / a.len() as f64)
        .sqrt();
    assert!(
        rms < 0.5,
        "auto windows change theta_hy by {rms:.3} deg RMS"
    );
    println!("theta_hy with detected vs operator windows: {rms:.4} deg RMS");
}

/// Real Xsens MTw walking (right leg, tests/data/xsens) with a synthetic goniometer: both
/// methods against the orientation-derived reference. There are no calibration flexions in
/// this trial, so the alignment uses the first second (the N-pose) and Eq. 6 over the walk,
/// with the residual limit raised (docs/fusion.md, "Real data").
#[test]
fn real_xsens_walking_both_methods_against_the_reference() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = kneelog_tests::repo_root().join("tests/data/xsens");
    let raw = dir.path().join("right.raw.mcap");
    kneelog_ok(&[
        "record",
        "import",
        "xsens",
        "--thigh",
        p(&data.join("MT_012005D6_009-001_00B4227C.txt")),
        "--shank",
        p(&data.join("MT_012005D6_009-001_00B4227D.txt")),
        "--synth-goniometer",
        "--side",
        "right",
        "-o",
        p(&raw),
    ]);
    let params = dir.path().join("walk.toml");
    std::fs::write(&params, "[alignment]\nmax_residual_rms_mps2 = 5.0\n").expect("params");
    let mut hy = Vec::new();
    let mut g = None;
    for method in ["kneelog", "tognetti2015"] {
        let out = dir.path().join(format!("right.{method}.mcap"));
        kneelog_ok(&[
            "fuse",
            p(&raw),
            "-o",
            p(&out),
            "--method",
            method,
            "--static-window",
            "0..1",
            "--flexion-window",
            "1..24",
            "--params",
            p(&params),
        ]);
        let json: serde_json::Value = eval_json(&out);
        let t = &json["trials"][0];
        assert_eq!(t["name"], "whole_session");
        hy.push(t["rmse"]["hy"].as_f64().expect("hy"));
        g = t["rmse"]["g"].as_f64();
    }
    let g = g.expect("g");
    println!(
        "xsens right: hy kneelog {:.2}, tognetti2015 {:.2}, g {g:.2}",
        hy[0], hy[1]
    );
    // Measured 1.94 / 3.71 / 3.50 deg: the kneelog method improves on the goniometer alone
    // on real walking, the paper's filter does not.
    assert!(hy[0] < g, "kneelog {:.2} !< goniometer {g:.2}", hy[0]);
    assert!(
        hy[0] < hy[1],
        "kneelog {:.2} !< tognetti2015 {:.2}",
        hy[0],
        hy[1]
    );
    assert!(hy[0] < 2.5, "kneelog {:.2} deg on real walking", hy[0]);
}

/// The `/fusion/events` of a fused session with their log times.
fn fusion_events(path: &Path) -> Vec<(u64, kneelog_schema::SessionEvent)> {
    use kneelog_schema::prost::Message as _;
    let r = kneelog_mcap::SessionReader::open(path).expect("open");
    r.messages(&kneelog_mcap::Filter::topics([
        kneelog_mcap::topics::FUSION_EVENTS,
    ]))
    .expect("iter")
    .map(|m| {
        let m = m.expect("message");
        let e = kneelog_schema::SessionEvent::decode(m.data.as_slice()).expect("decodes");
        (m.log_time_ns, e)
    })
    .collect()
}

/// `(t_ns, degrees)` of a KneeAngle channel, valid values only.
fn angles(path: &Path, topic: &str) -> std::collections::BTreeMap<u64, f64> {
    use kneelog_schema::prost::Message as _;
    let r = kneelog_mcap::SessionReader::open(path).expect("open");
    r.messages(&kneelog_mcap::Filter::topics([topic]))
        .expect("iter")
        .filter_map(|m| {
            let m = m.expect("message");
            let a = kneelog_schema::KneeAngle::decode(m.data.as_slice()).expect("decodes");
            a.valid.then_some((m.log_time_ns, a.degrees))
        })
        .collect()
}

#[test]
fn a_slipped_sensor_is_realigned_and_the_event_logged() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("slip.raw.mcap");
    let fused = dir.path().join("slip.fused.mcap");
    let frozen = dir.path().join("slip.frozen.mcap");
    let no_realign = dir.path().join("no-realign.toml");
    // Nothing watching for slips: no re-alignment, no slip latch, no prior check (each of
    // the latter two alone keeps the slip out of the angle).
    std::fs::write(
        &no_realign,
        "[realign]\nenabled = false\n[kneelog.guard]\nslip_latch = false\nprior_sigma = 0.0\n",
    )
    .expect("params");
    record_sim(
        &raw,
        &[
            "--protocol",
            "daily",
            "--subject",
            "1",
            "--seed",
            "7",
            "--duration",
            "1600s",
            "--slip",
            "thigh:0,12,9@600",
        ],
    );
    kneelog_ok(&["fuse", p(&raw), "-o", p(&fused)]);
    kneelog_ok(&[
        "fuse",
        p(&raw),
        "-o",
        p(&frozen),
        "--params",
        p(&no_realign),
    ]);

    let r = kneelog_mcap::SessionReader::open(&fused).expect("open");
    let t0 = r.info().expect("info").start_ns.expect("start");
    let marks: Vec<(u64, kneelog_schema::SessionEvent)> = fusion_events(&fused)
        .into_iter()
        .filter(|(_, e)| e.label == "realignment")
        .collect();
    assert!(!marks.is_empty(), "no realignment event");
    let (t_re, first) = &marks[0];
    assert!(*t_re > t0 + 600_000_000_000, "re-aligned before the slip");
    assert!(first.detail.starts_with("thigh"), "{}", first.detail);

    // After the re-alignment (plus a minute to settle) the error returns to its pre-slip
    // level; without it the slip stays in the angle.
    let truth = angles(&raw, kneelog_mcap::topics::TRUTH_KNEE_ANGLE);
    let rmse = |f: &Path, from: u64, to: u64| {
        let hy = angles(f, kneelog_mcap::topics::FUSION_THETA_HY);
        let e: Vec<f64> = hy
            .range(from..to)
            .filter_map(|(t, v)| truth.get(t).map(|x| (v - x).powi(2)))
            .collect();
        assert!(e.len() > 1000, "too few frames");
        (e.iter().sum::<f64>() / e.len() as f64).sqrt()
    };
    let before = rmse(&fused, t0 + 60_000_000_000, t0 + 600_000_000_000);
    let after = rmse(&fused, t_re + 60_000_000_000, u64::MAX);
    let stuck = rmse(&frozen, t_re + 60_000_000_000, u64::MAX);
    println!("slip: before {before:.2}, after re-alignment {after:.2}, without {stuck:.2} deg");
    assert!(
        after < before + 1.0,
        "after {after:.2} vs before {before:.2}"
    );
    assert!(
        stuck > after + 3.0,
        "without re-alignment {stuck:.2} vs {after:.2}"
    );
}

/// Real Xsens walking (no calibration windows, no event marks) with default `fuse`: no
/// windows or parameters given, it fuses unattended, says what is weak, and the fused angle
/// is well below the goniometer's error on both legs (the left leg's files are read from
/// ../shared/data when present: they are not in tests/data).
#[test]
fn real_xsens_walking_fuses_unattended_with_defaults() {
    let dir = tempfile::tempdir().expect("tempdir");
    let root = kneelog_tests::repo_root();
    let shared = root.join("../shared/data/xsens-mtw-walking");
    let right = root.join("tests/data/xsens");
    let mut legs = vec![(
        "right",
        right.join("MT_012005D6_009-001_00B4227C.txt"),
        right.join("MT_012005D6_009-001_00B4227D.txt"),
    )];
    if shared.is_dir() {
        legs.push((
            "left",
            shared.join("MT_012005D6_009-001_00B421EE.txt"),
            shared.join("MT_012005D6_009-001_00B421ED.txt"),
        ));
    } else {
        println!("left leg skipped: {} is absent", shared.display());
    }
    for (side, thigh, shank) in legs {
        let raw = dir.path().join(format!("{side}.raw.mcap"));
        let out = dir.path().join(format!("{side}.fused.mcap"));
        kneelog_ok(&[
            "record",
            "import",
            "xsens",
            "--thigh",
            p(&thigh),
            "--shank",
            p(&shank),
            "--synth-goniometer",
            "--side",
            side,
            "-o",
            p(&raw),
        ]);
        let r = kneelog(&["fuse", p(&raw), "-o", p(&out)]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(r.status.success(), "{side}: {err}");
        assert!(err.contains("no calibration windows"), "{side}: {err}");
        let m = kneelog_mcap::SessionReader::open(&out)
            .expect("open")
            .metadata_record("kneelog.fusion")
            .expect("metadata")
            .expect("kneelog.fusion");
        assert_eq!(m["quality"], "degraded", "{side}");
        let json: serde_json::Value = eval_json(&out);
        let t = &json["trials"][0];
        let hy = t["rmse"]["hy"].as_f64().expect("hy");
        let g = t["rmse"]["g"].as_f64().expect("g");
        println!("xsens {side}, default fuse: hy {hy:.2}, g {g:.2}");
        // Measured 1.81 / 3.50 (right) and 1.51 / 3.54 (left).
        assert!(hy <= 0.6 * g, "{side}: hy {hy:.2} vs g {g:.2}");
    }
}

/// Sensors strapped mid-segment (15-25 cm from the joint line) and no calibration at all:
/// default `fuse` runs unattended and beats the goniometer in every trial, with the pocket
/// gyros and without them (`gyro_rate = false`, the paper's hardware).
#[test]
fn mid_segment_sensors_without_calibration_fuse_with_defaults() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("s4.raw.mcap");
    record_sim(
        &raw,
        &[
            "--subject",
            "4",
            "--placement",
            "mid-segment",
            "--no-calibration",
        ],
    );
    let no_gyro = dir.path().join("nogyro.toml");
    std::fs::write(&no_gyro, "[kneelog]\ngyro_rate = false\n").expect("params");
    for extra in [vec![], vec!["--params", p(&no_gyro)]] {
        let out = dir.path().join("s4.fused.mcap");
        let mut args = vec!["fuse", p(&raw), "-o", p(&out)];
        args.extend(extra.iter().copied());
        kneelog_ok(&args);
        let v: serde_json::Value = eval_json(&out);
        let trials = v["trials"].as_array().expect("trials");
        assert_eq!(trials.len(), 6);
        let (mut shy, mut sg) = (0.0, 0.0);
        for t in trials {
            let hy = t["rmse"]["hy"].as_f64().expect("hy");
            let g = t["rmse"]["g"].as_f64().expect("g");
            assert!(hy < g, "{extra:?} {}: hy {hy:.2} vs g {g:.2}", t["name"]);
            shy += hy;
            sg += g;
        }
        // Measured 1.04 / 4.92 with the gyros, 2.01 / 4.92 without.
        assert!(shy <= 0.6 * sg, "{extra:?}: mean hy {shy} vs g {sg}");
    }
}

/// Timed Up and Go starting seated, no calibration, sensors mid-segment: default `fuse`
/// runs unattended and beats the goniometer in each of the nine parts.
#[test]
fn tug_from_seated_without_calibration_fuses_with_defaults() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("tug.raw.mcap");
    let out = dir.path().join("tug.fused.mcap");
    record_sim(
        &raw,
        &[
            "--protocol",
            "tug",
            "--subject",
            "2",
            "--placement",
            "mid-segment",
            "--no-calibration",
        ],
    );
    kneelog_ok(&["fuse", p(&raw), "-o", p(&out)]);
    let v: serde_json::Value = eval_json(&out);
    let trials = v["trials"].as_array().expect("trials");
    assert_eq!(trials.len(), 9);
    let (mut shy, mut sg) = (0.0, 0.0);
    for t in trials {
        let hy = t["rmse"]["hy"].as_f64().expect("hy");
        let g = t["rmse"]["g"].as_f64().expect("g");
        assert!(hy < g, "{}: hy {hy:.2} vs g {g:.2}", t["name"]);
        shy += hy;
        sg += g;
    }
    // Measured 0.74 / 3.30.
    assert!(shy <= 0.6 * sg, "mean hy {shy} vs g {sg}");
}

/// Timed Up and Go of subject 3 (band, no calibration): the knee is straight only between
/// rising and walking off, so the static pose must be a short quiet stretch there (a 1 s
/// one took in the end of the rise, the knee still flexed by ~2 deg, and the third rise
/// fused worse than the goniometer: 2.74 vs 2.60 deg). Every part beats the goniometer.
#[test]
fn tug_without_a_stand_takes_the_straight_knee_between_rise_and_walk() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("tug3.raw.mcap");
    let out = dir.path().join("tug3.fused.mcap");
    record_sim(
        &raw,
        &[
            "--protocol",
            "tug",
            "--subject",
            "3",
            "--placement",
            "band",
            "--no-calibration",
        ],
    );
    kneelog_ok(&["fuse", p(&raw), "-o", p(&out)]);
    let v: serde_json::Value = eval_json(&out);
    let trials = v["trials"].as_array().expect("trials");
    assert_eq!(trials.len(), 9);
    for t in trials {
        let hy = t["rmse"]["hy"].as_f64().expect("hy");
        let g = t["rmse"]["g"].as_f64().expect("g");
        // Measured: worst margin tug3_stand_up 2.26 vs 2.60.
        assert!(hy < g, "{}: hy {hy:.2} vs g {g:.2}", t["name"]);
    }
}
