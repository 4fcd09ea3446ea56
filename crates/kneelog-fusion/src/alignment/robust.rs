//! Eq. 6 over any movement of a session, robustly: each frame weighted by how well the
//! hinge model can hold for it, impacts left out, and a Huber loss solved by iteratively
//! reweighted least squares (IRLS) instead of plain least squares.
//!
//! Prior weight of frame k (docs/fusion.md, "Calibration from what the session holds"):
//! `p_k = 1 / ((1 + (d_k/s_d)^2) (1 + (w_k/s_w)^2) (1 + (v_k/s_v)^2))` with `d_k` the larger
//! `| |eta_i| - g |` of the two accelerometers, `w_k` the larger gyro rate (where recorded) and
//! `v_k` the goniometer's knee rate; 0 within `impact_margin_s` of a `d > impact_mps2`.
//! The robust objective is `H(a1, a2) = sum_k p_k rho_c(|r_k|)`, `r_k = Rx(a2) eta2*_k -
//! R21(theta_k) Rx(a1) eta1*_k`, `rho_c(r) = r^2/2` for `r <= c`, `c r - c^2/2` beyond; IRLS
//! minimises it as a sequence of weighted Eq. 6 problems with `w_k = p_k min(1, c/|r_k|)`, each
//! solved by [`super::FlexionSums`] in closed form; `c = huber_k * 1.4826 * median|r_k|`.

use nalgebra::{Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use super::{AlignmentParams, AlphaFit, FlexionSums, fit_alphas, refine};
use crate::frame::SensorFrame;
use crate::hinge::{drx_dalpha, r21, rx};
use crate::validate::{ParamsError, at_least, positive};

/// Settings of the robust Eq. 6 fit over a session's movement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobustParams {
    /// Dynamic-acceleration level `| |eta| - g |` that halves a frame's weight, m/s^2.
    pub dynamic_scale_mps2: f64,
    /// Dynamic-acceleration level above which a frame is an impact (weight 0), m/s^2.
    pub impact_mps2: f64,
    /// Frames this close to an impact are left out too (ringing), s.
    pub impact_margin_s: f64,
    /// Gyro rate that halves a frame's weight (lever-arm accelerations grow with it), rad/s.
    pub gyro_scale_rad_s: f64,
    /// Goniometer knee rate that halves a frame's weight, deg/s.
    pub knee_rate_scale_deg_s: f64,
    /// Huber threshold in robust standard deviations of the residual (1.345: 95 % efficiency).
    pub huber_k: f64,
    /// Iteration cap of the reweighting.
    pub max_iter: usize,
}

impl Default for RobustParams {
    fn default() -> Self {
        Self {
            dynamic_scale_mps2: 3.0,
            impact_mps2: 5.0,
            impact_margin_s: 0.1,
            gyro_scale_rad_s: 4.0,
            knee_rate_scale_deg_s: 300.0,
            huber_k: 1.345,
            max_iter: 30,
        }
    }
}

impl RobustParams {
    /// Checks ranges (called by `AlignmentParams::validate`).
    pub fn validate(&self) -> Result<(), ParamsError> {
        positive(
            "alignment.robust.dynamic_scale_mps2",
            self.dynamic_scale_mps2,
        )?;
        positive("alignment.robust.impact_mps2", self.impact_mps2)?;
        crate::validate::non_negative("alignment.robust.impact_margin_s", self.impact_margin_s)?;
        positive("alignment.robust.gyro_scale_rad_s", self.gyro_scale_rad_s)?;
        positive(
            "alignment.robust.knee_rate_scale_deg_s",
            self.knee_rate_scale_deg_s,
        )?;
        positive("alignment.robust.huber_k", self.huber_k)?;
        at_least(
            "alignment.robust.max_iter",
            self.max_iter,
            1,
            "must be >= 1",
        )
    }
}

/// One frame of the robust fit: knee angle, static-step-aligned accelerations, prior weight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Goniometer angle (nominal calibration, minus the static pose's offset), degrees.
    pub theta_deg: f64,
    /// Thigh acceleration after the static step, m/s^2.
    pub e1: Vector3<f64>,
    /// Shank acceleration after the static step, m/s^2.
    pub e2: Vector3<f64>,
    /// How well the hinge model can hold for this frame, 0..1.
    pub prior: f64,
}

