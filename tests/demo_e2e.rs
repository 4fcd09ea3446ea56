//! The demo's claims, checked: five simulated subjects through `kneelog demo`, the Table 1
//! comparison in `eval.json`, and the golden sample in samples/.

use kneelog_tests::{kneelog_ok, repo_root};

fn get(v: &serde_json::Value, path: &[&str]) -> f64 {
    let mut x = v;
    for p in path {
        x = &x[*p];
    }
    x.as_f64()
        .unwrap_or_else(|| panic!("{path:?} is not a number: {x}"))
}

#[test]
fn demo_fuses_five_subjects_and_the_fused_angle_beats_the_goniometer() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("demo");
    let table = kneelog_ok(&["demo", "--out", out.to_str().expect("utf-8")]);
    assert!(
        table.contains("slow_flexion") && table.contains("walking_4"),
        "{table}"
    );
    for s in 1..=5 {
        assert!(out.join(format!("S{s}.raw.mcap")).exists());
        assert!(out.join(format!("S{s}.fused.mcap")).exists());
        let html =
            std::fs::read_to_string(out.join(format!("S{s}.report.html"))).expect("report written");
        assert!(
            html.contains("walking_4"),
            "S{s} report lacks the last trial"
        );
    }
    assert!(
        std::fs::metadata(out.join("S1.rrd")).map_or(0, |m| m.len()) > 10_000,
        "no viewer file"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).expect("eval.json"))
            .expect("json");
    let trials = v["trials"].as_array().expect("trials");
    let names: Vec<&str> = trials.iter().filter_map(|t| t["name"].as_str()).collect();
    assert_eq!(
        names,
        [
            "slow_flexion",
            "fast_flexion",
            "walking_1",
            "walking_2",
            "walking_3",
            "walking_4"
        ]
    );
    for t in trials {
        let name = t["name"].as_str().unwrap_or("?");
        let (hy, g, acc) = (
            get(t, &["rmse", "hy"]),
            get(t, &["rmse", "g"]),
            get(t, &["rmse", "acc"]),
        );
        assert_eq!(t["per_subject"].as_array().map(Vec::len), Some(5), "{name}");
        // The fused angle beats the goniometer alone in every trial ...
        assert!(hy < g, "{name}: hy {hy:.2} !< g {g:.2}");
        // ... and the accelerometers alone in every dynamic trial. In slow flexion the
        // accelerometers are nearly exact (0.97 deg) while the goniometer's hysteresis puts
        // the best constant (c1, c2) at 1.82 deg: see docs/fusion.md, "Results".
        if name != "slow_flexion" {
            assert!(hy < acc, "{name}: hy {hy:.2} !< acc {acc:.2}");
        }
    }
    let (hy, g, acc) = (
        get(&v, &["mean", "hy"]),
        get(&v, &["mean", "g"]),
        get(&v, &["mean", "acc"]),
    );
    assert!(
        hy < 0.6 * g && hy < 0.5 * acc,
        "means hy {hy:.2} g {g:.2} acc {acc:.2}"
    );
    // The default method (kneelog, with the pocket gyros) against our last measurement
    // (1.07; docs/fusion.md) and the paper's own result (1.96).
    assert!(
        hy < 1.14,
        "mean fused RMSE {hy:.2} deg regressed (measured 1.07, the paper 1.96)"
    );
    // Nominal calibration error of the textile goniometer, as in the paper (5.15).
    assert!((3.5..7.0).contains(&g), "goniometer mean {g:.2}");
    // Alignment recovered: mis_S after alignment well below before (Eq. 10-11).
    for s in v["sessions"].as_array().expect("sessions") {
        for a in s["alignment"].as_array().expect("alignment") {
            let before = get(a, &["mis_s_before"]);
            let after = get(a, &["mis_s_after"]);
            assert!(after < before, "{s}: mis_S {before} -> {after}");
        }
    }
    // The kneelog method's targets against the paper's method re-run on the same raw sessions: at most
    // half its mean RMSE, no subject-trial worse, fast flexion under 2 degrees.
    let mut paper_files = Vec::new();
    for s in 1..=5 {
        let fused = out.join(format!("S{s}.paper.mcap"));
        kneelog_ok(&[
            "fuse",
            "--method",
            "tognetti2015",
            out.join(format!("S{s}.raw.mcap")).to_str().expect("utf-8"),
            "-o",
            fused.to_str().expect("utf-8"),
        ]);
        paper_files.push(fused.to_str().expect("utf-8").to_string());
    }
    let mut args = vec!["eval", "--json"];
    args.extend(paper_files.iter().map(String::as_str));
    let paper: serde_json::Value = serde_json::from_str(&kneelog_ok(&args)).expect("json");
    let paper_hy = get(&paper, &["mean", "hy"]);
    println!("mean RMSE vs theta_r: kneelog {hy:.3}, tognetti2015 {paper_hy:.3}");
    assert!(
        hy <= 0.5 * paper_hy,
        "kneelog {hy:.3} vs tognetti2015 {paper_hy:.3}"
    );
    let trials = |v: &serde_json::Value| -> Vec<(String, String, f64)> {
        let mut t = Vec::new();
        for s in v["sessions"].as_array().expect("sessions") {
            for tr in s["trials"].as_array().expect("trials") {
                t.push((
                    s["subject"].as_str().expect("subject").to_string(),
                    tr["name"].as_str().expect("name").to_string(),
                    get(tr, &["reference", "hy"]),
                ));
            }
        }
        t
    };
    let (ours, theirs) = (trials(&v), trials(&paper));
    assert_eq!(ours.len(), 30);
    for (a, b) in ours.iter().zip(&theirs) {
        assert_eq!((&a.0, &a.1), (&b.0, &b.1));
        assert!(
            a.2 < b.2,
            "{} {}: kneelog {:.2} vs paper {:.2}",
            a.0,
            a.1,
            a.2,
            b.2
        );
    }
    let fast: Vec<f64> = ours
        .iter()
        .filter(|t| t.1 == "fast_flexion")
        .map(|t| t.2)
        .collect();
    let fast_mean = fast.iter().sum::<f64>() / fast.len() as f64;
    assert!(fast_mean < 2.0, "fast flexion {fast_mean:.2}");
}

#[test]
fn golden_sample_session_regenerates_byte_for_byte() {
    let root = repo_root();
    let sample = root.join("samples/S1-45s.raw.mcap");
    let golden = std::fs::read(&sample).expect("samples/S1-45s.raw.mcap");
    let dir = tempfile::tempdir().expect("tempdir");
    let fresh = dir.path().join("fresh.mcap");
    kneelog_ok(&[
        "record",
        "sim",
        "--subject",
        "1",
        "--duration",
        "45s",
        "-o",
        fresh.to_str().expect("utf-8"),
    ]);
    let now = std::fs::read(&fresh).expect("fresh");
    assert!(
        now == golden,
        "the simulator or the writer changed its output: regenerate samples/ (see samples/README.md) and say why in the commit"
    );
    // Fusing the sample gives the committed fused sample (archives re-fuse identically).
    let fused = dir.path().join("fused.mcap");
    kneelog_ok(&[
        "fuse",
        sample.to_str().expect("utf-8"),
        "-o",
        fused.to_str().expect("utf-8"),
    ]);
    let golden_fused = std::fs::read(root.join("samples/S1-45s.fused.mcap")).expect("fused sample");
    assert!(
        std::fs::read(&fused).expect("fused") == golden_fused,
        "fusion output changed: regenerate samples/S1-45s.fused.mcap and say why"
    );
}
