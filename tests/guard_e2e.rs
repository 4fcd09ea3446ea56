//! End to end: a wrong alignment (the calibration windows pointed at the wrong motion) must
//! not make the fused angle worse than the goniometer: the consistency guard of `--method
//! kneelog` stops trusting the accelerometers, `/fusion/frames` records its weight and
//! `eval` reads it back.

use std::path::Path;

use kneelog_tests::{arg as p, eval_json, kneelog_ok, record_sim, trials_vs_truth};

/// Per trial (name, hy, g, mean weight, fraction below 0.5) from `eval --json`.
fn trials(fused: &Path) -> Vec<(String, f64, f64, f64, f64)> {
    let v: serde_json::Value = eval_json(fused);
    v["trials"]
        .as_array()
        .expect("trials")
        .iter()
        .map(|t| {
            let f = |k: &str| t[k].as_f64().unwrap_or(f64::NAN);
            (
                t["name"].as_str().expect("name").to_string(),
                t["rmse"]["hy"].as_f64().expect("hy"),
                t["rmse"]["g"].as_f64().expect("g"),
                f("acc_weight_mean"),
                f("acc_weight_low_fraction"),
            )
        })
        .collect()
}

#[test]
fn a_wrong_alignment_falls_back_on_the_goniometer_and_the_weight_says_so() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("tug.raw.mcap");
    record_sim(&raw, &["--protocol", "tug", "--subject", "2"]);
    // Its own windows: the accelerometers are trusted.
    let good = dir.path().join("good.mcap");
    kneelog_ok(&["fuse", p(&raw), "-o", p(&good)]);
    for (name, hy, g, w, low) in trials(&good) {
        assert!(hy < g, "{name}: hy {hy:.2} vs g {g:.2}");
        assert!(
            w > 0.7 && low < 0.3,
            "{name}: weight {w:.2}, {low:.2} below 0.5"
        );
    }
    // The static window in a walk, the flexions over a stand and a sit: a wrong alignment.
    let args = |out: &Path| -> Vec<String> {
        [
            "fuse",
            p(&raw),
            "-o",
            p(out),
            "--static-window",
            "20..21",
            "--flexion-window",
            "40..60",
            "--force",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let bad = dir.path().join("bad.mcap");
    let a = args(&bad);
    kneelog_ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let t = trials(&bad);
    assert_eq!(t.len(), 9);
    for (name, hy, g, w, low) in &t {
        // Measured at most -0.01 (65 deg worse without the guard).
        assert!(*hy <= g + 0.1, "{name}: hy {hy:.2} vs g {g:.2}");
        assert!(
            *w < 0.1 && *low > 0.9,
            "{name}: weight {w:.2}, {low:.2} below 0.5"
        );
    }
    let text = kneelog_ok(&["eval", p(&bad)]);
    assert!(text.contains("acc weight (mean)"), "{text}");
    // The same without the guard: the case needs it.
    let params = dir.path().join("noguard.toml");
    std::fs::write(&params, "[kneelog.guard]\nenabled = false\n").expect("params");
    let off = dir.path().join("off.mcap");
    let mut a = args(&off);
    a.extend(["--params".to_string(), p(&params).to_string()]);
    kneelog_ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let worst = trials(&off)
        .iter()
        .map(|(_, hy, g, _, _)| hy - g)
        .fold(f64::MIN, f64::max);
    assert!(worst > 10.0, "unguarded worst hy - g {worst:.2}");
}

#[test]
fn a_sensor_turned_about_the_knee_axis_latches_and_the_angle_stays_with_the_goniometer() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("sport.raw.mcap");
    // The thigh sensor turns by 10 deg about the knee axis mid-session: the hinge model stays
    // consistent, the windowed figures let the filter take the step as a goniometer offset.
    record_sim(
        &raw,
        &[
            "--protocol",
            "sport",
            "--no-calibration",
            "--subject",
            "1",
            "--slip",
            "thigh:0,0,10@80",
        ],
    );
    let fused = dir.path().join("fused.mcap");
    kneelog_ok(&["fuse", p(&raw), "-o", p(&fused)]);
    let t = trials_vs_truth(&fused);
    assert_eq!(t.len(), 4);
    for (name, hy, g) in &t {
        assert!(*hy <= g + 0.1, "{name}: hy {hy:.2} vs g {g:.2}");
    }
    // Measured 2.39..2.50 vs 5.26..8.25: the latch keeps the pre-slip calibration, so every
    // trial keeps the fusion's gain.
    for (name, hy, g) in &t {
        assert!(*hy < 0.6 * g, "{name}: hy {hy:.2} vs g {g:.2}");
    }
    // Without the latch the step goes into the calibration (jumps 9.49 vs 5.26, running 10.42
    // vs 8.25) until the prior check returns the angle to the goniometer alone: the trials
    // after the slip lose the gain.
    let params = dir.path().join("nolatch.toml");
    std::fs::write(&params, "[kneelog.guard]\nslip_latch = false\n").expect("params");
    let off = dir.path().join("off.mcap");
    kneelog_ok(&["fuse", p(&raw), "-o", p(&off), "--params", p(&params)]);
    let worst = trials_vs_truth(&off)
        .iter()
        .map(|(_, hy, g)| hy / g)
        .fold(f64::MIN, f64::max);
    println!("unlatched worst hy / g {worst:.2}");
    assert!(worst > 0.8, "unlatched worst hy / g {worst:.2}");
}

