//! End to end: alignment from the calibration windows, streaming fusion, baselines, health,
//! robustness to bad frames and determinism.

use crate::common;

use common::*;
use kneelog_fusion::{AlignmentResult, Fuser, FusionError, Params, SensorFrame, align};
use nalgebra::{Matrix3, Vector3};

const NOM_SCALE: f64 = 0.93;
const NOM_OFFSET: f64 = -3.0;

#[test]
fn align_then_fuse_end_to_end() {
    let mut rng = Rng::new(31);
    let mut rig = Rig::new(&mut rng, 25.0);
    rig.dynamic = true;
    rig.acc_noise = 0.03;
    rig.dr_noise = 0.1;
    let gonio = Gonio::constant(2.0, 15.0);
    let (c1, c2) = gonio.coeffs(0.0);
    let nominal = Gonio::calibration_for(c1 * NOM_SCALE, c2 + NOM_OFFSET);
    let (st, fl) = calibration_windows_independent_hip(&rig, &gonio, &mut rng);
    let params = Params::default();
    let al = align(&st, &fl, &nominal, &params).expect("aligns");
    let mis = |r: &Matrix3<f64>, t: &Matrix3<f64>| {
        kneelog_fusion::metrics::mis_s_to_deg(kneelog_fusion::metrics::mis_s(r, t))
    };
    println!("gonio sensitivity {:?}", al.gonio_sensitivity_deg);
    println!(
        "alignment error thigh {:.2} deg, shank {:.2} deg",
        mis(&al.thigh.rotation, &rig.ra1),
        mis(&al.shank.rotation, &rig.ra2)
    );
    let data = generate(
        &rig,
        &flexions(90.0, 4.0, 0.2),
        &gonio,
        20.0,
        60.0,
        100.0,
        &mut rng,
    );
    let mut fuser = Fuser::new(&al, &nominal, &params, Some((rig.s1, rig.s2))).expect("fuser");
    let (mut hy, mut g, mut acc, mut r) = (vec![], vec![], vec![], vec![]);
    for f in &data.frames {
        let o = fuser.push(f);
        assert!(!o.flags.any());
        hy.push(o.theta_hy_deg.expect("hy"));
        g.push(o.theta_g_deg.expect("g"));
        acc.push(o.theta_acc_deg.expect("acc"));
        r.push(o.theta_r_deg.expect("r"));
    }
    let n = 2000;
    let t = &data.theta_true[data.theta_true.len() - n..];
    let tl = |v: &[f64]| rmse(&v[v.len() - n..], t);
    let (e_hy, e_g, e_acc, e_r) = (tl(&hy), tl(&g), tl(&acc), tl(&r));
    println!(
        "end to end (last 20 s): hy {e_hy:.3}, g {e_g:.3}, acc {e_acc:.3}, r {e_r:.2e} deg; alignment rms {:.3} m/s^2, sd {:.2}/{:.2} deg",
        al.residual_rms_mps2, al.alpha1_sd_deg, al.alpha2_sd_deg
    );
    assert!(
        e_r < 1e-6,
        "reference angle must be exact on synthetic truth: {e_r}"
    );
    assert!(e_hy < 0.7, "{e_hy}");
    assert!(e_g > 2.0, "{e_g}");
    assert!(
        e_hy < e_acc,
        "fusion should beat accelerometer-only: {e_hy} vs {e_acc}"
    );
    assert_eq!(fuser.stats().frames, data.frames.len() as u64);
}

#[test]
fn health_rises_after_a_sensor_slip() {
    let mut rng = Rng::new(32);
    let mut rig = Rig::new(&mut rng, 20.0);
    rig.dynamic = true;
    rig.acc_noise = 0.03;
    let gonio = Gonio::constant(2.0, 15.0);
    let (c1, c2) = gonio.coeffs(0.0);
    let mut m = flexions(90.0, 5.0, 0.2);
    // At 60 s the thigh band slips 4 deg about the segment's forward (y) axis.
    m.thigh_slip = Some((60.0, axis_rotation(Vector3::y(), 4.0)));
    let data = generate(&rig, &m, &gonio, 0.0, 120.0, 100.0, &mut rng);
    let align = AlignmentResult::from_rotations(rig.ra1, rig.ra2);
    let mut fuser = Fuser::new(
        &align,
        &Gonio::calibration_for(c1, c2),
        &Params::default(),
        None,
    )
    .expect("fuser");
    let mut reports = vec![];
    for f in &data.frames {
        if let Some(h) = fuser.push(f).health {
            reports.push(h);
        }
    }
    reports.extend(fuser.finish());
    assert_eq!(reports.len(), 12, "10 s windows over 120 s");
    for h in &reports {
        let fig = h.figures.expect("enough quasi-static frames");
        println!(
            "window {:>3}-{:>3} s: frames {:4} value {:.4} tilt {:.2} deg, z_abs {:.4}, in-plane {:.2} deg",
            h.t_start_ns / 1_000_000_000,
            h.t_end_ns / 1_000_000_000,
            h.frames,
            fig.value,
            fig.tilt_deg,
            fig.z_abs_rms_g,
            fig.in_plane_rms_deg
        );
        if h.t_end_ns <= 60_000_000_000 {
            assert!(fig.tilt_deg < 1.0, "before slip: {fig:?}");
        } else if h.t_start_ns >= 60_000_000_000 {
            assert!(
                fig.tilt_deg > 2.5 && fig.tilt_deg < 5.0,
                "after slip: {fig:?}"
            );
        }
    }
}

