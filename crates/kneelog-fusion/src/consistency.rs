//! The consistency guard of `--method kneelog`: a per-frame weight (0..1) of the
//! accelerometer correction, low when the observation does not behave as the hinge model
//! says it should, so that the fused angle falls back on the goniometer instead of following
//! accelerometers that cannot be trusted (a wrong alignment, impacts, sensors far from the
//! joint, a slipped sensor).
//!
//! The weight is the product of ramps `ramp(x; lo, hi)` (1 below `lo`, 0 above `hi`, linear
//! between) of four figures, each a test of one assumption of the observation (docs/fusion.md,
//! "Consistency guard"):
//!
//! - the windowed NIS ratio `mean(min(NIS, nis_clip)) / 2` over the last `window_s`: the NIS
//!   of a consistent 2-D innovation has the chi-square(2) expectation 2;
//! - the windowed RMS of the out-of-plane innovation `zeta_z = eta2_z - eta1_z`, which the
//!   hinge (a common z axis) makes zero whatever the angle;
//! - the dynamic-acceleration level of the frame, `max_i | |eta_i| - g |`;
//! - where gyroscopes are recorded, the larger segment rate `max_i |omega_i|` (the
//!   centripetal and tangential terms at the sensors grow with it).

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::validate::{ParamsError, non_negative, positive, require};

/// Settings of the consistency guard (`[kneelog.guard]` in the parameter TOML).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GuardParams {
    /// Weigh the accelerometer correction by the guard (false: weight 1 on every frame).
    pub enabled: bool,
    /// Length of the sliding window of the NIS and out-of-plane figures, s.
    pub window_s: f64,
    /// Each frame's NIS is clipped here before it enters the window (a single impact, which
    /// the per-frame gates and the Huber weight handle, should not untrust a whole window).
    pub nis_clip: f64,
    /// The model part of the weight (NIS, out-of-plane) is the least it was over this last
    /// span, s: a brief dip of an inconsistency that lasts (a wrong alignment) must not
    /// let its updates through.
    pub hold_s: f64,
    /// Windowed NIS ratio (mean NIS / 2) where the weight starts to fall.
    pub nis_ratio_lo: f64,
    /// Windowed NIS ratio where the weight reaches 0.
    pub nis_ratio_hi: f64,
    /// Windowed RMS of zeta_z where the weight starts to fall, m/s^2.
    pub out_of_plane_lo_mps2: f64,
    /// Windowed RMS of zeta_z where the weight reaches 0, m/s^2.
    pub out_of_plane_hi_mps2: f64,
    /// Dynamic-acceleration level `max | |eta_i| - g |` where the weight starts to fall, m/s^2.
    pub dynamic_lo_mps2: f64,
    /// Dynamic-acceleration level where the weight reaches 0, m/s^2.
    pub dynamic_hi_mps2: f64,
    /// Larger segment angular rate where the weight starts to fall, rad/s.
    pub gyro_lo_rad_s: f64,
    /// Larger segment angular rate where the weight reaches 0, rad/s.
    pub gyro_hi_rad_s: f64,
    /// Below this weight the update is skipped (at lower weights R / w would only add
    /// round-off).
    pub min_weight: f64,
    /// Watch the in-plane residual of still frames for a step (a sensor turned about the
    /// knee axis, which the windowed figures let the filter absorb as a goniometer offset)
    /// and stop trusting the accelerometers after one ([`SlipLatch`]).
    pub slip_latch: bool,
    /// Span of the still frames' window of the slip latch, s.
    pub still_window_s: f64,
    /// Least span of still frames in that window before it gives a verdict, s.
    pub still_min_s: f64,
    /// A still frame counts only once stillness has lasted this long without a break, s
    /// (a quiet stand, not the instant of a gait cycle where the norm passes through g).
    pub still_run_s: f64,
    /// A still frame: `max_i | |eta_i| - g |` below this, m/s^2.
    pub still_dynamic_mps2: f64,
    /// A still frame: the larger segment rate and the goniometer's knee rate below this, rad/s.
    pub still_rate_rad_s: f64,
    /// Mean in-plane residual of the still window that is a slip, deg (plus `slip_sigma`
    /// prior standard deviations of the angle).
    pub slip_residual_deg: f64,
    /// Prior standard deviations of the angle added to `slip_residual_deg`.
    pub slip_sigma: f64,
    /// Windowed mean of the departure of the angle from the prior check's anchor, in nominal
    /// spreads (`[filter] p0_*`), beyond which the fusion contradicts its alignment's start:
    /// the state returns to the anchor and the accelerometers are untrusted
    /// ([`crate::prior_check::PriorCheck`]); 0 disables the check.
    pub prior_sigma: f64,
    /// Period of the prior check's re-anchoring, s: the anchor moves on to the state of one
    /// period before, so a slow drift of the goniometer (a long sit creeps its gain 10-20 %)
    /// is followed; 0 keeps the alignment's state as the anchor for the whole session.
    pub prior_anchor_s: f64,
    /// The limit of `prior_sigma` once the anchor has moved on: the departure within one to
    /// two periods that is a step (a sensor slipped and absorbed), not a drift.
    pub prior_step_sigma: f64,
}

