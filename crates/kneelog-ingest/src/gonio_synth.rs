//! Synthetic goniometer for recordings that have none (`--synth-goniometer`): the
//! simulator's textile-goniometer model ([`kneelog_sim::TextileGoniometer`]: hysteresis,
//! creep, curvature, warm-up drift, wander, noise) driven by a reference knee angle. Off by
//! default; a session built with it says `synthetic_goniometer = true`.

use std::collections::BTreeMap;

use kneelog_sim::TextileGoniometer;

use crate::Error;

/// A seeded synthetic goniometer with the parameters of one simulated subject.
#[derive(Debug, Clone)]
pub struct GonioSynth {
    model: TextileGoniometer,
    subject: u32,
    seed: Option<u64>,
}

impl GonioSynth {
    /// The goniometer of simulated subject `subject` (1..=5); `seed` defaults to the
    /// subject's own. Same subject and seed, same dR.
    pub fn new(subject: u32, seed: Option<u64>) -> Result<Self, Error> {
        let model = TextileGoniometer::for_subject(subject, seed).ok_or_else(|| {
            Error::Invalid(format!(
                "--synth-subject {subject}: the simulator has subjects 1 to {}",
                kneelog_sim::SUBJECT_COUNT
            ))
        })?;
        Ok(Self {
            model,
            subject,
            seed,
        })
    }

    /// dR (ohm) at time `t_s` since the start for reference flexion `theta_deg`.
    pub fn sample(&mut self, t_s: f64, theta_deg: f64, dt_s: f64) -> f64 {
        self.model.sample(t_s, theta_deg, dt_s)
    }

    /// The bench two-point calibration `(0, dR at 0 deg, 90, dR at 90 deg)`, as a lab would
    /// have measured it before the session.
    pub fn calibration(&self) -> (f64, f64, f64, f64) {
        let (r0, r90) = self.model.params().bench_readings;
        (0.0, r0, 90.0, r90)
    }

    /// `kneelog.session` keys describing the synthesis.
    pub fn metadata(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert(
            "synthetic_goniometer_model".into(),
            "kneelog-sim TextileGoniometer".into(),
        );
        m.insert(
            "synthetic_goniometer_subject".into(),
            self.subject.to_string(),
        );
        if let Some(s) = self.seed {
            m.insert("synthetic_goniometer_seed".into(), s.to_string());
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn follows_the_angle_through_the_bench_calibration() {
        let mut g = GonioSynth::new(1, Some(7)).unwrap();
        let (t1, r1, t2, r2) = g.calibration();
        let c1 = (t1 - t2) / (r1 - r2);
        let c2 = (r1 * t2 - r2 * t1) / (r1 - r2);
        // A slow 0..60 deg sweep; the calibrated angle tracks it within the model's errors.
        let mut worst: f64 = 0.0;
        for k in 0..2000 {
            let t = k as f64 * 0.01;
            let theta = 30.0 - 30.0 * (t * 0.5).cos();
            let dr = g.sample(t, theta, 0.01);
            worst = worst.max((c1 * dr + c2 - theta).abs());
        }
        assert!(worst < 15.0, "worst {worst}");
        assert!(worst > 0.01, "a perfect sensor is not a textile sensor");
        let mut a = GonioSynth::new(2, Some(3)).unwrap();
        let mut b = GonioSynth::new(2, Some(3)).unwrap();
        assert_eq!(
            a.sample(0.0, 10.0, 0.0).to_bits(),
            b.sample(0.0, 10.0, 0.0).to_bits()
        );
        assert!(GonioSynth::new(99, None).is_err());
    }
}
