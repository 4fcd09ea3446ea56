//! The alignment from what a session holds (`alignment::calibrate`): robust Eq. 6 against
//! impacts, the seated static pose, the gyros' joint axes, and a harmless ill-defined angle.

use crate::common;

use common::*;
use kneelog_fusion::alignment::axis::axes_from_frames;
use kneelog_fusion::alignment::{Aligned, AlignmentParams, Checks, SessionFit, calibrate};
use kneelog_fusion::hinge::r21;
use kneelog_fusion::metrics::{mis_s, mis_s_to_deg};
use kneelog_fusion::{SeelParams, SensorFrame};
use nalgebra::{Matrix3, Vector3};

fn gonio() -> Gonio {
    Gonio::constant(2.0, 15.0)
}

fn calib() -> kneelog_fusion::TwoPointCalibration {
    let (c1, c2) = gonio().coeffs(0.0);
    Gonio::calibration_for(c1, c2)
}

fn run(st: &[SensorFrame], mv: &[SensorFrame], a: &AlignmentParams, fit: SessionFit) -> Aligned {
    calibrate(st, mv, &calib(), a, G, Checks::Lenient, &fit).expect("aligns")
}

/// Worst sensor-to-segment error of the two segments, degrees.
fn errors(al: &Aligned, rig: &Rig) -> (f64, f64) {
    (
        mis_s_to_deg(mis_s(&al.result.thigh.rotation, &rig.ra1)),
        mis_s_to_deg(mis_s(&al.result.shank.rotation, &rig.ra2)),
    )
}

/// Gyro readings (sensor frames, rad/s) for generated frames: the segments' angular
/// velocities from the motion by central differences, `w_sensor = R_a^T w_segment`.
fn add_gyros(frames: &mut [SensorFrame], rig: &Rig, m: &Motion, fs: f64, rng: &mut Rng) {
    let orient = |t: f64| {
        let w1 = rig.base * stand() * r21((m.hip)(t).to_radians());
        let w2 = w1 * r21((m.theta)(t).to_radians()).transpose();
        (w1, w2)
    };
    let vee = |w: Matrix3<f64>, wp: Matrix3<f64>, wm: Matrix3<f64>, h: f64| {
        let s = w.transpose() * (wp - wm) / (2.0 * h);
        Vector3::new(s[(2, 1)], s[(0, 2)], s[(1, 0)])
    };
    let h = 1e-4;
    for (k, f) in frames.iter_mut().enumerate() {
        let t = k as f64 / fs;
        let (w1, w2) = orient(t);
        let (p1, p2) = orient(t + h);
        let (m1, m2) = orient(t - h);
        let g1 = rig.ra1.transpose() * vee(w1, p1, m1, h);
        let g2 = rig.ra2.transpose() * vee(w2, p2, m2, h);
        // A real gyro's noise (it also keeps Seel's residual from being exactly zero).
        let n = 0.01;
        let g1 = g1 + n * Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let g2 = g2 + n * Vector3::new(rng.normal(), rng.normal(), rng.normal());
        f.gyro_thigh = Some([g1.x, g1.y, g1.z]);
        f.gyro_shank = Some([g2.x, g2.y, g2.z]);
    }
}

fn still() -> Motion {
    Motion::new(|_| 0.0, |_| 0.0)
}

/// Knee and hip moving at their own pace (the thigh tilts too: both alphas identifiable).
fn free_motion() -> Motion {
    Motion::new(
        |t| 35.0 * (1.0 - (std::f64::consts::TAU * t / 4.0).cos()),
        |t| 20.0 * (std::f64::consts::TAU * t / 2.9).sin(),
    )
}

