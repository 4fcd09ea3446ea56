//! Gait cycles end to end: simulate, fuse, `eval --json`; the strides found on theta_hy
//! against the simulator's truth contacts (`Simulator::initial_contacts_ns`, the same
//! configuration simulated again), and the fused mean cycle against the reference's; and
//! strides on both legs of the real Xsens walk (no gyroscopes: angle + accelerometer path).
//!
//! `KNEELOG_GAIT_SUBJECTS=1,2,3,4,5` runs more subjects than the default two.

use std::path::Path;

use kneelog_sim::{SimConfig, Simulator};
use kneelog_tests::kneelog_ok;
use serde_json::Value;

fn p(path: &Path) -> &str {
    path.to_str().expect("utf-8 path")
}

fn eval_gait(fused: &Path) -> Vec<Value> {
    let json: Value =
        serde_json::from_str(&kneelog_ok(&["eval", "--json", p(fused)])).expect("eval json");
    json["sessions"][0]["gait"]
        .as_array()
        .expect("gait array")
        .clone()
}

/// Truth strides of `[a, b]` found (a detected stride within 60 ms at both contacts) and the
/// opening-contact errors of those found, s.
fn match_strides(truth: &[u64], found: &[(u64, u64)], a: u64, b: u64) -> (usize, usize, Vec<f64>) {
    let t: Vec<u64> = truth.iter().copied().filter(|c| *c > a && *c < b).collect();
    let d = |x: u64, y: u64| (x as f64 - y as f64).abs() * 1e-9;
    let mut errors = Vec::new();
    for (i, w) in t.windows(2).enumerate() {
        if let Some(f) = found
            .iter()
            .find(|f| d(f.0, w[0]) < 0.06 && d(f.1, w[1]) < 0.06)
        {
            errors.push(d(f.0, w[0]));
        } else {
            println!("  missed truth stride {i} of {}", t.len() - 1);
        }
    }
    (t.len().saturating_sub(1), errors.len(), errors)
}

#[test]
fn simulated_strides_and_mean_cycles_match_the_truth_and_the_reference() {
    let subjects: Vec<u32> = std::env::var("KNEELOG_GAIT_SUBJECTS")
        .unwrap_or_else(|_| "2,5".into())
        .split(',')
        .map(|s| s.trim().parse().expect("subject number"))
        .collect();
    let dir = tempfile::tempdir().expect("tempdir");
    let (mut total, mut found, mut errors, mut worst) = (0, 0, Vec::new(), 0.0f64);
    for s in subjects {
        let raw = dir.path().join(format!("s{s}.raw.mcap"));
        let fused = dir.path().join(format!("s{s}.fused.mcap"));
        kneelog_ok(&["record", "sim", "--subject", &s.to_string(), "-o", p(&raw)]);
        kneelog_ok(&["fuse", p(&raw), "-o", p(&fused)]);
        let truth = Simulator::new(SimConfig {
            subject: s,
            ..SimConfig::default()
        })
        .expect("sim")
        .initial_contacts_ns();
        let windows: Vec<(String, u64, u64)> =
            kneelog_mcap::events(&kneelog_mcap::SessionReader::open(&fused).expect("open"))
                .expect("events")
                .into_iter()
                .filter(|e| e.label.starts_with("trial:walking"))
                .fold(Vec::new(), |mut v, e| {
                    match e.kind {
                        kneelog_mcap::EventKind::Begin => v.push((e.label, e.t_ns, u64::MAX)),
                        _ => v.last_mut().expect("begin before end").2 = e.t_ns,
                    }
                    v
                });
        let gait = eval_gait(&fused);
        assert_eq!(gait.len(), 4, "S{s}: one gait entry per walking trial");
        for (g, (label, a, b)) in gait.iter().zip(&windows) {
            assert_eq!(
                format!("trial:{}", g["name"].as_str().expect("name")),
                *label
            );
            let strides: Vec<(u64, u64)> =
                serde_json::from_value(g["stride_contacts_ns"].clone()).expect("contacts");
            let (n, k, e) = match_strides(&truth, &strides, *a, *b);
            let rms = g["fused_vs_reference_rms_deg"].as_f64().expect("rms");
            let mean = |k: &str| -> Vec<f64> {
                serde_json::from_value(g[k]["mean"].clone()).expect("mean curve")
            };
            let vs_truth = kneelog_fusion::gait::rms_difference(&mean("fused"), &mean("truth"));
            let ref_vs_truth =
                kneelog_fusion::gait::rms_difference(&mean("reference"), &mean("truth"));
            let mut es = e.clone();
            es.sort_by(f64::total_cmp);
            println!(
                "S{s} {label}: {k}/{n} strides found ({} detected), median IC error {:.1} ms, \
                 fused vs reference mean cycle {rms:.2} deg RMS, vs truth {vs_truth:.2} (reference vs \
                 truth {ref_vs_truth:.2}), vs Bovi 2011 {:.2}",
                strides.len(),
                1e3 * es.get(es.len() / 2).copied().unwrap_or(f64::NAN),
                g["fused_vs_normative_rms_deg"].as_f64().expect("normative"),
            );
            worst = worst.max(rms);
            total += n;
            found += k;
            errors.extend(e);
        }
    }
    errors.sort_by(f64::total_cmp);
    let share = found as f64 / total as f64;
    let median = errors[errors.len() / 2];
    println!(
        "all: {found}/{total} = {:.1} % strides found, median IC error {:.1} ms",
        100.0 * share,
        1e3 * median
    );
    assert!(
        worst <= 2.0,
        "fused vs reference mean cycle up to {worst:.2} deg RMS"
    );
    assert!(share >= 0.98, "{found}/{total} strides found");
    assert!(median <= 0.020, "median IC error {:.1} ms", 1e3 * median);
}

