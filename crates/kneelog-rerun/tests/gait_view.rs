//! The clinician layout's gait cycles: strides of a walking trial found on the fused angle
//! and sent as static 2D plots under `gait/<trial>`, checked on the chunks a memory sink
//! received; and the series styles that keep the plots readable.

#![allow(clippy::unwrap_used)] // tests may unwrap

use std::collections::BTreeSet;

use kneelog_fusion::gait::synthetic_stride_deg;
use kneelog_rerun::log::{paths, series};
use kneelog_rerun::{Event, EventKind, LogOptions, SessionData, gait, log_session};

const STRIDE_S: f64 = 1.1;

/// 5 s standing, then `walk_s` of walking (trial `name`), then 5 s standing, at 100 Hz.
fn walking_session(name: &str, walk_s: f64) -> SessionData {
    let mut d = SessionData::empty();
    let n = ((10.0 + walk_s) * 100.0) as i64;
    for i in 0..n {
        let t_ns = i * 10_000_000;
        let t = i as f64 * 0.01;
        let walking = (5.0..5.0 + walk_s).contains(&t);
        let hy = if walking {
            synthetic_stride_deg((t - 5.0) / STRIDE_S)
        } else {
            5.0
        };
        d.theta_hy.push(t_ns, t_ns, &[hy]).unwrap();
        d.theta_g.push(t_ns, t_ns, &[hy - 3.0]).unwrap();
        d.theta_r.push(t_ns, t_ns, &[hy + 1.0]).unwrap();
        d.shank_accel.push(t_ns, t_ns, &[9.81, 0.0, 0.0]).unwrap();
    }
    d.duration_ns = (n - 1) * 10_000_000;
    let ev = |t: f64, kind| Event {
        session_ns: (t * 1e9) as i64,
        sensor_ns: (t * 1e9) as i64,
        kind,
        label: format!("trial:{name}"),
        detail: String::new(),
    };
    d.events = vec![ev(5.0, EventKind::Begin), ev(5.0 + walk_s, EventKind::End)];
    d
}

fn static_entities(data: &SessionData) -> BTreeSet<String> {
    let (rec, storage) = rerun::RecordingStreamBuilder::new("kneelog_test")
        .memory()
        .unwrap();
    let summary = log_session(&rec, data, &LogOptions::default()).unwrap();
    rec.flush_blocking().unwrap();
    let mut statics = BTreeSet::new();
    for msg in storage.take() {
        if let rerun::log::LogMsg::ArrowMsg(_, arrow) = msg {
            let chunk = rerun::log::Chunk::from_arrow_msg(&arrow).unwrap();
            if chunk.is_static() {
                statics.insert(
                    chunk
                        .entity_path()
                        .to_string()
                        .trim_start_matches('/')
                        .to_owned(),
                );
            }
        }
    }
    for p in &summary.static_entities {
        assert!(statics.contains(p), "{p} in the summary but not sent");
    }
    statics
}

#[test]
fn walking_trial_gets_its_gait_cycles() {
    let data = walking_session("walking_1", 22.0);
    let cycles = gait::cycles(&data);
    assert_eq!(cycles.len(), 1);
    let c = &cycles[0];
    assert_eq!(c.name, "walking_1");
    // 20 strides in 22 s; the first opens without a swing before it and the last runs out.
    assert!((17..=20).contains(&c.fused.n), "{} strides", c.fused.n);
    assert_eq!(c.strides.len(), c.fused.n);
    // Each mean is the curve it was made from (the contact sits at the terminal-swing minimum,
    // 3 % before the curve's phase 0: compare shifted).
    let expect: Vec<f64> = (0..101)
        .map(|j| synthetic_stride_deg((j as f64 - 3.0) / 100.0))
        .collect();
    let rms = |m: &[f64], off: f64| {
        (m.iter()
            .zip(&expect)
            .map(|(a, b)| (a - off - b).powi(2))
            .sum::<f64>()
            / 101.0)
            .sqrt()
    };
    assert!(
        rms(&c.fused.mean, 0.0) < 1.5,
        "fused {}",
        rms(&c.fused.mean, 0.0)
    );
    let g = c.goniometer.as_ref().unwrap();
    let r = c.reference.as_ref().unwrap();
    assert!(rms(&g.mean, -3.0) < 1.5 && rms(&r.mean, 1.0) < 1.5);

    let statics = static_entities(&data);
    for p in [
        "gait/walking_1/fused/mean",
        "gait/walking_1/fused/sd",
        "gait/walking_1/fused/strides",
        "gait/walking_1/goniometer/mean",
        "gait/walking_1/reference/mean",
        "gait/walking_1/normative",
        "gait/walking_1/normative_mean",
        "gait/walking_1/grid",
        "gait/walking_1/ticks",
        "gait/normative_source",
    ] {
        assert!(statics.contains(p), "{p} missing: {statics:?}");
    }
}

#[test]
fn no_gait_plot_without_walking() {
    let data = walking_session("squats", 22.0);
    assert!(gait::cycles(&data).is_empty());
    assert!(!static_entities(&data).iter().any(|p| p.starts_with("gait")));
    // A raw session (no fused angle) has none either.
    let mut raw = walking_session("walking_1", 22.0);
    raw.theta_hy = kneelog_rerun::Series::new(1);
    assert!(gait::cycles(&raw).is_empty());
}

#[test]
fn series_styles_keep_sensors_and_the_fused_angle_apart() {
    let thigh = series::style(paths::RAW_THIGH_ACCEL).unwrap();
    let shank = series::style(paths::RAW_SHANK_ACCEL).unwrap();
    for (a, b) in thigh.colors.iter().zip(shank.colors) {
        assert_ne!(a, b, "thigh and shank axes share a colour");
    }
    // The reference is drawn over the fused angle (entity order): it must be thinner.
    assert!(series::width(paths::ANGLE_REFERENCE) < series::width(paths::ANGLE_FUSED));
}