impl Default for GuardParams {
    fn default() -> Self {
        Self {
            enabled: true,
            window_s: 1.0,
            nis_clip: 50.0,
            hold_s: 2.0,
            nis_ratio_lo: 5.0,
            nis_ratio_hi: 10.0,
            out_of_plane_lo_mps2: 4.0,
            out_of_plane_hi_mps2: 5.0,
            dynamic_lo_mps2: 4.0,
            dynamic_hi_mps2: 8.0,
            gyro_lo_rad_s: 10.0,
            gyro_hi_rad_s: 20.0,
            min_weight: 0.1,
            slip_latch: true,
            still_window_s: 2.0,
            still_min_s: 1.0,
            still_run_s: 0.5,
            still_dynamic_mps2: 0.3,
            still_rate_rad_s: 0.3,
            slip_residual_deg: 4.0,
            slip_sigma: 3.0,
            prior_sigma: 2.0,
            prior_anchor_s: 120.0,
            prior_step_sigma: 1.0,
        }
    }
}

impl GuardParams {
    /// Checks ranges (called by `KneelogParams::validate`).
    pub fn validate(&self) -> Result<(), ParamsError> {
        positive("kneelog.guard.window_s", self.window_s)?;
        positive("kneelog.guard.nis_clip", self.nis_clip)?;
        non_negative("kneelog.guard.hold_s", self.hold_s)?;
        let pairs = [
            (
                "kneelog.guard.nis_ratio_hi",
                self.nis_ratio_lo,
                self.nis_ratio_hi,
            ),
            (
                "kneelog.guard.out_of_plane_hi_mps2",
                self.out_of_plane_lo_mps2,
                self.out_of_plane_hi_mps2,
            ),
            (
                "kneelog.guard.dynamic_hi_mps2",
                self.dynamic_lo_mps2,
                self.dynamic_hi_mps2,
            ),
            (
                "kneelog.guard.gyro_hi_rad_s",
                self.gyro_lo_rad_s,
                self.gyro_hi_rad_s,
            ),
        ];
        positive("kneelog.guard.still_window_s", self.still_window_s)?;
        non_negative("kneelog.guard.still_min_s", self.still_min_s)?;
        require(
            self.still_min_s <= self.still_window_s,
            "kneelog.guard.still_min_s",
            self.still_min_s,
            "must not exceed still_window_s",
        )?;
        non_negative("kneelog.guard.still_run_s", self.still_run_s)?;
        positive("kneelog.guard.still_dynamic_mps2", self.still_dynamic_mps2)?;
        positive("kneelog.guard.still_rate_rad_s", self.still_rate_rad_s)?;
        positive("kneelog.guard.slip_residual_deg", self.slip_residual_deg)?;
        non_negative("kneelog.guard.slip_sigma", self.slip_sigma)?;
        non_negative("kneelog.guard.prior_sigma", self.prior_sigma)?;
        non_negative("kneelog.guard.prior_anchor_s", self.prior_anchor_s)?;
        positive("kneelog.guard.prior_step_sigma", self.prior_step_sigma)?;
        for (field, lo, hi) in pairs {
            require(
                lo.is_finite() && lo >= 0.0 && hi.is_finite() && hi > lo,
                field,
                hi,
                "must be finite and above its `_lo` partner, which must be finite and >= 0",
            )?;
        }
        require(
            self.min_weight.is_finite() && (0.0..1.0).contains(&self.min_weight),
            "kneelog.guard.min_weight",
            self.min_weight,
            "must be in [0, 1)",
        )
    }
}

