//! `--method kneelog`: fusion beyond the paper (docs/fusion.md, "Beyond the paper").
//!
//! Four additions on top of the paper's error-state filter; the first three use only the
//! band's own sensors (goniometer + two accelerometers), the fourth the pocket gyroscopes
//! where they are recorded:
//!
//! 1. A richer goniometer model (`model`), its reading `dR` from a local quadratic fit over
//!    its neighbours (`local_fit`; its white noise would otherwise pass straight into the
//!    angle) and its play term reshaped across each dead zone once the reversal that ends it
//!    is confirmed (here).
//! 2. Robust updates (`forward`).
//! 3. A Rauch-Tung-Striebel smoother over the forward filter, in overlapping windows
//!    (`smoother`).
//! 4. The knee rate from the two gyroscopes (`gyro_rate`). Without gyro channels the output
//!    is exactly the band-only method's.
//!
//! This module holds the frames until their look-ahead has come and drives the parts.
//! Frames come out with a delay (about `lag_s + 2 block_s`, plus `play_lookahead_frames`), in
//! input order, each carrying its own `t_ns`; [`KneelogFuser::finish`] flushes the rest.

use std::collections::VecDeque;

use nalgebra::Matrix3;

use crate::alignment::AlignmentResult;
use crate::forward::{ForwardFilter, PendingFrame};
use crate::goniometer::{Coefficients, TwoPointCalibration};
use crate::gyro_rate::{MAX_GYRO_LOOKBACK_FRAMES, RATE_READING_HALF_FRAMES, gyro_knee_rate};
use crate::health::HealthReport;
use crate::kneelog_params::KneelogParams;
use crate::local_fit::LocalFitter;
use crate::model::{DEG, DirectionTracker, N_STATES, StateVector, play_transition_shape};
use crate::params::Params;
use crate::pipeline::{FusedFrame, Fuser, FuserStats, FusionError, SensorFrame};
use crate::smoother::WindowedSmoother;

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
    /// Accelerometer updates skipped or down-weighted by the consistency guard.
    pub guarded: u64,
    /// Frame time at which the slip latch stopped trusting the accelerometers, ns.
    pub slip_latched_ns: Option<u64>,
}

/// The local fits the method makes per frame, each keeping its own weights (reused while
/// the sample times repeat).
#[derive(Debug, Default)]
struct Fitters {
    /// The smoothed resistance reading the model uses.
    reading: LocalFitter,
    /// theta_g's rate and acceleration (robust updates, lever arm).
    derivatives: LocalFitter,
    /// The reading of the gyro rate observation's regressor.
    rate_reading: LocalFitter,
}

