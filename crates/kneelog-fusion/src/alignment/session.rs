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
    Aligned, AlignmentError, AlignmentParams, AlignmentResult, AlphaFit, Checks, FlexionSums,
    MAX_ALPHA_EFFECT_DEG, MAX_ALPHA_PERTURBATION_DEG, SecondMinimum, Segment, SegmentAlignment,
    accumulate, alpha_effect_deg, alpha_sds, fit_alphas, refine, static_stats, wrap_pi,
    xy_fraction,
};
use crate::frame::SensorFrame;
use crate::goniometer::TwoPointCalibration;
use crate::hinge::{decompose, r21, rs, rx, static_angles};

/// Eq. 6 and the joint axis agree when their alphas differ by at most this many combined
/// standard errors plus [`AXIS_AGREEMENT_DEG`].
pub const AXIS_AGREEMENT_SIGMAS: f64 = 3.0;

/// Slack of that agreement, degrees (the gyro and accelerometer frames of a unit may differ
/// by a degree or two).
pub const AXIS_AGREEMENT_DEG: f64 = 2.0;

/// A static window whose mean knee angle exceeds this is modelled as a seated rest, deg.
pub const SEATED_MIN_DEG: f64 = 45.0;

/// Sums at the final weights, effective frame count, knee range (deg), first and last
/// frame time (ns), and the robust fit with its samples when robust.
type Fitted = (
    FlexionSums,
    f64,
    f64,
    u64,
    u64,
    Option<(RobustFit, Vec<Sample>)>,
);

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
    let mut warnings = Vec::new();
    let mut notes = Vec::new();
    let mut check = |e: AlignmentError| -> Result<(), AlignmentError> {
        match checks {
            Checks::Strict => Err(e),
            Checks::Lenient => {
                warnings.push(e);
                Ok(())
            }
        }
    };
    let coeffs = calib.coefficients()?;
    let st1 = static_stats(static_frames, Segment::Thigh, a, gravity_mps2)?;
    let st2 = static_stats(static_frames, Segment::Shank, a, gravity_mps2)?;
    let (beta1, gamma1) = static_angles(&st1.mean);
    let (beta2, gamma2) = static_angles(&st2.mean);
    let rs1 = rs(beta1, gamma1);
    let rs2 = rs(beta2, gamma2);
    let pose = static_pose(static_frames, &coeffs, opts.allow_seated);
    let offset = match pose {
        StaticPose::Upright => 0.0,
        StaticPose::Seated { theta_deg } => theta_deg,
    };
    let theta_of = |dr: f64| coeffs.theta_deg(dr) - offset;

    let (sums, nf, range, f0, f1, robust): Fitted = if opts.robust {
        let (smp, impacts) = samples(
            motion_frames,
            &theta_of,
            (&rs1, &rs2),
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
        (sums, nf, hi - lo, f0, f1, Some((rf, smp)))
    } else {
        let (sums, tmin, tmax, f0, f1) = accumulate(motion_frames, &theta_of, &rs1, &rs2)?;
        if sums.n < a.min_flexion_frames {
            return Err(AlignmentError::FlexionTooShort {
                frames: sums.n,
                min: a.min_flexion_frames,
            });
        }
        (sums, sums.n as f64, tmax - tmin, f0, f1, None)
    };
    if range < a.min_flexion_range_deg {
        return Err(AlignmentError::FlexionTooSmall {
            range_deg: range,
            min_deg: a.min_flexion_range_deg,
        });
    }
    let mut fit: AlphaFit = match &robust {
        Some((rf, _)) => rf.fit,
        None => fit_alphas(&sums, a),
    };
    // Which alpha came from the joint axis rather than Eq. 6.
    let mut from_axis = [false, false];
    if let Some(est) = &opts.joint_axes {
        let (s1, x1) = alpha_from_axis(&rs1, &est.axes.j1);
        let (s2, x2) = alpha_from_axis(&rs2, &est.axes.j2);
        let sa = axis_alpha_sds(&rs1, &rs2, est);
        if s1.is_finite() && s2.is_finite() {
            let (sd1, sd2) = alpha_sds(&fit, nf, a);
            // Eq. 6 keeps an alpha only where it is the better conditioned and agrees with
            // the axis; else the axis (a kinematic fit, free of dynamic accelerations and of
            // the goniometer's error) is the better estimate.
            let keep = |al: f64, s: f64, sd: f64, sa: f64| {
                sd <= sa
                    && wrap_pi(al - s).to_degrees().abs()
                        <= AXIS_AGREEMENT_SIGMAS * sd.hypot(sa) + AXIS_AGREEMENT_DEG
            };
            from_axis = [
                !keep(fit.alpha1, s1, sd1, sa[0]),
                !keep(fit.alpha2, s2, sd2, sa[1]),
            ];
            let (eq1, eq2) = (fit.alpha1, fit.alpha2);
            let (mut a1, mut a2) = (fit.alpha1, fit.alpha2);
            match from_axis {
                [true, true] => (a1, a2) = (s1, s2),
                [true, false] => {
                    a1 = s1;
                    a2 = best_alpha2(&sums, a1);
                }
                [false, true] => {
                    a2 = s2;
                    a1 = best_alpha1(&sums, a2);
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
        }
    }
    let rms = (fit.f_min / nf).sqrt();
    if rms > a.max_residual_rms_mps2 {
        check(AlignmentError::ResidualTooLarge {
            rms_mps2: rms,
            max_mps2: a.max_residual_rms_mps2,
            alpha1_deg: fit.alpha1.to_degrees(),
            alpha2_deg: fit.alpha2.to_degrees(),
        })?;
    }
    let pre1 = r21(offset.to_radians()).transpose();
    let r1 = pre1 * rx(fit.alpha1) * rs1;
    let r2 = rx(fit.alpha2) * rs2;
    let xy = xy_fraction(motion_frames, &r1, &r2);
    if xy < a.min_xy_fraction {
        check(AlignmentError::GravityAlongKneeAxis {
            xy_fraction: xy,
            min: a.min_xy_fraction,
        })?;
    }
    let (sd1, sd2) = alpha_sds(&fit, nf, a);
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
            &rs1,
            &rs2,
            (fit.alpha1, fit.alpha2),
            (d1, d2),
        );
        if alpha_effect.is_nan() || alpha_effect > MAX_ALPHA_EFFECT_DEG {
            check(AlignmentError::PoorlyDefined {
                alpha1_sd_deg: sd1,
                alpha2_sd_deg: sd2,
                max_deg: a.max_alpha_sd_deg,
                theta_effect_deg: alpha_effect,
            })?;
        }
    }
    let sens = sensitivity(&robust, motion_frames, &theta_of, (&rs1, &rs2), &fit, a)?;
    let second_minimum = fit.second.map(|(s1, s2, fs)| {
        let rms2 = (fs / nf).sqrt();
        SecondMinimum {
            alpha1_deg: s1.to_degrees(),
            alpha2_deg: s2.to_degrees(),
            rms_mps2: rms2,
            ratio: if rms2 > 0.0 { rms / rms2 } else { 1.0 },
        }
    });
    if let StaticPose::Seated { theta_deg } = pose {
        notes.push(format!(
            "static pose seated (knee {theta_deg:.1} deg): shank taken upright, thigh inclined by the goniometer's angle; the thigh's alignment about the knee axis is only as good as the goniometer there"
        ));
    }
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
    let result = AlignmentResult {
        thigh: seg(r1, &st1),
        shank: seg(r2, &st2),
        residual_rms_mps2: rms,
        alpha1_sd_deg: sd1,
        alpha2_sd_deg: sd2,
        second_minimum,
        gonio_sensitivity_deg: sens,
        flexion_frames: robust.as_ref().map_or(sums.n, |(rf, _)| {
            rf.weights.iter().filter(|w| **w > 0.0).count()
        }),
        flexion_range_deg: range,
        xy_fraction: xy,
        static_start_ns: st1.t0.min(st2.t0),
        static_end_ns: st1.t1.max(st2.t1),
        flexion_start_ns: f0,
        flexion_end_ns: f1,
        alpha_effect_deg: judged.then_some(alpha_effect),
    };
    notes.extend(super::harmless_note(&result, a));
    Ok(Aligned {
        result,
        warnings,
        notes,
    })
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
