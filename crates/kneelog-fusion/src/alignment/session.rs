//! The alignment from what a session holds: the static pose from any quiet stretch, upright
//! or seated, and Eq. 6 over any movement (robust), with the gyros' joint axes where they
//! exist. [`super::two_step`] stays the paper's procedure on its calibration windows.
//!
//! Seated pose (docs/fusion.md): the shank is taken as upright and the thigh's gravity
//! direction as `R21(theta_s)^T e_x` from the goniometer's angle `theta_s` in the pose
//! (Eq. 5 assumes both upright). With `R_1 = R21(theta_s)^T Rx(a1) R_s1` and
//! `R_2 = Rx(a2) R_s2`, Eq. 6's residual becomes
//! `R21(theta_s)^T (Rx(a2) eta2* - R21(theta_k - theta_s) Rx(a1) eta1*)`: the same problem
//! with `theta_k - theta_s`, since rotations about z commute.

use nalgebra::{Matrix3, Vector3};

use super::axis::{AxisEstimate, alpha_from_axis, axis_alpha_sds};
use super::robust::{RobustFit, Sample, robust_alphas, samples};
use super::{
    Aligned, AlignmentError, AlignmentParams, AlignmentResult, AlphaFit, Checker, Checks,
    FlexionSums, MAX_ALPHA_EFFECT_DEG, MAX_ALPHA_PERTURBATION_DEG, SecondMinimum, SegmentAlignment,
    StaticTilts, accumulate, alpha_effect_deg, alpha_sds, fit_alphas, refine, static_tilts,
    wrap_pi, xy_fraction,
};
use crate::frame::SensorFrame;
use crate::goniometer::TwoPointCalibration;
use crate::hinge::{decompose, r21, rx};

/// Eq. 6 and the joint axis agree when their alphas differ by at most this many combined
/// standard errors plus [`AXIS_AGREEMENT_DEG`].
pub const AXIS_AGREEMENT_SIGMAS: f64 = 3.0;

/// Slack of that agreement, degrees (the gyro and accelerometer frames of a unit may differ
/// by a degree or two).
pub const AXIS_AGREEMENT_DEG: f64 = 2.0;

/// A static window whose mean knee angle exceeds this is modelled as a seated rest, deg.
pub const SEATED_MIN_DEG: f64 = 45.0;

/// Eq. 6's sums over the movement and what came with them.
struct Fitted {
    /// Sums at the final weights.
    sums: FlexionSums,
    /// Effective frame count (the weight sum when robust).
    nf: f64,
    /// Knee range over the frames used, degrees.
    range: f64,
    /// First frame time, ns.
    f0: u64,
    /// Last frame time, ns.
    f1: u64,
    /// The robust fit with its samples, when robust.
    robust: Option<(RobustFit, Vec<Sample>)>,
}

/// How the static pose was modelled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StaticPose {
    /// Both segments upright (Eq. 5).
    Upright,
    /// Shank upright, thigh inclined by the goniometer's angle (degrees) in the pose.
    Seated {
        /// Mean nominal goniometer angle over the static window, degrees.
        theta_deg: f64,
    },
}

/// What [`calibrate`] may use beyond the paper's procedure.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SessionFit {
    /// Robust Eq. 6 (prior weights, impacts out, Huber IRLS) instead of least squares.
    pub robust: bool,
    /// Model a static window with the knee bent beyond [`SEATED_MIN_DEG`] as seated.
    pub allow_seated: bool,
    /// Joint axes from the gyros (Seel 2014): choose Eq. 6's basin and replace an alpha
    /// that Eq. 6 leaves poorly defined.
    pub joint_axes: Option<AxisEstimate>,
}

