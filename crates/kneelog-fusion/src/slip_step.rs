//! The out-of-plane step watch of `--method kneelog`: a slip about a segment's long axis.
//!
//! A sensor turned by `psi` about its segment's long axis (x) leaves gravity where it was
//! while standing, so the still-frame slip latch cannot see it; in motion it leaks that
//! segment's in-plane y acceleration into z: `zeta_z = eta2_z - eta1_z` gains about
//! `-sin(psi) eta_i,y`. The watch follows, per block of movement, the slope of `zeta_z` on each
//! segment's `eta_i,y` (both taken about their block means, so static leaks such as a seated
//! thigh's gravity stay out): 0.00 +- 0.01 simulated and 0.0 +- 0.15 in real walking for a
//! hinge-consistent mounting, -0.83 on the shank after a 40 deg slip. It latches when each of
//! `run_blocks` consecutive blocks departs from the mean of the `base_blocks` before them, on
//! the same side, by more than `min_step` and `base_sigma` of that baseline's spread. A wrong
//! alignment from the start holds a steady slope and does not step; the guard's absolute
//! out-of-plane ramp would need thresholds below real walking's level to see the step.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::validate::{ParamsError, non_negative, positive, require};

/// Settings of the out-of-plane step watch (`[kneelog.slip_step]` in the parameter TOML).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlipStepParams {
    /// Watch for the step (false: never latches).
    pub enabled: bool,
    /// Length of one block of the level, s.
    pub block_s: f64,
    /// A block counts only when both segments' `eta_i,y` vary by this standard deviation
    /// (m/s^2): the slope needs movement (walking, not standing, sitting or rising).
    pub min_inplane_mps2: f64,
    /// Frames with `max_i | |eta_i| - g |` above this (impacts) stay out of the blocks, m/s^2.
    pub max_dynamic_mps2: f64,
    /// A block counts only with at least this many frames.
    pub min_frames: usize,
    /// Moving blocks of the baseline before the run.
    pub base_blocks: usize,
    /// Consecutive moving blocks that must all stand above the baseline.
    pub run_blocks: usize,
    /// Smallest departure of every run block's slope from the baseline mean (`sin(psi)`).
    pub min_step: f64,
    /// Every run block's departure at least this many baseline standard deviations.
    pub base_sigma: f64,
}

impl Default for SlipStepParams {
    fn default() -> Self {
        Self {
            enabled: true,
            block_s: 2.0,
            min_inplane_mps2: 1.5,
            max_dynamic_mps2: 4.0,
            min_frames: 20,
            base_blocks: 5,
            run_blocks: 3,
            min_step: 0.3,
            base_sigma: 4.0,
        }
    }
}

impl SlipStepParams {
    /// Checks ranges (called by `KneelogParams::validate`).
    pub fn validate(&self) -> Result<(), ParamsError> {
        positive("kneelog.slip_step.block_s", self.block_s)?;
        non_negative("kneelog.slip_step.min_inplane_mps2", self.min_inplane_mps2)?;
        positive("kneelog.slip_step.max_dynamic_mps2", self.max_dynamic_mps2)?;
        positive("kneelog.slip_step.min_step", self.min_step)?;
        non_negative("kneelog.slip_step.base_sigma", self.base_sigma)?;
        require(
            self.base_blocks >= 2,
            "kneelog.slip_step.base_blocks",
            self.base_blocks as f64,
            "must be at least 2 (the baseline needs a spread)",
        )?;
        require(
            self.run_blocks >= 1,
            "kneelog.slip_step.run_blocks",
            self.run_blocks as f64,
            "must be at least 1",
        )
    }
}

/// One frame as the step watch sees it (segment frames, after the alignment).
#[derive(Debug, Clone, Copy)]
pub struct StepInput {
    /// Frame time, ns.
    pub t_ns: u64,
    /// Out-of-plane innovation `eta2_z - eta1_z`, m/s^2.
    pub zeta_z: f64,
    /// In-plane y accelerations of thigh and shank, m/s^2.
    pub eta_y: [f64; 2],
    /// `max_i | |eta_i| - g |`, m/s^2.
    pub dynamic_mps2: f64,
}

/// The running block's sums: frames, `z`, `y_i`, `y_i^2`, `z y_i`.
#[derive(Debug, Clone, Copy, Default)]
struct Block {
    start_ns: u64,
    frames: usize,
    z: f64,
    y: [f64; 2],
    y2: [f64; 2],
    zy: [f64; 2],
}

impl Block {
    /// Per segment the slope of `z` on `y_i` about the means, when both vary by `min_sd`.
    fn slopes(&self, min_sd: f64) -> Option<[f64; 2]> {
        let n = self.frames as f64;
        let mz = self.z / n;
        let mut out = [0.0; 2];
        for (i, o) in out.iter_mut().enumerate() {
            let my = self.y[i] / n;
            let var = self.y2[i] / n - my * my;
            if !(var >= min_sd * min_sd && var > 0.0) {
                return None;
            }
            *o = (self.zy[i] / n - mz * my) / var;
        }
        Some(out)
    }
}

