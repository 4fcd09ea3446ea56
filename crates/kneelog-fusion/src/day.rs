//! Daily-life summary of a long session, computed in one streaming pass with per-hour
//! accumulators (docs/report.md, "Day"): wear time, walking bouts, steps and cadence, time
//! in knee-flexion bands, flexion cycles above thresholds, peak flexion, sit-stand
//! transitions.
//!
//! Steps come from the swing peaks of the knee angle with the rules of
//! [`crate::gait::swing_peaks`] (local maximum over +-`peak_window_s`, prominence over
//! `prominence_window_s` each side), evaluated on a sliding buffer of about one second; the
//! relative-prominence filter that keeps loading-response peaks out uses the 90th percentile
//! over the neighbouring candidates of the same bout instead of the whole bout. Each swing
//! peak of the instrumented leg is one stride, two steps.

use std::collections::VecDeque;

use serde::Serialize;

use crate::gait::GaitParams;

/// Upper edges of the knee-flexion bands, degrees: bands 0-30, 30-60, 60-90 and > 90
/// (negative angles count in the first band).
pub const BAND_EDGES_DEG: [f64; 3] = [30.0, 60.0, 90.0];

/// Thresholds a flexion cycle is counted above, degrees.
pub const CYCLE_THRESHOLDS_DEG: [f64; 3] = [30.0, 60.0, 90.0];

/// Shortest recorded time that gets a day page in the report and a day overview in the
/// viewer, s (a trial session of minutes does not).
pub const DAY_OVERVIEW_MIN_S: f64 = 1800.0;

/// Settings of the summary (defaults in [`DayParams::default`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DayParams {
    /// The swing-peak rules shared with the gait cycles.
    pub gait: GaitParams,
    /// Candidates each side whose prominences set the relative threshold.
    pub rel_neighbours: usize,
    /// Longest time between swing peaks of one bout, s.
    pub bout_gap_s: f64,
    /// Fewest swing peaks (strides) of a walking bout.
    pub bout_min_strides: usize,
    /// Longest sample interval counted as recorded time, s.
    pub max_gap_s: f64,
    /// A cycle above a threshold ends when the angle falls this far below it, degrees.
    pub cycle_hysteresis_deg: f64,
    /// One-second mean knee angle above which the subject sits, degrees.
    pub sit_deg: f64,
    /// One-second mean knee angle below which the subject stands, degrees.
    pub stand_deg: f64,
    /// Consecutive one-second blocks a posture must hold to count.
    pub posture_hold_blocks: usize,
    /// Wear-time block, s (a divisor of an hour).
    pub wear_block_s: f64,
    /// Blocks of the window a non-wear decision is made over (van Hees et al. 2011: 60 min).
    pub wear_window_blocks: usize,
    /// An accelerometer axis is still below this SD over the window, m/s^2 (13 mg).
    pub still_sd_m_s2: f64,
    /// ... or below this range, m/s^2 (50 mg).
    pub still_range_m_s2: f64,
    /// The knee angle's range over a non-wear window stays below this, degrees.
    pub still_knee_range_deg: f64,
}

impl Default for DayParams {
    fn default() -> Self {
        let g = 9.80665;
        Self {
            gait: GaitParams::default(),
            rel_neighbours: 8,
            bout_gap_s: 3.0,
            bout_min_strides: 3,
            max_gap_s: 0.1,
            cycle_hysteresis_deg: 5.0,
            sit_deg: 60.0,
            stand_deg: 30.0,
            posture_hold_blocks: 3,
            wear_block_s: 900.0,
            wear_window_blocks: 4,
            still_sd_m_s2: 0.013 * g,
            still_range_m_s2: 0.050 * g,
            still_knee_range_deg: 5.0,
        }
    }
}

/// One hour of the session (hour 0 starts at the session start).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct HourSummary {
    /// Hours since the session start.
    pub hour: usize,
    /// Time with knee-angle samples, s.
    pub recorded_s: f64,
    /// Recorded time with the band worn, s.
    pub worn_s: f64,
    /// Time inside walking bouts, s.
    pub walking_s: f64,
    /// Steps (two per stride of the instrumented leg) inside walking bouts.
    pub steps: u64,
    /// Steps per minute of walking; `None` without walking.
    pub cadence_steps_per_min: Option<f64>,
    /// Time in each knee-flexion band (0-30, 30-60, 60-90, > 90 deg), s.
    pub band_s: [f64; 4],
    /// Flexion cycles rising above 30, 60 and 90 deg.
    pub cycles_above: [u64; 3],
    /// Largest knee flexion, degrees; `None` without samples.
    pub peak_flexion_deg: Option<f64>,
    /// Sit-to-stand transitions.
    pub sit_to_stand: u64,
    /// Stand-to-sit transitions.
    pub stand_to_sit: u64,
}