#[test]
fn robust_eq6_recovers_the_alphas_with_impacts_where_least_squares_does_not() {
    let mut rng = Rng::new(31);
    let mut rig = Rig::new(&mut rng, 25.0);
    rig.acc_noise = 0.02;
    let st = generate(&rig, &still(), &gonio(), 0.0, 3.0, 100.0, &mut rng);
    // Heel strikes: 3 frames of 8 g on the shank twice a second, in a varying direction.
    let mut m = free_motion();
    m.shank_extra = Box::new(|t: f64| {
        let phase = (t * 100.0).round() as i64 % 50;
        if phase < 3 {
            Vector3::new(40.0, 60.0 * (0.7 * t).sin(), 50.0 * (1.3 * t).cos())
        } else {
            Vector3::zeros()
        }
    });
    let mv = generate(&rig, &m, &gonio(), 3.0, 30.0, 100.0, &mut rng);
    let a = AlignmentParams::default();
    let plain = run(&st.frames, &mv.frames, &a, SessionFit::default());
    let robust = run(
        &st.frames,
        &mv.frames,
        &a,
        SessionFit {
            robust: true,
            ..SessionFit::default()
        },
    );
    let (p1, p2) = errors(&plain, &rig);
    let (r1, r2) = errors(&robust, &rig);
    println!("impacts: least squares {p1:.2} / {p2:.2} deg, robust {r1:.2} / {r2:.2} deg");
    assert!(p1.max(p2) > 3.0, "least squares {p1:.2} / {p2:.2}");
    assert!(r1.max(r2) < 0.5, "robust {r1:.2} / {r2:.2}");

    // Outliers below the impact level: the Huber loss alone (no prior weights, nothing
    // excluded) still beats least squares.
    let mut m = free_motion();
    m.shank_extra = Box::new(|t: f64| {
        let phase = (t * 100.0).round() as i64 % 20;
        if phase < 2 {
            Vector3::new(0.0, 4.0 * (0.9 * t).sin().signum(), 4.0)
        } else {
            Vector3::zeros()
        }
    });
    let mv = generate(&rig, &m, &gonio(), 3.0, 30.0, 100.0, &mut rng);
    let mut huber_only = AlignmentParams::default();
    huber_only.robust.impact_mps2 = 1e6;
    huber_only.robust.dynamic_scale_mps2 = 1e6;
    huber_only.robust.gyro_scale_rad_s = 1e6;
    huber_only.robust.knee_rate_scale_deg_s = 1e9;
    let plain = run(&st.frames, &mv.frames, &huber_only, SessionFit::default());
    let robust = run(
        &st.frames,
        &mv.frames,
        &huber_only,
        SessionFit {
            robust: true,
            ..SessionFit::default()
        },
    );
    let (p1, p2) = errors(&plain, &rig);
    let (r1, r2) = errors(&robust, &rig);
    println!("outliers: least squares {p1:.2} / {p2:.2} deg, Huber {r1:.2} / {r2:.2} deg");
    assert!(r2 < 0.5 * p2, "Huber {r2:.2} vs least squares {p2:.2}");
}

#[test]
fn a_seated_rest_with_the_goniometer_angle_recovers_a_known_alignment() {
    let mut rng = Rng::new(32);
    let mut rig = Rig::new(&mut rng, 25.0);
    rig.acc_noise = 0.02;
    // Seated: hip and knee at 90 deg, so the thigh is horizontal and the shank upright.
    let seated = Motion::new(|_| 90.0, |_| 90.0);
    let st = generate(&rig, &seated, &gonio(), 0.0, 3.0, 100.0, &mut rng);
    // Then leg swings and trunk sway while seated (knee and hip at their own pace).
    let m = Motion::new(
        |t| 90.0 - 40.0 * (1.0 - (std::f64::consts::TAU * t / 4.0).cos()),
        |t| 90.0 - 25.0 * (1.0 - (std::f64::consts::TAU * t / 3.1).cos()),
    );
    let mv = generate(&rig, &m, &gonio(), 3.0, 30.0, 100.0, &mut rng);
    let a = AlignmentParams::default();
    let fit = |allow_seated| SessionFit {
        robust: true,
        allow_seated,
        joint_axes: None,
    };
    let seated = run(&st.frames, &mv.frames, &a, fit(true));
    let upright = run(&st.frames, &mv.frames, &a, fit(false));
    let (s1, s2) = errors(&seated, &rig);
    let (u1, u2) = errors(&upright, &rig);
    println!("seated model {s1:.2} / {s2:.2} deg, upright assumption {u1:.2} / {u2:.2} deg");
    assert!(s1 < 1.0 && s2 < 1.0, "seated model {s1:.2} / {s2:.2}");
    assert!(
        u1 > 30.0,
        "the upright assumption cannot hold here: {u1:.2}"
    );
    assert!(
        seated.notes.iter().any(|n| n.contains("seated")),
        "{:?}",
        seated.notes
    );
}