/// `1` for `x <= lo`, `0` for `x >= hi`, linear between (NaN counts as `hi`).
pub fn ramp(x: f64, lo: f64, hi: f64) -> f64 {
    if x.is_nan() {
        return 0.0;
    }
    ((hi - x) / (hi - lo)).clamp(0.0, 1.0)
}

/// What the guard sees of one accelerometer observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuardInput {
    /// Frame time, ns.
    pub t_ns: u64,
    /// Normalised innovation squared of the 2-D innovation before any down-weighting.
    pub nis: f64,
    /// Out-of-plane innovation `eta2_z - eta1_z`, m/s^2.
    pub zeta_z: f64,
    /// `max_i | |eta_i| - g |`, m/s^2.
    pub dynamic_mps2: f64,
    /// Larger segment angular rate `max_i |omega_i|`, rad/s, where gyros are recorded.
    pub gyro_rad_s: Option<f64>,
}

/// The guard's four figures at one frame and the weight they give.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuardFigures {
    /// Windowed NIS ratio, mean(min(NIS, clip)) / 2.
    pub nis_ratio: f64,
    /// Windowed RMS of zeta_z, m/s^2.
    pub out_of_plane_rms_mps2: f64,
    /// The weight of the accelerometer correction, 0..1.
    pub weight: f64,
    /// The part of `weight` from the two windowed figures (NIS, out-of-plane): whether the
    /// hinge model and the alignment hold at all, which the gyro knee rate (projected with
    /// the same alignment) depends on too; 1 when the guard is disabled.
    pub model_weight: f64,
}

/// Most frames held in the window (stalled timestamps never age out).
const MAX_WINDOW_FRAMES: usize = 4096;

/// The sliding window of the guard and its running sums.
#[derive(Debug, Clone)]
pub struct ConsistencyGuard {
    cfg: GuardParams,
    /// (time, clipped NIS, zeta_z^2) of the frames in the window.
    window: VecDeque<(u64, f64, f64)>,
    sum_nis: f64,
    sum_zz: f64,
    /// (time, model weight) with increasing weights: the front is the least over `hold_s`.
    held: VecDeque<(u64, f64)>,
    /// Time of the first observation: no weight until the window spans `window_s`.
    first_ns: Option<u64>,
}

impl ConsistencyGuard {
    /// An empty window with these settings.
    pub fn new(cfg: &GuardParams) -> Self {
        Self {
            cfg: cfg.clone(),
            window: VecDeque::new(),
            sum_nis: 0.0,
            sum_zz: 0.0,
            held: VecDeque::new(),
            first_ns: None,
        }
    }