/// The alignment over a static stretch and any movement (see the module docs); quality
/// checks as in [`super::two_step`], and `notes` say what the fit chose.
pub fn calibrate(
    static_frames: &[SensorFrame],
    motion_frames: &[SensorFrame],
    calib: &TwoPointCalibration,
    a: &AlignmentParams,
    gravity_mps2: f64,
    checks: Checks,
    opts: &SessionFit,
) -> Result<Aligned, AlignmentError> {
    let mut checker = Checker::new(checks);
    let mut notes = Vec::new();
    let coeffs = calib.coefficients()?;
    let tilts = static_tilts(static_frames, a, gravity_mps2)?;
    let pose = static_pose(static_frames, &coeffs, opts.allow_seated);
    let offset = match pose {
        StaticPose::Upright => 0.0,
        StaticPose::Seated { theta_deg } => theta_deg,
    };
    let theta_of = |dr: f64| coeffs.theta_deg(dr) - offset;

    let fitted = if opts.robust {
        robust_flexion(
            motion_frames,
            &theta_of,
            &tilts,
            gravity_mps2,
            a,
            &mut notes,
        )?
    } else {
        least_squares_flexion(motion_frames, &theta_of, &tilts, a)?
    };
    if fitted.range < a.min_flexion_range_deg {
        return Err(AlignmentError::FlexionTooSmall {
            range_deg: fitted.range,
            min_deg: a.min_flexion_range_deg,
        });
    }
    let mut fit: AlphaFit = match &fitted.robust {
        Some((rf, _)) => rf.fit,
        None => fit_alphas(&fitted.sums, a),
    };
    // Which alpha came from the joint axis rather than Eq. 6.
    let from_axis = match &opts.joint_axes {
        Some(est) => joint_axis_step(
            est,
            &tilts,
            &fitted.sums,
            fitted.nf,
            a,
            &mut fit,
            &mut notes,
        ),
        None => [false, false],
    };
    let (rms, r1, r2, xy) = residual_and_plane_checks(
        motion_frames,
        &tilts,
        offset,
        &fit,
        fitted.nf,
        a,
        &mut checker,
    )?;
    let spread = alpha_spread_check(
        motion_frames,
        &tilts,
        &fit,
        fitted.nf,
        from_axis,
        a,
        &mut checker,
    )?;
    let sens = sensitivity(
        &fitted.robust,
        motion_frames,
        &theta_of,
        (&tilts.rs1, &tilts.rs2),
        &fit,
        a,
    )?;
    if let StaticPose::Seated { theta_deg } = pose {
        notes.push(format!(
            "static pose seated (knee {theta_deg:.1} deg): shank taken upright, thigh inclined by the goniometer's angle; the thigh's alignment about the knee axis is only as good as the goniometer there"
        ));
    }
    let result = session_result(&tilts, &fitted, &fit, (rms, r1, r2, xy), spread, sens);
    notes.extend(super::harmless_note(&result, a));
    Ok(Aligned {
        result,
        warnings: checker.warnings,
        notes,
    })
}

/// Robust Eq. 6 over the movement: the samples (impacts out), Huber IRLS, and the sums at
/// the final weights.
fn robust_flexion(
    motion_frames: &[SensorFrame],
    theta_of: &dyn Fn(f64) -> f64,
    tilts: &StaticTilts,
    gravity_mps2: f64,
    a: &AlignmentParams,
    notes: &mut Vec<String>,
) -> Result<Fitted, AlignmentError> {
    let (smp, impacts) = samples(
        motion_frames,
        theta_of,
        (&tilts.rs1, &tilts.rs2),
        gravity_mps2,
        &a.robust,
    );
    let used: Vec<&Sample> = smp.iter().filter(|s| s.prior > 0.0).collect();
    if used.len() < a.min_flexion_frames {
        return Err(AlignmentError::FlexionTooShort {
            frames: used.len(),
            min: a.min_flexion_frames,
        });
    }
    let (lo, hi) = used
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), s| {
            (l.min(s.theta_deg), h.max(s.theta_deg))
        });
    let rf = robust_alphas(&smp, a);
    let mut sums = FlexionSums::default();
    for (s, &w) in smp.iter().zip(&rf.weights) {
        if w > 0.0 {
            sums.push_weighted(s.theta_deg, &s.e1, &s.e2, w);
        }
    }
    notes.push(format!(
            "robust Eq. 6 over {} frames ({} impact frames left out, effective weight {:.0}, Huber threshold {:.2} m/s^2, {} reweightings)",
            smp.len(),
            impacts,
            rf.weight_sum,
            rf.huber_c_mps2,
            rf.iterations
        ));
    let times = motion_frames.iter().map(|f| f.t_ns);
    let (f0, f1) = times.fold((u64::MAX, 0), |(l, h), t| (l.min(t), h.max(t)));
    let nf = rf.weight_sum;
    Ok(Fitted {
        sums,
        nf,
        range: hi - lo,
        f0,
        f1,
        robust: Some((rf, smp)),
    })
}

