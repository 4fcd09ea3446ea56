//! What the logging layer sends, checked on the chunks a memory sink received, and the
//! saved .rrd checked by the `rerun rrd verify` of rerun-sdk 0.36.3 when it is installed.

#![allow(clippy::unwrap_used)] // tests may unwrap

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::process::Command;

use kneelog_rerun::log::paths;
use kneelog_rerun::synth::{SynthOptions, session};
use kneelog_rerun::{Layout, LogOptions, LogSummary, SessionData, Sink, blueprint, log_session};

/// Temporal rows per entity and the static entities, from the chunks the SDK emitted.
fn chunks_of(
    data: &SessionData,
    opts: &LogOptions,
) -> (LogSummary, BTreeMap<String, usize>, BTreeSet<String>) {
    let (rec, storage) = rerun::RecordingStreamBuilder::new("kneelog_test")
        .memory()
        .unwrap();
    let summary = log_session(&rec, data, opts).unwrap();
    rec.flush_blocking().unwrap();
    let mut temporal = BTreeMap::new();
    let mut statics = BTreeSet::new();
    for msg in storage.take() {
        if let rerun::log::LogMsg::ArrowMsg(_, arrow) = msg {
            let chunk = rerun::log::Chunk::from_arrow_msg(&arrow).unwrap();
            let path = chunk.entity_path().to_string();
            let path = path.trim_start_matches('/').to_owned();
            if chunk.is_static() {
                statics.insert(path);
            } else {
                *temporal.entry(path).or_insert(0) += chunk.num_rows();
            }
        }
    }
    (summary, temporal, statics)
}

#[test]
fn fused_session_entities_and_rows() {
    let data = session(&SynthOptions {
        duration_s: 30.0,
        ..SynthOptions::default()
    });
    let n = data.theta_hy.len();
    assert_eq!(n, 3000);
    let (summary, temporal, statics) = chunks_of(&data, &LogOptions::default());
    assert!(!summary.decimated);
    assert_eq!(summary.rows, temporal, "summary must match the chunks sent");
    for p in [
        paths::ANGLE_FUSED,
        paths::ANGLE_GONIOMETER,
        paths::ANGLE_ACCEL,
        paths::ANGLE_REFERENCE,
        paths::C1,
        paths::C2,
        paths::ZETA,
        paths::NIS,
        paths::ACC_WEIGHT,
        paths::NORM_DIFFERENCE,
        paths::DELTA_R,
        paths::RAW_THIGH_ACCEL,
        paths::RAW_SHANK_ACCEL,
        paths::THIGH,
        paths::SHANK,
        paths::SHANK_REFERENCE,
        paths::THIGH_ACCEL_VECTOR,
        paths::SHANK_ACCEL_VECTOR,
    ] {
        assert_eq!(temporal.get(p), Some(&n), "{p}");
    }
    // Gated updates every 250 frames; misalignment once a second; 6 events; 2 alignment poses.
    assert_eq!(temporal[paths::GATED], 12);
    assert_eq!(temporal[paths::MISALIGNMENT], 30);
    assert_eq!(temporal[paths::EVENTS], 6);
    assert_eq!(temporal[paths::MARKERS], 6);
    assert_eq!(temporal[paths::THIGH_ACCEL_SENSOR], 2);
    assert_eq!(temporal["windows/static_stand"], 4);
    assert_eq!(temporal["windows/trial_flexions"], 4);
    for p in [
        paths::WORLD,
        paths::GRAVITY,
        paths::THIGH_BODY,
        paths::SHANK_BODY,
        paths::SHANK_REFERENCE_BODY,
        paths::THIGH_ACCEL,
        paths::SHANK_ACCEL,
    ] {
        assert!(statics.contains(p), "{p} static: {statics:?}");
    }
    assert_eq!(
        summary
            .static_entities
            .iter()
            .filter(|p| !statics.contains(*p))
            .count(),
        0
    );
}