    /// Adds one observation to the window (dropping those older than `window_s`) and returns
    /// the figures and the weight for it; the weight is 1 when the guard is disabled.
    pub fn observe(&mut self, o: &GuardInput) -> GuardFigures {
        let c = &self.cfg;
        let nis = if o.nis.is_finite() {
            o.nis.min(c.nis_clip)
        } else {
            c.nis_clip
        };
        let zz = if o.zeta_z.is_finite() {
            o.zeta_z * o.zeta_z
        } else {
            0.0
        };
        self.window.push_back((o.t_ns, nis, zz));
        self.sum_nis += nis;
        self.sum_zz += zz;
        let span_ns = (c.window_s * 1e9) as u64;
        while let Some(&(t, n, z)) = self.window.front() {
            let old = o.t_ns.saturating_sub(t) >= span_ns;
            if !(old || self.window.len() > MAX_WINDOW_FRAMES) {
                break;
            }
            self.window.pop_front();
            self.sum_nis -= n;
            self.sum_zz -= z;
        }
        // A window down to this frame restarts the sums: round-off of the subtractions never
        // accumulates across quiet stretches.
        if self.window.len() == 1 {
            self.sum_nis = nis;
            self.sum_zz = zz;
        }
        let n = self.window.len() as f64;
        let nis_ratio = (self.sum_nis / n).max(0.0) / 2.0;
        let oop = (self.sum_zz / n).max(0.0).sqrt();
        if !c.enabled {
            return GuardFigures {
                nis_ratio,
                out_of_plane_rms_mps2: oop,
                weight: 1.0,
                model_weight: 1.0,
            };
        }
        // The first updates have the largest gains (the initial spreads): a wrong alignment
        // would pull the state off within a few frames, before a window could show it.
        // The warm-up is not an inconsistency: it is not held (a session would otherwise lose
        // window_s + hold_s of corrections at its start, 12 % of a 25 s walk).
        let first = *self.first_ns.get_or_insert(o.t_ns);
        if o.t_ns.saturating_sub(first) < span_ns {
            return GuardFigures {
                nis_ratio,
                out_of_plane_rms_mps2: oop,
                weight: 0.0,
                model_weight: 0.0,
            };
        }
        let now = ramp(nis_ratio, c.nis_ratio_lo, c.nis_ratio_hi)
            * ramp(oop, c.out_of_plane_lo_mps2, c.out_of_plane_hi_mps2);
        while self.held.back().is_some_and(|&(_, w)| w >= now) {
            self.held.pop_back();
        }
        self.held.push_back((o.t_ns, now));
        let hold_ns = (c.hold_s * 1e9) as u64;
        while self.held.len() > 1
            && (self.held.len() > MAX_WINDOW_FRAMES
                || self
                    .held
                    .front()
                    .is_some_and(|&(t, _)| o.t_ns.saturating_sub(t) > hold_ns))
        {
            self.held.pop_front();
        }
        let model_weight = self.held.front().map_or(now, |&(_, w)| w);
        let weight = model_weight
            * ramp(o.dynamic_mps2, c.dynamic_lo_mps2, c.dynamic_hi_mps2)
            * o.gyro_rad_s
                .map_or(1.0, |g| ramp(g, c.gyro_lo_rad_s, c.gyro_hi_rad_s));
        GuardFigures {
            nis_ratio,
            out_of_plane_rms_mps2: oop,
            weight,
            model_weight,
        }
    }

    /// Below this weight the update is skipped.
    pub fn min_weight(&self) -> f64 {
        self.cfg.min_weight
    }
}

/// What the slip latch made of one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StillVerdict {
    /// Not a still frame, or too few still frames in the window for a verdict.
    NoVerdict,
    /// The still window agrees with the prior: the state may be kept as the last good one.
    Consistent,
    /// The still window disagrees, but no consistent window came before (nothing to fall
    /// back on: the windowed figures of [`ConsistencyGuard`] handle an alignment wrong from
    /// the start).
    Inconsistent,
    /// A step after a consistent window: the accelerometers are untrusted from this frame
    /// (the caller restores its last good state once, on the frame that latches).
    Slipped {
        /// True only on the frame that latched.
        new: bool,
    },
}

/// Watches still frames for a step in the in-plane residual `e = theta_acc - theta^-`.
///
/// On still frames the accelerometers give the knee angle within a degree or two, so a
/// windowed mean `|mean(e)| > slip_residual_deg + slip_sigma sd(theta^-)` is a sensor that
/// turned in its pocket (or a goniometer that jumped, which the random-walk model of c2 does
/// not allow either), not a dynamic error. A slip about the knee axis keeps the hinge model
/// consistent, so the NIS and out-of-plane figures of [`ConsistencyGuard`] see it only until
/// the filter has absorbed it as an offset; this test sees it at the next still stretch.
#[derive(Debug, Clone)]
pub struct SlipLatch {
    cfg: GuardParams,
    /// e (deg) over the still frames of the window.
    window: WindowedMean,
    /// A consistent window was seen since the start (or the last reset).
    had_good: bool,
    /// Start of the current run of still frames.
    run_start: Option<u64>,
    latched: bool,
    /// False after a re-alignment: see [`SlipLatch::disarm`].
    armed: bool,
}