/// Least-squares Eq. 6's sums over the movement, every usable frame at weight one.
fn least_squares_flexion(
    motion_frames: &[SensorFrame],
    theta_of: &dyn Fn(f64) -> f64,
    tilts: &StaticTilts,
    a: &AlignmentParams,
) -> Result<Fitted, AlignmentError> {
    let (sums, tmin, tmax, f0, f1) = accumulate(motion_frames, theta_of, &tilts.rs1, &tilts.rs2)?;
    if sums.n < a.min_flexion_frames {
        return Err(AlignmentError::FlexionTooShort {
            frames: sums.n,
            min: a.min_flexion_frames,
        });
    }
    Ok(Fitted {
        sums,
        nf: sums.n as f64,
        range: tmax - tmin,
        f0,
        f1,
        robust: None,
    })
}

/// The joint-axis step: each alpha from the gyros' axis where Eq. 6's is the worse
/// conditioned or disagrees (the other then refitted to it), noted; which alphas came from
/// the axis.
fn joint_axis_step(
    est: &AxisEstimate,
    tilts: &StaticTilts,
    sums: &FlexionSums,
    nf: f64,
    a: &AlignmentParams,
    fit: &mut AlphaFit,
    notes: &mut Vec<String>,
) -> [bool; 2] {
    let (rs1, rs2) = (&tilts.rs1, &tilts.rs2);
    let (s1, x1) = alpha_from_axis(rs1, &est.axes.j1);
    let (s2, x2) = alpha_from_axis(rs2, &est.axes.j2);
    let sa = axis_alpha_sds(rs1, rs2, est);
    if !(s1.is_finite() && s2.is_finite()) {
        return [false, false];
    }
    let (sd1, sd2) = alpha_sds(fit, nf, a);
    // Eq. 6 keeps an alpha only where it is the better conditioned and agrees with
    // the axis; else the axis (a kinematic fit, free of dynamic accelerations and of
    // the goniometer's error) is the better estimate.
    let keep = |al: f64, s: f64, sd: f64, sa: f64| {
        sd <= sa
            && wrap_pi(al - s).to_degrees().abs()
                <= AXIS_AGREEMENT_SIGMAS * sd.hypot(sa) + AXIS_AGREEMENT_DEG
    };
    let from_axis = [
        !keep(fit.alpha1, s1, sd1, sa[0]),
        !keep(fit.alpha2, s2, sd2, sa[1]),
    ];
    let (eq1, eq2) = (fit.alpha1, fit.alpha2);
    let (mut a1, mut a2) = (fit.alpha1, fit.alpha2);
    match from_axis {
        [true, true] => (a1, a2) = (s1, s2),
        [true, false] => {
            a1 = s1;
            a2 = best_alpha2(sums, a1);
        }
        [false, true] => {
            a2 = s2;
            a1 = best_alpha1(sums, a2);
        }
        [false, false] => {}
    }
    if from_axis.contains(&true) {
        fit.second = Some((fit.alpha1, fit.alpha2, fit.f_min));
        fit.alpha1 = a1;
        fit.alpha2 = a2;
        fit.f_min = sums.objective(a1, a2);
        fit.hessian = sums.hessian(a1, a2);
    }
    notes.push(format!(
        "joint axes (Seel 2014, {} frames, {:.3} rad/s RMS): alpha {:.1} / {:.1} deg (sd {:.2} / {:.2}) against Eq. 6's {:.1} / {:.1} deg (sd {:.2} / {:.2}; axis off the y-z plane {:.1} / {:.1} deg); used: thigh {}, shank {}",
        est.axes.frames,
        est.axes.rms_rad_s,
        s1.to_degrees(),
        s2.to_degrees(),
        sa[0],
        sa[1],
        eq1.to_degrees(),
        eq2.to_degrees(),
        sd1,
        sd2,
        x1.asin().to_degrees(),
        x2.asin().to_degrees(),
        if from_axis[0] { "axis" } else { "Eq. 6" },
        if from_axis[1] { "axis" } else { "Eq. 6" },
    ));
    from_axis
}

