//! The prior check of `--method kneelog`: how far the fused calibration has moved from an
//! anchor state, in units of the nominal calibration's spread, telling a slow drift of the
//! goniometer (which the filter should follow) from a wrong alignment or a slipped sensor
//! (which it should not). docs/fusion.md, "prior check".
//!
//! The figure is `z = |phi^T (x^- - x_a)| / sd0`, `sd0^2 = phi^T P0 phi`, averaged over the
//! frames of the last `still_window_s`. The anchor `x_a` starts as the state at the
//! alignment (the nominal calibration at the start of a session) and is judged against
//! `prior_sigma`: a wrong alignment about the knee axis keeps the hinge model consistent but
//! drags the calibration many spreads off within its first minute.
//!
//! Every `prior_anchor_s` the anchor moves on to the state saved one period before (so it
//! always lies one to two periods back) and the limit becomes `prior_step_sigma`: what is
//! judged then is the departure within the last one to two periods, a rate. A long sit creeps
//! the textile goniometer's gain by 10-20 % over a quarter of an hour (a quarter of a spread
//! per period); an accelerometer that slips in its pocket is absorbed into the calibration
//! within a minute or two (a spread or more). On a latch the caller returns the state to the
//! nominal calibration (the goniometer alone) and untrusts the accelerometers until the next
//! alignment.

use crate::consistency::{GuardParams, WindowedMean};
use crate::model::StateVector;

/// Watches the departure of the fused calibration from its anchor ([module docs](self)).
#[derive(Debug, Clone)]
pub struct PriorCheck {
    cfg: GuardParams,
    /// `z` over the last `still_window_s` since the anchor last moved.
    window: WindowedMean,
    latched: bool,
    /// Time of the first frame observed (the alignment's start of use), ns.
    first_ns: Option<u64>,
    /// The state departures are measured from.
    anchor: StateVector,
    /// The state at the last period boundary: the next anchor.
    candidate: Option<StateVector>,
    /// Re-anchoring periods since `first_ns` at the latest frame.
    period: u64,
    /// The anchor has moved on from the alignment's state (the limit is `prior_step_sigma`).
    moved: bool,
}

impl PriorCheck {
    /// A check anchored at `anchor` (the nominal calibration, or the state at a re-alignment).
    pub fn new(cfg: &GuardParams, anchor: StateVector) -> Self {
        Self {
            cfg: cfg.clone(),
            window: WindowedMean::default(),
            latched: false,
            first_ns: None,
            anchor,
            candidate: None,
            period: 0,
            moved: false,
        }
    }

    /// Whether the fusion has been found to depart from its anchor too far or too fast.
    pub fn latched(&self) -> bool {
        self.latched
    }

    /// The state departures are measured from.
    pub fn anchor(&self) -> StateVector {
        self.anchor
    }