impl SlipLatch {
    /// An empty latch with these settings.
    pub fn new(cfg: &GuardParams) -> Self {
        Self {
            cfg: cfg.clone(),
            window: WindowedMean::default(),
            had_good: false,
            run_start: None,
            latched: false,
            armed: true,
        }
    }

    /// Whether the accelerometers are untrusted since a slip.
    pub fn latched(&self) -> bool {
        self.latched
    }

    /// Forgets the window and the latch (a new alignment must show a consistent still
    /// window before a later step can latch again).
    pub fn reset(&mut self) {
        *self = Self::new(&self.cfg);
    }

    /// Lifts the latch and keeps it off: after a re-alignment the health monitor and the
    /// re-aligner own later slips, and a static-only re-alignment keeps the old alpha, so the
    /// still-frame residual then depends on the posture and would latch on a sit-down.
    pub fn disarm(&mut self) {
        self.reset();
        self.armed = false;
    }

    /// Adds a frame: `still` (the caller's test of `still_dynamic_mps2`, `still_rate_rad_s`),
    /// the in-plane residual `e_deg` and the prior's standard deviation of the angle.
    pub fn observe(
        &mut self,
        t_ns: u64,
        still: bool,
        e_deg: f64,
        prior_sd_deg: f64,
    ) -> StillVerdict {
        let c = &self.cfg;
        if !c.enabled || !c.slip_latch || !self.armed {
            return StillVerdict::NoVerdict;
        }
        if self.latched {
            return StillVerdict::Slipped { new: false };
        }
        if !(still && e_deg.is_finite() && prior_sd_deg.is_finite()) {
            self.run_start = None;
            return StillVerdict::NoVerdict;
        }
        let run_start = *self.run_start.get_or_insert(t_ns);
        if (t_ns.saturating_sub(run_start) as f64) < c.still_run_s * 1e9 {
            return StillVerdict::NoVerdict;
        }
        let Some(mean) = self
            .window
            .push(t_ns, e_deg, c.still_window_s, c.still_min_s)
        else {
            return StillVerdict::NoVerdict;
        };
        let threshold = c.slip_residual_deg + c.slip_sigma * prior_sd_deg;
        if mean.abs() > threshold {
            if self.had_good {
                self.latched = true;
                return StillVerdict::Slipped { new: true };
            }
            return StillVerdict::Inconsistent;
        }
        // The frame itself must agree too: the first frames after a step leave the mean low.
        if mean.abs() <= 0.5 * threshold && e_deg.abs() <= threshold {
            self.had_good = true;
            return StillVerdict::Consistent;
        }
        StillVerdict::NoVerdict
    }
}

/// Mean of a value over the frames of the last `span_s`: the window of the slip latch and of
/// the prior check.
#[derive(Debug, Clone, Default)]
pub(crate) struct WindowedMean {
    window: VecDeque<(u64, f64)>,
    sum: f64,
}