/// A wrong alignment that keeps the hinge model consistent (the static window on a jump
/// landing, the flexions over a stand: the alignment turns about the knee axis) passes the
/// windowed guard; the fused angle then leaves the goniometer's nominal calibration by many
/// of its spreads, which the prior check catches: the angle returns to the goniometer.
#[test]
fn a_wrong_alignment_about_the_knee_axis_is_caught_by_the_prior_check() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("sport.raw.mcap");
    record_sim(
        &raw,
        &[
            "--protocol",
            "sport",
            "--placement",
            "band",
            "--no-calibration",
            "--subject",
            "2",
        ],
    );
    let fuse = |out: &Path, params: Option<&Path>| {
        let mut a = vec![
            "fuse",
            p(&raw),
            "-o",
            p(out),
            "--static-window",
            "60..61",
            "--flexion-window",
            "5..25",
            "--force",
        ];
        if let Some(x) = params {
            a.extend(["--params", p(x)]);
        }
        kneelog_ok(&a);
        trials_vs_truth(out)
    };
    let on = fuse(&dir.path().join("on.mcap"), None);
    assert!(!on.is_empty());
    for (name, hy, g) in &on {
        // Measured: within 0.01 of the goniometer (33-38 deg worse without the check).
        assert!(*hy <= g + 0.1, "{name}: hy {hy:.2} vs g {g:.2}");
    }
    let params = dir.path().join("noprior.toml");
    std::fs::write(&params, "[kneelog.guard]\nprior_sigma = 0.0\n").expect("params");
    let worst = fuse(&dir.path().join("off.mcap"), Some(&params))
        .iter()
        .map(|(_, hy, g)| hy - g)
        .fold(f64::MIN, f64::max);
    assert!(
        worst > 10.0,
        "without the prior check: worst hy - g {worst:.2}"
    );
}

#[test]
fn a_slip_latch_after_the_prior_check_keeps_the_nominal_calibration() {
    // A TUG starting seated, aligned on the wrong windows: consistent while seated, the
    // alignment pulls the calibration off; the prior check returns it to the nominal one,
    // and a later latch of the slip watch must not restore the pulled state of the seated
    // still window.
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("tug.raw.mcap");
    let out = dir.path().join("tug.fused.mcap");
    record_sim(
        &raw,
        &[
            "--protocol",
            "tug",
            "--placement",
            "band",
            "--no-calibration",
            "--subject",
            "3",
        ],
    );
    kneelog_ok(&[
        "fuse",
        p(&raw),
        "-o",
        p(&out),
        "--static-window",
        "60..61",
        "--flexion-window",
        "5..25",
        "--force",
    ]);
    let t = trials_vs_truth(&out);
    assert!(!t.is_empty());
    for (name, hy, g) in &t {
        // Measured: every trial within the goniometer + 0.1 (before: up to 10.7 deg worse,
        // mean 9.77 vs 4.32).
        assert!(*hy <= g + 0.1, "{name}: hy {hy:.2} vs g {g:.2}");
    }
}

#[test]
fn a_long_sit_keeps_following_the_goniometer_drift() {
    // Daily life with the default parameters: long sitting creeps the textile goniometer's
    // gain 10-20 % below its nominal calibration over a quarter of an hour. That is what the
    // filter should follow, not a wrong alignment: the prior check judges the departure from
    // a re-anchored recent state, not from the nominal calibration (docs/fusion.md, prior
    // check).
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("daily.raw.mcap");
    let out = dir.path().join("daily.fused.mcap");
    record_sim(&raw, &["--protocol", "daily", "--duration", "20m"]);
    kneelog_ok(&["fuse", p(&raw), "-o", p(&out)]);
    let t = trials_vs_truth(&out);
    assert!(!t.is_empty());
    for (name, hy, g) in &t {
        // Measured: 1.86 vs 17.43 (judged against the nominal calibration for the whole
        // session, `prior_anchor_s = 0`, the check latches at 16 min and the last minutes are
        // the goniometer alone: 8.31).
        assert!(*hy < 3.0 && *hy < 0.3 * g, "{name}: hy {hy:.2} vs g {g:.2}");
    }
}
