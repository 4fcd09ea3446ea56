//! The consistency guard of `--method kneelog`: accelerometers that contradict the hinge
//! model (here a shank sensor turned after the alignment, as a wrong alignment or a slipped
//! sensor would leave it) lose their weight, and the fused angle stays with the goniometer.

use crate::simio;

use kneelog_fusion::{FusedFrame, KneelogFuser, Params, SensorFrame, align};
use kneelog_sim::{Protocol, SimConfig, Simulator};
use nalgebra::{Rotation3, Vector3};

/// Fuses `frames` with the alignment from the session's own calibration windows.
fn fuse(s: &simio::Session, frames: &[SensorFrame], p: &Params) -> Vec<FusedFrame> {
    let stat = s.frames_in(s.interval("static_stand").expect("static"));
    let flex = s.frames_in(s.interval("calibration_flexions").expect("flexions"));
    let alignment = align(&stat, &flex, &s.calib, p).expect("align");
    let mut fuser = KneelogFuser::new(&alignment, &s.calib, p, None).expect("fuser");
    let mut out = Vec::new();
    for f in frames {
        fuser.push(f, &mut out);
    }
    fuser.finish(&mut out);
    out
}

/// RMSE (deg) of theta_hy and of theta_g against the truth, and the mean weight.
fn figures(s: &simio::Session, out: &[FusedFrame]) -> (f64, f64, f64) {
    assert_eq!(out.len(), s.truth.len());
    let (mut hy, mut g, mut w, mut n, mut nw) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (o, t) in out.iter().zip(&s.truth) {
        if let (Some(a), Some(b)) = (o.theta_hy_deg, o.theta_g_deg) {
            hy += (a - t).powi(2);
            g += (b - t).powi(2);
            n += 1.0;
        }
        if let Some(x) = o.acc_weight {
            w += x;
            nw += 1.0;
        }
    }
    ((hy / n).sqrt(), (g / n).sqrt(), w / nw)
}

/// The shank sensor turned by `deg` about its own y axis (accelerometer and gyro).
fn turned_shank(frames: &[SensorFrame], deg: f64) -> Vec<SensorFrame> {
    let r = Rotation3::from_axis_angle(&Vector3::y_axis(), deg.to_radians());
    let turn = |v: Option<[f64; 3]>| v.map(|v| (r * Vector3::from(v)).into());
    frames
        .iter()
        .map(|f| SensorFrame {
            acc_shank: turn(f.acc_shank),
            gyro_shank: turn(f.gyro_shank),
            ..*f
        })
        .collect()
}

#[test]
fn inconsistent_accelerometers_lose_their_weight_and_the_angle_stays_with_the_goniometer() {
    let sim = Simulator::new(SimConfig {
        protocol: Protocol::Tognetti2015,
        subject: 1,
        ..Default::default()
    })
    .expect("sim");
    let s = simio::run(sim);
    let p = Params::default();
    // Consistent: the guard leaves the correction alone.
    let (hy, g, w) = figures(&s, &fuse(&s, &s.frames, &p));
    println!("consistent: hy {hy:.2} g {g:.2} mean weight {w:.3}");
    // Frames the impact gates skip count as 0: measured 0.88.
    assert!(w > 0.8, "mean weight {w} on a consistent session");
    assert!(hy < 0.5 * g, "hy {hy} vs g {g}");
    // The shank sensor turned 90 deg out of the sagittal plane after the alignment.
    let bad = turned_shank(&s.frames, 90.0);
    let (hy, g, w) = figures(&s, &fuse(&s, &bad, &p));
    println!("turned: hy {hy:.2} g {g:.2} mean weight {w:.3}");
    assert!(w < 0.1, "mean weight {w} with a turned sensor");
    // Measured 5.41 against 5.44.
    assert!(hy <= g + 0.1, "guarded: hy {hy} vs g {g}");
    // Without the guard the same frames pull theta_hy off the goniometer.
    let mut off = p.clone();
    off.kneelog.guard.enabled = false;
    // The out-of-plane step watch would see the turn too: it has its own switch.
    off.kneelog.slip_step.enabled = false;
    let (hy_off, g_off, w_off) = figures(&s, &fuse(&s, &bad, &off));
    println!("unguarded: hy {hy_off:.2} g {g_off:.2} mean weight {w_off:.3}");
    assert!(
        w_off > 0.8,
        "unguarded weights are 1 where applied: {w_off}"
    );
    // Measured 64.0.
    assert!(
        hy_off > g_off + 10.0,
        "the case must need the guard: {hy_off} vs {g_off}"
    );
}

#[test]
fn guard_settings_are_validated() {
    let mut p = Params::default();
    p.kneelog.guard.nis_ratio_hi = p.kneelog.guard.nis_ratio_lo;
    assert!(p.validate().is_err());
    let mut p = Params::default();
    p.kneelog.guard.min_weight = 1.0;
    assert!(p.validate().is_err());
    let p =
        Params::from_toml_str("[kneelog.guard]\nenabled = false\nwindow_s = 2.0\n").expect("toml");
    assert!(!p.kneelog.guard.enabled);
    assert_eq!(p.kneelog.guard.window_s, 2.0);
}
