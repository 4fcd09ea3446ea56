//! The daily-life summary end to end: a 2 h simulated daily session, fused; `eval --json`
//! and `info --json` `day` against a direct computation over the whole theta_hy series held
//! in memory (batch code, not the streaming accumulator: swing peaks by
//! `gait::swing_peaks`), and the steps, bouts and sit-stand transitions against the
//! simulator's truth (its contacts and activity windows); the report's day page and the
//! viewer's day overview in a saved .rrd.

use std::path::Path;

use kneelog_fusion::day::{BAND_EDGES_DEG, CYCLE_THRESHOLDS_DEG, DayParams};
use kneelog_fusion::gait::{self, GaitParams, Series};
use kneelog_mcap::{EventKind, Filter, SessionReader};
use kneelog_schema::FusedFrames;
use kneelog_schema::prost::Message;
use kneelog_sim::{Protocol, SimConfig, Simulator};
use kneelog_tests::{arg as p, eval_json, kneelog_ok, record_sim};
use serde_json::Value;

/// theta_hy of the whole session: (s since `t0`, degrees), time order, finite values.
fn knee_series(fused: &Path, t0: u64) -> Vec<(f64, f64)> {
    let r = SessionReader::open(fused).expect("open");
    let mut out = Vec::new();
    for m in r
        .messages(&Filter::topics(["/fusion/frames"]))
        .expect("messages")
    {
        let m = m.expect("message");
        let b = FusedFrames::decode(m.data.as_slice()).expect("frames");
        for row in b.rows().expect("rows") {
            if row.theta_hy_deg.is_finite() {
                out.push(((row.t_ns as f64 - t0 as f64) * 1e-9, row.theta_hy_deg));
            }
        }
    }
    out
}