/// The residual and in-plane checks at the chosen alphas; the residual RMS, both
/// sensor-to-segment rotations (the thigh's through the seated offset) and the in-plane
/// fraction.
fn residual_and_plane_checks(
    motion_frames: &[SensorFrame],
    tilts: &StaticTilts,
    offset: f64,
    fit: &AlphaFit,
    nf: f64,
    a: &AlignmentParams,
    checker: &mut Checker,
) -> Result<(f64, Matrix3<f64>, Matrix3<f64>, f64), AlignmentError> {
    let rms = checker.residual(fit, nf, a)?;
    let pre1 = r21(offset.to_radians()).transpose();
    let r1 = pre1 * rx(fit.alpha1) * tilts.rs1;
    let r2 = rx(fit.alpha2) * tilts.rs2;
    let xy = xy_fraction(motion_frames, &r1, &r2);
    if xy < a.min_xy_fraction {
        checker.check(AlignmentError::GravityAlongKneeAxis {
            xy_fraction: xy,
            min: a.min_xy_fraction,
        })?;
    }
    Ok((rms, r1, r2, xy))
}

/// The alphas' spread check, judged by its effect on theta; both sds and that effect when
/// judged.
fn alpha_spread_check(
    motion_frames: &[SensorFrame],
    tilts: &StaticTilts,
    fit: &AlphaFit,
    nf: f64,
    from_axis: [bool; 2],
    a: &AlignmentParams,
    checker: &mut Checker,
) -> Result<(f64, f64, Option<f64>), AlignmentError> {
    let (sd1, sd2) = alpha_sds(fit, nf, a);
    // Only the spread of an alpha that Eq. 6 set counts, and only by its effect on theta.
    let d = |sd: f64, axis: bool| {
        if axis || sd <= a.max_alpha_sd_deg {
            0.0
        } else {
            sd.min(MAX_ALPHA_PERTURBATION_DEG).to_radians()
        }
    };
    let (d1, d2) = (d(sd1, from_axis[0]), d(sd2, from_axis[1]));
    let mut alpha_effect = 0.0;
    let mut judged = false;
    if d1 > 0.0 || d2 > 0.0 {
        judged = true;
        alpha_effect = alpha_effect_deg(
            motion_frames,
            &tilts.rs1,
            &tilts.rs2,
            (fit.alpha1, fit.alpha2),
            (d1, d2),
        );
        if alpha_effect.is_nan() || alpha_effect > MAX_ALPHA_EFFECT_DEG {
            checker.check(AlignmentError::PoorlyDefined {
                alpha1_sd_deg: sd1,
                alpha2_sd_deg: sd2,
                max_deg: a.max_alpha_sd_deg,
                theta_effect_deg: alpha_effect,
            })?;
        }
    }
    Ok((sd1, sd2, judged.then_some(alpha_effect)))
}

