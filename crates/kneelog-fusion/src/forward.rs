//! The kneelog method's robust forward filter over the goniometer model: measurement noise
//! grown by the relative rotational acceleration predicted from the goniometer's own rate and
//! acceleration, the norm-difference and gravity gates, a Huber weight on the normalised
//! innovation, the shank sensor's lever arm, and the gyro knee-rate update.

use nalgebra::{Vector2, Vector3};

use crate::consistency::{ConsistencyGuard, GuardInput, SlipLatch, StillVerdict};
use crate::gyro_rate::{GyroLag, rate_observation};
use crate::hinge::r21;
use crate::kalman::{FilterParams, GateReason, InnovationRecord};
use crate::kneelog_params::KneelogParams;
use crate::model::{DEG, N_STATES, StateMatrix, StateVector, observation_matrix, regressor};
use crate::pipeline::FusedFrame;
use crate::prior_check::PriorCheck;
use crate::slip_step::{SlipStepWatch, StepInput};
use crate::smoother::Filtered;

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

/// A frame as the forward filter takes it; the fuser holds it until its look-ahead has come
/// (derivatives need future goniometer samples).
#[derive(Debug, Clone)]
pub(crate) struct PendingFrame {
    pub(crate) base: FusedFrame,
    pub(crate) delta_r: f64,
    pub(crate) out_of_order: bool,
    /// Direction of motion used in the play term (reshaped across a dead zone later).
    pub(crate) direction: f64,
    /// Frame counter, to stop a dead-zone scan at the previous reversal.
    pub(crate) seq: u64,
    /// Knee flexion rate from the two gyroscopes (segment z), rad/s.
    pub(crate) gyro_rate: Option<f64>,
    /// Larger segment angular rate `max_i |omega_i|`, rad/s, where both gyros are recorded.
    pub(crate) gyro_peak: Option<f64>,
}

/// Counters of the forward filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) struct ForwardStats {
    /// Measurement updates applied.
    pub(crate) updates: u64,
    /// Updates skipped by a gate.
    pub(crate) gated: u64,
    /// Updates down-weighted by the Huber weight.
    pub(crate) downweighted: u64,
    /// Gyro knee-rate updates applied.
    pub(crate) gyro_updates: u64,
    /// Gyro knee-rate observations skipped by their gate.
    pub(crate) gyro_gated: u64,
    /// Accelerometer updates skipped or down-weighted by the consistency guard.
    pub(crate) guarded: u64,
    /// Frame time at which the slip latch stopped trusting the accelerometers (the last
    /// latch since the start or the last re-alignment).
    pub(crate) slip_latched_ns: Option<u64>,
}

/// The forward filter's state, covariance and the per-frame memory its updates need.
#[derive(Debug)]
pub(crate) struct ForwardFilter {
    cfg: KneelogParams,
    gravity: f64,
    max_dt_s: f64,
    x: StateVector,
    p: StateMatrix,
    q_rate: StateMatrix,
    last_t: Option<u64>,
    creep_lp: Option<f64>,
    last_phi: Option<(u64, StateVector)>,
    /// Gyro knee rate of the most recently filtered frame (time, rad/s).
    last_gyro: Option<(u64, f64)>,
    /// Estimated lag of the gyros behind the goniometer.
    lag: GyroLag,
    /// Regressor of the rate observation at the most recently filtered frame (time, phi).
    last_rate_phi: Option<(u64, StateVector)>,
    /// Latest frame time filtered in order.
    t_max: u64,
    /// Weight of the accelerometer correction from the consistency of its observations.
    guard: ConsistencyGuard,
    /// The guard's model weight at the latest accelerometer step (the gyro rate update's).
    model_weight: f64,
    /// Step watch of the still frames' in-plane residual.
    latch: SlipLatch,
    /// State at the latest consistent still window: where a latched slip returns to.
    good_x: Option<StateVector>,
    /// Departure of the angle from its anchor (first the nominal calibration).
    prior_check: PriorCheck,
    /// Step watch of the out-of-plane level (a slip about a segment's long axis).
    slip_step: SlipStepWatch<StateVector>,
    /// The initial (nominal) state, where a latched prior check returns to, and covariance,
    /// the spread the check measures departures in.
    x0: StateVector,
    p0: StateMatrix,
    stats: ForwardStats,
}

