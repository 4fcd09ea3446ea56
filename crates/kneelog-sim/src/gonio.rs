//! The textile goniometer's response model, shared by the simulator and by importers that
//! synthesise a goniometer for recordings without one (kneelog-ingest `--synth-goniometer`).

use std::f64::consts::TAU;

use crate::rng::Rng;
use crate::subject::{GonioParams, Subject, default_seed};

/// A textile KPF goniometer: play (backlash) hysteresis, first-order creep, curvature,
/// warm-up drift, slow wander of sensitivity and offset, white noise.
#[derive(Debug, Clone)]
pub struct TextileGoniometer {
    params: GonioParams,
    rng: Rng,
    play: f64,
    creep: f64,
    started: bool,
}

impl TextileGoniometer {
    /// A sensor with `params`, its noise drawn from `seed` (the simulator's goniometer
    /// noise stream of that seed).
    pub fn new(params: GonioParams, seed: u64) -> Self {
        Self {
            params,
            rng: Rng::new(seed, 15),
            play: 0.0,
            creep: 0.0,
            started: false,
        }
    }

    /// The goniometer of simulated subject `subject` (1..=SUBJECT_COUNT) with `seed`
    /// (default: the subject's own seed); `None` for an unknown subject.
    pub fn for_subject(subject: u32, seed: Option<u64>) -> Option<Self> {
        let seed = seed.unwrap_or_else(|| default_seed(subject));
        let s = Subject::generate(subject, seed)?;
        Some(Self::new(s.gonio, seed))
    }

    /// The model parameters.
    pub fn params(&self) -> &GonioParams {
        &self.params
    }

    /// Resistance difference (ohm) at session time `t_s` for true flexion `theta_deg`,
    /// `dt_s` after the previous sample.
    pub fn sample(&mut self, t_s: f64, theta_deg: f64, dt_s: f64) -> f64 {
        let g = &self.params;
        let half = 0.5 * g.hysteresis_deg;
        if !self.started {
            self.play = theta_deg;
            self.creep = theta_deg;
            self.started = true;
        }
        // Play (backlash) operator: the output follows only once the input has moved
        // half a width past it.
        self.play = self.play.clamp(theta_deg - half, theta_deg + half);
        self.creep += (self.play - self.creep) * (1.0 - (-dt_s / g.creep_tau_s).exp());
        let y = (1.0 - g.creep_fraction) * self.play + g.creep_fraction * self.creep;
        let y = y + g.nonlinearity * y * (y - 90.0) / 90.0;
        let warm = 1.0 - (-t_s / g.drift_tau_s).exp();
        let mut wander = 0.0;
        for (i, (p, ph)) in g.wander_terms.iter().enumerate() {
            wander += (TAU * t_s / p + ph).sin() / (i as f64 + 1.0);
        }
        let wander = wander / 1.833;
        let s = g.sensitivity * (1.0 + g.sensitivity_drift * warm + g.wander_sensitivity * wander);
        let r0 =
            g.offset + g.sensitivity * (g.offset_drift_deg * warm + g.wander_offset_deg * wander);
        s * y + r0 + g.sensitivity * g.noise_deg * self.rng.normal()
    }
}