/// Step watch of the out-of-plane level; `S` is what the caller restores after a latch
/// (the filter state at the end of each moving block).
#[derive(Debug, Clone)]
pub struct SlipStepWatch<S> {
    cfg: SlipStepParams,
    block: Option<Block>,
    /// Slopes of the latest moving blocks with the snapshot at each one's end.
    history: VecDeque<([f64; 2], S)>,
    latched_at: Option<u64>,
}

impl<S: Copy> SlipStepWatch<S> {
    /// A watch with an empty baseline.
    pub fn new(cfg: &SlipStepParams) -> Self {
        Self {
            cfg: cfg.clone(),
            block: None,
            history: VecDeque::with_capacity(cfg.base_blocks + cfg.run_blocks + 1),
            latched_at: None,
        }
    }

    /// Latched: the accelerometers are not to be trusted until a new alignment.
    pub fn latched(&self) -> bool {
        self.latched_at.is_some()
    }

    /// Frame time of the latch.
    pub fn latched_at(&self) -> Option<u64> {
        self.latched_at
    }

    /// Adds one frame; `now` is the caller's state after this frame. Returns, once, at the
    /// frame that latches, the snapshot at the end of the last baseline block: the state
    /// before the updates that began to absorb the step.
    pub fn observe(&mut self, f: &StepInput, now: S) -> Option<S> {
        if !self.cfg.enabled || self.latched() {
            return None;
        }
        let span_ns = (self.cfg.block_s * 1e9) as u64;
        let b = self.block.get_or_insert(Block {
            start_ns: f.t_ns,
            ..Block::default()
        });
        let finite = f.zeta_z.is_finite() && f.eta_y.iter().all(|v| v.is_finite());
        if f.dynamic_mps2 < self.cfg.max_dynamic_mps2 && finite {
            b.frames += 1;
            b.z += f.zeta_z;
            for (i, &e) in f.eta_y.iter().enumerate() {
                b.y[i] += e;
                b.y2[i] += e * e;
                b.zy[i] += f.zeta_z * e;
            }
        }
        if f.t_ns.saturating_sub(b.start_ns) < span_ns {
            return None;
        }
        let done = *b;
        self.block = None;
        if done.frames < self.cfg.min_frames {
            return None;
        }
        let slopes = done.slopes(self.cfg.min_inplane_mps2)?;
        self.history.push_back((slopes, now));
        let need = self.cfg.base_blocks + self.cfg.run_blocks;
        while self.history.len() > need {
            self.history.pop_front();
        }
        if self.history.len() < need || !self.steps_up() {
            return None;
        }
        self.latched_at = Some(f.t_ns);
        Some(self.history[self.cfg.base_blocks - 1].1)
    }

    /// For either segment, every run block's slope beyond the baseline's
    /// [`step_band`], all on the same side.
    fn steps_up(&self) -> bool {
        (0..2).any(|i| {
            let slope = |h: &([f64; 2], S)| h.0[i];
            let base: Vec<f64> = self
                .history
                .iter()
                .take(self.cfg.base_blocks)
                .map(slope)
                .collect();
            let (m, half) = step_band(&self.cfg, &base);
            let run = || self.history.iter().skip(self.cfg.base_blocks).map(slope);
            run().all(|v| v > m + half) || run().all(|v| v < m - half)
        })
    }
}

