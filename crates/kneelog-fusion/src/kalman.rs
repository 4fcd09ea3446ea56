//! Error-state (indirect) Kalman filter on the goniometer coefficients (paper Eq. 12-27).
//!
//! State `xi = [dc1, dc2]` (c1 in degrees per unit of delta_r, c2 in degrees), A = I.
//! Observation `zeta = (eta_acc2 - R21(theta_prior) eta_acc1)_xy` (Eq. 23, z row dropped
//! because it does not depend on theta). Observation matrix (derived, docs/fusion.md):
//! `C = (pi/180) [b_y, -b_x]^T [delta_r, 1]`, `b = R21(theta_prior) eta_acc1`.

use nalgebra::{Matrix2, Matrix2x1, Matrix3x1, RowVector2, Vector2, Vector3};

use crate::goniometer::Coefficients;
use crate::hinge::{dr21_dtheta, r21};
use crate::validate::{ParamsError, non_negative, positive};

use serde::{Deserialize, Serialize};

/// Error-state Kalman filter settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FilterParams {
    /// Initial standard deviation of the c1 error, as a fraction of |c1_0| (dimensionless).
    pub p0_c1_rel: f64,
    /// Initial standard deviation of the c2 error, degrees.
    pub p0_c2_deg: f64,
    /// Random-walk rate of c1, variance per second as a fraction of c1_0^2 (1/s).
    pub q_c1_rel2_per_s: f64,
    /// Random-walk rate of c2, deg^2 per second.
    pub q_c2_deg2_per_s: f64,
    /// Base measurement noise s0, standard deviation per axis of zeta, m/s^2.
    pub r0_mps2: f64,
    /// Adapt R per frame as `R = (s0^2 + adapt_k * d^2) I`, d = | |eta2| - |eta1| |.
    pub adaptive_r: bool,
    /// Weight of d^2 in the adaptive R (dimensionless).
    pub adapt_k: f64,
    /// Skip the update when d exceeds `max_norm_difference_mps2`.
    pub gate_norm_difference: bool,
    /// Gate threshold on d, m/s^2.
    pub max_norm_difference_mps2: f64,
    /// Skip the update when either | |eta_i| - g | exceeds `max_gravity_deviation_mps2`.
    pub gate_gravity: bool,
    /// Gate threshold on | |eta_i| - g |, m/s^2.
    pub max_gravity_deviation_mps2: f64,
    /// Optional chi-square (2 dof) gate on the NIS; absent = off. 13.8 is the 99.9% point.
    pub nis_gate: Option<f64>,
    /// Largest time step used in the time update, seconds (caps P growth over clock jumps).
    pub max_dt_s: f64,
}

impl Default for FilterParams {
    fn default() -> Self {
        Self {
            p0_c1_rel: 0.10,
            p0_c2_deg: 5.0,
            q_c1_rel2_per_s: 1.0e-7,
            q_c2_deg2_per_s: 1.5e-4,
            r0_mps2: 0.2,
            adaptive_r: true,
            adapt_k: 30.0,
            gate_norm_difference: true,
            max_norm_difference_mps2: 0.7,
            gate_gravity: true,
            max_gravity_deviation_mps2: 1.0,
            nis_gate: None,
            max_dt_s: 1.0,
        }
    }
}

impl FilterParams {
    /// Checks ranges (called by `Params::validate`).
    pub fn validate(&self) -> Result<(), ParamsError> {
        non_negative("filter.p0_c1_rel", self.p0_c1_rel)?;
        non_negative("filter.p0_c2_deg", self.p0_c2_deg)?;
        non_negative("filter.q_c1_rel2_per_s", self.q_c1_rel2_per_s)?;
        non_negative("filter.q_c2_deg2_per_s", self.q_c2_deg2_per_s)?;
        positive("filter.r0_mps2", self.r0_mps2)?;
        non_negative("filter.adapt_k", self.adapt_k)?;
        positive(
            "filter.max_norm_difference_mps2",
            self.max_norm_difference_mps2,
        )?;
        positive(
            "filter.max_gravity_deviation_mps2",
            self.max_gravity_deviation_mps2,
        )?;
        if let Some(g) = self.nis_gate {
            positive("filter.nis_gate", g)?;
        }
        non_negative("filter.max_dt_s", self.max_dt_s)
    }
}

const DEG: f64 = std::f64::consts::PI / 180.0;

/// Why a measurement update was skipped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GateReason {
    /// d = | |eta2| - |eta1| | above the threshold (rotational acceleration).
    NormDifference,
    /// A sensor's |eta| is too far from g (linear acceleration, impact).
    Gravity,
    /// The normalised innovation squared exceeded the chi-square gate.
    Nis,
    /// The consistency guard of `--method kneelog` gave the observation (almost) no weight.
    Inconsistent,
}

