//! Settings of `--method kneelog` (`[kneelog]` in the parameter TOML): one flat table read
//! by the goniometer model, the forward filter, the gyro rate and the smoother, checked here.
//!
//! Three keys share their TOML names with `[filter]` but not their meaning for the method
//! (other defaults, tuned for the robust updates): `adapt_k`, `max_norm_difference_mps2` and
//! `max_gravity_deviation_mps2`; their Rust names say what they are for here.

use serde::{Deserialize, Serialize};

use crate::consistency::GuardParams;
use crate::validate::{ParamsError, non_negative, positive, require};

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
    /// Weight of d^2, d = | |eta2| - |eta1| |, in R (dimensionless; TOML `adapt_k`, not the
    /// paper filter's `filter.adapt_k`).
    #[serde(rename = "adapt_k")]
    pub norm_difference_weight: f64,
    /// Lever arm of the predicted rotational acceleration, m.
    pub lever_arm_m: f64,
    /// Weight of the predicted rotational acceleration squared in R (dimensionless).
    pub rot_k: f64,
    /// Half width of the local quadratic fit for theta_dot, theta_ddot, frames.
    pub deriv_half_frames: usize,
    /// Skip the update when d exceeds this, m/s^2 (TOML `max_norm_difference_mps2`, not the
    /// paper filter's gate).
    #[serde(rename = "max_norm_difference_mps2")]
    pub norm_difference_gate_mps2: f64,
    /// Skip the update when either | |eta_i| - g | exceeds this, m/s^2 (TOML
    /// `max_gravity_deviation_mps2`, not the paper filter's gate).
    #[serde(rename = "max_gravity_deviation_mps2")]
    pub gravity_deviation_gate_mps2: f64,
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
    /// The consistency guard's weight of the accelerometer correction (`[kneelog.guard]`).
    pub guard: GuardParams,
    /// The out-of-plane step watch of a slip about a long axis (`[kneelog.slip_step]`).
    pub slip_step: crate::slip_step::SlipStepParams,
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
            norm_difference_weight: 1.0,
            lever_arm_m: 0.1,
            rot_k: 10.0,
            deriv_half_frames: 5,
            norm_difference_gate_mps2: 3.0,
            gravity_deviation_gate_mps2: 4.0,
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
            guard: GuardParams::default(),
            slip_step: crate::slip_step::SlipStepParams::default(),
        }
    }
}

impl KneelogParams {
    /// Checks ranges (called by `Params::validate`).
    pub fn validate(&self) -> Result<(), ParamsError> {
        self.guard.validate()?;
        self.slip_step.validate()?;
        // The local fits hold at most 64 points (no allocation per frame).
        require(
            self.smooth_reading_half_frames <= 31,
            "kneelog.smooth_reading_half_frames",
            self.smooth_reading_half_frames as f64,
            "must be at most 31",
        )?;
        positive("kneelog.gyro_rate_sd_rad_s", self.gyro_rate_sd_rad_s)?;
        non_negative("kneelog.gyro_lag_max_s", self.gyro_lag_max_s)?;
        positive("kneelog.gyro_rate_gate_sigma", self.gyro_rate_gate_sigma)?;
        non_negative("kneelog.play_band_deg", self.play_band_deg)?;
        positive("kneelog.play_shape_exp", self.play_shape_exp)?;
        positive(
            "kneelog.play_max_transition_frames",
            self.play_max_transition_frames as f64,
        )?;
        positive("kneelog.p0_lever_m", self.p0_lever_m)?;
        non_negative("kneelog.q_lever_m2_per_s", self.q_lever_m2_per_s)?;
        non_negative("kneelog.q_c1_rel2_per_s", self.q_c1_rel2_per_s)?;
        non_negative("kneelog.q_c2_deg2_per_s", self.q_c2_deg2_per_s)?;
        positive("kneelog.p0_h_deg", self.p0_h_deg)?;
        non_negative("kneelog.q_h_deg2_per_s", self.q_h_deg2_per_s)?;
        non_negative("kneelog.reversal_deg", self.reversal_deg)?;
        positive("kneelog.creep_tau_s", self.creep_tau_s)?;
        positive("kneelog.p0_k", self.p0_k)?;
        non_negative("kneelog.q_k_per_s", self.q_k_per_s)?;
        positive("kneelog.p0_a", self.p0_a)?;
        non_negative("kneelog.q_a_per_s", self.q_a_per_s)?;
        positive("kneelog.r0_mps2", self.r0_mps2)?;
        non_negative("kneelog.adapt_k", self.norm_difference_weight)?;
        non_negative("kneelog.lever_arm_m", self.lever_arm_m)?;
        non_negative("kneelog.rot_k", self.rot_k)?;
        positive(
            "kneelog.max_norm_difference_mps2",
            self.norm_difference_gate_mps2,
        )?;
        positive(
            "kneelog.max_gravity_deviation_mps2",
            self.gravity_deviation_gate_mps2,
        )?;
        positive("kneelog.huber", self.huber)?;
        non_negative("kneelog.lag_s", self.lag_s)?;
        positive("kneelog.block_s", self.block_s)?;
        positive("kneelog.deriv_half_frames", self.deriv_half_frames as f64)?;
        // inf is allowed here: it disables the gate.
        let rot = self.max_rot_accel_mps2;
        require(
            rot == f64::INFINITY || (rot.is_finite() && rot > 0.0),
            "kneelog.max_rot_accel_mps2",
            rot,
            "must be finite and > 0",
        )?;
        require(
            self.gyro_lag_initial_s.abs() <= self.gyro_lag_max_s,
            "kneelog.gyro_lag_initial_s",
            self.gyro_lag_initial_s,
            "must be finite and within +-gyro_lag_max_s",
        )
    }
}