fn percentile(mut v: Vec<f64>, q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// The swing peaks the summary counts, computed in batch: `gait::swing_peaks` without its
/// whole-series relative filter, then the relative filter over +-n candidates of a group.
fn batch_peaks(knee: &[(f64, f64)], p: &DayParams) -> Vec<f64> {
    let (t, v): (Vec<f64>, Vec<f64>) = knee.iter().copied().unzip();
    let g = GaitParams {
        rel_prominence: 0.0,
        ..p.gait
    };
    let cand: Vec<(f64, f64)> = gait::swing_peaks(Series { t_s: &t, v: &v }, &g)
        .into_iter()
        .map(|i| {
            let lo = t.partition_point(|x| *x < t[i] - g.prominence_window_s);
            let hi = t.partition_point(|x| *x <= t[i] + g.prominence_window_s);
            let lmin = v[lo..=i].iter().copied().fold(f64::INFINITY, f64::min);
            let rmin = v[i..hi].iter().copied().fold(f64::INFINITY, f64::min);
            (t[i], v[i] - lmin.max(rmin))
        })
        .collect();
    let mut groups: Vec<Vec<(f64, f64)>> = Vec::new();
    for c in cand {
        match groups.last_mut() {
            Some(gr) if c.0 - gr.last().expect("non-empty").0 <= p.bout_gap_s => gr.push(c),
            _ => groups.push(vec![c]),
        }
    }
    let mut out = Vec::new();
    for gr in groups {
        for k in 0..gr.len() {
            let lo = k.saturating_sub(p.rel_neighbours);
            let hi = (k + p.rel_neighbours + 1).min(gr.len());
            let p90 = percentile(gr[lo..hi].iter().map(|c| c.1).collect(), 0.9);
            if gr[k].1 >= p.gait.rel_prominence * p90 {
                out.push(gr[k].0);
            }
        }
    }
    out
}

/// Steps per hour and bouts (start of first peak, last peak) from the accepted peaks.
fn batch_bouts(peaks: &[f64], p: &DayParams) -> Vec<Vec<f64>> {
    let mut bouts: Vec<Vec<f64>> = Vec::new();
    for &t in peaks {
        match bouts.last_mut() {
            Some(b) if t - b.last().expect("non-empty") <= p.bout_gap_s => b.push(t),
            _ => bouts.push(vec![t]),
        }
    }
    bouts.retain(|b| b.len() >= p.bout_min_strides);
    bouts
}

/// Sit-stand transitions in batch: one-second block means and the hold rule.
fn batch_transitions(knee: &[(f64, f64)], p: &DayParams) -> Vec<(f64, bool)> {
    let mut blocks: Vec<(f64, f64)> = Vec::new();
    let mut cur: Option<(f64, f64, usize)> = None;
    for &(t, v) in knee {
        let b = t.floor();
        cur = match cur {
            Some((cb, s, n)) if cb == b => Some((cb, s + v, n + 1)),
            Some((cb, s, n)) => {
                blocks.push((cb, s / n as f64));
                Some((b, v, 1))
            }
            None => Some((b, v, 1)),
        };
    }
    if let Some((cb, s, n)) = cur {
        blocks.push((cb, s / n as f64));
    }
    // true = sitting.
    let state: Vec<Option<bool>> = blocks
        .iter()
        .map(|b| {
            if b.1 > p.sit_deg {
                Some(true)
            } else if b.1 < p.stand_deg {
                Some(false)
            } else {
                None
            }
        })
        .collect();
    let (mut posture, mut out) = (None, Vec::new());
    let mut k = 0;
    while k < blocks.len() {
        let Some(s) = state[k] else {
            k += 1;
            continue;
        };
        let run = state[k..].iter().take_while(|x| **x == Some(s)).count();
        if run >= p.posture_hold_blocks && posture != Some(s) {
            if posture.is_some() {
                out.push((blocks[k].0, s));
            }
            posture = Some(s);
        }
        k += run;
    }
    out
}

fn f(v: &Value) -> f64 {
    v.as_f64().expect("number")
}

/// The truth windows `activity:<label>` (begin, end), s since `t0`.
fn truth_windows(fused: &Path, t0: u64, pred: impl Fn(&str) -> bool) -> Vec<(f64, f64)> {
    let r = SessionReader::open(fused).expect("open");
    let mut out: Vec<(f64, f64)> = Vec::new();
    for e in kneelog_mcap::events(&r).expect("events") {
        if !pred(&e.label) {
            continue;
        }
        let t = (e.t_ns as f64 - t0 as f64) * 1e-9;
        match e.kind {
            EventKind::Begin => out.push((t, f64::NAN)),
            _ => {
                if let Some(w) = out.last_mut() {
                    w.1 = t;
                }
            }
        }
    }
    out
}

#[test]
fn day_summary_matches_a_direct_computation_and_the_truth() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("d.raw.mcap");
    let fused = dir.path().join("d.fused.mcap");
    record_sim(&raw, &["--protocol", "daily", "--duration", "2h"]);
    kneelog_ok(&["fuse", p(&raw), "-o", p(&fused)]);
    let eval: Value = eval_json(&fused);
    let day = &eval["sessions"][0]["day"];
    let info: Value =
        serde_json::from_str(&kneelog_ok(&["info", "--json", p(&fused)])).expect("info json");
    assert_eq!(&info["day"], day, "info and eval give the same day");
    let t0 = day["start_ns"].as_u64().expect("start_ns");
    let hours = day["hours"].as_array().expect("hours");
    assert_eq!(hours.len(), 2, "{day}");

    // Direct computation over the whole series.
    let par = DayParams::default();
    let knee = knee_series(&fused, t0);
    let mut rec = [0.0; 2];
    let mut band = [[0.0; 4]; 2];
    let mut peak = [f64::NEG_INFINITY; 2];
    let mut cycles = [[0u64; 3]; 2];
    let mut armed = [true; 3];
    let hour = |t: f64| ((t / 3600.0) as usize).min(1);
    for (k, &(t, v)) in knee.iter().enumerate() {
        if k > 0 {
            let (t0, v0) = knee[k - 1];
            let dt = (t - t0).min(par.max_gap_s);
            rec[hour(t0)] += dt;
            band[hour(t0)][BAND_EDGES_DEG.iter().filter(|e| v0 >= **e).count()] += dt;
        }
        peak[hour(t)] = peak[hour(t)].max(v);
        for (j, thr) in CYCLE_THRESHOLDS_DEG.iter().enumerate() {
            if armed[j] && v > *thr {
                armed[j] = false;
                cycles[hour(t)][j] += 1;
            } else if v < thr - par.cycle_hysteresis_deg {
                armed[j] = true;
            }
        }
    }
    let peaks = batch_peaks(&knee, &par);
    let bouts = batch_bouts(&peaks, &par);
    let mut steps = [0u64; 2];
    for b in &bouts {
        for t in b {
            steps[hour(*t)] += 2;
        }
    }
    let transitions = batch_transitions(&knee, &par);
    for (h, j) in hours.iter().enumerate() {
        assert!((f(&j["recorded_s"]) - rec[h]).abs() < 1e-6, "hour {h}: {j}");
        for k in 0..4 {
            assert!(
                (f(&j["band_s"][k]) - band[h][k]).abs() < 1e-6,
                "hour {h} band {k}: {j} vs {:?}",
                band[h]
            );
        }
        assert!(
            (f(&j["peak_flexion_deg"]) - peak[h]).abs() < 1e-9,
            "hour {h}"
        );
        let c: Vec<u64> = (0..3)
            .map(|k| j["cycles_above"][k].as_u64().expect("u64"))
            .collect();
        assert_eq!(c, cycles[h], "hour {h}");
        assert_eq!(j["steps"].as_u64(), Some(steps[h]), "hour {h}");
        // No band-off period in the simulation: every recorded second is worn.
        assert!((f(&j["worn_s"]) - rec[h]).abs() < 1e-6, "hour {h}: {j}");
    }
    let jb = day["bouts"].as_array().expect("bouts");
    assert_eq!(jb.len(), bouts.len());
    for (a, b) in jb.iter().zip(&bouts) {
        // JSON keeps the shortest decimal that parses back, not always the same last bit.
        assert!((f(&a["end_s"]) - b.last().expect("peak")).abs() < 1e-9);
        assert_eq!(a["steps"].as_u64(), Some(2 * b.len() as u64));
    }
    let jt: Vec<(f64, bool)> = day["transitions"]
        .as_array()
        .expect("transitions")
        .iter()
        .map(|t| (f(&t["t_s"]), t["kind"] == "stand_to_sit"))
        .collect();
    assert_eq!(jt.len(), transitions.len());
    for (a, b) in jt.iter().zip(&transitions) {
        assert!((a.0 - b.0).abs() < 1e-9 && a.1 == b.1, "{a:?} vs {b:?}");
    }

    // Against the simulator's truth.
    let sim = Simulator::new(SimConfig {
        protocol: Protocol::Daily,
        duration_s: Some(7200.0),
        ..SimConfig::default()
    })
    .expect("sim");
    let contacts: Vec<f64> = sim
        .initial_contacts_ns()
        .into_iter()
        .map(|c| (c as f64 - t0 as f64) * 1e-9)
        .collect();
    let truth_steps = 2 * contacts.len() as u64;
    let found_steps = day["totals"]["steps"].as_u64().expect("steps");
    let walks = truth_windows(&fused, t0, |l| {
        l == "activity:walking" || l.starts_with("activity:stairs")
    });
    let found_bouts: Vec<(f64, f64)> = jb
        .iter()
        .map(|b| (f(&b["start_s"]), f(&b["end_s"])))
        .collect();
    let matched = walks
        .iter()
        .filter(|w| found_bouts.iter().any(|b| b.0 < w.1 && b.1 > w.0))
        .count();
    let spurious = found_bouts
        .iter()
        .filter(|b| !walks.iter().any(|w| b.0 < w.1 && b.1 > w.0))
        .count();
    let sits = truth_windows(&fused, t0, |l| l == "activity:sit_down");
    let stands = truth_windows(&fused, t0, |l| l == "activity:stand_up");
    let near = |truth: &[(f64, f64)], sitting: bool| {
        truth
            .iter()
            .filter(|w| {
                jt.iter()
                    .any(|t| t.1 == sitting && (t.0 - w.0).abs() <= 5.0)
            })
            .count()
    };
    let (sit_ok, stand_ok) = (near(&sits, true), near(&stands, false));
    println!(
        "day vs truth: steps {found_steps} / {truth_steps} ({:.1} %); bouts {matched} of {} truth walks found, {spurious} spurious of {}; stand-to-sit {sit_ok}/{} within 5 s ({} found); sit-to-stand {stand_ok}/{} ({} found)",
        100.0 * found_steps as f64 / truth_steps as f64,
        walks.len(),
        found_bouts.len(),
        sits.len(),
        jt.iter().filter(|t| t.1).count(),
        stands.len(),
        jt.iter().filter(|t| !t.1).count(),
    );
    let ratio = found_steps as f64 / truth_steps as f64;
    assert!((0.95..=1.05).contains(&ratio), "steps ratio {ratio}");
    assert!(matched as f64 >= 0.9 * walks.len() as f64);
    assert!(spurious <= 1);
    assert_eq!(sit_ok, sits.len());
    assert_eq!(stand_ok, stands.len());
    assert_eq!(jt.len(), sits.len() + stands.len());

    // The report's day page and the viewer's day overview.
    let html = dir.path().join("d.html");
    kneelog_ok(&["report", p(&fused), "-o", p(&html)]);
    let page = std::fs::read_to_string(&html).expect("html");
    assert!(page.contains("<section id=\"day\""), "no day page");
    assert!(page.contains(&format!("data-steps=\"{found_steps}\"")));
    assert!(page.contains("Steps per hour") && page.contains("walking bouts</summary>"));
    let rrd = dir.path().join("d.rrd");
    let out = kneelog_ok(&["view", p(&fused), "--save", p(&rrd)]);
    assert!(rrd.exists(), "{out}");
    let bytes = std::fs::read(&rrd).expect("rrd");
    for path in [
        "day/steps_per_hour",
        "day/timeline/walking",
        "day/flexion_bands",
    ] {
        assert!(
            bytes.windows(path.len()).any(|w| w == path.as_bytes()),
            "{path} not in the .rrd"
        );
    }
}