/// What the measurement step saw and did at one frame (the /fusion/innovation record).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InnovationRecord {
    /// `eta_acc2 - R21(theta_prior) eta_acc1`, m/s^2 (z kept for diagnosis only).
    pub zeta: [f64; 3],
    /// Innovation covariance `S = C P C^T + R` of the x, y components, (m/s^2)^2.
    pub s: [[f64; 2]; 2],
    /// `zeta_xy^T S^-1 zeta_xy` (chi-square with 2 dof when the filter is consistent).
    pub nis: f64,
    /// Per-axis measurement variance used, (m/s^2)^2.
    pub r_used: f64,
    /// True when the update was skipped.
    pub gated: bool,
    /// The first gate that fired, when gated.
    pub gate: Option<GateReason>,
    /// d = | |eta2| - |eta1| |, m/s^2.
    pub norm_difference: f64,
    /// max_i | |eta_i| - g |, m/s^2.
    pub gravity_deviation: f64,
}

/// Goniometer coefficients and error covariance after a frame (the /fusion/calibration record).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationState {
    /// Sensitivity coefficient, degrees per unit of delta_r.
    pub c1: f64,
    /// Offset coefficient, degrees.
    pub c2: f64,
    /// Error-state covariance [[P11, P12], [P21, P22]] (c1 units^2, c1 units * deg, deg^2).
    pub p: [[f64; 2]; 2],
}

/// Observation matrix `C = d zeta_xy / d xi` at the prior (2x2; rank 1).
pub fn observation_matrix(theta_prior_deg: f64, eta1: &Vector3<f64>, delta_r: f64) -> Matrix2<f64> {
    // d zeta / d theta_rad = dR21/dtheta eta1 = (b_y, -b_x, 0); theta_deg = dR dc1 + dc2.
    let g: Matrix3x1<f64> = dr21_dtheta(theta_prior_deg * DEG) * eta1;
    let col = Matrix2x1::new(g.x, g.y) * DEG;
    col * RowVector2::new(delta_r, 1.0)
}

/// The filter: current coefficients and error-state covariance. One `step` per frame.
#[derive(Debug, Clone)]
pub struct KalmanFilter {
    c1: f64,
    c2: f64,
    p: Matrix2<f64>,
    q_rate: Matrix2<f64>,
    cfg: FilterParams,
    gravity: f64,
}

impl KalmanFilter {
    /// Starts from the nominal coefficients (Eq. 4) with `P0 = diag((p0_c1_rel c1_0)^2, p0_c2^2)`.
    /// `f` is the `[filter]` section, `gravity_mps2` the gravity its gates compare with.
    pub fn new(nominal: Coefficients, f: &FilterParams, gravity_mps2: f64) -> Self {
        let c1s = f.p0_c1_rel * nominal.c1.abs();
        let p = Matrix2::new(c1s * c1s, 0.0, 0.0, f.p0_c2_deg * f.p0_c2_deg);
        let q_rate = Matrix2::new(
            f.q_c1_rel2_per_s * nominal.c1 * nominal.c1,
            0.0,
            0.0,
            f.q_c2_deg2_per_s,
        );
        Self {
            c1: nominal.c1,
            c2: nominal.c2,
            p,
            q_rate,
            cfg: f.clone(),
            gravity: gravity_mps2,
        }
    }

    /// Current coefficients.
    pub fn coefficients(&self) -> Coefficients {
        Coefficients {
            c1: self.c1,
            c2: self.c2,
        }
    }

    /// Current coefficients and covariance.
    pub fn state(&self) -> CalibrationState {
        CalibrationState {
            c1: self.c1,
            c2: self.c2,
            p: [
                [self.p[(0, 0)], self.p[(0, 1)]],
                [self.p[(1, 0)], self.p[(1, 1)]],
            ],
        }
    }

    /// Eq. 22 for a step of `dt_s` seconds: `P = P + Q dt` (A = I; dt capped at `max_dt_s`).
    pub fn time_update(&mut self, dt_s: f64) {
        let dt = if dt_s.is_finite() {
            dt_s.clamp(0.0, self.cfg.max_dt_s)
        } else {
            0.0
        };
        self.p += self.q_rate * dt;
    }

    /// Eq. 12: the prior angle for a reading, degrees.
    pub fn prior_deg(&self, delta_r: f64) -> f64 {
        self.c1 * delta_r + self.c2
    }