/// The result from the phases' outputs: `(rms, r1, r2, xy)` from the residual and in-plane
/// checks, `(sd1, sd2, alpha effect)` from the spread check.
fn session_result(
    tilts: &StaticTilts,
    fitted: &Fitted,
    fit: &AlphaFit,
    (rms, r1, r2, xy): (f64, Matrix3<f64>, Matrix3<f64>, f64),
    (sd1, sd2, alpha_effect): (f64, f64, Option<f64>),
    sens: [[f64; 2]; 2],
) -> AlignmentResult {
    let nf = fitted.nf;
    let second_minimum = fit.second.map(|(s1, s2, fs)| {
        let rms2 = (fs / nf).sqrt();
        SecondMinimum {
            alpha1_deg: s1.to_degrees(),
            alpha2_deg: s2.to_degrees(),
            rms_mps2: rms2,
            ratio: if rms2 > 0.0 { rms / rms2 } else { 1.0 },
        }
    });
    let seg = |rotation: Matrix3<f64>, st: &super::StaticStats| {
        let (al, be, ga) = decompose(&rotation);
        SegmentAlignment {
            alpha_deg: al.to_degrees(),
            beta_deg: be.to_degrees(),
            gamma_deg: ga.to_degrees(),
            rotation,
            static_mean: [st.mean.x, st.mean.y, st.mean.z],
            static_std_mps2: st.std_norm,
            static_frames: st.n,
        }
    };
    let (st1, st2) = (&tilts.st1, &tilts.st2);
    AlignmentResult {
        thigh: seg(r1, st1),
        shank: seg(r2, st2),
        residual_rms_mps2: rms,
        alpha1_sd_deg: sd1,
        alpha2_sd_deg: sd2,
        second_minimum,
        gonio_sensitivity_deg: sens,
        flexion_frames: fitted.robust.as_ref().map_or(fitted.sums.n, |(rf, _)| {
            rf.weights.iter().filter(|w| **w > 0.0).count()
        }),
        flexion_range_deg: fitted.range,
        xy_fraction: xy,
        static_start_ns: st1.t0.min(st2.t0),
        static_end_ns: st1.t1.max(st2.t1),
        flexion_start_ns: fitted.f0,
        flexion_end_ns: fitted.f1,
        alpha_effect_deg: alpha_effect,
    }
}

/// The static pose of a window: seated when allowed and the mean nominal knee angle is
/// beyond [`SEATED_MIN_DEG`].
pub fn static_pose(
    frames: &[SensorFrame],
    coeffs: &crate::goniometer::Coefficients,
    allow_seated: bool,
) -> StaticPose {
    let (sum, n) = frames
        .iter()
        .filter(|f| f.delta_r.is_finite())
        .fold((0.0, 0usize), |(s, n), f| {
            (s + coeffs.theta_deg(f.delta_r), n + 1)
        });
    let theta = if n > 0 { sum / n as f64 } else { 0.0 };
    if allow_seated && theta > SEATED_MIN_DEG {
        StaticPose::Seated { theta_deg: theta }
    } else {
        StaticPose::Upright
    }
}

/// The alpha2 minimising Eq. 6 for a fixed alpha1 (closed form: `u(a2) . M u(a1)` is largest).
fn best_alpha2(s: &FlexionSums, a1: f64) -> f64 {
    let v: Vector3<f64> = s.m * super::u(a1);
    v.z.atan2(v.y)
}

/// The alpha1 minimising Eq. 6 for a fixed alpha2.
fn best_alpha1(s: &FlexionSums, a2: f64) -> f64 {
    let v: Vector3<f64> = s.m.transpose() * super::u(a2);
    v.z.atan2(v.y)
}

/// The alphas' sensitivity to the goniometer's nominal calibration (see
/// `AlignmentResult::gonio_sensitivity_deg`), on the robust fit's final weights when robust.
fn sensitivity(
    robust: &Option<(RobustFit, Vec<Sample>)>,
    frames: &[SensorFrame],
    theta_of: &dyn Fn(f64) -> f64,
    (rs1, rs2): (&Matrix3<f64>, &Matrix3<f64>),
    fit: &AlphaFit,
    a: &AlignmentParams,
) -> Result<[[f64; 2]; 2], AlignmentError> {
    let mut sens = [[0.0; 2]; 2];
    for (row, k, o) in [(0usize, 1.01f64, 0.0f64), (1, 1.0, 1.0)] {
        let ps = match robust {
            Some((rf, smp)) => {
                let mut ps = FlexionSums::default();
                for (s, &w) in smp.iter().zip(&rf.weights) {
                    if w > 0.0 {
                        ps.push_weighted(k * s.theta_deg + o, &s.e1, &s.e2, w);
                    }
                }
                ps
            }
            None => accumulate(frames, &|dr| k * theta_of(dr) + o, rs1, rs2)?.0,
        };
        let (p1, p2, _) = refine(&ps, (fit.alpha1, fit.alpha2), a.refine_max_iter);
        sens[row] = [
            wrap_pi(p1 - fit.alpha1).to_degrees().abs(),
            wrap_pi(p2 - fit.alpha2).to_degrees().abs(),
        ];
    }
    Ok(sens)
}
