//! `--method kneelog`: fusion beyond the paper (docs/fusion.md, "Beyond the paper").
//!
//! Four additions on top of the paper's error-state filter; the first three use only the
//! band's own sensors (goniometer + two accelerometers), the fourth the pocket gyroscopes
//! where they are recorded:
//!
//! 1. A richer goniometer model, linear in its coefficients:
//!    `theta = c1 dR + c2 + h s + k hp + a nl`, with `s` the direction of motion of the
//!    goniometer (play hysteresis; reshaped across each dead zone once the reversal that ends
//!    it is confirmed), `hp = theta_g - LP_tau(theta_g)` (creep) and
//!    `nl = theta_g (theta_g - 90) / 90` (curvature). The observation matrix keeps the paper's
//!    form, `C = (pi/180) [b_y, -b_x]^T phi^T` with the regressor `phi`. `dR` is the reading
//!    from a local quadratic fit over its neighbours (its white noise would otherwise pass
//!    straight into the angle).
//! 2. Robust updates: measurement noise grown by the relative rotational acceleration
//!    predicted from the goniometer's own rate and acceleration, the norm-difference and
//!    gravity gates, and a Huber weight on the normalised innovation.
//! 3. A Rauch-Tung-Striebel smoother over the forward filter, run in overlapping windows so
//!    memory stays bounded (at most `lag_s + 2 block_s` of frames are held). Its backward
//!    passes run on a thread of their own while the forward filter goes on; a pass's frames
//!    are taken at the next pass, so what comes out, and when, never depends on timing.
//! 4. The knee rate from the two gyroscopes, `z . (R2 g2) - z . (R1 g1)`, observed as the
//!    model's rate over each step, `(pi/180) (phi_k - phi_(k-1)) . x / dt` (`gyro_rate`).
//!    Without gyro channels the output is exactly the band-only method's.
//!
//! Frames come out with a delay (about `lag_s + 2 block_s`, plus `play_lookahead_frames`), in
//! input order, each carrying its own `t_ns`; [`KneelogFuser::finish`] flushes the rest.

use std::collections::VecDeque;
use std::sync::Arc;

use nalgebra::{Matrix3, SMatrix, SVector, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::alignment::AlignmentResult;
use crate::goniometer::{Coefficients, TwoPointCalibration};
use crate::health::HealthReport;
use crate::hinge::{dr21_dtheta, r21};
use crate::kalman::{CalibrationState, GateReason, InnovationRecord};
use crate::params::{Params, ParamsError};
use crate::pipeline::{FusedFrame, Fuser, FuserStats, FusionError, SensorFrame};

const DEG: f64 = std::f64::consts::PI / 180.0;

/// Number of states: c1, c2, h (play), k (creep), a (curvature), and the shank sensor's
/// in-plane position relative to the knee (r2x, r2y, m, shank frame).
pub const N_STATES: usize = 7;

/// State vector of the goniometer model.
pub type StateVector = SVector<f64, N_STATES>;
/// Covariance of the goniometer-model state.
pub type StateMatrix = SMatrix<f64, N_STATES, N_STATES>;

/// Which fusion method to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// The paper's method (Tognetti 2015), frame in, frame out.
    Tognetti2015,
    /// Robust updates, hysteresis/creep-aware goniometer model and RTS smoothing.
    #[default]
    Kneelog,
}

/// A method name that is not known.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown fusion method `{0}`: expected `tognetti2015` or `kneelog`")]
pub struct UnknownMethod(pub String);

impl Method {
    /// The name used on the command line and in the `kneelog.fusion` metadata.
    pub fn as_str(&self) -> &'static str {
        match self {
            Method::Tognetti2015 => "tognetti2015",
            Method::Kneelog => "kneelog",
        }
    }
}