#[test]
fn the_gyro_joint_axes_recover_a_known_alignment_without_flexion_windows() {
    let mut rng = Rng::new(33);
    let mut rig = Rig::new(&mut rng, 25.0);
    rig.acc_noise = 0.02;
    // Mid-segment sensors and brisk movement: lever-arm accelerations bias Eq. 6.
    rig.dynamic = true;
    rig.pos1 = Vector3::new(0.22, 0.07, 0.02);
    rig.pos2 = Vector3::new(-0.22, 0.06, -0.02);
    let st = generate(&rig, &still(), &gonio(), 0.0, 3.0, 100.0, &mut rng);
    // Squats: the thigh tilts mostly in proportion to the knee angle, so Eq. 6 trades an
    // error of the nominal goniometer calibration against the alignment; the gyros' axes
    // do not depend on the goniometer (a little sway of their own makes the two segments'
    // rates independent, which Seel's fit needs).
    let m = Motion::new(
        |t| 40.0 * (1.0 - (std::f64::consts::TAU * t / 1.2).cos()),
        |t| 1.5 * (std::f64::consts::TAU * t / 0.7).sin(),
    );
    let mut mv = generate(&rig, &m, &gonio(), 3.0, 30.0, 100.0, &mut rng);
    add_gyros(&mut mv.frames, &rig, &m, 100.0, &mut rng);
    let (c1, c2) = gonio().coeffs(0.0);
    let off = Gonio::calibration_for(1.2 * c1, c2 + 4.0);
    let nominal = off.coefficients().expect("calibration");
    let axes = axes_from_frames(&mv.frames, &nominal, &SeelParams::default()).expect("axes");
    let a = AlignmentParams::default();
    let fit = |joint_axes| SessionFit {
        robust: true,
        allow_seated: false,
        joint_axes,
    };
    let go = |f: SessionFit| {
        calibrate(&st.frames, &mv.frames, &off, &a, G, Checks::Lenient, &f).expect("aligns")
    };
    let without = go(fit(None));
    let with = go(fit(Some(axes)));
    let (w1, w2) = errors(&with, &rig);
    let (o1, o2) = errors(&without, &rig);
    println!(
        "joint axes {w1:.2} / {w2:.2} deg, Eq. 6 alone {o1:.2} / {o2:.2} deg; {:?}",
        with.notes
    );
    assert!(w1 < 0.5 && w2 < 0.5, "with the axes {w1:.2} / {w2:.2}");
    assert!(o1 > 1.0, "Eq. 6 alone {o1:.2} / {o2:.2}");
    assert!(
        with.notes.iter().any(|n| n.contains("used: thigh axis")),
        "{:?}",
        with.notes
    );
}

#[test]
fn a_poorly_defined_angle_that_barely_moves_theta_goes_on_with_a_note() {
    // The thigh never tilts: alpha1 is unidentifiable but cannot move theta.
    let mut rng = Rng::new(8);
    let rig = Rig::new(&mut rng, 20.0);
    let st = generate(&rig, &still(), &gonio(), 0.0, 3.0, 100.0, &mut rng);
    let mv = generate(
        &rig,
        &flexions(90.0, 5.0, 0.0),
        &gonio(),
        3.0,
        15.0,
        100.0,
        &mut rng,
    );
    let a = AlignmentParams::default();
    for robust in [false, true] {
        let al = run(
            &st.frames,
            &mv.frames,
            &a,
            SessionFit {
                robust,
                ..SessionFit::default()
            },
        );
        assert!(al.result.alpha1_sd_deg > a.max_alpha_sd_deg, "{robust}");
        assert!(al.warnings.is_empty(), "{robust}: {:?}", al.warnings);
        assert!(
            al.notes.iter().any(|n| n.contains("harmless, going on")),
            "{robust}: {:?}",
            al.notes
        );
    }
    // The paper's procedure says the same.
    let paper = kneelog_fusion::pipeline::align_with(
        &st.frames,
        &mv.frames,
        &calib(),
        &kneelog_fusion::Params::default(),
        Checks::Lenient,
    )
    .expect("aligns");
    assert!(paper.warnings.is_empty(), "{:?}", paper.warnings);
    assert!(
        paper.notes.iter().any(|n| n.contains("harmless, going on")),
        "{:?} {:?}",
        paper.notes,
        paper.result
    );
}
