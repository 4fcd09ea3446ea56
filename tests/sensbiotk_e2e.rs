//! Real IMUs without a goniometer: every sensbiotk FOX trial (GPL v3, read from
//! ../shared/data, never copied here) imports and fuses unattended with default `kneelog
//! fuse` to the IMU-only angle. There is no reference, so what is checked is what can be
//! known: exit 0, the level of the rests (seated, standing) and one sit/stand transition of
//! the angle per transition of the protocol (the README's table).

use std::path::{Path, PathBuf};

use kneelog_mcap::{Filter, Sample, SessionReader, topics};
use kneelog_schema::KneeAngle;
use kneelog_schema::prost::Message;
use kneelog_tests::{kneelog, kneelog_ok, repo_root};

/// The recordings, or None (said plainly) when this checkout has no ../shared/data.
fn data_dir() -> Option<PathBuf> {
    let d = repo_root().join("../shared/data/sensbiotk-fox-imu");
    if d.is_dir() {
        Some(d)
    } else {
        println!(
            "skipped: {} is absent (the GPL v3 sensbiotk recordings are not in the repository; CI has them)",
            d.display()
        );
        None
    }
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// What one trial's protocol says about its rests.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Protocol {
    /// Timed Up and Go: seated, stand up, walk, turn, walk back, sit down.
    Tug,
    /// Standing, sitting, standing, sitting.
    StandSit,
    /// Standing still, leg vertical.
    Stand,
}

/// A fused trial: the angle per frame and the frames where both gyros are quiet.
struct Fused {
    t_s: Vec<f64>,
    theta: Vec<f64>,
    /// Quiet stretches of at least [`MIN_REST_S`], as index ranges into `t_s`.
    rests: Vec<(usize, usize)>,
    stderr: String,
}

/// Shortest stretch of quiet gyros that counts as a rest, s.
const MIN_REST_S: f64 = 1.5;