impl ForwardFilter {
    /// Starts at the nominal coefficients `(c1, c2)` with the `[filter]` initial spreads and
    /// time-step cap and the `[kneelog]` model terms.
    pub(crate) fn new(
        nominal: crate::goniometer::Coefficients,
        f: &FilterParams,
        k: &KneelogParams,
        gravity_mps2: f64,
    ) -> Self {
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
        Self {
            cfg: k.clone(),
            gravity: gravity_mps2,
            max_dt_s: f.max_dt_s,
            x: StateVector::from([nominal.c1, nominal.c2, 0.0, 0.0, 0.0, 0.0, 0.0]),
            p,
            q_rate,
            last_t: None,
            creep_lp: None,
            last_phi: None,
            last_gyro: None,
            lag: GyroLag::new(k.gyro_lag_initial_s, k.gyro_lag_max_s),
            last_rate_phi: None,
            t_max: 0,
            guard: ConsistencyGuard::new(&k.guard),
            model_weight: 1.0,
            latch: SlipLatch::new(&k.guard),
            good_x: None,
            prior_check: PriorCheck::new(
                &k.guard,
                StateVector::from([nominal.c1, nominal.c2, 0.0, 0.0, 0.0, 0.0, 0.0]),
            ),
            slip_step: SlipStepWatch::new(&k.slip_step),
            x0: StateVector::from([nominal.c1, nominal.c2, 0.0, 0.0, 0.0, 0.0, 0.0]),
            p0: p,
            stats: ForwardStats::default(),
        }
    }

    /// A new alignment from the next frame: the guard's windows start afresh, so the new
    /// alignment has to pass the guard's warm-up before its corrections count; the slip
    /// latch is lifted and stays off ([`SlipLatch::disarm`]); the prior check starts afresh
    /// from the nominal state it returned to if it had latched, else from its anchor (from
    /// before the last one to two re-anchoring periods: not a state the old alignment may
    /// have been dragging).
    pub(crate) fn realigned(&mut self) {
        self.guard = ConsistencyGuard::new(&self.cfg.guard);
        self.latch.disarm();
        self.good_x = None;
        let anchor = if self.prior_check.latched() {
            self.x0
        } else {
            self.prior_check.anchor()
        };
        self.prior_check = PriorCheck::new(&self.cfg.guard, anchor);
        self.slip_step = SlipStepWatch::new(&self.cfg.slip_step);
    }

    /// Random-walk rate of the state (per second).
    pub(crate) fn q_rate(&self) -> StateMatrix {
        self.q_rate
    }

    /// Current state (c1, c2, h, k, a, r2x, r2y).
    pub(crate) fn state(&self) -> StateVector {
        self.x
    }

    /// Latest frame time filtered in order.
    pub(crate) fn t_max(&self) -> u64 {
        self.t_max
    }

    /// Counters so far.
    pub(crate) fn stats(&self) -> ForwardStats {
        self.stats
    }

    /// Current estimate of the gyros' lag behind the goniometer, s.
    pub(crate) fn gyro_lag_s(&self) -> f64 {
        self.lag.lag_s()
    }

    /// Regressor of the most recently filtered frame if its time is `t_ns`.
    pub(crate) fn last_regressor(&self, t_ns: u64) -> Option<[f64; N_STATES]> {
        self.last_phi
            .filter(|(t, _)| *t == t_ns)
            .map(|(_, p)| p.into())
    }