#[test]
fn real_xsens_walking_has_strides_on_both_legs() {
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
        let fused = dir.path().join(format!("{side}.fused.mcap"));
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
        kneelog_ok(&["fuse", p(&raw), "-o", p(&fused)]);
        let gait = eval_gait(&fused);
        assert_eq!(gait.len(), 1, "{side}: the whole session is one bout");
        let g = &gait[0];
        let n = g["strides"].as_u64().expect("strides");
        let rms = g["fused_vs_reference_rms_deg"].as_f64().expect("rms");
        let stride = g["stride_s"].as_f64().expect("stride");
        let ch = &g["fused"]["characteristics"];
        println!(
            "xsens {side}: {n} strides, stride {stride:.2} s, stance {:.1} %, contacts from the \
             accelerometer {:.0} %, fused vs reference {rms:.2} deg RMS, peak swing {:.1} deg at \
             {} %",
            g["stance_percent"].as_f64().expect("stance"),
            g["contacts_from_accelerometer_percent"]
                .as_f64()
                .expect("acc"),
            ch["peak_swing_deg"].as_f64().expect("peak"),
            ch["peak_swing_pct"],
        );
        assert!(n >= 5, "{side}: {n} strides");
        // The report's gait page: the curves, the table and the corridor's source.
        let html = dir.path().join(format!("{side}.html"));
        kneelog_ok(&["report", p(&fused), "-o", p(&html)]);
        let html = std::fs::read_to_string(&html).expect("html");
        let page = &html[html.find("<section id=\"gait\">").expect("gait section")..];
        assert!(page.contains(&format!("id=\"gait-whole_session\" data-strides=\"{n}\"")));
        for text in [
            "θhy fused",
            "θg goniometer",
            "θr reference",
            "fused − reference",
            "Bovi G, Rabuffetti M",
        ] {
            assert!(page.contains(text), "{side}: gait page lacks {text}");
        }
        assert_eq!(page.matches("<svg").count(), 1, "{side}: one cycle plot");
        assert!((0.8..1.6).contains(&stride), "{side}: stride {stride:.2} s");
    }
}