/// Prior weights of `frames` (in time order) from the dynamic acceleration, the gyro rates
/// and the knee rate `theta_deg[k]` (NaN where unknown); also the number of impact frames.
pub fn prior_weights(
    frames: &[SensorFrame],
    theta_deg: &[f64],
    gravity_mps2: f64,
    p: &RobustParams,
) -> (Vec<f64>, usize) {
    let n = frames.len();
    let mut w = vec![0.0; n];
    let mut impact = vec![false; n];
    for (k, f) in frames.iter().enumerate() {
        let dev = |v: Option<[f64; 3]>| {
            v.map_or(f64::NAN, |v| (Vector3::from(v).norm() - gravity_mps2).abs())
        };
        let d = dev(f.acc_thigh).max(dev(f.acc_shank));
        impact[k] = d > p.impact_mps2;
        let rate = |v: Option<[f64; 3]>| v.map_or(0.0, |v| Vector3::from(v).norm());
        let g = rate(f.gyro_thigh).max(rate(f.gyro_shank));
        let g = if g.is_finite() { g } else { 0.0 };
        let v = knee_rate(frames, theta_deg, k);
        let q = |x: f64, s: f64| 1.0 / (1.0 + (x / s) * (x / s));
        w[k] = if d.is_finite() {
            q(d, p.dynamic_scale_mps2) * q(g, p.gyro_scale_rad_s) * q(v, p.knee_rate_scale_deg_s)
        } else {
            0.0
        };
    }
    // Leave out the frames around each impact (two passes over the sorted times).
    let margin = (p.impact_margin_s * 1e9).round() as u64;
    let mut impacts = 0usize;
    let mut last: Option<u64> = None;
    for k in 0..n {
        if impact[k] {
            last = Some(frames[k].t_ns);
        }
        if last.is_some_and(|t| frames[k].t_ns.saturating_sub(t) <= margin) {
            w[k] = 0.0;
        }
    }
    let mut next: Option<u64> = None;
    for k in (0..n).rev() {
        if impact[k] {
            next = Some(frames[k].t_ns);
            impacts += 1;
        }
        if next.is_some_and(|t| t.saturating_sub(frames[k].t_ns) <= margin) {
            w[k] = 0.0;
        }
    }
    (w, impacts)
}

/// |d theta / dt| at frame k, deg/s, from its neighbours (0 where it cannot be told).
fn knee_rate(frames: &[SensorFrame], theta_deg: &[f64], k: usize) -> f64 {
    let lo = k.saturating_sub(1);
    let hi = (k + 1).min(frames.len() - 1);
    if hi == lo {
        return 0.0;
    }
    let dt = frames[hi].t_ns.saturating_sub(frames[lo].t_ns) as f64 * 1e-9;
    let v = (theta_deg[hi] - theta_deg[lo]) / dt;
    if dt > 0.0 && dt < 0.25 && v.is_finite() {
        v.abs()
    } else {
        0.0
    }
}

/// Residual vector of Eq. 6 for one sample.
fn residual(s: &Sample, a1: f64, a2: f64) -> Vector3<f64> {
    rx(a2) * s.e2 - r21(s.theta_deg.to_radians()) * rx(a1) * s.e1
}

/// Huber loss of a residual norm.
fn rho(r: f64, c: f64) -> f64 {
    if r <= c {
        0.5 * r * r
    } else {
        c * r - 0.5 * c * c
    }
}

/// The robust objective `H(a1, a2)` for a fixed Huber threshold `c`, m/s^2.
pub fn huber_objective(samples: &[Sample], a1: f64, a2: f64, c: f64) -> f64 {
    samples
        .iter()
        .map(|s| s.prior * rho(residual(s, a1, a2).norm(), c))
        .sum()
}

