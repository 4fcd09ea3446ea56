//! Alignment (Eq. 5-6) on synthetic data: recovery of known mountings and every failure mode.

use crate::common;

use common::*;
use kneelog_fusion::metrics::{mis_s, mis_s_to_deg};
use kneelog_fusion::{AlignmentError, Params, SensorFrame, align};
use nalgebra::Vector3;

fn gonio() -> Gonio {
    Gonio::constant(2.0, 15.0)
}

fn calib() -> kneelog_fusion::TwoPointCalibration {
    let (c1, c2) = gonio().coeffs(0.0);
    Gonio::calibration_for(c1, c2)
}

#[test]
fn recovers_random_mountings_ideal_data() {
    let mut worst: f64 = 0.0;
    for seed in 0..8 {
        let mut rng = Rng::new(seed);
        let rig = Rig::new(&mut rng, 25.0);
        let (st, fl) = calibration_windows(&rig, &gonio(), &mut rng);
        let res = align(&st, &fl, &calib(), &Params::default()).expect("aligns");
        let e1 = mis_s_to_deg(mis_s(&res.thigh.rotation, &rig.ra1));
        let e2 = mis_s_to_deg(mis_s(&res.shank.rotation, &rig.ra2));
        assert!(
            e1 < 0.5 && e2 < 0.5,
            "seed {seed}: thigh {e1} deg, shank {e2} deg"
        );
        // Same parameters as the truth.
        let (a, b, g) = kneelog_fusion::hinge::decompose(&rig.ra2);
        assert!((res.shank.alpha_deg - a.to_degrees()).abs() < 0.5);
        assert!((res.shank.beta_deg - b.to_degrees()).abs() < 0.5);
        assert!((res.shank.gamma_deg - g.to_degrees()).abs() < 0.5);
        assert!(
            res.residual_rms_mps2 < 1e-6,
            "ideal data residual {}",
            res.residual_rms_mps2
        );
        if let Some(s) = res.second_minimum {
            assert!(s.ratio < 0.1, "ambiguous minimum: {s:?}");
        }
        worst = worst.max(e1).max(e2);
    }
    println!("ideal alignment: worst frame error {worst:.2e} deg");
}

#[test]
fn recovers_mountings_with_dynamics_and_noise() {
    let mut worst: f64 = 0.0;
    for seed in 10..14 {
        let mut rng = Rng::new(seed);
        let mut rig = Rig::new(&mut rng, 25.0);
        rig.dynamic = true;
        rig.acc_noise = 0.02;
        rig.dr_noise = 0.1;
        let (st, fl) = calibration_windows(&rig, &gonio(), &mut rng);
        let res = align(&st, &fl, &calib(), &Params::default()).expect("aligns");
        let e1 = mis_s_to_deg(mis_s(&res.thigh.rotation, &rig.ra1));
        let e2 = mis_s_to_deg(mis_s(&res.shank.rotation, &rig.ra2));
        assert!(
            e1 < 1.0 && e2 < 1.0,
            "seed {seed}: thigh {e1} deg, shank {e2} deg"
        );
        assert!(
            res.alpha1_sd_deg < 1.0 && res.alpha2_sd_deg < 1.0,
            "{res:?}"
        );
        worst = worst.max(e1).max(e2);
        println!(
            "seed {seed}: err thigh {e1:.3} shank {e2:.3} deg, rms {:.3} m/s^2, sd {:.3}/{:.3} deg",
            res.residual_rms_mps2, res.alpha1_sd_deg, res.alpha2_sd_deg
        );
    }
    println!("noisy alignment: worst {worst:.3} deg");
}

fn setup(
    seed: u64,
) -> (
    Rig,
    Vec<kneelog_fusion::SensorFrame>,
    Vec<kneelog_fusion::SensorFrame>,
) {
    let mut rng = Rng::new(seed);
    let rig = Rig::new(&mut rng, 20.0);
    let (st, fl) = calibration_windows(&rig, &gonio(), &mut rng);
    (rig, st, fl)
}

#[test]
fn static_too_short() {
    let (_, st, fl) = setup(1);
    let e = align(&st[..20], &fl, &calib(), &Params::default()).expect_err("must fail");
    assert!(
        matches!(
            e,
            AlignmentError::StaticTooShort {
                frames: 20,
                min: 50,
                ..
            }
        ),
        "{e}"
    );
    let e = align(&[], &fl, &calib(), &Params::default()).expect_err("must fail");
    assert!(
        matches!(e, AlignmentError::StaticTooShort { frames: 0, .. }),
        "{e}"
    );
}

#[test]
fn static_not_static() {
    let (_, _, fl) = setup(2);
    // Use part of the flexions as the "static" window.
    let e = align(&fl[..300], &fl, &calib(), &Params::default()).expect_err("must fail");
    assert!(matches!(e, AlignmentError::NotStatic { .. }), "{e}");
    assert!(e.to_string().contains("not static"));
}

