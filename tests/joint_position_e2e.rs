//! End to end: sensor positions estimated from the gyros, accelerations moved to the joint
//! centre, lever arms in `/fusion/alignment`.

use std::path::Path;

use kneelog_tests::kneelog_ok;

fn p(path: &Path) -> &str {
    path.to_str().expect("utf-8 path")
}

/// The first `/fusion/alignment` message of a fused session.
fn alignment(path: &Path) -> kneelog_schema::Alignment {
    use kneelog_schema::prost::Message as _;
    let r = kneelog_mcap::SessionReader::open(path).expect("open");
    let m = r
        .messages(&kneelog_mcap::Filter::topics([
            kneelog_mcap::topics::FUSION_ALIGNMENT,
        ]))
        .expect("iter")
        .next()
        .expect("an alignment message")
        .expect("message");
    kneelog_schema::Alignment::decode(m.data.as_slice()).expect("decodes")
}

/// A `kneelog.truth` vector or matrix (comma-separated numbers).
fn truth(path: &Path, key: &str) -> Vec<f64> {
    let r = kneelog_mcap::SessionReader::open(path).expect("open");
    let t = r
        .metadata_record("kneelog.truth")
        .expect("metadata")
        .expect("truth record");
    t[key]
        .split(',')
        .map(|x| x.trim().parse().expect("number"))
        .collect()
}

/// Mean theta_acc and theta_hy RMSE over the trials of a fused session.
fn mean_rmse(path: &Path) -> (f64, f64) {
    let v: serde_json::Value =
        serde_json::from_str(&kneelog_ok(&["eval", "--json", p(path)])).expect("eval json");
    let trials = v["trials"].as_array().expect("trials");
    let n = trials.len() as f64;
    let sum = |k: &str| {
        trials
            .iter()
            .map(|t| t["rmse"][k].as_f64().expect("rmse"))
            .sum::<f64>()
    };
    (sum("acc") / n, sum("hy") / n)
}

/// Sport with the sensors strapped mid-segment: the lever arms come out within 2 cm of the
/// simulator's truth (in the knee plane; along the axis only the closest point is defined),
/// the accelerometer-only angle is several times better than without compensation, and the
/// paper's method is left uncompensated.
#[test]
fn lever_arms_are_estimated_and_the_accelerations_compensated() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("sport.raw.mcap");
    kneelog_ok(&[
        "record",
        "sim",
        "--protocol",
        "sport",
        "--subject",
        "1",
        "--placement",
        "mid-segment",
        "--no-calibration",
        "-o",
        p(&raw),
    ]);
    let on = dir.path().join("on.mcap");
    kneelog_ok(&["fuse", p(&raw), "-o", p(&on)]);
    let off_params = dir.path().join("off.toml");
    std::fs::write(&off_params, "[joint_position]\nenabled = false\n").expect("params");
    let off = dir.path().join("off.mcap");
    kneelog_ok(&["fuse", p(&raw), "-o", p(&off), "--params", p(&off_params)]);

    let a = alignment(&on);
    assert!(a.lever_arm_samples > 1000, "{}", a.lever_arm_samples);
    assert!(
        a.lever_arm_residual_after < 0.5 * a.lever_arm_residual_before,
        "{} -> {}",
        a.lever_arm_residual_before,
        a.lever_arm_residual_after
    );
    for (seg, name) in a.segments.iter().zip(["thigh", "shank"]) {
        let want = truth(&raw, &format!("{name}_mount_position_m"));
        let got = &seg.lever_arm_m;
        assert_eq!(got.len(), 3, "{name}");
        let err = (got[0] - want[0]).hypot(got[1] - want[1]);
        // Measured 0.7 (thigh) and 0.2 cm (shank) in the true segment frames; the estimated
        // alignment's rotation adds a little.
        assert!(err < 0.02, "{name}: {got:?} vs {want:?}: {err:.3} m");
        assert!(
            seg.lever_arm_sd_m > 0.0 && seg.lever_arm_sd_m < 0.01,
            "{name}"
        );
    }
    let b = alignment(&off);
    assert!(b.segments.iter().all(|s| s.lever_arm_m.is_empty()));
    assert_eq!(b.lever_arm_samples, 0);

    let (acc_on, hy_on) = mean_rmse(&on);
    let (acc_off, hy_off) = mean_rmse(&off);
    // Measured 1.8 vs 32.5 deg (theta_acc), 0.97 vs 0.97 deg (theta_hy).
    assert!(
        acc_on < 0.2 * acc_off,
        "theta_acc {acc_on:.2} vs {acc_off:.2}"
    );
    assert!(hy_on < hy_off + 0.1, "theta_hy {hy_on:.2} vs {hy_off:.2}");

    let paper = dir.path().join("paper.mcap");
    kneelog_ok(&["fuse", p(&raw), "-o", p(&paper), "--method", "tognetti2015"]);
    assert!(
        alignment(&paper)
            .segments
            .iter()
            .all(|s| s.lever_arm_m.is_empty())
    );
}