#[test]
fn bad_frames_are_flagged_not_fatal() {
    let mut rng = Rng::new(33);
    let rig = Rig::new(&mut rng, 20.0);
    let gonio = Gonio::constant(2.0, 15.0);
    let (c1, c2) = gonio.coeffs(0.0);
    let data = generate(
        &rig,
        &flexions(90.0, 5.0, 0.2),
        &gonio,
        0.0,
        5.0,
        100.0,
        &mut rng,
    );
    let align = AlignmentResult::from_rotations(rig.ra1, rig.ra2);
    let mut fuser = Fuser::new(
        &align,
        &Gonio::calibration_for(c1, c2),
        &Params::default(),
        Some((rig.s1, rig.s2)),
    )
    .expect("fuser");
    for (k, f) in data.frames.iter().enumerate() {
        let mut f = *f;
        match k % 7 {
            1 => f.delta_r = f64::NAN,
            2 => f.acc_thigh = Some([f64::INFINITY, 0.0, 0.0]),
            3 => f.acc_shank = None,
            4 => f.q_shank = Some([f64::NAN, 0.0, 0.0, 1.0]),
            5 => f.t_ns = f.t_ns.saturating_sub(50_000_000),
            _ => {}
        }
        let o = fuser.push(&f);
        match k % 7 {
            1 => {
                assert!(
                    o.flags.non_finite_goniometer
                        && o.theta_hy_deg.is_none()
                        && o.innovation.is_none()
                );
            }
            2 => {
                assert!(
                    o.flags.non_finite_accel && o.innovation.is_none() && o.theta_acc_deg.is_none()
                );
                assert!(o.theta_hy_deg.is_some());
            }
            3 => assert!(!o.flags.any() && o.innovation.is_none() && o.theta_hy_deg.is_some()),
            4 => assert!(o.flags.non_finite_quat && o.theta_r_deg.is_none()),
            5 if k > 5 => assert!(o.flags.out_of_order && o.innovation.is_none()),
            _ => {}
        }
        let c = o.calibration;
        assert!(
            c.c1.is_finite() && c.c2.is_finite() && c.p.iter().flatten().all(|v| v.is_finite())
        );
    }
    let s = fuser.stats();
    assert!(s.flagged > 0 && s.no_accel > 0);
}

#[test]
fn deterministic_output() {
    let mut rng = Rng::new(34);
    let mut rig = Rig::new(&mut rng, 20.0);
    rig.dynamic = true;
    rig.acc_noise = 0.05;
    let gonio = Gonio::constant(2.0, 15.0);
    let (c1, c2) = gonio.coeffs(0.0);
    let (st, fl) = calibration_windows(&rig, &gonio, &mut rng);
    let data = generate(
        &rig,
        &flexions(90.0, 5.0, 0.2),
        &gonio,
        20.0,
        20.0,
        100.0,
        &mut rng,
    );
    let cal = Gonio::calibration_for(c1 * 1.05, c2 + 2.0);
    let once = || {
        let al = align(&st, &fl, &cal, &Params::default()).expect("aligns");
        let mut fuser =
            Fuser::new(&al, &cal, &Params::default(), Some((rig.s1, rig.s2))).expect("fuser");
        let frames: Vec<_> = data.frames.iter().map(|f| fuser.push(f)).collect();
        (al, frames)
    };
    assert_eq!(once(), once());
}

#[test]
fn fuser_rejects_non_rotations() {
    let align = AlignmentResult::from_rotations(Matrix3::identity() * 2.0, Matrix3::identity());
    let cal = Gonio::calibration_for(0.5, -7.5);
    let e = Fuser::new(&align, &cal, &Params::default(), None).expect_err("must fail");
    assert!(
        matches!(
            e,
            FusionError::NotARotation {
                what: "thigh alignment",
                ..
            }
        ),
        "{e}"
    );
    let ok = AlignmentResult::from_rotations(Matrix3::identity(), Matrix3::identity());
    let e = Fuser::new(
        &ok,
        &cal,
        &Params::default(),
        Some((Matrix3::zeros(), Matrix3::identity())),
    )
    .expect_err("must fail");
    assert!(
        matches!(
            e,
            FusionError::NotARotation {
                what: "reference S1",
                ..
            }
        ),
        "{e}"
    );
    let _ = SensorFrame::default();
}