    /// Eq. 17-21 for one frame with aligned accelerations (segment frames, m/s^2).
    /// Returns the innovation record; the posterior angle is `prior_deg(delta_r)` afterwards.
    /// Inputs must be finite (the pipeline checks).
    pub fn measurement_update(
        &mut self,
        delta_r: f64,
        eta1: &Vector3<f64>,
        eta2: &Vector3<f64>,
    ) -> InnovationRecord {
        let theta_prior = self.prior_deg(delta_r);
        let b = r21(theta_prior * DEG) * eta1;
        let zeta3 = eta2 - b;
        let zeta = Vector2::new(zeta3.x, zeta3.y);
        let n1 = eta1.norm();
        let n2 = eta2.norm();
        let d = (n2 - n1).abs();
        let gdev = (n1 - self.gravity).abs().max((n2 - self.gravity).abs());
        let mut r = self.cfg.r0_mps2 * self.cfg.r0_mps2;
        if self.cfg.adaptive_r {
            r += self.cfg.adapt_k * d * d;
        }
        let c = observation_matrix(theta_prior, eta1, delta_r);
        let pct = self.p * c.transpose();
        let mut s = c * pct;
        s[(0, 0)] += r;
        s[(1, 1)] += r;
        // S is SPD (R > 0); a closed-form inverse keeps the step allocation- and branch-light.
        let det = s[(0, 0)] * s[(1, 1)] - s[(0, 1)] * s[(1, 0)];
        let s_inv = Matrix2::new(s[(1, 1)], -s[(0, 1)], -s[(1, 0)], s[(0, 0)]) / det;
        let nis = (zeta.transpose() * s_inv * zeta)[(0, 0)];
        let gate = if self.cfg.gate_norm_difference && d > self.cfg.max_norm_difference_mps2 {
            Some(GateReason::NormDifference)
        } else if self.cfg.gate_gravity && gdev > self.cfg.max_gravity_deviation_mps2 {
            Some(GateReason::Gravity)
        } else if self.cfg.nis_gate.is_some_and(|g| nis > g) {
            Some(GateReason::Nis)
        } else {
            None
        };
        if gate.is_none() && det.is_finite() && det > 0.0 {
            let k = pct * s_inv;
            // Error state is zero before the update (reset after every angle update), so
            // Eq. 17 reduces to xi = K zeta; Eq. 20 injects it into c1, c2.
            let xi = k * zeta;
            self.c1 += xi.x;
            self.c2 += xi.y;
            // Joseph form keeps P symmetric positive definite in finite precision.
            let ikc = Matrix2::identity() - k * c;
            let p = ikc * self.p * ikc.transpose() + k * k.transpose() * r;
            self.p = (p + p.transpose()) * 0.5;
        }
        InnovationRecord {
            zeta: [zeta3.x, zeta3.y, zeta3.z],
            s: [[s[(0, 0)], s[(0, 1)]], [s[(1, 0)], s[(1, 1)]]],
            nis,
            r_used: r,
            gated: gate.is_some(),
            gate,
            norm_difference: d,
            gravity_deviation: gdev,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn zeta_of_state(
        theta_prior_deg: f64,
        eta1: &Vector3<f64>,
        dr: f64,
        xi: Vector2<f64>,
    ) -> Vector2<f64> {
        // Measurement model: truth angle = prior + dR dc1 + dc2; eta2 = R21(truth) eta1.
        let truth = theta_prior_deg + dr * xi.x + xi.y;
        let z = r21(truth * DEG) * eta1 - r21(theta_prior_deg * DEG) * eta1;
        Vector2::new(z.x, z.y)
    }

    #[test]
    fn observation_matrix_matches_finite_differences() {
        let etas = [
            Vector3::new(9.81, 0.0, 0.0),
            Vector3::new(8.0, 4.0, -2.0),
            Vector3::new(-3.0, 9.0, 1.0),
            Vector3::new(0.5, -9.7, 0.3),
        ];
        let h = 1e-5;
        for theta in [-20.0, 0.0, 15.0, 47.0, 90.0, 130.0] {
            for eta1 in &etas {
                for dr in [-40.0, 0.0, 3.5, 160.0] {
                    let c = observation_matrix(theta, eta1, dr);
                    for j in 0..2 {
                        let mut e = Vector2::zeros();
                        e[j] = h;
                        let fd = (zeta_of_state(theta, eta1, dr, e)
                            - zeta_of_state(theta, eta1, dr, -e))
                            / (2.0 * h);
                        let col = c.column(j);
                        let err = (fd - col).norm();
                        assert!(
                            err < 1e-6 * (1.0 + col.norm()),
                            "theta {theta} dr {dr} col {j}: fd {fd} vs C {col}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn z_row_is_identically_zero() {
        // dR21/dtheta has a zero third row, so zeta_z carries no information on theta.
        let m = dr21_dtheta(0.8);
        assert_eq!(m.row(2).norm(), 0.0);
    }

    #[test]
    fn p_stays_symmetric_positive_definite() {
        // The paper's plain filter (`Params::paper`): constant R, no gates.
        let paper = FilterParams {
            adaptive_r: false,
            gate_norm_difference: false,
            gate_gravity: false,
            nis_gate: None,
            ..FilterParams::default()
        };
        let mut kf = KalmanFilter::new(Coefficients { c1: 0.5, c2: -3.0 }, &paper, 9.81);
        let eta1 = Vector3::new(9.81, 0.0, 0.0);
        for k in 0..2000 {
            let th = 45.0 * (1.0 - (k as f64 * 0.01).cos());
            let dr = (th + 3.0) / 0.5;
            let eta2 = r21(th * DEG) * eta1;
            kf.time_update(0.01);
            kf.measurement_update(dr, &eta1, &eta2);
            let p = kf.state().p;
            assert_eq!(p[0][1], p[1][0]);
            assert!(p[0][0] > 0.0 && p[1][1] > 0.0 && p[0][0] * p[1][1] - p[0][1] * p[1][0] > 0.0);
        }
        let c = kf.coefficients();
        assert!(
            (c.c1 - 0.5).abs() < 1e-6 && (c.c2 + 3.0).abs() < 1e-4,
            "{c:?}"
        );
    }
}