/// A walking bout: consecutive swing peaks no more than `bout_gap_s` apart.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WalkingBout {
    /// Start (one mean stride before the first swing peak), s since the session start.
    pub start_s: f64,
    /// The last swing peak, s.
    pub end_s: f64,
    /// Steps (twice the strides).
    pub steps: u64,
    /// Steps per minute over the bout.
    pub cadence_steps_per_min: f64,
}

/// A change of posture between sitting and standing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TransitionKind {
    /// Standing up.
    SitToStand,
    /// Sitting down.
    StandToSit,
}

/// A sit-stand transition: the start of the first one-second block of the new posture.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Transition {
    /// s since the session start.
    pub t_s: f64,
    /// Which way.
    pub kind: TransitionKind,
}

/// The whole session, summed over the hours.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DayTotals {
    /// Time with knee-angle samples, s.
    pub recorded_s: f64,
    /// Recorded time with the band worn, s.
    pub worn_s: f64,
    /// Time inside walking bouts, s.
    pub walking_s: f64,
    /// Walking bouts.
    pub bouts: usize,
    /// Steps.
    pub steps: u64,
    /// Steps per minute of walking.
    pub cadence_steps_per_min: Option<f64>,
    /// Time in each knee-flexion band, s.
    pub band_s: [f64; 4],
    /// Flexion cycles above 30, 60 and 90 deg.
    pub cycles_above: [u64; 3],
    /// Largest knee flexion, degrees.
    pub peak_flexion_deg: Option<f64>,
    /// Sit-to-stand transitions.
    pub sit_to_stand: u64,
    /// Stand-to-sit transitions.
    pub stand_to_sit: u64,
}

/// The daily-life summary.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DaySummary {
    /// Whole-session figures.
    pub totals: DayTotals,
    /// One entry per hour from the session start to its last sample.
    pub hours: Vec<HourSummary>,
    /// Walking bouts in time order.
    pub bouts: Vec<WalkingBout>,
    /// Sit-stand transitions in time order.
    pub transitions: Vec<Transition>,
}

/// Running moments of one accelerometer axis (or the knee angle) over a wear block.
#[derive(Debug, Clone, Copy)]
struct Moments {
    n: f64,
    sum: f64,
    sum2: f64,
    min: f64,
    max: f64,
}

impl Default for Moments {
    fn default() -> Self {
        Self {
            n: 0.0,
            sum: 0.0,
            sum2: 0.0,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
        }
    }
}

impl Moments {
    fn push(&mut self, x: f64, offset: f64) {
        // Offset by the first value seen so the sums of squares keep their precision.
        let d = x - offset;
        self.n += 1.0;
        self.sum += d;
        self.sum2 += d * d;
        self.min = self.min.min(x);
        self.max = self.max.max(x);
    }

    fn merge(&mut self, o: &Moments) {
        self.n += o.n;
        self.sum += o.sum;
        self.sum2 += o.sum2;
        self.min = self.min.min(o.min);
        self.max = self.max.max(o.max);
    }

    fn sd(&self) -> f64 {
        if self.n < 2.0 {
            return 0.0;
        }
        let m = self.sum / self.n;
        ((self.sum2 - self.n * m * m) / (self.n - 1.0))
            .max(0.0)
            .sqrt()
    }

    fn range(&self) -> f64 {
        if self.n == 0.0 {
            0.0
        } else {
            self.max - self.min
        }
    }
}

/// Statistics of one wear block.
#[derive(Debug, Clone, Copy, Default)]
struct WearBlock {
    recorded_s: f64,
    acc: [[Moments; 3]; 2],
    knee: Moments,
}

/// A swing-peak candidate waiting for its right-hand window.
#[derive(Debug, Clone, Copy)]
struct Pending {
    t: f64,
    v: f64,
}

/// The open walking bout.
#[derive(Debug, Clone, Default)]
struct OpenBout {
    peaks: Vec<f64>,
}