    /// One forward step; returns the filtered frame.
    /// `rate_reading`: the reading for the rate observation's regressor when the model's own
    /// reading is smoothed less than [`crate::gyro_rate::RATE_READING_HALF_FRAMES`].
    pub(crate) fn step(
        &mut self,
        c: &PendingFrame,
        rate: f64,
        accel: f64,
        rate_reading: Option<f64>,
    ) -> Filtered {
        let mut base = c.base;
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
            let (rec, weight) = self.measurement_update(
                &phi,
                &Vector3::from(a),
                &Vector3::from(b),
                (rate, accel),
                (base.t_ns, c.gyro_peak),
            );
            innovation = Some(rec);
            base.acc_weight = Some(weight);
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
                // `w` was read at t + lag^ (`gyro_at`): the innovation left after the update
                // moves the lag estimate (`GyroLag`).
                if let Some(e) = self.gyro_update(&h, w)
                    && self.cfg.gyro_lag_estimate
                {
                    self.lag.update(wdot, e);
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

    /// Scalar update with the gyro knee rate `w` (rad/s) observed as `h . x`; the covariance
    /// update is the rank-one `P - P h h^T P / s` (optimal gain), symmetrised. Its noise is
    /// divided by the guard's model weight: the rate is projected with the accelerometers'
    /// alignment, so where the guard finds that inconsistent the rate is no better.
    /// Returns the innovation after the update (`None`: not applied).
    fn gyro_update(&mut self, h: &StateVector, w: f64) -> Option<f64> {
        if self.model_weight < self.guard.min_weight() {
            self.stats.gyro_gated += 1;
            return None;
        }
        let ph = self.p * h;
        let r = self.cfg.gyro_rate_sd_rad_s * self.cfg.gyro_rate_sd_rad_s / self.model_weight;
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

    /// The accelerometer update (Eq. 23 with the model's regressor): R grown by d and the
    /// predicted rotational acceleration, the gates, a Huber weight on the innovation and the
    /// consistency guard's weight `w` (R / w; skipped below `min_weight`). `knee`: theta_g's
    /// rate and acceleration; `frame`: the time and the larger segment gyro rate.
    /// Returns the record and the weight the correction got (0 when skipped).
    fn measurement_update(
        &mut self,
        phi: &StateVector,
        eta1: &Vector3<f64>,
        eta2: &Vector3<f64>,
        (rate, accel): (f64, f64),
        (t_ns, gyro_peak): (u64, Option<f64>),
    ) -> (InnovationRecord, f64) {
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
        let r_base =
            k.r0_mps2 * k.r0_mps2 + k.norm_difference_weight * d * d + k.rot_k * a_rot * a_rot;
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
        let figures = self.guard.observe(&GuardInput {
            t_ns,
            nis,
            zeta_z: zeta3.z,
            dynamic_mps2: gdev,
            gyro_rad_s: gyro_peak,
        });
        let still = gdev < k.guard.still_dynamic_mps2
            && d < k.guard.still_dynamic_mps2
            && rate.abs() < k.guard.still_rate_rad_s
            && gyro_peak.is_none_or(|g| g < k.guard.still_rate_rad_s);
        // In-plane angle from R21(theta^-) eta1 to eta2: theta_acc - theta^- up to the sign.
        let e_deg = (b.x * eta2.y - b.y * eta2.x).atan2(b.x * eta2.x + b.y * eta2.y) / DEG;
        let prior_sd_deg = (phi.transpose() * self.p * phi)[(0, 0)].max(0.0).sqrt();
        match self.latch.observe(t_ns, still, e_deg, prior_sd_deg) {
            StillVerdict::Consistent => self.good_x = Some(self.x),
            StillVerdict::Slipped { new: true } => {
                // The updates since the last consistent still window have started to absorb
                // the step into the calibration: undo them. After a latched prior check the
                // state is the nominal calibration and that window's state is no better: it
                // holds the corrections the prior check rejected.
                if let (Some(x), false) = (self.good_x, self.prior_check.latched()) {
                    self.x = x;
                }
                self.stats.slip_latched_ns = Some(t_ns);
            }
            _ => {}
        }
        let step = StepInput {
            t_ns,
            zeta_z: zeta3.z,
            eta_y: [eta1.y, eta2.y],
            dynamic_mps2: gdev,
        };
        if let Some(x) = self.slip_step.observe(&step, self.x) {
            // As for the still-frame latch: the blocks since the step absorbed it.
            if !self.prior_check.latched() {
                self.x = x;
            }
            self.stats.slip_latched_ns.get_or_insert(t_ns);
        }
        let sd0_deg = (phi.transpose() * self.p0 * phi)[(0, 0)].max(0.0).sqrt();
        if self.prior_check.observe(t_ns, &self.x, phi, sd0_deg) {
            // The nominal calibration is the goniometer alone. Not the anchor: a state
            // anchored in a long sit is right only at that angle (gain and offset trade
            // along the direction one posture leaves unobserved).
            self.x = self.x0;
            self.stats.slip_latched_ns.get_or_insert(t_ns);
        }
        let latched =
            self.latch.latched() || self.prior_check.latched() || self.slip_step.latched();
        let weight = if latched { 0.0 } else { figures.weight };
        self.model_weight = if latched { 0.0 } else { figures.model_weight };
        let gate = if d > k.norm_difference_gate_mps2 {
            Some(GateReason::NormDifference)
        } else if gdev > k.gravity_deviation_gate_mps2 || a_rot > k.max_rot_accel_mps2 {
            Some(GateReason::Gravity)
        } else if !nis.is_finite() {
            Some(GateReason::Nis)
        } else if weight < self.guard.min_weight() {
            Some(GateReason::Inconsistent)
        } else {
            None
        };
        if gate.is_none() {
            let m = nis.sqrt();
            if m > k.huber {
                // Huber weight w = huber / m on the whole innovation: same as R / w.
                r = r_base * m / k.huber;
                self.stats.downweighted += 1;
            }
            if weight < 1.0 {
                r /= weight;
            }
            s = innov_cov(r);
        }
        if weight < 1.0 {
            self.stats.guarded += 1;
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
        let rec = InnovationRecord {
            zeta: [zeta.x, zeta.y, zeta3.z],
            s: [[s[(0, 0)], s[(0, 1)]], [s[(1, 0)], s[(1, 1)]]],
            nis,
            r_used: r,
            gated: !applied,
            gate,
            norm_difference: d,
            gravity_deviation: gdev,
        };
        (rec, if applied { weight } else { 0.0 })
    }
}