/// The baseline's mean `m` and the half width of the band about it that every run block
/// must leave: `max(min_step, base_sigma s)`, `s` the baseline's sample standard deviation.
pub fn step_band(cfg: &SlipStepParams, base: &[f64]) -> (f64, f64) {
    let n = base.len().max(1) as f64;
    let m = base.iter().sum::<f64>() / n;
    let var = base.iter().map(|q| (q - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (m, cfg.min_step.max(cfg.base_sigma * var.sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames at 100 Hz: in-plane y sines of amplitude `amp` (thigh 0.8 of the shank's) over
    /// a static offset of 9 m/s^2 on the thigh (a seated thigh's gravity), zeta_z the shank's
    /// y times `leak(t)` plus an offset and a term of `floor` uncorrelated with y (a cosine).
    fn frames(
        t0_s: f64,
        secs: f64,
        amp: f64,
        leak: impl Fn(f64) -> f64,
        floor: f64,
    ) -> Vec<StepInput> {
        (0..(secs * 100.0) as usize)
            .map(|i| {
                let t = t0_s + i as f64 * 0.01;
                let y = amp * (2.0 * std::f64::consts::PI * t).sin();
                StepInput {
                    t_ns: (t * 1e9).round() as u64,
                    zeta_z: 0.5 + leak(t) * y + floor * (2.0 * std::f64::consts::PI * t).cos(),
                    eta_y: [9.0 + 0.8 * y, y],
                    dynamic_mps2: 0.5,
                }
            })
            .collect()
    }

    fn run(w: &mut SlipStepWatch<f64>, fs: &[StepInput]) -> Option<(u64, f64)> {
        fs.iter()
            .find_map(|f| w.observe(f, f.t_ns as f64 * 1e-9).map(|s| (f.t_ns, s)))
    }

    const fn k(v: f64) -> impl Fn(f64) -> f64 {
        move |_| v
    }

    #[test]
    fn a_step_in_the_slope_latches_once_and_returns_the_state_before_it() {
        let cfg = SlipStepParams::default();
        let mut w = SlipStepWatch::new(&cfg);
        assert_eq!(run(&mut w, &frames(0.0, 30.0, 4.0, k(0.0), 0.15)), None);
        // Standing still between: no blocks, no baseline change.
        assert_eq!(run(&mut w, &frames(30.0, 5.0, 0.01, k(0.0), 0.0)), None);
        let (t, snap) = run(&mut w, &frames(35.0, 30.0, 4.0, k(-0.6), 0.15)).expect("latches");
        assert!(w.latched());
        // Three moving blocks of 2 s after the step, the snapshot at the end of the last
        // block before it (the still blocks do not count).
        let t_s = t as f64 * 1e-9;
        assert!((40.0..42.5).contains(&t_s), "latched at {t_s}");
        assert!((29.0..31.0).contains(&snap), "snapshot at {snap}");
        assert_eq!(run(&mut w, &frames(65.0, 30.0, 4.0, k(0.0), 0.15)), None);
        assert_eq!(w.latched_at(), Some(t));
        // Up as well as down.
        let mut w = SlipStepWatch::new(&cfg);
        assert_eq!(run(&mut w, &frames(0.0, 30.0, 4.0, k(0.1), 0.15)), None);
        assert!(run(&mut w, &frames(30.0, 30.0, 4.0, k(0.5), 0.15)).is_some());
    }

    #[test]
    fn a_steady_or_fluctuating_slope_a_brief_burst_or_no_movement_does_not_latch() {
        let cfg = SlipStepParams::default();
        // A wrong alignment from the start: a steady slope of 0.4.
        let mut w = SlipStepWatch::new(&cfg);
        assert_eq!(run(&mut w, &frames(0.0, 120.0, 4.0, k(0.4), 1.5)), None);
        // Real walking: the slope wanders by +-0.2 from block to block.
        let mut w = SlipStepWatch::new(&cfg);
        let wander = |t: f64| 0.2 * (1.7 * (t / 2.0).floor()).sin();
        assert_eq!(run(&mut w, &frames(0.0, 300.0, 4.0, wander, 1.5)), None);
        // Two blocks of another slope in a steady walk: shorter than the run.
        let mut w = SlipStepWatch::new(&cfg);
        assert_eq!(run(&mut w, &frames(0.0, 20.0, 4.0, k(0.0), 0.15)), None);
        assert_eq!(run(&mut w, &frames(20.0, 4.0, 4.0, k(0.6), 0.15)), None);
        assert_eq!(run(&mut w, &frames(24.0, 40.0, 4.0, k(0.0), 0.15)), None);
        // Sitting (no in-plane movement) then walking with a slope: still blocks do not count.
        let mut w = SlipStepWatch::new(&cfg);
        assert_eq!(run(&mut w, &frames(0.0, 30.0, 0.2, k(0.0), 0.05)), None);
        assert_eq!(run(&mut w, &frames(30.0, 60.0, 4.0, k(0.4), 1.5)), None);
        // Disabled.
        let off = SlipStepParams {
            enabled: false,
            ..cfg
        };
        let mut w = SlipStepWatch::new(&off);
        assert_eq!(run(&mut w, &frames(0.0, 30.0, 4.0, k(0.0), 0.15)), None);
        assert_eq!(run(&mut w, &frames(30.0, 30.0, 4.0, k(-0.6), 0.15)), None);
    }

    #[test]
    fn impact_frames_stay_out_of_the_blocks() {
        let cfg = SlipStepParams::default();
        let mut w = SlipStepWatch::new(&cfg);
        assert_eq!(run(&mut w, &frames(0.0, 30.0, 4.0, k(0.0), 0.15)), None);
        let mut hits = frames(30.0, 30.0, 4.0, k(-0.6), 0.15);
        for f in &mut hits {
            f.dynamic_mps2 = 20.0;
        }
        assert_eq!(run(&mut w, &hits), None);
    }

    #[test]
    fn the_band_is_the_larger_of_the_step_and_the_spread() {
        let cfg = SlipStepParams::default();
        assert_eq!(step_band(&cfg, &[0.04, 0.04]), (0.04, 0.3));
        // m 0.2, s = sqrt(0.02): 4 s = 0.566 above 0.3.
        let (m, h) = step_band(&cfg, &[0.1, 0.3]);
        assert!(
            (m - 0.2).abs() < 1e-12 && (h - 4.0 * 0.02f64.sqrt()).abs() < 1e-12,
            "{m} {h}"
        );
        assert!(SlipStepParams::default().validate().is_ok());
        let bad = SlipStepParams {
            base_blocks: 1,
            ..SlipStepParams::default()
        };
        assert!(bad.validate().is_err());
    }
}