/// The streaming accumulator: feed samples in time order per stream, then [`Self::finish`].
#[derive(Debug, Clone)]
pub struct DayAccumulator {
    p: DayParams,
    hours: Vec<HourSummary>,
    // Knee stream.
    last: Option<(f64, f64)>,
    buf: VecDeque<(f64, f64)>,
    pending: VecDeque<Pending>,
    // Candidates (time, prominence) of the current group, for the relative filter.
    cands: VecDeque<(f64, f64)>,
    cand_decided: usize,
    bout: OpenBout,
    bouts: Vec<WalkingBout>,
    armed: [bool; 3],
    block: Option<(i64, f64, usize)>,
    posture: Option<TransitionKind>,
    run: Option<(TransitionKind, f64, usize)>,
    transitions: Vec<Transition>,
    // Wear.
    wear: Vec<WearBlock>,
    acc_offset: [[Option<f64>; 3]; 2],
    knee_offset: Option<f64>,
    #[cfg(test)]
    accepted: Vec<f64>,
}

fn percentile(mut v: Vec<f64>, q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Longest session the accumulator takes samples from, s (the per-hour and per-block
/// vectors grow with the time of the latest sample, so a damaged timestamp must not make
/// them huge).
pub const MAX_SPAN_S: f64 = 366.0 * 86400.0;

fn in_span(t_s: f64) -> bool {
    (0.0..=MAX_SPAN_S).contains(&t_s)
}

/// The band index of a knee angle.
pub fn band_of(deg: f64) -> usize {
    BAND_EDGES_DEG.iter().take_while(|e| deg >= **e).count()
}

impl DayAccumulator {
    /// An empty accumulator.
    pub fn new(p: DayParams) -> Self {
        Self {
            p,
            hours: Vec::new(),
            last: None,
            buf: VecDeque::new(),
            pending: VecDeque::new(),
            cands: VecDeque::new(),
            cand_decided: 0,
            bout: OpenBout::default(),
            bouts: Vec::new(),
            armed: [true; 3],
            block: None,
            posture: None,
            run: None,
            transitions: Vec::new(),
            wear: Vec::new(),
            acc_offset: [[None; 3]; 2],
            knee_offset: None,
            #[cfg(test)]
            accepted: Vec::new(),
        }
    }

    fn hour(&mut self, t_s: f64) -> &mut HourSummary {
        let h = (t_s.max(0.0) / 3600.0) as usize;
        while self.hours.len() <= h {
            let hour = self.hours.len();
            self.hours.push(HourSummary {
                hour,
                ..HourSummary::default()
            });
        }
        &mut self.hours[h]
    }

    fn wear_block(&mut self, t_s: f64) -> &mut WearBlock {
        let b = (t_s.max(0.0) / self.p.wear_block_s) as usize;
        if self.wear.len() <= b {
            self.wear.resize(b + 1, WearBlock::default());
        }
        &mut self.wear[b]
    }

    /// One accelerometer sample: `sensor` 0 is the thigh, 1 the shank; `t_s` since the
    /// session start; specific force in m/s^2. Non-finite samples are ignored.
    pub fn push_accel(&mut self, sensor: usize, t_s: f64, v: [f64; 3]) {
        if sensor > 1 || !in_span(t_s) || v.iter().any(|x| !x.is_finite()) {
            return;
        }
        let off = self.acc_offset[sensor];
        let off: [f64; 3] = std::array::from_fn(|j| off[j].unwrap_or(v[j]));
        self.acc_offset[sensor] = off.map(Some);
        let b = self.wear_block(t_s);
        for j in 0..3 {
            b.acc[sensor][j].push(v[j], off[j]);
        }
    }

    /// One knee-angle sample (degrees) at `t_s` since the session start; samples must come
    /// in increasing time, others (and non-finite values) are ignored.
    pub fn push_knee(&mut self, t_s: f64, deg: f64) {
        if !in_span(t_s) || !deg.is_finite() || self.last.is_some_and(|l| t_s <= l.0) {
            return;
        }
        let off = *self.knee_offset.get_or_insert(deg);
        self.wear_block(t_s).knee.push(deg, off);
        if let Some((t0, v0)) = self.last {
            let dt = (t_s - t0).min(self.p.max_gap_s);
            let h = self.hour(t0);
            h.recorded_s += dt;
            h.band_s[band_of(v0)] += dt;
            self.wear_block(t0).recorded_s += dt;
        }
        let h = self.hour(t_s);
        h.peak_flexion_deg = Some(h.peak_flexion_deg.map_or(deg, |m| m.max(deg)));
        for (k, thr) in CYCLE_THRESHOLDS_DEG.iter().enumerate() {
            if self.armed[k] && deg > *thr {
                self.armed[k] = false;
                self.hour(t_s).cycles_above[k] += 1;
            } else if !self.armed[k] && deg < thr - self.p.cycle_hysteresis_deg {
                self.armed[k] = true;
            }
        }
        self.peaks(t_s, deg);
        self.posture(t_s, deg);
        self.last = Some((t_s, deg));
    }

    fn peaks(&mut self, t: f64, v: f64) {
        // A three-point maximum at the previous sample is a candidate (the strict/non-strict
        // sides of gait::swing_peaks, so a plateau gives its first sample).
        if let (Some(&(t1, v1)), Some(&(_, v0))) = (self.buf.back(), self.buf.iter().nth_back(1))
            && v0 < v1
            && v <= v1
        {
            self.pending.push_back(Pending { t: t1, v: v1 });
        }
        self.buf.push_back((t, v));
        let pw = self.p.gait.prominence_window_s;
        while let Some(c) = self.pending.front().copied() {
            if t <= c.t + pw {
                break;
            }
            self.pending.pop_front();
            self.evaluate(c);
        }
        let keep_from = self.pending.front().map_or(t, |c| c.t).min(t) - pw - 1e-9;
        while self.buf.front().is_some_and(|s| s.0 < keep_from) {
            self.buf.pop_front();
        }
    }

    fn evaluate(&mut self, c: Pending) {
        let g = self.p.gait;
        let mut is_max = true;
        let (mut lmin, mut rmin) = (f64::INFINITY, f64::INFINITY);
        for &(t, v) in &self.buf {
            if t >= c.t - g.peak_window_s && t < c.t && v >= c.v {
                is_max = false;
            }
            if t > c.t && t <= c.t + g.peak_window_s && v > c.v {
                is_max = false;
            }
            if t >= c.t - g.prominence_window_s && t <= c.t {
                lmin = lmin.min(v);
            }
            if t >= c.t && t <= c.t + g.prominence_window_s {
                rmin = rmin.min(v);
            }
        }
        let prom = c.v - lmin.max(rmin);
        if !is_max || prom < g.min_prominence_deg {
            return;
        }
        if self
            .cands
            .back()
            .is_some_and(|b| c.t - b.0 > self.p.bout_gap_s)
        {
            self.flush_cands();
        }
        self.cands.push_back((c.t, prom));
        self.decide_cands(false);
    }

    /// Decides the candidates that have `rel_neighbours` after them (all when `all`).
    fn decide_cands(&mut self, all: bool) {
        let n = self.p.rel_neighbours;
        while self.cand_decided < self.cands.len()
            && (all || self.cand_decided + n < self.cands.len())
        {
            let k = self.cand_decided;
            let lo = k.saturating_sub(n);
            let hi = (k + n + 1).min(self.cands.len());
            let p90 = percentile(self.cands.range(lo..hi).map(|c| c.1).collect(), 0.9);
            let (t, prom) = self.cands[k];
            if prom >= self.p.gait.rel_prominence * p90 {
                self.accept_peak(t);
            }
            self.cand_decided += 1;
            if self.cand_decided > n {
                self.cands.pop_front();
                self.cand_decided -= 1;
            }
        }
    }

    fn flush_cands(&mut self) {
        self.decide_cands(true);
        self.cands.clear();
        self.cand_decided = 0;
    }

    fn accept_peak(&mut self, t: f64) {
        if self
            .bout
            .peaks
            .last()
            .is_some_and(|l| t - l > self.p.bout_gap_s)
        {
            self.close_bout();
        }
        #[cfg(test)]
        self.accepted.push(t);
        self.bout.peaks.push(t);
    }

    fn close_bout(&mut self) {
        let peaks = std::mem::take(&mut self.bout.peaks);
        if peaks.len() < self.p.bout_min_strides.max(2) {
            return;
        }
        let (first, last) = (peaks[0], peaks[peaks.len() - 1]);
        let stride = (last - first) / (peaks.len() - 1) as f64;
        // Each peak closes the stride before it; the first one's is the bout's mean stride.
        for (i, &t) in peaks.iter().enumerate() {
            let d = if i == 0 { stride } else { t - peaks[i - 1] };
            let h = self.hour(t);
            h.steps += 2;
            h.walking_s += d;
        }
        self.bouts.push(WalkingBout {
            start_s: first - stride,
            end_s: last,
            steps: 2 * peaks.len() as u64,
            cadence_steps_per_min: 120.0 / stride.max(1e-9),
        });
    }

    fn posture(&mut self, t: f64, v: f64) {
        let b = t.floor() as i64;
        match self.block {
            Some((cur, sum, n)) if cur == b => self.block = Some((cur, sum + v, n + 1)),
            Some((cur, sum, n)) => {
                self.posture_block(cur as f64, sum / n as f64);
                self.block = Some((b, v, 1));
            }
            None => self.block = Some((b, v, 1)),
        }
    }

    fn posture_block(&mut self, start: f64, mean: f64) {
        let kind = if mean > self.p.sit_deg {
            Some(TransitionKind::StandToSit)
        } else if mean < self.p.stand_deg {
            Some(TransitionKind::SitToStand)
        } else {
            None
        };
        let Some(kind) = kind else {
            self.run = None;
            return;
        };
        let run = match self.run {
            Some((k, s, n)) if k == kind => (k, s, n + 1),
            _ => (kind, start, 1),
        };
        self.run = Some(run);
        if run.2 >= self.p.posture_hold_blocks && self.posture != Some(kind) {
            if self.posture.is_some() {
                self.transitions.push(Transition { t_s: run.1, kind });
                let h = self.hour(run.1);
                match kind {
                    TransitionKind::SitToStand => h.sit_to_stand += 1,
                    TransitionKind::StandToSit => h.stand_to_sit += 1,
                }
            }
            self.posture = Some(kind);
        }
    }

    /// Non-wear wear blocks: those inside a window of `wear_window_blocks` recorded blocks
    /// where both accelerometers are still on at least two axes (SD or range below the
    /// thresholds) and the knee angle barely moves.
    fn non_wear(&self) -> Vec<bool> {
        let (p, w) = (&self.p, self.p.wear_window_blocks.max(1));
        let mut off = vec![false; self.wear.len()];
        if self.wear.len() < w {
            return off;
        }
        for s in 0..=self.wear.len() - w {
            let mut acc = [[Moments::default(); 3]; 2];
            let mut knee = Moments::default();
            for b in &self.wear[s..s + w] {
                for (a, ba) in acc.iter_mut().zip(&b.acc) {
                    for (m, bm) in a.iter_mut().zip(ba) {
                        m.merge(bm);
                    }
                }
                knee.merge(&b.knee);
            }
            let still = |a: &[Moments; 3]| {
                a[0].n > 0.0
                    && a.iter()
                        .filter(|m| m.sd() < p.still_sd_m_s2 || m.range() < p.still_range_m_s2)
                        .count()
                        >= 2
            };
            if acc.iter().all(still) && knee.range() < p.still_knee_range_deg {
                off[s..s + w].iter_mut().for_each(|o| *o = true);
            }
        }
        off
    }

    /// Evaluates what waits for later samples (candidates, the open bout and posture block);
    /// a second call does nothing.
    fn close(&mut self) {
        let pending: Vec<Pending> = self.pending.drain(..).collect();
        for c in pending {
            self.evaluate(c);
        }
        self.flush_cands();
        self.close_bout();
        if let Some((cur, sum, n)) = self.block.take() {
            self.posture_block(cur as f64, sum / n as f64);
        }
    }

    /// Closes the open bout, block and candidates and returns the summary.
    pub fn finish(mut self) -> DaySummary {
        self.close();
        let off = self.non_wear();
        let per_hour = (3600.0 / self.p.wear_block_s).round().max(1.0) as usize;
        let recorded: Vec<f64> = self.wear.iter().map(|b| b.recorded_s).collect();
        for (b, (rec, off)) in recorded.into_iter().zip(off).enumerate() {
            if !off && rec > 0.0 {
                self.hour((b / per_hour) as f64 * 3600.0).worn_s += rec;
            }
        }
        let mut tot = DayTotals {
            bouts: self.bouts.len(),
            ..DayTotals::default()
        };
        for h in &mut self.hours {
            h.cadence_steps_per_min =
                (h.walking_s > 0.0).then(|| h.steps as f64 * 60.0 / h.walking_s);
            tot.recorded_s += h.recorded_s;
            tot.worn_s += h.worn_s;
            tot.walking_s += h.walking_s;
            tot.steps += h.steps;
            for k in 0..4 {
                tot.band_s[k] += h.band_s[k];
            }
            for k in 0..3 {
                tot.cycles_above[k] += h.cycles_above[k];
            }
            tot.peak_flexion_deg = match (tot.peak_flexion_deg, h.peak_flexion_deg) {
                (Some(a), Some(b)) => Some(a.max(b)),
                (a, b) => a.or(b),
            };
            tot.sit_to_stand += h.sit_to_stand;
            tot.stand_to_sit += h.stand_to_sit;
        }
        tot.cadence_steps_per_min =
            (tot.walking_s > 0.0).then(|| tot.steps as f64 * 60.0 / tot.walking_s);
        DaySummary {
            totals: tot,
            hours: self.hours,
            bouts: self.bouts,
            transitions: self.transitions,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gait::{self, Series};

    /// A knee-like stride at phase `ph` (0..1): an 18 deg loading bump, a 60 deg swing peak.
    fn knee_at(ph: f64) -> f64 {
        let bump = |x: f64, a: f64, b: f64| {
            if x > a && x < b {
                (std::f64::consts::PI * (x - a) / (b - a)).sin().powi(2)
            } else {
                0.0
            }
        };
        3.0 + 15.0 * bump(ph, 0.0, 0.3) + 57.0 * bump(ph, 0.5, 1.0)
    }

    fn walk(t0: f64, strides: usize, period: f64, fs: f64) -> Vec<(f64, f64)> {
        let n = (strides as f64 * period * fs) as usize;
        (0..n)
            .map(|k| {
                let t = k as f64 / fs;
                let wobble = 0.02 * (k as f64 * 0.013).sin();
                (t0 + t, knee_at((t / period).fract()) + wobble)
            })
            .collect()
    }

    fn run(p: DayParams, knee: &[(f64, f64)]) -> (Vec<f64>, DaySummary) {
        let mut a = DayAccumulator::new(p);
        for &(t, v) in knee {
            a.push_knee(t, v);
        }
        a.close();
        let peaks = a.accepted.clone();
        (peaks, a.finish())
    }

    #[test]
    fn streaming_swing_peaks_are_the_gait_modules() {
        let w = walk(10.0, 40, 1.1, 100.0);
        let (t, v): (Vec<f64>, Vec<f64>) = w.iter().copied().unzip();
        // The whole walk is one candidate group of up to 81 peaks: the same 90th percentile.
        let p = DayParams {
            rel_neighbours: 100,
            ..DayParams::default()
        };
        let (peaks, s) = run(p, &w);
        let batch: Vec<f64> = gait::swing_peaks(Series { t_s: &t, v: &v }, &p.gait)
            .into_iter()
            .map(|i| t[i])
            .collect();
        assert_eq!(peaks, batch);
        assert!(batch.len() >= 39, "{}", batch.len());
        assert_eq!(s.bouts.len(), 1);
        assert_eq!(s.totals.steps, 2 * batch.len() as u64);
        let cad = s.bouts[0].cadence_steps_per_min;
        assert!((cad - 120.0 / 1.1).abs() < 0.5, "{cad}");
    }

    #[test]
    fn loading_peaks_are_not_steps_and_bouts_split_at_pauses() {
        let mut w = walk(0.0, 20, 1.0, 100.0);
        // A pause: standing at 3 deg for 10 s, then another walk of 3 strides.
        let t_end = w.last().expect("test").0;
        w.extend((1..1000).map(|k| (t_end + k as f64 * 0.01, 3.0)));
        w.extend(walk(t_end + 10.0, 3, 1.0, 100.0));
        let (_, s) = run(DayParams::default(), &w);
        assert_eq!(s.bouts.len(), 2, "{:?}", s.bouts);
        // One swing peak per stride, none at the loading bumps.
        assert_eq!(s.bouts[0].steps, 40);
        assert_eq!(s.bouts[1].steps, 6);
        let few = DayParams {
            bout_min_strides: 4,
            ..DayParams::default()
        };
        assert_eq!(run(few, &w).1.bouts.len(), 1);
    }

    #[test]
    fn bands_cycles_peaks_and_hours() {
        // A triangle 0 -> 100 -> 0 deg over 20 s, repeated, for 2 h at 10 Hz.
        let knee: Vec<(f64, f64)> = (0..72_000)
            .map(|k| {
                let t = k as f64 * 0.1;
                let x = (t / 20.0).fract();
                (t, 200.0 * x.min(1.0 - x))
            })
            .collect();
        let (_, s) = run(DayParams::default(), &knee);
        assert_eq!(s.hours.len(), 2);
        let h = &s.hours[0];
        assert!((h.recorded_s - 3600.0).abs() < 1e-6, "{}", h.recorded_s);
        // 30 % of the time in each of the first three bands, 10 % above 90 (to a sample).
        for (k, want) in [1080.0, 1080.0, 1080.0, 360.0].iter().enumerate() {
            assert!(
                (h.band_s[k] - want).abs() < 20.0,
                "band {k}: {:?}",
                h.band_s
            );
        }
        assert_eq!(h.cycles_above, [180, 180, 180]);
        assert_eq!(h.peak_flexion_deg, Some(100.0));
        assert_eq!(s.totals.cycles_above, [360, 360, 360]);
        assert!(s.bouts.is_empty(), "slow flexions are not walking");
        // Without accelerometers no window is still on them: all worn.
        assert!((s.totals.worn_s - s.totals.recorded_s).abs() < 1e-6);
    }

    #[test]
    fn sitting_and_standing_up_are_transitions() {
        let mut knee = Vec::new();
        for k in 0..12_000 {
            let t = k as f64 * 0.01;
            let v = if t < 30.0 {
                2.0
            } else if t < 32.0 {
                2.0 + 44.0 * (t - 30.0)
            } else if t < 90.0 {
                90.0
            } else if t < 92.0 {
                90.0 - 44.0 * (t - 90.0)
            } else {
                2.0
            };
            knee.push((t, v));
        }
        let (_, s) = run(DayParams::default(), &knee);
        let kinds: Vec<TransitionKind> = s.transitions.iter().map(|t| t.kind).collect();
        assert_eq!(
            kinds,
            [TransitionKind::StandToSit, TransitionKind::SitToStand]
        );
        assert!(
            (s.transitions[0].t_s - 31.0).abs() <= 1.0,
            "{:?}",
            s.transitions
        );
        assert!(
            (s.transitions[1].t_s - 91.0).abs() <= 1.0,
            "{:?}",
            s.transitions
        );
        assert_eq!((s.totals.sit_to_stand, s.totals.stand_to_sit), (1, 1));
    }

    #[test]
    fn a_band_lying_still_is_not_worn() {
        let mut a = DayAccumulator::new(DayParams::default());
        // 3 h at 10 Hz: worn (moving) for the first hour, then still on a table for two.
        for k in 0..108_000 {
            let t = k as f64 * 0.1;
            let moving = t < 3600.0;
            let wob = if moving { (t * 2.0).sin() } else { 0.0 };
            let noise = 0.01 * ((k * 7919 % 101) as f64 / 101.0 - 0.5);
            a.push_knee(t, if moving { 20.0 + 20.0 * wob } else { 1.0 });
            a.push_accel(0, t, [9.8 + wob + noise, noise, 0.1]);
            a.push_accel(1, t, [9.8 - wob, 0.5 * wob + noise, noise]);
        }
        let s = a.finish();
        assert_eq!(s.hours.len(), 3);
        assert!(
            (s.hours[0].worn_s - 3600.0).abs() < 1e-6,
            "{:?}",
            s.hours[0]
        );
        assert_eq!(s.hours[1].worn_s, 0.0);
        assert_eq!(s.hours[2].worn_s, 0.0);
        assert!((s.totals.recorded_s - 10_800.0).abs() < 1.0);
    }

    #[test]
    fn out_of_order_and_damaged_samples_are_ignored() {
        let mut a = DayAccumulator::new(DayParams::default());
        a.push_knee(1.0, 10.0);
        a.push_knee(0.5, 80.0);
        a.push_knee(1.01, f64::NAN);
        a.push_knee(1e300, 10.0);
        a.push_accel(0, -1.0, [0.0; 3]);
        a.push_accel(5, 1.0, [0.0; 3]);
        let s = a.finish();
        assert_eq!(s.hours.len(), 1);
        assert_eq!(s.totals.peak_flexion_deg, Some(10.0));
    }
}