#[test]
fn static_gravity_mismatch() {
    let (_, mut st, fl) = setup(3);
    for f in &mut st {
        // Accelerometer reporting in g instead of m/s^2.
        f.acc_thigh = f.acc_thigh.map(|v| [v[0] / G, v[1] / G, v[2] / G]);
    }
    let e = align(&st, &fl, &calib(), &Params::default()).expect_err("must fail");
    assert!(
        matches!(e, AlignmentError::StaticGravityMismatch { .. }),
        "{e}"
    );
}

#[test]
fn non_finite_input() {
    let (_, mut st, mut fl) = setup(4);
    st[7].acc_shank = Some([f64::NAN, 0.0, 9.8]);
    let e = align(&st, &fl, &calib(), &Params::default()).expect_err("must fail");
    assert!(
        matches!(
            e,
            AlignmentError::NonFinite {
                window: "static",
                index: 7,
                ..
            }
        ),
        "{e}"
    );
    let (_, st, _) = setup(4);
    fl[11].delta_r = f64::INFINITY;
    let e = align(&st, &fl, &calib(), &Params::default()).expect_err("must fail");
    assert!(
        matches!(
            e,
            AlignmentError::NonFinite {
                window: "flexion",
                index: 11,
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn flexion_too_short_and_too_small() {
    let (rig, st, fl) = setup(5);
    let e = align(&st, &fl[..50], &calib(), &Params::default()).expect_err("must fail");
    assert!(
        matches!(e, AlignmentError::FlexionTooShort { frames: 50, .. }),
        "{e}"
    );
    // Missing shank accelerations do not count.
    let mut fl2 = fl.clone();
    for f in fl2.iter_mut().skip(60) {
        f.acc_shank = None;
    }
    let e = align(&st, &fl2, &calib(), &Params::default()).expect_err("must fail");
    assert!(
        matches!(e, AlignmentError::FlexionTooShort { frames: 60, .. }),
        "{e}"
    );
    let mut rng = Rng::new(55);
    let small = generate(
        &rig,
        &flexions(20.0, 5.0, 0.25),
        &gonio(),
        3.0,
        15.0,
        100.0,
        &mut rng,
    );
    let e = align(&st, &small.frames, &calib(), &Params::default()).expect_err("must fail");
    match e {
        AlignmentError::FlexionTooSmall { range_deg, .. } => {
            assert!((range_deg - 20.0).abs() < 0.1)
        }
        other => panic!("{other}"),
    }
}

#[test]
fn residual_too_large() {
    let (_, st, fl) = setup(6);
    // Goniometer sensitivity 60% off: no (alpha1, alpha2) explains the data.
    let (c1, c2) = gonio().coeffs(0.0);
    let wrong = Gonio::calibration_for(1.6 * c1, c2);
    let e = align(&st, &fl, &wrong, &Params::default()).expect_err("must fail");
    assert!(matches!(e, AlignmentError::ResidualTooLarge { .. }), "{e}");
}

#[test]
fn goniometer_sign_error_is_absorbed_as_reversed_knee_axis() {
    // Documented limitation: R21(-theta) = D R21(theta) D with D = diag(1, -1, -1) = Rx(180),
    // so a sign-flipped goniometer is explained exactly by alpha1, alpha2 + 180 deg.
    let (_, st, fl) = setup(6);
    let (c1, c2) = gonio().coeffs(0.0);
    let flipped = Gonio::calibration_for(-c1, -c2);
    let res = align(&st, &fl, &flipped, &Params::default()).expect("fits exactly");
    let ok = align(&st, &fl, &calib(), &Params::default()).expect("aligns");
    let d = (res.shank.alpha_deg - ok.shank.alpha_deg).rem_euclid(360.0);
    assert!((d - 180.0).abs() < 0.5, "{d}");
}

#[test]
fn gravity_along_knee_axis() {
    let mut rng = Rng::new(7);
    let mut rig = Rig::new(&mut rng, 20.0);
    let st = generate(
        &rig,
        &kneelog_fusion_motion_still(),
        &gonio(),
        0.0,
        3.0,
        100.0,
        &mut rng,
    );
    // Flexions lying on the side: the knee axis (body left) points up.
    rig.base = axis_rotation(Vector3::x(), 90.0);
    let fl = generate(
        &rig,
        &flexions(90.0, 5.0, 0.25),
        &gonio(),
        3.0,
        15.0,
        100.0,
        &mut rng,
    );
    let e = align(&st.frames, &fl.frames, &calib(), &Params::default()).expect_err("must fail");
    assert!(
        matches!(e, AlignmentError::GravityAlongKneeAxis { .. }),
        "{e}"
    );
}

fn kneelog_fusion_motion_still() -> Motion {
    Motion::new(|_| 0.0, |_| 0.0)
}

#[test]
fn a_poorly_defined_angle_that_does_not_move_theta_is_harmless() {
    // The thigh never tilts: gravity stays along its x axis, so alpha1 (a rotation about x)
    // is unidentifiable, but it cannot move theta either. Judged by that effect, the
    // alignment passes and says how little the spread matters.
    let mut rng = Rng::new(8);
    let rig = Rig::new(&mut rng, 20.0);
    let st = generate(
        &rig,
        &kneelog_fusion_motion_still(),
        &gonio(),
        0.0,
        3.0,
        100.0,
        &mut rng,
    );
    let fl = generate(
        &rig,
        &flexions(90.0, 5.0, 0.0),
        &gonio(),
        3.0,
        15.0,
        100.0,
        &mut rng,
    );
    let a = align(&st.frames, &fl.frames, &calib(), &Params::default()).expect("harmless");
    assert!(a.alpha1_sd_deg > 3.0, "{}", a.alpha1_sd_deg);
    assert!(a.alpha2_sd_deg < 1.0, "{}", a.alpha2_sd_deg);
    let effect = a.alpha_effect_deg.expect("the effect was judged");
    assert!(
        effect <= kneelog_fusion::alignment::MAX_ALPHA_EFFECT_DEG,
        "{effect}"
    );
}

#[test]
fn the_effect_of_an_alpha_on_theta_depends_on_where_gravity_lies() {
    use kneelog_fusion::alignment::alpha_effect_deg;
    // Shank upright in both; thigh reading gravity along x (upright) or 60 deg towards the
    // sensor z (a mounting still to be turned by Rx(alpha1)): a 10 deg change of alpha1
    // barely moves theta_acc in the first case and moves it by degrees in the second.
    let frame = |thigh: [f64; 3]| SensorFrame {
        acc_thigh: Some(thigh),
        acc_shank: Some([9.81, 0.0, 0.0]),
        delta_r: 0.0,
        ..SensorFrame::default()
    };
    let i = nalgebra::Matrix3::identity();
    let d = 10f64.to_radians();
    let c = 60f64.to_radians();
    let upright = vec![frame([9.81, 0.05, 0.0]); 10];
    let tilted = vec![frame([9.81 * c.cos(), 0.0, 9.81 * c.sin()]); 10];
    let small = alpha_effect_deg(&upright, &i, &i, (0.0, 0.0), (d, 0.0));
    let large = alpha_effect_deg(&tilted, &i, &i, (0.0, 0.0), (d, 0.0));
    assert!(small < 0.1, "{small}");
    assert!(large > 1.0, "{large}");
}

#[test]
fn bad_calibration_is_reported() {
    let (_, st, fl) = setup(9);
    let bad = kneelog_fusion::TwoPointCalibration {
        theta1_deg: 0.0,
        delta_r1: 3.0,
        theta2_deg: 90.0,
        delta_r2: 3.0,
    };
    let e = align(&st, &fl, &bad, &Params::default()).expect_err("must fail");
    assert!(matches!(e, AlignmentError::Calibration(_)), "{e}");
}

#[test]
fn proportional_hip_motion_makes_alignment_sensitive_to_goniometer_error() {
    // Thigh tilt proportional to theta: a goniometer scale error is traded against alpha.
    let mut rng = Rng::new(40);
    let mut rig = Rig::new(&mut rng, 20.0);
    rig.dynamic = true;
    rig.acc_noise = 0.02;
    let (c1, c2) = gonio().coeffs(0.0);
    let wrong = Gonio::calibration_for(0.97 * c1, c2 - 1.0);
    let (st, fl) = calibration_windows(&rig, &gonio(), &mut rng);
    let prop = align(&st, &fl, &wrong, &Params::default()).expect("aligns");
    let e_prop = mis_s_to_deg(mis_s(&prop.thigh.rotation, &rig.ra1));
    let (st, fl) = calibration_windows_independent_hip(&rig, &gonio(), &mut rng);
    let ind = align(&st, &fl, &wrong, &Params::default()).expect("aligns");
    let e_ind = mis_s_to_deg(mis_s(&ind.thigh.rotation, &rig.ra1));
    println!(
        "3%/1deg nominal error: thigh alignment error {e_prop:.2} deg (proportional hip), {e_ind:.3} deg (independent hip); \
         sensitivity {:?} vs {:?}",
        prop.gonio_sensitivity_deg, ind.gonio_sensitivity_deg
    );
    assert!(e_prop > 5.0, "{e_prop}");
    assert!(e_ind < 0.5, "{e_ind}");
    // The reported sensitivity tells the two protocols apart.
    assert!(prop.gonio_sensitivity_deg[0][0] > 10.0 * ind.gonio_sensitivity_deg[0][0]);
}