/// Real thigh and shank units (sensbiotk FOX, 200 Hz, Timed Up and Go; GPL v3, read from
/// ../shared/data): no reference, so what can be known: the estimate is accepted, both units
/// come out at a plausible distance from the knee, and the lever arms explain part of the
/// norm difference.
#[test]
fn real_sensbiotk_lever_arms_are_plausible() {
    let trial = kneelog_tests::repo_root().join("../shared/data/sensbiotk-fox-imu/tug/1");
    if !trial.is_dir() {
        eprintln!("skipped: {} is absent", trial.display());
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = dir.path().join("tug1.mcap");
    kneelog_ok(&[
        "record",
        "import",
        "sensbiotk",
        "--trial",
        p(&trial),
        "--side",
        "right",
        "-o",
        p(&raw),
    ]);
    let frames = imu_frames(&raw);
    assert!(frames.len() > 5000, "{}", frames.len());
    let params = kneelog_fusion::joint_position::JointPositionParams::default();
    let samples = kneelog_fusion::joint_position::samples_from_frames(&frames, &params);
    let jp = kneelog_fusion::joint_position::estimate(&samples, &params).expect("estimate");
    let norm = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    eprintln!("sensbiotk tug/1 right: {jp:?}");
    // Measured 3.9 cm (thigh), 12.3 cm (shank); residual 1.11 -> 0.82 m/s^2 (two separate
    // units joined on their own clocks, skin motion: less than on simulated data).
    for (name, o) in [("thigh", jp.thigh_m), ("shank", jp.shank_m)] {
        assert!((0.02..0.45).contains(&norm(o)), "{name}: {o:?}");
    }
    assert!(
        jp.residual_rms_mps2 < 0.85 * jp.residual_rms_zero_mps2,
        "{} -> {}",
        jp.residual_rms_zero_mps2,
        jp.residual_rms_mps2
    );
}

/// The IMU samples of a session without a goniometer as frames on the thigh accelerometer's
/// clock, the other streams linearly interpolated (frames beyond their ends left out).
fn imu_frames(path: &Path) -> Vec<kneelog_fusion::SensorFrame> {
    use kneelog_mcap::{Sample, Segment};
    let r = kneelog_mcap::SessionReader::open(path).expect("open");
    let mut streams: [Vec<(u64, [f64; 3])>; 4] = Default::default();
    for s in r
        .samples(&kneelog_mcap::Filter::default())
        .expect("samples")
    {
        match s.expect("sample") {
            Sample::Accel {
                segment, t_ns, v, ..
            } => streams[if segment == Segment::Thigh { 0 } else { 1 }].push((t_ns, v)),
            Sample::Gyro {
                segment, t_ns, v, ..
            } => streams[if segment == Segment::Thigh { 2 } else { 3 }].push((t_ns, v)),
            _ => {}
        }
    }
    let at = |s: &[(u64, [f64; 3])], t: u64| -> Option<[f64; 3]> {
        let k = s.partition_point(|x| x.0 <= t);
        let (a, b) = (s.get(k.checked_sub(1)?)?, s.get(k)?);
        let u = (t - a.0) as f64 / (b.0 - a.0).max(1) as f64;
        Some(std::array::from_fn(|i| a.1[i] + u * (b.1[i] - a.1[i])))
    };
    streams[0]
        .iter()
        .filter_map(|&(t, a1)| {
            Some(kneelog_fusion::SensorFrame {
                t_ns: t,
                acc_thigh: Some(a1),
                acc_shank: Some(at(&streams[1], t)?),
                gyro_thigh: Some(at(&streams[2], t)?),
                gyro_shank: Some(at(&streams[3], t)?),
                ..Default::default()
            })
        })
        .collect()
}