    /// Adds a frame: the state before its update `x`, its regressor `phi` and the nominal
    /// spread of its angle `sd0_deg`; true on the frame that latches.
    pub fn observe(&mut self, t_ns: u64, x: &StateVector, phi: &StateVector, sd0_deg: f64) -> bool {
        let c = &self.cfg;
        if self.latched || !c.enabled || c.prior_sigma <= 0.0 {
            return false;
        }
        let first = *self.first_ns.get_or_insert(t_ns);
        if c.prior_anchor_s > 0.0 {
            let period = (t_ns.saturating_sub(first) as f64 * 1e-9 / c.prior_anchor_s) as u64;
            if period > self.period {
                self.period = period;
                if let Some(next) = self.candidate.replace(*x) {
                    self.anchor = next;
                    self.moved = true;
                    // z of the old anchor is not z of the new one.
                    self.window = WindowedMean::default();
                }
            }
        }
        let z = phi.dot(&(x - self.anchor)).abs() / sd0_deg;
        if !z.is_finite() {
            return false;
        }
        let Some(mean) = self.window.push(t_ns, z, c.still_window_s, c.still_min_s) else {
            return false;
        };
        let limit = if self.moved {
            c.prior_step_sigma
        } else {
            c.prior_sigma
        };
        self.latched = mean > limit;
        self.latched
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A state with offset `c2` (deg) and unit gain; `phi = [0, 1, 0...]` reads the offset.
    fn offset(c2: f64) -> StateVector {
        StateVector::from([1.0, c2, 0.0, 0.0, 0.0, 0.0, 0.0])
    }

    fn ns(s: f64) -> u64 {
        (s * 1e9) as u64
    }

    #[test]
    fn a_lasting_departure_from_the_nominal_calibration_latches_a_brief_one_does_not() {
        let cfg = GuardParams::default();
        let mut c = PriorCheck::new(&cfg, offset(0.0));
        let phi = offset(1.0) - offset(0.0);
        let at =
            |c: &mut PriorCheck, i: u64, d: f64| c.observe(i * 10_000_000, &offset(d), &phi, 5.0);
        // Deviations in units of the limit k = prior_sigma sd0 (sd0 = 5 deg): 0.5 k for
        // 10 s, then 2 k for 0.5 s in every 2 s (mean over 2 s 0.875 k), then 1.25 k.
        let k = cfg.prior_sigma * 5.0;
        for i in 0..1000 {
            assert!(!at(&mut c, i, 0.5 * k), "{i}");
        }
        for i in 1000..1600 {
            let d = if i % 200 < 50 { 2.0 * k } else { 0.5 * k };
            assert!(!at(&mut c, i, d), "{i}");
        }
        let mut latched_at = None;
        for i in 1600..2000 {
            if at(&mut c, i, -1.25 * k) {
                assert!(latched_at.is_none());
                latched_at = Some(i);
            }
        }
        let i = latched_at.expect("latches");
        assert!((1600..1800).contains(&i), "{i}");
        assert!(c.latched());
        assert_eq!(
            c.anchor(),
            offset(0.0),
            "the anchor is still the alignment state"
        );
        let mut off = PriorCheck::new(
            &GuardParams {
                prior_sigma: 0.0,
                ..cfg
            },
            offset(0.0),
        );
        assert!((0..500).all(|i| !at(&mut off, i, 100.0)));
    }

    /// Runs a check over `secs` of frames at 10 Hz with the offset `c2(t)`; the latch time.
    fn run(cfg: &GuardParams, secs: f64, c2: impl Fn(f64) -> f64) -> (PriorCheck, Option<f64>) {
        let mut c = PriorCheck::new(cfg, offset(0.0));
        let phi = offset(1.0) - offset(0.0);
        let at = (0..(secs * 10.0) as u64)
            .map(|i| i as f64 * 0.1)
            .find(|&t| c.observe(ns(t), &offset(c2(t)), &phi, 5.0));
        (c, at)
    }

    #[test]
    fn a_slow_drift_is_followed_far_beyond_the_nominal_spread_a_step_is_not() {
        let cfg = GuardParams::default();
        // A drift of 0.25 sd0 per period (a long sit creeping the gain) over 20 periods, 5 sd0
        // in all: followed, although far beyond prior_sigma from the nominal calibration.
        let rate = 0.25 * 5.0 / cfg.prior_anchor_s;
        let drift = |t: f64| rate * t;
        let (c, at) = run(&cfg, 20.0 * cfg.prior_anchor_s, drift);
        assert_eq!(at, None);
        assert!(
            c.anchor()[1] > 4.0 * 5.0 * 0.8,
            "the anchor follows: {}",
            c.anchor()[1]
        );
        // Measured against the nominal calibration for the whole session, the same drift
        // latches once it passes prior_sigma spreads.
        let level = GuardParams {
            prior_anchor_s: 0.0,
            ..cfg.clone()
        };
        let (_, at) = run(&level, 20.0 * cfg.prior_anchor_s, drift);
        let t = at.expect("latches");
        let expected = cfg.prior_sigma * 5.0 / rate;
        assert!((t - expected).abs() < 5.0, "{t} vs {expected}");
        // The same drift with a step of 1.5 sd0 over 60 s in its ninth period (a slipped
        // sensor absorbed into the offset): a latch, and an anchor from before the step.
        let t_step = 8.5 * cfg.prior_anchor_s;
        let slipped = |t: f64| drift(t) + 7.5 * ((t - t_step) / 60.0).clamp(0.0, 1.0);
        let (c, at) = run(&cfg, 20.0 * cfg.prior_anchor_s, slipped);
        let t = at.expect("latches on the step");
        assert!(t > t_step && t < t_step + 60.0, "{t}");
        assert!(c.latched());
        let a = c.anchor()[1];
        assert!(
            a <= drift(t_step) && a >= drift(t_step - 2.0 * cfg.prior_anchor_s),
            "anchor {a} vs the drift before the step {}",
            drift(t_step)
        );
    }

    #[test]
    fn the_first_periods_are_judged_against_the_alignment_state_with_prior_sigma() {
        // Within the first two periods the anchor is the alignment's state, the limit
        // prior_sigma: a calibration 1.5 sd0 off the nominal one (a correct alignment that
        // finds the goniometer's own bench error) is kept, 2.5 sd0 latches.
        let cfg = GuardParams::default();
        let settle = |d: f64| move |t: f64| d * (t / 30.0).min(1.0);
        let (_, at) = run(&cfg, 1.9 * cfg.prior_anchor_s, settle(1.5 * 5.0));
        assert_eq!(at, None);
        let (c, at) = run(&cfg, 1.9 * cfg.prior_anchor_s, settle(2.5 * 5.0));
        assert!(at.expect("latches") < 60.0);
        assert_eq!(c.anchor(), offset(0.0));
    }
}