/// Analytic gradient of [`huber_objective`]: `sum_k p_k min(1, c/|r_k|) r_k . dr_k/da`.
pub fn huber_gradient(samples: &[Sample], a1: f64, a2: f64, c: f64) -> Vector2<f64> {
    let (d1, d2) = (drx_dalpha(a1), drx_dalpha(a2));
    let mut g = Vector2::zeros();
    for s in samples {
        let r = residual(s, a1, a2);
        let n = r.norm();
        let psi = if n <= c { 1.0 } else { c / n };
        let dr1 = -(r21(s.theta_deg.to_radians()) * d1 * s.e1);
        let dr2 = d2 * s.e2;
        g += s.prior * psi * Vector2::new(r.dot(&dr1), r.dot(&dr2));
    }
    g
}

/// The robust minimiser and what went into it.
#[derive(Debug, Clone, PartialEq)]
pub struct RobustFit {
    /// The minimiser; `f_min` and `hessian` are those of the final weighted Eq. 6 problem.
    pub fit: AlphaFit,
    /// Final weights (prior times Huber), one per sample.
    pub weights: Vec<f64>,
    /// Sum of the final weights (the effective number of frames).
    pub weight_sum: f64,
    /// Final Huber threshold, m/s^2.
    pub huber_c_mps2: f64,
    /// Reweighting iterations done.
    pub iterations: usize,
}