#[test]
fn raw_session_has_no_derived_entities() {
    let data = session(&SynthOptions {
        duration_s: 10.0,
        fused: false,
        reference: false,
        ..SynthOptions::default()
    });
    let (summary, temporal, _) = chunks_of(&data, &LogOptions::default());
    assert_eq!(summary.rows, temporal);
    for p in temporal.keys() {
        assert!(
            !p.starts_with("angles/fused")
                && !p.starts_with("calibration")
                && !p.starts_with("innovation")
                && !p.starts_with("misalignment")
                && p != paths::ANGLE_REFERENCE,
            "derived entity {p} in a raw session"
        );
    }
    // The leg still moves: the shank from the two accelerometers.
    assert_eq!(temporal[paths::SHANK], 1000);
    assert_eq!(temporal[paths::DELTA_R], 1000);
    assert!(!temporal.contains_key(paths::SHANK_REFERENCE));
}

#[test]
fn long_session_is_decimated_except_the_window() {
    let data = session(&SynthOptions {
        duration_s: 120.0,
        ..SynthOptions::default()
    });
    let opts = LogOptions {
        full_rate_limit_ns: 60_000_000_000,
        overview_bins: 200,
        window: Some((20_000_000_000, 30_000_000_000)),
        ..LogOptions::default()
    };
    let (summary, temporal, _) = chunks_of(&data, &opts);
    assert!(summary.decimated);
    assert_eq!(summary.rows, temporal);
    let full_in_window = data.theta_hy.window(20_000_000_000, 30_000_000_000).len();
    let fused = temporal[paths::ANGLE_FUSED];
    // Full rate inside, at most 2 rows per 0.6 s bin outside.
    assert!(fused >= full_in_window + 200, "{fused}");
    assert!(fused <= full_in_window + 2 * 201, "{fused}");
    // Gated markers are never decimated.
    assert_eq!(temporal[paths::GATED], 48);
}

#[test]
fn bad_window_is_an_error_not_a_panic() {
    let data = session(&SynthOptions {
        duration_s: 2.0,
        ..SynthOptions::default()
    });
    let (rec, _storage) = rerun::RecordingStreamBuilder::new("kneelog_test")
        .memory()
        .unwrap();
    let opts = LogOptions {
        window: Some((10, 5)),
        ..LogOptions::default()
    };
    assert!(matches!(
        log_session(&rec, &data, &opts),
        Err(kneelog_rerun::ViewError::BadWindow(_))
    ));
}

fn rerun_cli() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("KNEELOG_RERUN_CLI") {
        return Some(PathBuf::from(p));
    }
    let venv = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/.venv-rerun/bin/rerun");
    if venv.is_file() {
        return Some(venv);
    }
    kneelog_rerun::rerun_on_path(std::env::var_os("PATH").as_deref())
}

#[test]
fn saved_rrd_verifies_with_the_rerun_cli() {
    let dir = tempfile::tempdir().unwrap();
    for layout in [Layout::Clinician, Layout::Alignment] {
        let out = dir.path().join(format!("{}.rrd", layout.name()));
        let data = session(&SynthOptions {
            duration_s: 20.0,
            ..SynthOptions::default()
        });
        // The blueprint with the view properties `kneelog view` adds (view_props).
        let rec = kneelog_rerun::open_session_stream(
            &Sink::Save(out.clone()),
            "kneelog",
            "test",
            &blueprint::blueprint(layout, Some((1_000_000_000, 5_000_000_000))),
        )
        .unwrap();
        log_session(&rec, &data, &LogOptions::default()).unwrap();
        rec.flush_blocking().unwrap();
        drop(rec);
        let len = std::fs::metadata(&out).unwrap().len();
        assert!(len > 10_000, "{len} bytes");
        let Some(cli) = rerun_cli() else {
            println!(
                "note: no `rerun` CLI (pip install rerun-sdk==0.36.3): skipped `rerun rrd verify`"
            );
            return;
        };
        let o = Command::new(&cli)
            .args(["rrd", "verify"])
            .arg(&out)
            .env("RERUN_ANALYTICS", "0")
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "rerun rrd verify {}: {}\n{}",
            out.display(),
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
    }
}