/// The kneelog fusion: paper front end (alignment, baselines, health) + extended goniometer
/// model + robust forward filter + windowed RTS smoother.
#[derive(Debug)]
pub struct KneelogFuser {
    inner: Fuser,
    cfg: KneelogParams,
    nominal: Coefficients,
    /// Direction of motion, tracked as frames arrive.
    direction: DirectionTracker,
    seq: u64,
    last_reversal_seq: u64,
    /// Frames waiting for their look-ahead; `pending[next]` is filtered next, the ones
    /// before it are kept as look-back.
    pending: VecDeque<PendingFrame>,
    next: usize,
    fitters: Fitters,
    forward: ForwardFilter,
    smoother: WindowedSmoother,
    /// Most frames held at once.
    max_buffered: usize,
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
        let k = &params.kneelog;
        let forward = ForwardFilter::new(nominal, &params.filter, k, params.gravity_mps2);
        let smoother = WindowedSmoother::new(k.smoother, k.lag_s, k.block_s, forward.q_rate());
        Ok(Self {
            inner,
            cfg: k.clone(),
            nominal,
            direction: DirectionTracker::new(k.reversal_deg),
            seq: 0,
            last_reversal_seq: 0,
            pending: VecDeque::new(),
            next: 0,
            fitters: Fitters::default(),
            forward,
            smoother,
            max_buffered: 0,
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
        let f = self.forward.stats();
        KneelogStats {
            updates: f.updates,
            gated: f.gated,
            downweighted: f.downweighted,
            smoother_passes: self.smoother.passes(),
            max_buffered: self.max_buffered,
            gyro_updates: f.gyro_updates,
            gyro_gated: f.gyro_gated,
            guarded: f.guarded,
            slip_latched_ns: f.slip_latched_ns,
        }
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
        self.inner.set_alignment(thigh, shank)?;
        self.forward.realigned();
        Ok(())
    }

    /// Regressor of the most recently filtered frame if its time is `t_ns` (diagnostics).
    pub fn last_regressor(&self, t_ns: u64) -> Option<[f64; N_STATES]> {
        self.forward.last_regressor(t_ns)
    }

    /// Estimated lag of the gyros behind the goniometer, s (`None` without gyro updates).
    pub fn gyro_lag_s(&self) -> Option<f64> {
        (self.forward.stats().gyro_updates > 0).then_some(self.forward.gyro_lag_s())
    }

    /// Current forward-filter state (c1, c2, h, k, a).
    pub fn forward_state(&self) -> StateVector {
        self.forward.state()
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
            flip = self.direction.push(y);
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
        self.pending.push_back(PendingFrame {
            base,
            delta_r: f.delta_r,
            out_of_order: base.flags.out_of_order,
            direction: self.direction.direction(),
            seq: self.seq,
            gyro_rate,
            gyro_peak: segment_rate_peak(f.gyro_thigh, f.gyro_shank),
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
        self.smoother
            .smooth_and_emit(true, self.forward.t_max(), out);
        self.inner.finish()
    }

    /// Records the number of frames held now (look-ahead, smoother, pass in flight).
    fn track_buffer(&mut self) {
        let n = self.pending.len() + self.smoother.held() + self.smoother.in_flight();
        self.max_buffered = self.max_buffered.max(n);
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
    fn smoothed_reading(&mut self, idx: usize) -> Option<f64> {
        let f = &mut self.fitters.reading;
        fit_around(
            &self.pending,
            f,
            idx,
            self.cfg.smooth_reading_half_frames,
            |r| r,
        )
        .map(|(a, _, _)| a)
    }

    /// Derivatives of theta_g (rad) at pending[idx] from its neighbours.
    fn derivatives(&mut self, idx: usize) -> (f64, f64) {
        let nominal = self.nominal;
        let f = &mut self.fitters.derivatives;
        fit_around(&self.pending, f, idx, self.cfg.deriv_half_frames, |r| {
            nominal.theta_deg(r) * DEG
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
            (Some(_), _) => {
                let f = &mut self.fitters.rate_reading;
                fit_around(&self.pending, f, idx, RATE_READING_HALF_FRAMES, |r| r)
                    .map(|(a, _, _)| a)
            }
        };
        if self.cfg.smooth_reading_half_frames > 0 {
            c.delta_r = self.smoothed_reading(idx).unwrap_or(c.delta_r);
        }
        if c.gyro_rate.is_some() {
            c.gyro_rate = self.gyro_at(idx, self.forward.gyro_lag_s());
        }
        let rec = self.forward.step(&c, rate, accel, rate_reading);
        self.smoother.push(rec);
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
        self.smoother
            .smooth_and_emit(false, self.forward.t_max(), out);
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
}

/// Fits `fitter` to `value(dR)` of the in-order, finite neighbours of pending[idx] within
/// `half` frames (time relative to the frame); `None` when the frame's own reading is not
/// usable or there are too few points.
fn fit_around(
    pending: &VecDeque<PendingFrame>,
    fitter: &mut LocalFitter,
    idx: usize,
    half: usize,
    value: impl Fn(f64) -> f64,
) -> Option<(f64, f64, f64)> {
    let c = pending.get(idx)?;
    if c.out_of_order || !c.delta_r.is_finite() {
        return None;
    }
    let lo = idx.saturating_sub(half);
    let hi = (idx + half).min(pending.len().saturating_sub(1));
    let mut pts = [(0.0, 0.0); 64];
    let mut n = 0;
    for j in lo..=hi {
        let Some(p) = pending.get(j) else {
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
    fitter.fit(&pts[..n])
}

/// The larger of the two segments' angular rates, rad/s (a norm: no alignment needed), for
/// the consistency guard; `None` unless both gyros are recorded and finite.
fn segment_rate_peak(thigh: Option<[f64; 3]>, shank: Option<[f64; 3]>) -> Option<f64> {
    let norm = |g: [f64; 3]| (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
    let m = norm(thigh?).max(norm(shank?));
    m.is_finite().then_some(m)
}