fn import_and_fuse(trial: &Path, side: &str, dir: &Path) -> Fused {
    let name = format!(
        "{}-{side}",
        trial.file_name().and_then(|n| n.to_str()).unwrap_or("t")
    );
    let raw = dir.join(format!("{name}.mcap"));
    let fused = dir.join(format!("{name}.fused.mcap"));
    kneelog_ok(&[
        "record",
        "import",
        "sensbiotk",
        "--trial",
        s(trial),
        "--side",
        side,
        "-o",
        s(&raw),
    ]);
    let out = kneelog(&["fuse", s(&raw), "-o", s(&fused)]);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        out.status.success(),
        "{name}: default fuse refused ({}):\n{stderr}",
        out.status
    );
    let r = SessionReader::open(&fused).expect("open fused");
    let t0 = r.start_ns().expect("start").unwrap_or(0);
    let mut t_s = Vec::new();
    let mut theta = Vec::new();
    for m in r
        .messages(&Filter {
            topics: Some(vec![topics::FUSION_THETA_HY.to_string()]),
            ..Filter::default()
        })
        .expect("messages")
    {
        let m = m.expect("message");
        let k = KneeAngle::decode(m.data.as_slice()).expect("KneeAngle");
        if k.valid && k.degrees.is_finite() {
            t_s.push((m.log_time_ns - t0) as f64 * 1e-9);
            theta.push(k.degrees);
        }
    }
    assert!(theta.len() > 1000, "{name}: {} angles", theta.len());
    // Rests from the raw gyros, independent of the angle: both below 0.3 rad/s.
    let mut quiet_until: Vec<(f64, bool)> = Vec::new();
    let (mut g1, mut g2) = (f64::INFINITY, f64::INFINITY);
    for smp in r.samples(&Filter::default()).expect("samples") {
        if let Sample::Gyro {
            segment, t_ns, v, ..
        } = smp.expect("sample")
        {
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            match segment {
                kneelog_mcap::Segment::Thigh => g1 = n,
                kneelog_mcap::Segment::Shank => g2 = n,
            }
            quiet_until.push(((t_ns - t0) as f64 * 1e-9, g1 < 0.3 && g2 < 0.3));
        }
    }
    let mut rests = Vec::new();
    let mut q = 0;
    let mut start: Option<usize> = None;
    for (i, t) in t_s.iter().enumerate() {
        while q + 1 < quiet_until.len() && quiet_until[q + 1].0 <= *t {
            q += 1;
        }
        let quiet = quiet_until.get(q).is_some_and(|x| x.1);
        match (quiet, start) {
            (true, None) => start = Some(i),
            (false, Some(a)) => {
                if t_s[i - 1] - t_s[a] >= MIN_REST_S {
                    rests.push((a, i));
                }
                start = None;
            }
            _ => {}
        }
    }
    if let Some(a) = start
        && t_s[t_s.len() - 1] - t_s[a] >= MIN_REST_S
    {
        rests.push((a, t_s.len()));
    }
    Fused {
        t_s,
        theta,
        rests,
        stderr,
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// Sit/stand transitions of the angle: its 1 s moving average crosses from below 30 deg to
/// above 55 deg or back (hysteresis, so gait's swing flexions, averaged out, do not count).
fn transitions(f: &Fused) -> usize {
    let n = f.theta.len();
    let mut pre = vec![0.0; n + 1];
    for i in 0..n {
        pre[i + 1] = pre[i] + f.theta[i];
    }
    let mut state: Option<bool> = None;
    let mut count = 0;
    let mut j = 0;
    for i in 0..n {
        while j < n && f.t_s[j] < f.t_s[i] + 1.0 {
            j += 1;
        }
        let avg = (pre[j] - pre[i]) / (j - i) as f64;
        let now = if avg > 55.0 {
            Some(true)
        } else if avg < 30.0 {
            Some(false)
        } else {
            None
        };
        if let Some(seated) = now {
            if state.is_some_and(|s| s != seated) {
                count += 1;
            }
            state = Some(seated);
        }
    }
    count
}

/// Checks one trial and returns its line of the summary printed at the end.
fn check(name: &str, protocol: Protocol, f: &Fused) -> String {
    assert!(
        f.stderr.contains("imu-only: no goniometer"),
        "{name}: no imu-only warning:\n{}",
        f.stderr
    );
    let levels: Vec<f64> = f
        .rests
        .iter()
        .map(|(a, b)| mean(&f.theta[*a..*b]))
        .collect();
    let seated_band = match protocol {
        // The protocol's nominal 90 deg.
        Protocol::StandSit => (80.0, 100.0),
        // The chair's height is not known: the README's "about 80-100", widened below to
        // what a low-seated TUG gives (knee 60-80 deg on a standard chair).
        Protocol::Tug => (55.0, 100.0),
        Protocol::Stand => (f64::NAN, f64::NAN),
    };
    let (expect_transitions, seated_rests): (usize, Vec<usize>) = match protocol {
        Protocol::Tug => (2, vec![0, levels.len().saturating_sub(1)]),
        Protocol::StandSit => (3, (0..levels.len()).filter(|k| levels[*k] > 45.0).collect()),
        Protocol::Stand => (0, vec![]),
    };
    assert!(!levels.is_empty(), "{name}: no rest found");
    for k in &seated_rests {
        let l = levels[*k];
        assert!(
            l >= seated_band.0 && l <= seated_band.1,
            "{name}: seated rest {k} at {l:.1} deg, outside {seated_band:?}; rests {levels:?}"
        );
    }
    let standing: Vec<f64> = match protocol {
        Protocol::Tug => {
            // No quiet stand in a TUG: the knee's most extended moments of the walk between
            // the two seated rests (5th percentile) are the standing level.
            let (a, b) = (f.rests[0].1, f.rests[f.rests.len() - 1].0);
            assert!(b > a + 200, "{name}: no walk between the rests");
            let mut w = f.theta[a..b].to_vec();
            w.sort_by(f64::total_cmp);
            vec![w[w.len() / 20]]
        }
        _ => (0..levels.len())
            .filter(|k| !seated_rests.contains(k))
            .map(|k| levels[k])
            .collect(),
    };
    assert!(!standing.is_empty(), "{name}: no standing level");
    for l in &standing {
        assert!(
            l.abs() <= 10.0,
            "{name}: standing at {l:.1} deg, not within +-10; rests {levels:?}"
        );
    }
    let n = transitions(f);
    assert_eq!(
        n, expect_transitions,
        "{name}: {n} sit/stand transitions of the angle, the protocol has {expect_transitions}"
    );
    let fmt = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.1}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let seated: Vec<f64> = seated_rests.iter().map(|k| levels[*k]).collect();
    format!(
        "{name}: seated [{}] standing [{}] transitions {n}/{expect_transitions}",
        fmt(&seated),
        fmt(&standing)
    )
}

#[test]
fn every_sensbiotk_trial_fuses_unattended_to_plausible_imu_only_angles() {
    let Some(data) = data_dir() else { return };
    let dir = tempfile::tempdir().expect("tempdir");
    let mut lines = Vec::new();
    let ss = data.join("stand-sit");
    for (trial, protocol) in [
        ("STAND_TO_SIT_TO_STAND_TO_SIT", Protocol::StandSit),
        ("CALIB_GEOM", Protocol::Stand),
    ] {
        let f = import_and_fuse(&ss.join(trial), "right", dir.path());
        lines.push(check(trial, protocol, &f));
    }
    for t in 1..=8 {
        for side in ["right", "left"] {
            let trial = data.join(format!("tug/{t}"));
            let f = import_and_fuse(&trial, side, dir.path());
            lines.push(check(&format!("tug/{t} {side}"), Protocol::Tug, &f));
        }
    }
    // The measured levels, for the record (no reference: these are what was seen).
    for l in &lines {
        println!("{l}");
    }
}