impl WindowedMean {
    /// Adds `v` at `t_ns` and drops the frames older than `span_s`; the mean once the window
    /// spans at least `min_s`.
    pub(crate) fn push(&mut self, t_ns: u64, v: f64, span_s: f64, min_s: f64) -> Option<f64> {
        self.window.push_back((t_ns, v));
        self.sum += v;
        let span_ns = (span_s * 1e9) as u64;
        while let Some(&(t, old)) = self.window.front() {
            if t_ns.saturating_sub(t) < span_ns && self.window.len() <= MAX_WINDOW_FRAMES {
                break;
            }
            self.window.pop_front();
            self.sum -= old;
        }
        // A window down to this frame restarts the sum: round-off never accumulates.
        if self.window.len() == 1 {
            self.sum = v;
        }
        let first = self.window.front().map_or(t_ns, |&(t, _)| t);
        if (t_ns.saturating_sub(first) as f64) < min_s * 1e9 {
            return None;
        }
        Some(self.sum / self.window.len() as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(t_s: f64, nis: f64, zeta_z: f64) -> GuardInput {
        GuardInput {
            t_ns: (t_s * 1e9) as u64,
            nis,
            zeta_z,
            dynamic_mps2: 0.0,
            gyro_rad_s: None,
        }
    }

    #[test]
    fn ramp_is_one_below_zero_above_and_linear_between() {
        assert_eq!(ramp(1.0, 2.0, 4.0), 1.0);
        assert_eq!(ramp(3.0, 2.0, 4.0), 0.5);
        assert_eq!(ramp(9.0, 2.0, 4.0), 0.0);
        assert_eq!(ramp(f64::NAN, 2.0, 4.0), 0.0);
    }

    #[test]
    fn a_lasting_inconsistency_drops_the_weight_which_recovers_after_the_hold() {
        let cfg = GuardParams::default();
        let mut g = ConsistencyGuard::new(&cfg);
        let at = |g: &mut ConsistencyGuard, t: f64, nis: f64, z: f64| g.observe(&obs(t, nis, z));
        // No weight until the window spans window_s; then, with consistent innovations
        // (NIS ~ 2), full weight at once (the warm-up is not held).
        for i in 0..400 {
            let w = at(&mut g, i as f64 * 0.01, 2.0, 0.1).weight;
            assert_eq!(w, if i < 100 { 0.0 } else { 1.0 }, "{i}");
        }
        // NIS far above its chi-square expectation for a second: no weight.
        let mut last = 1.0;
        for i in 400..500 {
            last = at(&mut g, i as f64 * 0.01, 40.0, 0.1).weight;
        }
        assert_eq!(last, 0.0);
        // Consistent again: the window clears in window_s, the weight stays 0 for hold_s.
        let mut first_full = None;
        for i in 500..1000 {
            let t = i as f64 * 0.01;
            if at(&mut g, t, 2.0, 0.1).weight == 1.0 && first_full.is_none() {
                first_full = Some(t);
            }
        }
        let t = first_full.expect("recovers");
        assert!(
            t > 5.0 + cfg.hold_s && t < 5.0 + cfg.window_s + cfg.hold_s + 0.05,
            "{t}"
        );
        // Out of the sagittal plane (a common z axis would make zeta_z zero): no weight.
        let mut g = ConsistencyGuard::new(&cfg);
        let f = (0..400)
            .map(|i| at(&mut g, i as f64 * 0.01, 1.0, 6.0))
            .last()
            .expect("frames");
        assert_eq!(f.weight, 0.0);
        assert!((f.out_of_plane_rms_mps2 - 6.0).abs() < 1e-9);
        // Disabled: always 1.
        let mut g = ConsistencyGuard::new(&GuardParams {
            enabled: false,
            ..cfg
        });
        assert_eq!(at(&mut g, 0.0, 1e6, 50.0).weight, 1.0);
    }

    #[test]
    fn dynamic_level_and_gyro_rate_lower_the_frame_weight_only() {
        let cfg = GuardParams::default();
        let mut g = ConsistencyGuard::new(&cfg);
        for i in 0..400 {
            g.observe(&obs(i as f64 * 0.01, 1.0, 0.0));
        }
        let f = g.observe(&GuardInput {
            dynamic_mps2: 6.0,
            gyro_rad_s: Some(15.0),
            ..obs(4.0, 1.0, 0.0)
        });
        assert!((f.weight - 0.25).abs() < 1e-12, "{f:?}");
        assert_eq!(f.model_weight, 1.0);
    }

    #[test]
    fn a_step_after_a_consistent_still_window_latches_once_and_for_good() {
        let cfg = GuardParams::default();
        let mut l = SlipLatch::new(&cfg);
        let ns = |i: u64| i * 10_000_000;
        let mut consistent = 0;
        for i in 0..300 {
            // A moving frame breaks the run: the next 0.5 s of still frames do not count.
            let still = i != 100;
            let v = l.observe(ns(i), still, 0.5, 0.3);
            assert_ne!(v, StillVerdict::Inconsistent, "{i}");
            consistent += usize::from(v == StillVerdict::Consistent);
        }
        assert!(consistent > 100, "{consistent}");
        let mut latched_at = None;
        for i in 300..600 {
            match l.observe(ns(i), true, 10.0, 0.3) {
                StillVerdict::Slipped { new: true } => {
                    assert!(latched_at.is_none(), "latched twice");
                    latched_at = Some(i);
                }
                StillVerdict::Slipped { new: false } => assert!(latched_at.is_some()),
                StillVerdict::Consistent => assert!(i < 302, "consistent at {i}"),
                _ => {}
            }
        }
        // The mean crosses 4 + 3 * 0.3 deg after about half the 2 s window.
        let at = latched_at.expect("latches");
        assert!((340..420).contains(&at), "latched at frame {at}");
        assert!(l.latched());
        // Even a consistent residual afterwards does not lift it; a reset does.
        assert_eq!(
            l.observe(ns(600), true, 0.0, 0.3),
            StillVerdict::Slipped { new: false }
        );
        l.reset();
        assert!(!l.latched());
    }

    #[test]
    fn a_disarmed_latch_lifts_and_never_latches_again() {
        let cfg = GuardParams::default();
        let mut l = SlipLatch::new(&cfg);
        let ns = |i: u64| i * 10_000_000;
        let run = |l: &mut SlipLatch, from: u64| {
            (from..from + 300).any(|i| l.observe(ns(i), true, 0.5, 0.3) == StillVerdict::Consistent)
                && (from + 300..from + 600).any(|i| {
                    matches!(
                        l.observe(ns(i), true, 10.0, 0.3),
                        StillVerdict::Slipped { .. }
                    )
                })
        };
        assert!(run(&mut l, 0), "an armed latch latches on the step");
        l.disarm();
        assert!(!l.latched());
        assert!(
            !run(&mut l, 600),
            "a disarmed latch sees neither window nor step"
        );
    }

    #[test]
    fn a_residual_wrong_from_the_start_or_within_the_prior_spread_does_not_latch() {
        let cfg = GuardParams::default();
        let mut l = SlipLatch::new(&cfg);
        for i in 0..500u64 {
            let v = l.observe(i * 10_000_000, true, 10.0, 0.3);
            assert!(!matches!(v, StillVerdict::Slipped { .. }), "{i}");
        }
        // A prior spread of 3 deg puts the threshold at 13 deg.
        let mut l = SlipLatch::new(&cfg);
        for i in 0..500u64 {
            let e = if i < 200 { 0.0 } else { 10.0 };
            let v = l.observe(i * 10_000_000, true, e, 3.0);
            assert!(!matches!(v, StillVerdict::Slipped { .. }), "{i}");
        }
        // Moving frames alone give no verdict, nor still runs shorter than 0.5 s; a disabled
        // latch none at all.
        let mut l = SlipLatch::new(&cfg);
        for i in 0..1000u64 {
            let e = if i < 500 { 0.0 } else { 10.0 };
            let v = l.observe(i * 10_000_000, i % 40 != 0, e, 0.3);
            assert_eq!(v, StillVerdict::NoVerdict, "{i}");
        }
        let mut l = SlipLatch::new(&cfg);
        for i in 0..500u64 {
            assert_eq!(
                l.observe(i * 10_000_000, false, 30.0, 0.3),
                StillVerdict::NoVerdict
            );
        }
        let mut l = SlipLatch::new(&GuardParams {
            slip_latch: false,
            ..cfg
        });
        for i in 0..500u64 {
            let e = if i < 200 { 0.0 } else { 10.0 };
            assert_eq!(
                l.observe(i * 10_000_000, true, e, 0.3),
                StillVerdict::NoVerdict
            );
        }
    }
}