fn weighted_sums(samples: &[Sample], w: &[f64]) -> FlexionSums {
    let mut sums = FlexionSums::default();
    for (s, &wk) in samples.iter().zip(w) {
        if wk > 0.0 {
            sums.push_weighted(s.theta_deg, &s.e1, &s.e2, wk);
        }
    }
    sums
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

/// IRLS for the Huber objective: a global grid search on the prior-weighted problem and
/// again after the first reweighting, then local refinements until the alphas settle.
pub fn robust_alphas(samples: &[Sample], a: &AlignmentParams) -> RobustFit {
    let mut w: Vec<f64> = samples.iter().map(|s| s.prior).collect();
    let mut fit = fit_alphas(&weighted_sums(samples, &w), a);
    let mut c = f64::NAN;
    let mut iterations = 0;
    for it in 0..a.robust.max_iter {
        iterations = it + 1;
        let norms: Vec<f64> = samples
            .iter()
            .map(|s| residual(s, fit.alpha1, fit.alpha2).norm())
            .collect();
        let used: Vec<f64> = norms
            .iter()
            .zip(samples)
            .filter(|(_, s)| s.prior > 0.0)
            .map(|(r, _)| *r)
            .collect();
        c = a.robust.huber_k * (1.4826 * median(used)).max(a.noise_floor_mps2);
        for (k, s) in samples.iter().enumerate() {
            w[k] = s.prior * if norms[k] <= c { 1.0 } else { c / norms[k] };
        }
        let sums = weighted_sums(samples, &w);
        let next = if it == 0 {
            fit_alphas(&sums, a)
        } else {
            let (a1, a2, f) = refine(&sums, (fit.alpha1, fit.alpha2), a.refine_max_iter);
            AlphaFit {
                alpha1: a1,
                alpha2: a2,
                f_min: f,
                hessian: sums.hessian(a1, a2),
                second: fit.second,
            }
        };
        let moved = super::torus_dist((next.alpha1, next.alpha2), (fit.alpha1, fit.alpha2));
        fit = next;
        if it > 0 && moved < 1e-9 {
            break;
        }
    }
    let weight_sum = w.iter().sum();
    RobustFit {
        fit,
        weights: w,
        weight_sum,
        huber_c_mps2: c,
        iterations,
    }
}

/// Samples for the robust fit from raw frames: static-step rotations applied, theta from
/// `theta_of` (nominal calibration and pose offset), prior weights from [`prior_weights`].
/// Frames without a finite goniometer reading or both finite accelerations are skipped;
/// the count of impact frames comes back too.
pub fn samples(
    frames: &[SensorFrame],
    theta_of: &dyn Fn(f64) -> f64,
    (rs1, rs2): (&Matrix3<f64>, &Matrix3<f64>),
    gravity_mps2: f64,
    p: &RobustParams,
) -> (Vec<Sample>, usize) {
    let fin = |v: Option<[f64; 3]>| v.filter(|v| v.iter().all(|x| x.is_finite()));
    let kept: Vec<SensorFrame> = frames
        .iter()
        .filter(|f| {
            f.delta_r.is_finite() && fin(f.acc_thigh).is_some() && fin(f.acc_shank).is_some()
        })
        .copied()
        .collect();
    let theta: Vec<f64> = kept.iter().map(|f| theta_of(f.delta_r)).collect();
    let (prior, impacts) = prior_weights(&kept, &theta, gravity_mps2, p);
    let out = kept
        .iter()
        .zip(theta.iter().zip(prior))
        .map(|(f, (&th, pr))| Sample {
            theta_deg: th,
            e1: rs1 * Vector3::from(f.acc_thigh.unwrap_or_default()),
            e2: rs2 * Vector3::from(f.acc_shank.unwrap_or_default()),
            prior: pr,
        })
        .collect();
    (out, impacts)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture() -> Vec<Sample> {
        (0..300)
            .map(|k| {
                let t = k as f64 * 0.05;
                Sample {
                    theta_deg: 40.0 * (1.0 - t.cos()),
                    e1: Vector3::new(9.0 + 0.3 * t.sin(), 2.0 * (0.7 * t).sin(), -1.0),
                    e2: Vector3::new(8.0 * (0.3 * t).cos(), 3.0, 1.5 * t.sin()),
                    prior: 0.5 + 0.5 * (0.37 * t).sin().abs(),
                }
            })
            .collect()
    }

    #[test]
    fn weighted_sums_gradient_and_hessian_match_finite_differences() {
        let s = fixture();
        let w: Vec<f64> = s.iter().map(|x| x.prior).collect();
        let sums = weighted_sums(&s, &w);
        let h = 1e-6;
        for (a1, a2) in [(0.1, 0.2), (-1.4, 2.2), (3.0, -2.9)] {
            let direct: f64 = s
                .iter()
                .map(|x| x.prior * residual(x, a1, a2).norm_squared())
                .sum();
            assert!((sums.objective(a1, a2) - direct).abs() < 1e-8 * direct);
            let g = sums.gradient(a1, a2);
            let fd = Vector2::new(
                (sums.objective(a1 + h, a2) - sums.objective(a1 - h, a2)) / (2.0 * h),
                (sums.objective(a1, a2 + h) - sums.objective(a1, a2 - h)) / (2.0 * h),
            );
            assert!((g - fd).norm() < 1e-5 * (1.0 + g.norm()), "{g} vs {fd}");
            let hs = sums.hessian(a1, a2);
            let c1 = (sums.gradient(a1 + h, a2) - sums.gradient(a1 - h, a2)) / (2.0 * h);
            let c2 = (sums.gradient(a1, a2 + h) - sums.gradient(a1, a2 - h)) / (2.0 * h);
            let tol = 1e-4 * (1.0 + hs.norm());
            assert!((c1 - hs.column(0)).norm() < tol && (c2 - hs.column(1)).norm() < tol);
        }
    }

    #[test]
    fn huber_gradient_matches_finite_differences_and_vanishes_at_the_irls_solution() {
        let s = fixture();
        let h = 1e-6;
        for c in [0.5, 3.0, 50.0] {
            for (a1, a2) in [(0.1, 0.2), (-1.4, 2.2), (3.0, -2.9)] {
                let g = huber_gradient(&s, a1, a2, c);
                let fd = Vector2::new(
                    (huber_objective(&s, a1 + h, a2, c) - huber_objective(&s, a1 - h, a2, c))
                        / (2.0 * h),
                    (huber_objective(&s, a1, a2 + h, c) - huber_objective(&s, a1, a2 - h, c))
                        / (2.0 * h),
                );
                assert!(
                    (g - fd).norm() < 1e-5 * (1.0 + g.norm()),
                    "c {c}: {g} vs {fd}"
                );
            }
        }
        let fit = robust_alphas(&s, &AlignmentParams::default());
        let g = huber_gradient(&s, fit.fit.alpha1, fit.fit.alpha2, fit.huber_c_mps2);
        let scale = huber_gradient(&s, fit.fit.alpha1 + 0.1, fit.fit.alpha2, fit.huber_c_mps2);
        assert!(g.norm() < 1e-6 * scale.norm(), "{g} vs {scale}");
    }
}