impl std::str::FromStr for Method {
    type Err = UnknownMethod;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "tognetti2015" | "paper" => Ok(Method::Tognetti2015),
            "kneelog" => Ok(Method::Kneelog),
            _ => Err(UnknownMethod(s.to_string())),
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Settings of `--method kneelog` (`[kneelog]` in the parameter TOML).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KneelogParams {
    /// Random-walk rate of c1, variance per second as a fraction of c1_0^2 (1/s).
    pub q_c1_rel2_per_s: f64,
    /// Random-walk rate of c2, deg^2/s.
    pub q_c2_deg2_per_s: f64,
    /// Model the play hysteresis with a direction-dependent offset `h s`.
    pub hysteresis: bool,
    /// Initial standard deviation of h, degrees (h starts at 0).
    pub p0_h_deg: f64,
    /// Random-walk rate of h, deg^2/s.
    pub q_h_deg2_per_s: f64,
    /// Reversal threshold of the direction tracker, degrees of theta_g.
    pub reversal_deg: f64,
    /// Shape the play term across each dead zone: once a reversal is confirmed, the frames
    /// where the reading sat at its extremum (within `play_band_deg`) get a direction that goes
    /// from the old sign to the new one, `s = s_old (1 - 2 u^play_shape_exp)`, instead of
    /// keeping the old sign until the reversal threshold is crossed. Why: in the dead zone the
    /// reading is frozen while the angle turns through the whole play width, so a sign that
    /// flips late is wrong there and pulls the estimated half width towards zero.
    pub play_transition: bool,
    /// Band around the extremum that counts as "sat at the extremum", degrees of theta_g.
    pub play_band_deg: f64,
    /// Exponent of the transition shape (1: linear, 2: a parabolic turn).
    pub play_shape_exp: f64,
    /// Longest transition, frames (a longer dead zone, e.g. standing, turns in its last part).
    pub play_max_transition_frames: usize,
    /// Frames the forward filter waits before using a frame's direction (the longest dead
    /// zone that can still be reshaped); only with `play_transition`.
    pub play_lookahead_frames: usize,
    /// Half width of a local quadratic fit that smooths the resistance reading before the
    /// model uses it, frames (0: raw reading). Why: the reading's white noise otherwise goes
    /// straight into theta_hy through `c1 dR`.
    pub smooth_reading_half_frames: usize,
    /// Model creep with `k (theta_g - LP(theta_g))`.
    pub creep: bool,
    /// Time constant of the creep low-pass, s.
    pub creep_tau_s: f64,
    /// Initial standard deviation of k (dimensionless).
    pub p0_k: f64,
    /// Random-walk rate of k, 1/s.
    pub q_k_per_s: f64,
    /// Model curvature with `a theta_g (theta_g - 90) / 90`.
    pub curvature: bool,
    /// Initial standard deviation of a (dimensionless).
    pub p0_a: f64,
    /// Random-walk rate of a, 1/s.
    pub q_a_per_s: f64,
    /// Base measurement noise per axis, m/s^2.
    pub r0_mps2: f64,
    /// Weight of d^2, d = | |eta2| - |eta1| |, in R (dimensionless).
    pub adapt_k: f64,
    /// Lever arm of the predicted rotational acceleration, m.
    pub lever_arm_m: f64,
    /// Weight of the predicted rotational acceleration squared in R (dimensionless).
    pub rot_k: f64,
    /// Half width of the local quadratic fit for theta_dot, theta_ddot, frames.
    pub deriv_half_frames: usize,
    /// Skip the update when d exceeds this, m/s^2.
    pub max_norm_difference_mps2: f64,
    /// Skip the update when either | |eta_i| - g | exceeds this, m/s^2.
    pub max_gravity_deviation_mps2: f64,
    /// Skip the update when the predicted rotational acceleration exceeds this, m/s^2.
    pub max_rot_accel_mps2: f64,
    /// Huber threshold on sqrt(NIS); above it R is inflated by sqrt(NIS) / huber.
    pub huber: f64,
    /// Estimate the shank sensor's lever arm and subtract the rotational acceleration the
    /// knee's own rate and acceleration cause there.
    pub lever_compensation: bool,
    /// Initial standard deviation of each lever-arm component, m (starts at 0).
    pub p0_lever_m: f64,
    /// Random-walk rate of each lever-arm component, m^2/s.
    pub q_lever_m2_per_s: f64,
    /// Run the RTS smoother (false: forward filter only, no delay).
    pub smoother: bool,
    /// Future used by the smoother for every emitted frame, s.
    pub lag_s: f64,
    /// Frames emitted per smoother pass, s of data.
    pub block_s: f64,
    /// Observe the knee's flexion rate from the pocket gyroscopes where both are recorded.
    pub gyro_rate: bool,
    /// Noise of the gyro knee-rate observation, rad/s (it also covers the model's own error
    /// in the rate, which is far larger than the gyros' noise).
    pub gyro_rate_sd_rad_s: f64,
    /// Gyro rate observations whose innovation exceeds this many sigma are skipped.
    pub gyro_rate_gate_sigma: f64,
    /// Estimate the lag of the gyros behind the goniometer (a clock offset between them).
    pub gyro_lag_estimate: bool,
    /// Lag assumed at the start (and throughout without the estimate), s.
    pub gyro_lag_initial_s: f64,
    /// Largest lag the estimate may reach, either sign, s.
    pub gyro_lag_max_s: f64,
}

impl Default for KneelogParams {
    fn default() -> Self {
        Self {
            q_c1_rel2_per_s: 1.0e-7,
            q_c2_deg2_per_s: 1.5e-4,
            hysteresis: true,
            p0_h_deg: 3.0,
            q_h_deg2_per_s: 1.0e-3,
            reversal_deg: 2.0,
            play_transition: true,
            play_band_deg: 0.8,
            play_shape_exp: 1.0,
            play_max_transition_frames: 40,
            play_lookahead_frames: 60,
            smooth_reading_half_frames: 10,
            creep: true,
            creep_tau_s: 4.0,
            p0_k: 0.1,
            q_k_per_s: 1.0e-7,
            curvature: true,
            p0_a: 0.03,
            q_a_per_s: 1.0e-8,
            r0_mps2: 0.2,
            adapt_k: 1.0,
            lever_arm_m: 0.1,
            rot_k: 10.0,
            deriv_half_frames: 5,
            max_norm_difference_mps2: 3.0,
            max_gravity_deviation_mps2: 4.0,
            max_rot_accel_mps2: f64::INFINITY,
            huber: 3.0,
            lever_compensation: true,
            p0_lever_m: 0.1,
            q_lever_m2_per_s: 1.0e-8,
            smoother: true,
            lag_s: 60.0,
            block_s: 90.0,
            gyro_rate: true,
            gyro_rate_sd_rad_s: 0.2,
            gyro_rate_gate_sigma: 5.0,
            gyro_lag_estimate: true,
            gyro_lag_initial_s: 0.0,
            gyro_lag_max_s: 0.05,
        }
    }
}

impl KneelogParams {
    /// Checks ranges (called by [`Params::validate`]).
    pub fn validate(&self) -> Result<(), ParamsError> {
        let checks: [(&'static str, f64, bool); 29] = [
            ("kneelog.gyro_rate_sd_rad_s", self.gyro_rate_sd_rad_s, true),
            ("kneelog.gyro_lag_max_s", self.gyro_lag_max_s, false),
            (
                "kneelog.gyro_rate_gate_sigma",
                self.gyro_rate_gate_sigma,
                true,
            ),
            ("kneelog.play_band_deg", self.play_band_deg, false),
            ("kneelog.play_shape_exp", self.play_shape_exp, true),
            (
                "kneelog.play_max_transition_frames",
                self.play_max_transition_frames as f64,
                true,
            ),
            ("kneelog.p0_lever_m", self.p0_lever_m, true),
            ("kneelog.q_lever_m2_per_s", self.q_lever_m2_per_s, false),
            ("kneelog.q_c1_rel2_per_s", self.q_c1_rel2_per_s, false),
            ("kneelog.q_c2_deg2_per_s", self.q_c2_deg2_per_s, false),
            ("kneelog.p0_h_deg", self.p0_h_deg, true),
            ("kneelog.q_h_deg2_per_s", self.q_h_deg2_per_s, false),
            ("kneelog.reversal_deg", self.reversal_deg, false),
            ("kneelog.creep_tau_s", self.creep_tau_s, true),
            ("kneelog.p0_k", self.p0_k, true),
            ("kneelog.q_k_per_s", self.q_k_per_s, false),
            ("kneelog.p0_a", self.p0_a, true),
            ("kneelog.q_a_per_s", self.q_a_per_s, false),
            ("kneelog.r0_mps2", self.r0_mps2, true),
            ("kneelog.adapt_k", self.adapt_k, false),
            ("kneelog.lever_arm_m", self.lever_arm_m, false),
            ("kneelog.rot_k", self.rot_k, false),
            (
                "kneelog.max_norm_difference_mps2",
                self.max_norm_difference_mps2,
                true,
            ),
            (
                "kneelog.max_gravity_deviation_mps2",
                self.max_gravity_deviation_mps2,
                true,
            ),
            ("kneelog.huber", self.huber, true),
            ("kneelog.lag_s", self.lag_s, false),
            ("kneelog.block_s", self.block_s, true),
            (
                "kneelog.deriv_half_frames",
                self.deriv_half_frames as f64,
                true,
            ),
            (
                "kneelog.max_rot_accel_mps2",
                if self.max_rot_accel_mps2 == f64::INFINITY {
                    1.0
                } else {
                    self.max_rot_accel_mps2
                },
                true,
            ),
        ];
        // The local fits hold at most 64 points (no allocation per frame).
        if self.smooth_reading_half_frames > 31 {
            return Err(ParamsError::Invalid {
                field: "kneelog.smooth_reading_half_frames",
                value: self.smooth_reading_half_frames as f64,
                reason: "must be at most 31",
            });
        }
        for (field, value, strictly_positive) in checks {
            let ok = value.is_finite()
                && if strictly_positive {
                    value > 0.0
                } else {
                    value >= 0.0
                };
            if !ok {
                return Err(ParamsError::Invalid {
                    field,
                    value,
                    reason: if strictly_positive {
                        "must be finite and > 0"
                    } else {
                        "must be finite and >= 0"
                    },
                });
            }
        }
        let within = self.gyro_lag_initial_s.abs() <= self.gyro_lag_max_s;
        if !within {
            return Err(ParamsError::Invalid {
                field: "kneelog.gyro_lag_initial_s",
                value: self.gyro_lag_initial_s,
                reason: "must be finite and within +-gyro_lag_max_s",
            });
        }
        Ok(())
    }
}

/// The goniometer-model regressor `phi` (theta_deg = phi . x) for one reading.
pub fn regressor(delta_r: f64, direction: f64, creep_hp_deg: f64, theta_g_deg: f64) -> StateVector {
    StateVector::from([
        delta_r,
        1.0,
        direction,
        creep_hp_deg,
        theta_g_deg * (theta_g_deg - 90.0) / 90.0,
        0.0,
        0.0,
    ])
}

/// Direction values across a dead zone of `n` frames that ends a motion in direction `old`:
/// `old (1 - 2 u^exp)` with `u = (i + 1/2) / n`, from about `old` to about `-old`.
pub fn play_transition_shape(n: usize, old: f64, exp: f64) -> Vec<f64> {
    (0..n)
        .map(|i| {
            let u = (i as f64 + 0.5) / n as f64;
            old * (1.0 - 2.0 * u.powf(exp))
        })
        .collect()
}

/// Observation matrix `d zeta_xy / d x` (2 x N) at the prior angle for regressor `phi`.
pub fn observation_matrix(
    theta_prior_deg: f64,
    eta1: &Vector3<f64>,
    phi: &StateVector,
) -> SMatrix<f64, 2, N_STATES> {
    let g = dr21_dtheta(theta_prior_deg * DEG) * eta1;
    Vector2::new(g.x, g.y) * DEG * phi.transpose()
}

/// Half width (frames) of the reading's local fit that the gyro rate observation uses at
/// least: a difference of raw readings (0.3 deg of noise per sample) is noise at 100 Hz.
pub const RATE_READING_HALF_FRAMES: usize = 10;

/// Most frames kept behind (and, beyond the look-ahead, waited for ahead of) the one being
/// filtered, for reading gyros early or late by up to `gyro_lag_max_s`.
const MAX_GYRO_LOOKBACK_FRAMES: usize = 256;

/// Prior information of the gyro-lag estimate, (rad/s^2)^2: about 40 frames of walking, so
/// the first strides cannot throw it to its limit.
pub const LAG_PRIOR_INFO: f64 = 1.0e5;

/// Knee flexion rate (rad/s) from the two gyroscopes (raw sensor frames, rad/s) and the
/// sensor-to-segment rotations: `z . (R2 g2) - z . (R1 g1)`. The shank frame is the thigh
/// frame turned by theta about their common z, so the z components of the two segments'
/// angular velocities differ by exactly theta_dot; `None` if a value is not finite.
pub fn gyro_knee_rate(
    thigh: &Matrix3<f64>,
    shank: &Matrix3<f64>,
    gyro_thigh: [f64; 3],
    gyro_shank: [f64; 3],
) -> Option<f64> {
    let w1 = thigh * Vector3::from(gyro_thigh);
    let w2 = shank * Vector3::from(gyro_shank);
    Some(w2.z - w1.z).filter(|v| v.is_finite())
}

/// Observation row of the knee rate (rad/s) over one step: with the coefficients constant
/// over the step, `theta_dot = (phi_k - phi_(k-1)) . x / dt` (deg/s), so `H = (pi/180)
/// (phi_k - phi_(k-1)) / dt`. Linear in `x`, like the accelerometer observation.
pub fn rate_observation(phi: &StateVector, phi_prev: &StateVector, dt_s: f64) -> StateVector {
    (phi - phi_prev) * (DEG / dt_s)
}

/// Rotational acceleration at a sensor a lever arm `l` from the knee predicted from the
/// knee's angular rate and acceleration (rad/s, rad/s^2): `l sqrt(w_dot^2 + w^4)`, m/s^2.
pub fn predicted_rotational_accel(lever_arm_m: f64, rate_rad_s: f64, accel_rad_s2: f64) -> f64 {
    lever_arm_m * (accel_rad_s2 * accel_rad_s2 + rate_rad_s.powi(4)).sqrt()
}

/// In-plane acceleration of a point `r` (shank frame) rotating with the knee's rate and
/// acceleration (rad/s, rad/s^2) relative to the thigh: `alpha (z x r) - omega^2 r = M r`.
pub fn lever_matrix(rate_rad_s: f64, accel_rad_s2: f64) -> nalgebra::Matrix2<f64> {
    let w2 = rate_rad_s * rate_rad_s;
    nalgebra::Matrix2::new(-w2, -accel_rad_s2, accel_rad_s2, -w2)
}

/// Local quadratic least-squares fit `y = a + b t + c t^2` around t = 0: returns (b, 2c),
/// the first and second derivative at t = 0; `None` with fewer than 3 distinct times.
pub fn local_derivatives(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    local_fit(points).map(|(_, b, c2)| (b, c2))
}

/// Local quadratic least-squares fit `y = a + b t + c t^2` around t = 0: returns (a, b, 2c),
/// the value and the first and second derivative at t = 0; `None` with fewer than 3 points.
pub fn local_fit(points: &[(f64, f64)]) -> Option<(f64, f64, f64)> {
    if points.len() < 3 {
        return None;
    }
    // Normal equations in scaled time keep the 3x3 system well conditioned.
    let scale = points.iter().fold(0.0f64, |m, p| m.max(p.0.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    let mut a = Matrix3::zeros();
    let mut rhs = Vector3::zeros();
    for &(t, y) in points {
        let u = t / scale;
        let v = Vector3::new(1.0, u, u * u);
        a += v * v.transpose();
        rhs += v * y;
    }
    let sol = a.try_inverse()? * rhs;
    let (b, c) = (sol[1] / scale, sol[2] / (scale * scale));
    (sol[0].is_finite() && b.is_finite() && c.is_finite()).then_some((sol[0], b, 2.0 * c))
}

/// [`local_fit`] as weights on the values, kept while the sample times repeat (a steady
/// rate): each fit is then three dot products instead of a 3x3 solve, which the kneelog
/// method makes twice per frame.
#[derive(Debug, Clone, Default)]
pub struct LocalFitter {
    times: Vec<f64>,
    weights: Option<Vec<[f64; 3]>>,
}

impl LocalFitter {
    /// A fitter with no weights yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// The same fit as [`local_fit`] (equal up to rounding); reuses the weights when the
    /// times are exactly those of the previous call.
    pub fn fit(&mut self, points: &[(f64, f64)]) -> Option<(f64, f64, f64)> {
        let same = points.len() == self.times.len()
            && points.iter().zip(&self.times).all(|(p, t)| p.0 == *t);
        if !same {
            self.times.clear();
            self.times.extend(points.iter().map(|p| p.0));
            self.weights = local_fit_weights(&self.times);
        }
        let w = self.weights.as_ref()?;
        let mut r = [0.0f64; 3];
        for (wj, p) in w.iter().zip(points) {
            for (rk, wk) in r.iter_mut().zip(wj) {
                *rk += wk * p.1;
            }
        }
        r.iter()
            .all(|v| v.is_finite())
            .then_some((r[0], r[1], r[2]))
    }
}

/// Per point, the weights of (a, b, 2c) in `local_fit`'s solution: `(A^-1 v_j)` scaled back
/// to unscaled time, with `A = sum v v^T`, `v = [1, u, u^2]`, `u = t / scale`.
fn local_fit_weights(times: &[f64]) -> Option<Vec<[f64; 3]>> {
    if times.len() < 3 {
        return None;
    }
    let scale = times.iter().fold(0.0f64, |m, t| m.max(t.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    let v = |t: f64| {
        let u = t / scale;
        Vector3::new(1.0, u, u * u)
    };
    let mut a = Matrix3::zeros();
    for &t in times {
        let vt = v(t);
        a += vt * vt.transpose();
    }
    let inv = a.try_inverse()?;
    Some(
        times
            .iter()
            .map(|&t| {
                let w = inv * v(t);
                [w[0], w[1] / scale, 2.0 * w[2] / (scale * scale)]
            })
            .collect(),
    )
}

/// A frame waiting for its look-ahead (derivatives need future goniometer samples).
#[derive(Debug, Clone)]
struct Pending {
    base: FusedFrame,
    delta_r: f64,
    out_of_order: bool,
    /// Direction of motion used in the play term (reshaped across a dead zone later).
    direction: f64,
    /// Frame counter, to stop a dead-zone scan at the previous reversal.
    seq: u64,
    /// Knee flexion rate from the two gyroscopes (segment z), rad/s.
    gyro_rate: Option<f64>,
}

/// A forward-filtered frame waiting for the smoother.
#[derive(Debug, Clone)]
struct Filtered {
    base: FusedFrame,
    phi: Option<StateVector>,
    /// `phi . x-`, the angle before this frame's update (the prior itself is not kept:
    /// with A = I it is the previous frame's filtered state plus `q_rate dt_q`, which is
    /// how the smoother rebuilds it; a third less memory per held frame).
    theta_prior: Option<f64>,
    /// Time step of the prediction into this frame, s (0: none, e.g. out of order).
    dt_q: f64,
    xf: StateVector,
    pf: StateMatrix,
    innovation: Option<InnovationRecord>,
}

/// Counters of the kneelog method over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct KneelogStats {
    /// Measurement updates applied.
    pub updates: u64,
    /// Updates skipped by a gate.
    pub gated: u64,
    /// Updates down-weighted by the Huber weight.
    pub downweighted: u64,
    /// Smoother passes run.
    pub smoother_passes: u64,
    /// Most frames held at once (the memory bound in frames).
    pub max_buffered: usize,
    /// Gyro knee-rate updates applied.
    pub gyro_updates: u64,
    /// Gyro knee-rate observations skipped by their gate.
    pub gyro_gated: u64,
}

/// The kneelog fusion: paper front end (alignment, baselines, health) + extended goniometer
/// model + robust forward filter + windowed RTS smoother.
#[derive(Debug)]
pub struct KneelogFuser {
    inner: Fuser,
    cfg: KneelogParams,
    gravity: f64,
    max_dt_s: f64,
    nominal: Coefficients,
    x: StateVector,
    p: StateMatrix,
    q_rate: StateMatrix,
    last_t: Option<u64>,
    direction: f64,
    extremum: f64,
    seq: u64,
    last_reversal_seq: u64,
    creep_lp: Option<f64>,
    pending: VecDeque<Pending>,
    next: usize,
    last_phi: Option<(u64, StateVector)>,
    /// Gyro knee rate of the most recently filtered frame (time, rad/s).
    last_gyro: Option<(u64, f64)>,
    /// Estimated lag of the gyros behind the goniometer, s, and the information behind it
    /// (sum of the squared rate derivatives used), (rad/s^2)^2.
    gyro_lag_s: f64,
    lag_info: f64,
    /// Weights of the local fits (smoothed reading, derivatives, the rate observation's
    /// reading), reused at a steady rate.
    fitters: [std::cell::RefCell<LocalFitter>; 3],
    /// Regressor of the rate observation at the most recently filtered frame (time, phi).
    last_rate_phi: Option<(u64, StateVector)>,
    /// Held frames: segments closed at each smoother pass (shared with the pass running on
    /// the smoother's thread), the first `skip` frames of the first one already emitted...
    segs: VecDeque<Arc<Vec<Filtered>>>,
    skip: usize,
    /// ... and the frames filtered since the last pass.
    cur: Vec<Filtered>,
    /// The smoother's thread, started at the first pass; its result is taken at the next
    /// pass (or at `finish`), so output order and timing never depend on thread timing.
    worker: Option<SmootherWorker>,
    /// Frames the pass in flight will emit.
    in_flight: usize,
    t_max: u64,
    stats: KneelogStats,
}

impl KneelogFuser {
    /// Builds the method from an alignment, the two-point calibration, the parameters and,
    /// optionally, the reference IMUs' S1, S2 (for theta_r).
    pub fn new(
        alignment: &AlignmentResult,
        calib: &TwoPointCalibration,
        params: &Params,
        reference_s: Option<(Matrix3<f64>, Matrix3<f64>)>,
    ) -> Result<Self, FusionError> {
        let inner = Fuser::new(alignment, calib, params, reference_s)?;
        let nominal = inner.nominal();
        let f = &params.filter;
        let k = &params.kneelog;
        let c1s = f.p0_c1_rel * nominal.c1.abs();
        // A disabled term keeps a unit variance and a zero regressor: it never moves and
        // never makes the smoother's predicted covariance singular.
        let on = |b: bool, v: f64| if b { v } else { 1.0 };
        let p = StateMatrix::from_diagonal(&StateVector::from([
            c1s * c1s,
            f.p0_c2_deg * f.p0_c2_deg,
            on(k.hysteresis, k.p0_h_deg * k.p0_h_deg),
            on(k.creep, k.p0_k * k.p0_k),
            on(k.curvature, k.p0_a * k.p0_a),
            on(k.lever_compensation, k.p0_lever_m * k.p0_lever_m),
            on(k.lever_compensation, k.p0_lever_m * k.p0_lever_m),
        ]));
        let q_rate = StateMatrix::from_diagonal(&StateVector::from([
            k.q_c1_rel2_per_s * nominal.c1 * nominal.c1,
            k.q_c2_deg2_per_s,
            if k.hysteresis { k.q_h_deg2_per_s } else { 0.0 },
            if k.creep { k.q_k_per_s } else { 0.0 },
            if k.curvature { k.q_a_per_s } else { 0.0 },
            if k.lever_compensation {
                k.q_lever_m2_per_s
            } else {
                0.0
            },
            if k.lever_compensation {
                k.q_lever_m2_per_s
            } else {
                0.0
            },
        ]));
        Ok(Self {
            inner,
            cfg: k.clone(),
            gravity: params.gravity_mps2,
            max_dt_s: f.max_dt_s,
            nominal,
            x: StateVector::from([nominal.c1, nominal.c2, 0.0, 0.0, 0.0, 0.0, 0.0]),
            p,
            q_rate,
            last_t: None,
            direction: 0.0,
            extremum: f64::NAN,
            seq: 0,
            last_reversal_seq: 0,
            creep_lp: None,
            pending: VecDeque::new(),
            next: 0,
            last_phi: None,
            last_gyro: None,
            gyro_lag_s: k.gyro_lag_initial_s,
            lag_info: 0.0,
            fitters: Default::default(),
            last_rate_phi: None,
            segs: VecDeque::new(),
            skip: 0,
            cur: Vec::new(),
            worker: None,
            in_flight: 0,
            t_max: 0,
            stats: KneelogStats::default(),
        })
    }

    /// Nominal (Eq. 4) coefficients.
    pub fn nominal(&self) -> Coefficients {
        self.nominal
    }

    /// Counters of the paper front end (frames, flags; its own updates are not the output).
    pub fn front_end_stats(&self) -> FuserStats {
        self.inner.stats()
    }

    /// Counters of the kneelog filter and smoother.
    pub fn stats(&self) -> KneelogStats {
        self.stats
    }

    /// Current sensor-to-segment rotations (thigh, shank) of the front end.
    pub fn alignment(&self) -> (Matrix3<f64>, Matrix3<f64>) {
        self.inner.alignment()
    }

    /// Replaces the sensor-to-segment rotations for the frames pushed from now on (the
    /// front end aligns each frame as it arrives, so delayed output frames already in the
    /// buffer keep the old alignment).
    pub fn set_alignment(
        &mut self,
        thigh: Matrix3<f64>,
        shank: Matrix3<f64>,
    ) -> Result<(), FusionError> {
        self.inner.set_alignment(thigh, shank)
    }

    /// Regressor of the most recently filtered frame if its time is `t_ns` (diagnostics).
    pub fn last_regressor(&self, t_ns: u64) -> Option<[f64; N_STATES]> {
        self.last_phi
            .filter(|(t, _)| *t == t_ns)
            .map(|(_, p)| p.into())
    }

    /// Estimated lag of the gyros behind the goniometer, s (`None` without gyro updates).
    pub fn gyro_lag_s(&self) -> Option<f64> {
        (self.stats.gyro_updates > 0).then_some(self.gyro_lag_s)
    }

    /// Current forward-filter state (c1, c2, h, k, a).
    pub fn forward_state(&self) -> StateVector {
        self.x
    }

    /// Pushes one frame; appends to `out` every frame that is final (delayed, in order).
    pub fn push(&mut self, f: &SensorFrame, out: &mut Vec<FusedFrame>) {
        // The front end sees frames immediately, so its out-of-order flag is the reference.
        let base = self.inner.push(f);
        // The direction is tracked as frames arrive (not when they are filtered) so that a
        // confirmed reversal can still reshape the frames of its dead zone before use.
        let mut flip = None;
        if let (Some(y), true, false) = (
            base.theta_g_deg,
            f.delta_r.is_finite(),
            base.flags.out_of_order,
        ) {
            flip = self.track_direction(y);
        }
        self.seq += 1;
        // The front end has just aligned this frame's accelerometers; its rotations are the
        // ones in force for this frame (a re-alignment applies from the next push on).
        let gyro_rate = match (self.cfg.gyro_rate, f.gyro_thigh, f.gyro_shank) {
            (true, Some(g1), Some(g2)) => {
                let (r1, r2) = self.inner.alignment();
                gyro_knee_rate(&r1, &r2, g1, g2)
            }
            _ => None,
        };
        self.pending.push_back(Pending {
            base,
            delta_r: f.delta_r,
            out_of_order: base.flags.out_of_order,
            direction: self.direction,
            seq: self.seq,
            gyro_rate,
        });
        if let Some((old, extremum)) = flip {
            if self.cfg.play_transition {
                self.shape_dead_zone(old, extremum);
            }
            self.last_reversal_seq = self.seq;
        }
        let mut look = self
            .cfg
            .deriv_half_frames
            .max(self.cfg.smooth_reading_half_frames);
        if self.cfg.play_transition {
            look = look.max(self.cfg.play_lookahead_frames);
        }
        if self.cfg.gyro_rate {
            look = look.max(RATE_READING_HALF_FRAMES);
        }
        while self.pending.len() > self.next + look && self.lookahead_covers_gyro_lag(look) {
            self.process_next(out);
        }
        self.track_buffer();
    }

    /// Ends the run: every remaining frame, in order, and the last partial health window.
    pub fn finish(&mut self, out: &mut Vec<FusedFrame>) -> Option<HealthReport> {
        // Near the end there is less future; the fit uses what there is.
        while self.next < self.pending.len() {
            self.process_next(out);
        }
        self.pending.clear();
        self.next = 0;
        self.smooth_and_emit(true, out);
        self.inner.finish()
    }

    fn track_buffer(&mut self) {
        let n = self.pending.len() + self.held() + self.in_flight;
        self.stats.max_buffered = self.stats.max_buffered.max(n);
    }

    /// Fits `local_fit` to `value(dR)` of the in-order, finite neighbours of pending[idx]
    /// within `half` frames (time relative to the frame); `None` when the frame's own
    /// reading is not usable or there are too few points.
    fn fit_around(
        &self,
        fitter: usize,
        idx: usize,
        half: usize,
        value: impl Fn(f64) -> f64,
    ) -> Option<(f64, f64, f64)> {
        let c = self.pending.get(idx)?;
        if c.out_of_order || !c.delta_r.is_finite() {
            return None;
        }
        let lo = idx.saturating_sub(half);
        let hi = (idx + half).min(self.pending.len().saturating_sub(1));
        let mut pts = [(0.0, 0.0); 64];
        let mut n = 0;
        for j in lo..=hi {
            let Some(p) = self.pending.get(j) else {
                continue;
            };
            if p.out_of_order || !p.delta_r.is_finite() || n >= pts.len() {
                continue;
            }
            // The difference in integer ns first: epoch-based times as f64 are only good to
            // 256 ns, which would make steady sample times look uneven.
            pts[n] = (
                p.base.t_ns.wrapping_sub(c.base.t_ns) as i64 as f64 * 1e-9,
                value(p.delta_r),
            );
            n += 1;
        }
        self.fitters[fitter].borrow_mut().fit(&pts[..n])
    }

    /// How far (ns) behind and ahead of the frame being filtered gyros may have to be read.
    fn gyro_lag_reach_ns(&self) -> u64 {
        (self.cfg.gyro_lag_max_s * 1e9).ceil() as u64
    }

    /// Whether the frames after pending[next] reach `gyro_lag_max_s` ahead of it, so late gyros
    /// can be read (`gyro_at`); always true without the gyro rate, and past a frame-count cap
    /// (stalled timestamps never advance).
    fn lookahead_covers_gyro_lag(&self, look: usize) -> bool {
        if !self.cfg.gyro_rate || self.pending.len() > self.next + look + MAX_GYRO_LOOKBACK_FRAMES {
            return true;
        }
        let keep_ns = self.gyro_lag_reach_ns();
        match (self.pending.get(self.next), self.pending.back()) {
            (Some(now), Some(last)) => now.base.t_ns.saturating_add(keep_ns) <= last.base.t_ns,
            _ => true,
        }
    }

    /// The gyro knee rate `lag_s` after pending[idx]'s time (gyros late by `lag_s` show the
    /// knee's rate then), linear between the buffered frames that bracket it; `None` outside
    /// the buffer (the look-back covers `gyro_lag_max_s`, the look-ahead at least 10 frames).
    fn gyro_at(&self, idx: usize, lag_s: f64) -> Option<f64> {
        let t0 = self.pending.get(idx)?.base.t_ns;
        let at = |j: usize| -> Option<(f64, f64)> {
            let p = self.pending.get(j)?;
            let w = p.gyro_rate.filter(|_| !p.out_of_order)?;
            Some((p.base.t_ns.wrapping_sub(t0) as i64 as f64 * 1e-9, w))
        };
        let (mut j, step) = if lag_s >= 0.0 {
            (idx, 1isize)
        } else {
            (idx, -1)
        };
        let mut a = at(j)?;
        loop {
            if (a.0 - lag_s).abs() <= f64::EPSILON * 16.0 {
                return Some(a.1);
            }
            let next = j.checked_add_signed(step)?;
            let b = at(next)?;
            let (lo, hi) = if step > 0 { (a, b) } else { (b, a) };
            if hi.0 > lo.0 && lo.0 <= lag_s && lag_s <= hi.0 {
                let u = (lag_s - lo.0) / (hi.0 - lo.0);
                return Some(lo.1 + u * (hi.1 - lo.1));
            }
            if (step > 0 && b.0 > lag_s) || (step < 0 && b.0 < lag_s) {
                return None;
            }
            (j, a) = (next, b);
        }
    }

    /// The resistance reading at pending[idx] from a local quadratic fit over its neighbours.
    fn smoothed_reading(&self, idx: usize) -> Option<f64> {
        self.fit_around(0, idx, self.cfg.smooth_reading_half_frames, |r| r)
            .map(|(a, _, _)| a)
    }

    /// Derivatives of theta_g (rad) at pending[idx] from its neighbours.
    fn derivatives(&self, idx: usize) -> (f64, f64) {
        self.fit_around(1, idx, self.cfg.deriv_half_frames, |r| {
            self.nominal.theta_deg(r) * DEG
        })
        .map_or((0.0, 0.0), |(_, b, c2)| (b, c2))
    }

    /// Runs the forward filter on `pending[next]` (its look-back and look-ahead are in
    /// `pending`), then drops frames no longer needed as look-back.
    fn process_next(&mut self, out: &mut Vec<FusedFrame>) {
        let idx = self.next;
        let (rate, accel) = self.derivatives(idx);
        let Some(mut c) = self.pending.get(idx).cloned() else {
            return;
        };
        let rate_reading = match (c.gyro_rate, self.cfg.smooth_reading_half_frames) {
            (None, _) => None,
            (Some(_), h) if h >= RATE_READING_HALF_FRAMES => None,
            (Some(_), _) => self
                .fit_around(2, idx, RATE_READING_HALF_FRAMES, |r| r)
                .map(|(a, _, _)| a),
        };
        if self.cfg.smooth_reading_half_frames > 0 {
            c.delta_r = self.smoothed_reading(idx).unwrap_or(c.delta_r);
        }
        if c.gyro_rate.is_some() {
            c.gyro_rate = self.gyro_at(idx, self.gyro_lag_s);
        }
        let rec = self.forward_step(&c, rate, accel, rate_reading);
        self.cur.push(rec);
        if self.cur.len() >= SEGMENT_FRAMES {
            self.close_segment();
        }
        self.next += 1;
        if !self.cfg.gyro_rate {
            if self.next > self.cfg.deriv_half_frames {
                self.pending.pop_front();
                self.next -= 1;
            }
        } else {
            // Gyros early by up to `gyro_lag_max_s` are read that far back (`gyro_at`): keep
            // the frames that cover it, within a frame-count cap (stalled timestamps never age).
            let keep_ns = self.gyro_lag_reach_ns();
            while self.next > self.cfg.deriv_half_frames {
                let covered = match (self.pending.get(1), self.pending.get(self.next)) {
                    (Some(second), Some(now)) => {
                        second.base.t_ns.saturating_add(keep_ns) <= now.base.t_ns
                    }
                    _ => true,
                };
                if !covered && self.next <= MAX_GYRO_LOOKBACK_FRAMES {
                    break;
                }
                self.pending.pop_front();
                self.next -= 1;
            }
        }
        self.smooth_and_emit(false, out);
    }

    /// One forward step; returns the filtered frame.
    /// `rate_reading`: the reading for the rate observation's regressor when the model's own
    /// reading is smoothed less than [`RATE_READING_HALF_FRAMES`].
    fn forward_step(
        &mut self,
        c: &Pending,
        rate: f64,
        accel: f64,
        rate_reading: Option<f64>,
    ) -> Filtered {
        let base = c.base;
        let mut dt_q = 0.0;
        if !c.out_of_order {
            let dt = self
                .last_t
                .map_or(0.0, |l| base.t_ns.saturating_sub(l) as f64 * 1e-9)
                .clamp(0.0, self.max_dt_s);
            // The smoother rebuilds this prior from dt_q: keep the two expressions equal.
            self.p += self.q_rate * dt;
            dt_q = dt;
            if let (Some(lp), Some(l)) = (self.creep_lp, self.last_t) {
                let y = base.theta_g_deg.unwrap_or(lp);
                let dt = base.t_ns.saturating_sub(l) as f64 * 1e-9;
                let a = 1.0 - (-dt / self.cfg.creep_tau_s).exp();
                self.creep_lp = Some(lp + (y - lp) * a);
            }
            self.last_t = Some(base.t_ns);
            self.t_max = self.t_max.max(base.t_ns);
        }
        let xp = self.x;
        let mut innovation = None;
        let phi = base.theta_g_deg.filter(|_| c.delta_r.is_finite()).map(|y| {
            if !c.out_of_order && self.creep_lp.is_none() {
                self.creep_lp = Some(y);
            }
            let hp = self.creep_lp.map_or(0.0, |lp| y - lp);
            let mut phi = regressor(c.delta_r, c.direction, hp, y);
            if !self.cfg.hysteresis {
                phi[2] = 0.0;
            }
            if !self.cfg.creep {
                phi[3] = 0.0;
            }
            if !self.cfg.curvature {
                phi[4] = 0.0;
            }
            phi
        });
        if let (Some(phi), Some(a), Some(b), false) = (
            phi,
            base.acc_thigh_segment,
            base.acc_shank_segment,
            c.out_of_order,
        ) {
            innovation = Some(self.measurement_update(
                &phi,
                &Vector3::from(a),
                &Vector3::from(b),
                rate,
                accel,
            ));
        }
        let rate_phi = phi.map(|mut p| {
            p[0] = rate_reading.unwrap_or(p[0]);
            p
        });
        if let (Some(phi), Some((tl, pl)), Some(w), false) =
            (rate_phi, self.last_rate_phi, c.gyro_rate, c.out_of_order)
        {
            let dt = base.t_ns.saturating_sub(tl) as f64 * 1e-9;
            // Over a gap the difference of the readings is no longer a rate, and a sign that
            // jumps (a dead zone too short to reshape, or `play_transition = false`) would
            // claim a turn of 2h within one step.
            if dt > 0.0 && dt <= self.max_dt_s && (phi[2] - pl[2]).abs() < 1.0 {
                // The difference of phi is the mean rate over the step: compare it with the
                // mean of the gyro rates at its two ends.
                let prev = self.last_gyro.filter(|(t, _)| *t == tl).map(|(_, wl)| wl);
                let wdot = prev.map_or(0.0, |wl| (w - wl) / dt);
                let w = prev.map_or(w, |wl| 0.5 * (w + wl));
                let h = rate_observation(&phi, &pl, dt);
                // `w` was read at t + lag^ (`gyro_at`); gyros truly late by `lag` then show
                // theta_dot(t + lag^ - lag) ~ theta_dot + (lag^ - lag) w_dot, so the innovation
                // left after the update regresses on w_dot with slope (lag^ - lag), nearly
                // orthogonal to the rate-like errors the update takes out: a scalar recursive
                // least-squares step moves the estimate.
                if let Some(e) = self.gyro_update(&h, w)
                    && self.cfg.gyro_lag_estimate
                {
                    self.lag_info += wdot * wdot;
                    let max = self.cfg.gyro_lag_max_s;
                    self.gyro_lag_s = (self.gyro_lag_s
                        - wdot * e / (self.lag_info + LAG_PRIOR_INFO))
                        .clamp(-max, max);
                }
            }
        }
        self.last_gyro = c.gyro_rate.map(|w| (base.t_ns, w));
        self.last_rate_phi = rate_phi.map(|p| (base.t_ns, p));
        self.last_phi = phi.map(|p| (base.t_ns, p));
        Filtered {
            base,
            phi,
            theta_prior: phi.map(|phi| phi.dot(&xp)),
            dt_q,
            xf: self.x,
            pf: self.p,
            innovation,
        }
    }

    /// Reshapes the direction of the frames in the dead zone that just ended: the frames since
    /// the previous reversal where the reading sat within `play_band_deg` of `extremum` turn
    /// from `old` to `-old` (the last `play_max_transition_frames` of them), later ones get
    /// `-old`. Frames already filtered are left as they are.
    fn shape_dead_zone(&mut self, old: f64, extremum: f64) {
        let band = self.cfg.play_band_deg;
        let newest = self.pending.len().saturating_sub(1);
        let mut first = None;
        let mut last = None;
        for j in (self.next..newest).rev() {
            let Some(p) = self.pending.get(j) else {
                break;
            };
            if p.seq <= self.last_reversal_seq {
                break;
            }
            if let (Some(y), false) = (p.base.theta_g_deg, p.out_of_order)
                && old * (y - extremum) >= -band
            {
                first = Some(j);
                if last.is_none() {
                    last = Some(j);
                }
            }
        }
        let (Some(first), Some(last)) = (first, last) else {
            return;
        };
        let n = (last + 1 - first).min(self.cfg.play_max_transition_frames.max(1));
        for (j, s) in play_transition_shape(n, old, self.cfg.play_shape_exp)
            .into_iter()
            .enumerate()
        {
            if let Some(p) = self.pending.get_mut(last + 1 - n + j) {
                p.direction = s;
            }
        }
        for j in last + 1..newest {
            if let Some(p) = self.pending.get_mut(j) {
                p.direction = -old;
            }
        }
    }

    /// Play-operator direction: flips only after the reading reverses by `reversal_deg`.
    /// Returns the old direction and extremum when a known direction flipped.
    fn track_direction(&mut self, y: f64) -> Option<(f64, f64)> {
        if !self.extremum.is_finite() {
            self.extremum = y;
            return None;
        }
        let eps = self.cfg.reversal_deg;
        let before = (self.direction, self.extremum);
        if self.direction > 0.0 {
            if y > self.extremum {
                self.extremum = y;
            } else if y < self.extremum - eps {
                self.direction = -1.0;
                self.extremum = y;
                return Some(before);
            }
        } else if self.direction < 0.0 {
            if y < self.extremum {
                self.extremum = y;
            } else if y > self.extremum + eps {
                self.direction = 1.0;
                self.extremum = y;
                return Some(before);
            }
        } else if y > self.extremum + eps {
            self.direction = 1.0;
            self.extremum = y;
        } else if y < self.extremum - eps {
            self.direction = -1.0;
            self.extremum = y;
        }
        None
    }

    /// Scalar update with the gyro knee rate `w` (rad/s) observed as `h . x`; the covariance
    /// update is the rank-one `P - P h h^T P / s` (optimal gain), symmetrised.
    /// Returns the innovation after the update (`None`: not applied).
    fn gyro_update(&mut self, h: &StateVector, w: f64) -> Option<f64> {
        let ph = self.p * h;
        let r = self.cfg.gyro_rate_sd_rad_s * self.cfg.gyro_rate_sd_rad_s;
        let s = h.dot(&ph) + r;
        let innov = w - h.dot(&self.x);
        if !(s.is_finite() && s > 0.0 && innov.is_finite()) {
            return None;
        }
        if innov * innov > self.cfg.gyro_rate_gate_sigma.powi(2) * s {
            self.stats.gyro_gated += 1;
            return None;
        }
        let kg = ph / s;
        self.x += kg * innov;
        let p = self.p - kg * ph.transpose();
        self.p = (p + p.transpose()) * 0.5;
        self.stats.gyro_updates += 1;
        Some(w - h.dot(&self.x))
    }

    fn measurement_update(
        &mut self,
        phi: &StateVector,
        eta1: &Vector3<f64>,
        eta2: &Vector3<f64>,
        rate: f64,
        accel: f64,
    ) -> InnovationRecord {
        let k = &self.cfg;
        let theta_prior = phi.dot(&self.x);
        let b = r21(theta_prior * DEG) * eta1;
        let zeta3 = eta2 - b;
        // Rotational acceleration of the shank sensor about the knee from the knee's own
        // motion, shank frame: alpha (z x r2) - omega^2 r2 = M r2, linear in the lever arm.
        let lever = if k.lever_compensation {
            lever_matrix(rate, accel)
        } else {
            nalgebra::Matrix2::zeros()
        };
        let r2 = Vector2::new(self.x[5], self.x[6]);
        let zeta = Vector2::new(zeta3.x, zeta3.y) - lever * r2;
        let n1 = eta1.norm();
        let n2 = eta2.norm();
        let d = (n2 - n1).abs();
        let gdev = (n1 - self.gravity).abs().max((n2 - self.gravity).abs());
        let a_rot = predicted_rotational_accel(k.lever_arm_m, rate, accel);
        let r_base = k.r0_mps2 * k.r0_mps2 + k.adapt_k * d * d + k.rot_k * a_rot * a_rot;
        let mut c = observation_matrix(theta_prior, eta1, phi);
        c.fixed_view_mut::<2, 2>(0, 5).copy_from(&lever);
        let pct = self.p * c.transpose();
        let cpc = c * pct;
        let innov_cov = |r: f64| {
            let mut s = cpc;
            s[(0, 0)] += r;
            s[(1, 1)] += r;
            s
        };
        let mut r = r_base;
        let mut s = innov_cov(r);
        let inv = |s: &nalgebra::Matrix2<f64>| {
            s.try_inverse().filter(|m| m.iter().all(|v| v.is_finite()))
        };
        let nis = inv(&s).map_or(f64::INFINITY, |si| (zeta.transpose() * si * zeta)[(0, 0)]);
        let gate = if d > k.max_norm_difference_mps2 {
            Some(GateReason::NormDifference)
        } else if gdev > k.max_gravity_deviation_mps2 || a_rot > k.max_rot_accel_mps2 {
            Some(GateReason::Gravity)
        } else if !nis.is_finite() {
            Some(GateReason::Nis)
        } else {
            None
        };
        if gate.is_none() {
            let m = nis.sqrt();
            if m > k.huber {
                // Huber weight w = huber / m on the whole innovation: same as R / w.
                r = r_base * m / k.huber;
                s = innov_cov(r);
                self.stats.downweighted += 1;
            }
        }
        let mut applied = false;
        if let (None, Some(s_inv)) = (gate, inv(&s)) {
            let kg = pct * s_inv;
            self.x += kg * zeta;
            let ikc = StateMatrix::identity() - kg * c;
            let p = ikc * self.p * ikc.transpose() + kg * kg.transpose() * r;
            self.p = (p + p.transpose()) * 0.5;
            applied = true;
        }
        if applied {
            self.stats.updates += 1;
        } else {
            self.stats.gated += 1;
        }
        InnovationRecord {
            zeta: [zeta.x, zeta.y, zeta3.z],
            s: [[s[(0, 0)], s[(0, 1)]], [s[(1, 0)], s[(1, 1)]]],
            nis,
            r_used: r,
            gated: !applied,
            gate,
            norm_difference: d,
            gravity_deviation: gdev,
        }
    }

    /// Moves the frames filtered since the last segment into a shared segment.
    fn close_segment(&mut self) {
        if !self.cur.is_empty() {
            let next = Vec::with_capacity(SEGMENT_FRAMES);
            self.segs
                .push_back(Arc::new(std::mem::replace(&mut self.cur, next)));
        }
    }

    /// Frames held for the smoother (not yet handed to a pass for emission).
    fn held(&self) -> usize {
        self.segs.iter().map(|s| s.len()).sum::<usize>() - self.skip + self.cur.len()
    }

    /// Time of the oldest held frame.
    fn front_t(&self) -> Option<u64> {
        match self.segs.front() {
            Some(s) => s.get(self.skip).map(|f| f.base.t_ns),
            None => self.cur.first().map(|f| f.base.t_ns),
        }
    }

    /// Appends the result of the pass in flight, if any (waits for it).
    fn collect(&mut self, out: &mut Vec<FusedFrame>) {
        if self.in_flight == 0 {
            return;
        }
        self.in_flight = 0;
        if let Some(w) = self.worker.as_mut() {
            let frames = w.result();
            // Usually the caller has drained `out`: take the pass's buffer instead of copying.
            if out.is_empty() {
                *out = frames;
            } else {
                out.extend(frames);
            }
        }
    }

    /// Every `block_s` of data: takes the previous pass's frames, then hands the held frames
    /// to the smoother's thread for a backward pass that emits those with at least `lag_s`
    /// of future (all of them when `flush`, which also waits for that pass).
    fn smooth_and_emit(&mut self, flush: bool, out: &mut Vec<FusedFrame>) {
        if !self.cfg.smoother {
            for f in self.cur.drain(..) {
                out.push(emit(&f, &f.xf, &cov_block(&f.pf)));
            }
            return;
        }
        let Some(front_t) = self.front_t() else {
            if flush {
                self.collect(out);
            }
            return;
        };
        let lag_ns = (self.cfg.lag_s * 1e9) as u64;
        let block_ns = (self.cfg.block_s * 1e9) as u64;
        // A cap on frames keeps memory bounded even when timestamps stall.
        let cap = ((self.cfg.lag_s + self.cfg.block_s) * 1000.0) as usize + 1000;
        let n = self.held();
        let due = self.t_max.saturating_sub(front_t) >= lag_ns.saturating_add(block_ns) || n > cap;
        if !(flush || due) {
            return;
        }
        self.collect(out);
        self.stats.smoother_passes += 1;
        self.close_segment();
        let horizon = self.t_max.saturating_sub(lag_ns);
        let mut count = if flush {
            n
        } else {
            self.segs
                .iter()
                .flat_map(|s| s.iter())
                .skip(self.skip)
                .take_while(|f| f.base.t_ns <= horizon)
                .count()
        };
        if count == 0 && n > cap {
            count = n / 2;
        }
        let job = SmootherJob {
            segs: self.segs.iter().cloned().collect(),
            skip: self.skip,
            count,
            q_rate: self.q_rate,
        };
        if count > 0 {
            self.worker
                .get_or_insert_with(SmootherWorker::start)
                .send(job);
            self.in_flight = count;
        }
        self.skip += count;
        while self.segs.front().is_some_and(|s| s.len() <= self.skip) {
            if let Some(s) = self.segs.pop_front() {
                self.skip -= s.len();
            }
        }
        if flush {
            self.collect(out);
        }
    }
}

/// Frames per shared segment of held frames: emitted frames are freed at this granularity.
const SEGMENT_FRAMES: usize = 1024;

/// One backward pass: the held frames (segments, the first `skip` frames already emitted)
/// and how many of them to emit.
struct SmootherJob {
    segs: Vec<Arc<Vec<Filtered>>>,
    skip: usize,
    count: usize,
    q_rate: StateMatrix,
}

impl SmootherJob {
    /// The RTS backward pass over every held frame; returns the first `count` smoothed
    /// frames in order (the others are smoothed again, with more future, next pass).
    fn run(&self) -> Vec<FusedFrame> {
        let held: Vec<&Filtered> = self
            .segs
            .iter()
            .flat_map(|s| s.iter())
            .skip(self.skip)
            .collect();
        let n = held.len();
        let count = self.count.min(n);
        // The backward pass keeps only what the output needs (the state and the (c1, c2)
        // block of its covariance, 88 bytes), in reverse order; the frames (~400 bytes) are
        // then built once, in order, instead of being pushed backwards and reversed.
        let mut smoothed: Vec<(StateVector, [[f64; 2]; 2])> = Vec::with_capacity(count);
        let Some(last) = held.last() else {
            return Vec::new();
        };
        let mut xs = last.xf;
        let mut ps = last.pf;
        if n - 1 < count {
            smoothed.push((xs, cov_block(&ps)));
        }
        for i in (0..n - 1).rev() {
            let (cur, next) = (held[i], held[i + 1]);
            // The prior of k+1 is x-(k+1) = xf(k), P-(k+1) = Pf(k) + q_rate dt, the same
            // expression as in forward_step (so bit-identical). A = I: G = Pf(k) Pp(k+1)^-1,
            // computed here on the smoother's thread, not held per frame: 400 bytes less per
            // held frame and less work on the fusing thread, for a solve per frame and pass.
            // A singular Pp (nothing moved) passes through.
            let pp = cur.pf + self.q_rate * next.dt_q;
            if let Some(g) = rts_gain(&cur.pf, &pp) {
                let dp = ps - pp;
                xs = cur.xf + g * (xs - cur.xf);
                ps = add_sandwich(&cur.pf, &g, &dp);
            } else {
                xs = cur.xf;
                ps = cur.pf;
            }
            if i < count {
                smoothed.push((xs, cov_block(&ps)));
            }
        }
        held[..count]
            .iter()
            .zip(smoothed.iter().rev())
            .map(|(f, (x, p))| emit(f, x, p))
            .collect()
    }
}

/// The thread that runs the smoother's backward passes, one at a time, while the forward
/// filter goes on (half of the kneelog method's work, off the caller's thread).
struct SmootherWorker {
    jobs: Option<std::sync::mpsc::SyncSender<SmootherJob>>,
    results: std::sync::mpsc::Receiver<Vec<FusedFrame>>,
    handle: Option<std::thread::JoinHandle<()>>,
    /// Without a thread: the pass to run in line when its result is taken.
    last: Option<SmootherJob>,
}

impl std::fmt::Debug for SmootherWorker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SmootherWorker").finish_non_exhaustive()
    }
}

impl SmootherWorker {
    /// Starts the thread. If the system refuses one, each pass runs in line when its result
    /// is taken: the same frames at the same point, only slower.
    fn start() -> Self {
        let (jobs, rx) = std::sync::mpsc::sync_channel::<SmootherJob>(1);
        let (tx, results) = std::sync::mpsc::sync_channel::<Vec<FusedFrame>>(1);
        let handle = std::thread::Builder::new()
            .name("kneelog-smooth".into())
            .spawn(move || {
                for job in rx {
                    if tx.send(job.run()).is_err() {
                        break;
                    }
                }
            })
            .ok();
        Self {
            jobs: handle.as_ref().map(|_| jobs),
            results,
            handle,
            last: None,
        }
    }

    fn send(&mut self, job: SmootherJob) {
        match self.jobs.as_ref() {
            Some(j) => {
                // Fails only if the thread panicked; `result` reports that.
                let _ = j.send(job);
            }
            None => self.last = Some(job),
        }
    }

    /// The frames of the pass sent last.
    fn result(&mut self) -> Vec<FusedFrame> {
        if self.jobs.is_none() {
            return self.last.take().map(|j| j.run()).unwrap_or_default();
        }
        match self.results.recv() {
            Ok(v) => v,
            // The pass itself panicked (a bug, never bad input): re-raise it here rather
            // than lose its frames.
            Err(_) => match self.handle.take().map(|h| h.join()) {
                Some(Err(payload)) => std::panic::resume_unwind(payload),
                _ => panic!("the smoother's thread stopped without a result"),
            },
        }
    }
}

impl Drop for SmootherWorker {
    fn drop(&mut self) {
        self.jobs = None;
        while self.results.try_recv().is_ok() {}
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// RTS gain `G = Pf(k) Pp(k+1)^-1` (A = I), from a Cholesky solve `Pp G^T = Pf` (both
/// symmetric); `None` when `Pp` is not positive definite, and the smoother then passes the
/// filtered state through.
pub fn rts_gain(pf: &StateMatrix, pp_next: &StateMatrix) -> Option<StateMatrix> {
    // Written out over fixed arrays, the solve a whole row at a time (every right-hand side
    // at once, which vectorises): this runs once per frame on the fusing thread, and the
    // generic factorisation and column-by-column solve cost about five times as many
    // instructions.
    const N: usize = N_STATES;
    // Column-major storage: element (i, j) is at i + N j. `l[i][j]`, j <= i: the factor L
    // of Pp = L L^T.
    let a = pp_next.as_slice();
    let mut l = [[0.0f64; N]; N];
    let mut inv_diag = [0.0f64; N];
    for j in 0..N {
        let mut d = a[j + N * j];
        for ljk in &l[j][..j] {
            d -= ljk * ljk;
        }
        if d.is_nan() || d <= 0.0 {
            return None;
        }
        let ljj = d.sqrt();
        inv_diag[j] = 1.0 / ljj;
        l[j][j] = ljj;
        for i in j + 1..N {
            let mut v = a[i + N * j];
            for (lik, ljk) in l[i][..j].iter().zip(&l[j][..j]) {
                v -= lik * ljk;
            }
            l[i][j] = v * inv_diag[j];
        }
    }
    // Y = L^-1 Pf row by row, then X = L^-T Y = Pp^-1 Pf = G^T (Pf symmetric).
    let b = pf.as_slice();
    let mut x = [[0.0f64; N]; N];
    for i in 0..N {
        let mut r: [f64; N] = std::array::from_fn(|c| b[i + N * c]);
        for k in 0..i {
            let lik = l[i][k];
            for (rc, yc) in r.iter_mut().zip(&x[k]) {
                *rc -= lik * yc;
            }
        }
        x[i] = r.map(|v| v * inv_diag[i]);
    }
    for i in (0..N).rev() {
        let mut r = x[i];
        for k in i + 1..N {
            let lki = l[k][i];
            for (rc, xc) in r.iter_mut().zip(&x[k]) {
                *rc -= lki * xc;
            }
        }
        x[i] = r.map(|v| v * inv_diag[i]);
    }
    // Column c of G is row c of G^T.
    let flat = x.as_flattened();
    flat.iter()
        .all(|v| v.is_finite())
        .then(|| StateMatrix::from_column_slice(flat))
}

/// `base + g d g^T` for symmetric `base` and `d`, exactly symmetric: the RTS covariance step
/// `Ps(k) = Pf(k) + G (Ps(k+1) - Pp(k+1)) G^T`, the smoother's inner loop. Both products
/// go a whole column at a time over fixed arrays (which vectorises); the upper triangle is
/// mirrored into the lower one, so no symmetrisation pass is needed.
pub fn add_sandwich(base: &StateMatrix, g: &StateMatrix, d: &StateMatrix) -> StateMatrix {
    const N: usize = N_STATES;
    // Column-major storage: element (i, j) is at i + N j, so column k is [N k, N k + N).
    let (gs, ds) = (g.as_slice(), d.as_slice());
    let col = |m: &[f64], k: usize| -> [f64; N] { std::array::from_fn(|i| m[i + N * k]) };
    let gcols: [[f64; N]; N] = std::array::from_fn(|k| col(gs, k));
    // t = G D, column by column: t(:, j) = sum_k G(:, k) D(k, j).
    let mut t = [[0.0f64; N]; N];
    for (j, tj) in t.iter_mut().enumerate() {
        for (k, gk) in gcols.iter().enumerate() {
            let dkj = ds[k + N * j];
            for (ti, gi) in tj.iter_mut().zip(gk) {
                *ti += gi * dkj;
            }
        }
    }
    // u = t G^T: u(:, j) = sum_k t(:, k) G(j, k).
    let mut out = *base;
    for j in 0..N {
        let mut u = [0.0f64; N];
        for (k, tk) in t.iter().enumerate() {
            let gjk = gs[j + N * k];
            for (ui, ti) in u.iter_mut().zip(tk) {
                *ui += ti * gjk;
            }
        }
        for (i, ui) in u.iter().enumerate().take(j + 1) {
            let v = base[(i, j)] + ui;
            out[(i, j)] = v;
            out[(j, i)] = v;
        }
    }
    out
}

/// The (c1, c2) block of a state covariance: what a fused frame reports.
fn cov_block(p: &StateMatrix) -> [[f64; 2]; 2] {
    [[p[(0, 0)], p[(0, 1)]], [p[(1, 0)], p[(1, 1)]]]
}

fn emit(f: &Filtered, x: &StateVector, p: &[[f64; 2]; 2]) -> FusedFrame {
    let mut o = f.base;
    o.theta_hy_deg = f.phi.map(|phi| phi.dot(x));
    o.theta_prior_deg = f.theta_prior;
    o.calibration = CalibrationState {
        c1: x[0],
        c2: x[1],
        p: *p,
    };
    o.innovation = f.innovation;
    o
}

/// Either method behind one interface (what `kneelog fuse --method` needs).
#[derive(Debug)]
pub enum MethodFuser {
    /// The paper's method: one frame out per frame in, immediately.
    Tognetti2015(Box<Fuser>),
    /// The kneelog method: frames out delayed, in order.
    Kneelog(Box<KneelogFuser>),
}

impl MethodFuser {
    /// Builds the chosen method.
    pub fn new(
        method: Method,
        alignment: &AlignmentResult,
        calib: &TwoPointCalibration,
        params: &Params,
        reference_s: Option<(Matrix3<f64>, Matrix3<f64>)>,
    ) -> Result<Self, FusionError> {
        Ok(match method {
            Method::Tognetti2015 => MethodFuser::Tognetti2015(Box::new(Fuser::new(
                alignment,
                calib,
                params,
                reference_s,
            )?)),
            Method::Kneelog => MethodFuser::Kneelog(Box::new(KneelogFuser::new(
                alignment,
                calib,
                params,
                reference_s,
            )?)),
        })
    }

    /// Pushes one frame; appends the frames that are final to `out` (in input order).
    pub fn push(&mut self, f: &SensorFrame, out: &mut Vec<FusedFrame>) {
        match self {
            MethodFuser::Tognetti2015(x) => out.push(x.push(f)),
            MethodFuser::Kneelog(x) => x.push(f, out),
        }
    }

    /// Flushes the remaining frames to `out`; returns the last partial health window.
    pub fn finish(&mut self, out: &mut Vec<FusedFrame>) -> Option<HealthReport> {
        match self {
            MethodFuser::Tognetti2015(x) => x.finish(),
            MethodFuser::Kneelog(x) => x.finish(out),
        }
    }

    /// Current sensor-to-segment rotations (thigh, shank).
    pub fn alignment(&self) -> (Matrix3<f64>, Matrix3<f64>) {
        match self {
            MethodFuser::Tognetti2015(x) => x.alignment(),
            MethodFuser::Kneelog(x) => x.alignment(),
        }
    }

    /// Replaces the sensor-to-segment rotations for the frames pushed from now on.
    pub fn set_alignment(
        &mut self,
        thigh: Matrix3<f64>,
        shank: Matrix3<f64>,
    ) -> Result<(), FusionError> {
        match self {
            MethodFuser::Tognetti2015(x) => x.set_alignment(thigh, shank),
            MethodFuser::Kneelog(x) => x.set_alignment(thigh, shank),
        }
    }

    /// Estimated lag of the gyros behind the goniometer, s (kneelog with gyro updates only).
    pub fn gyro_lag_s(&self) -> Option<f64> {
        match self {
            MethodFuser::Tognetti2015(_) => None,
            MethodFuser::Kneelog(x) => x.gyro_lag_s(),
        }
    }

    /// Measurement updates skipped by a gate (the method's own filter).
    pub fn gated(&self) -> u64 {
        match self {
            MethodFuser::Tognetti2015(x) => x.stats().gated,
            MethodFuser::Kneelog(x) => x.stats().gated,
        }
    }
}
