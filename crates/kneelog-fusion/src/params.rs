//! All tunable numbers of the fusion, in one serde struct (read from a TOML string): one
//! section per module, which owns its section's type and its checks.
//!
//! The reasoning behind each default is in docs/fusion.md, "Parameters and defaults".

use serde::{Deserialize, Serialize};

pub use crate::alignment::AlignmentParams;
pub use crate::detect::DetectParams;
pub use crate::health::HealthParams;
pub use crate::joint_position::JointPositionParams;
pub use crate::kalman::FilterParams;
pub use crate::kneelog_params::KneelogParams;
pub use crate::realign::RealignParams;
pub use crate::seel::SeelParams;
pub use crate::validate::ParamsError;

/// Every tunable of the fusion: filter noises, adaptation and gating, alignment search and
/// failure thresholds, health window. `Params::default()` is the recommended set;
/// [`Params::paper`] is the paper's plain method (no adaptation, no gating).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Gravity magnitude used by the gates and the health monitor, m/s^2.
    pub gravity_mps2: f64,
    /// Error-state Kalman filter (Eq. 12-27) settings.
    pub filter: FilterParams,
    /// Accelerometer alignment (Eq. 5-6) settings and failure thresholds.
    pub alignment: AlignmentParams,
    /// Alignment-health monitor settings.
    pub health: HealthParams,
    /// Settings of `--method kneelog` (robust updates, goniometer model, smoother);
    /// unused by the paper's method.
    pub kneelog: KneelogParams,
    /// Operator-free detection of static standing windows and flexion episodes.
    pub detect: DetectParams,
    /// Re-alignment after a sensor slip, driven by the health monitor.
    pub realign: RealignParams,
    /// Gyro baseline (Seel et al. 2014).
    pub seel: SeelParams,
    /// Sensor positions from the gyros and accelerations moved to the joint centre.
    pub joint_position: JointPositionParams,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            gravity_mps2: DEFAULT_GRAVITY_MPS2,
            filter: FilterParams::default(),
            alignment: AlignmentParams::default(),
            health: HealthParams::default(),
            kneelog: KneelogParams::default(),
            detect: DetectParams::default(),
            realign: RealignParams::default(),
            seel: SeelParams::default(),
            joint_position: JointPositionParams::default(),
        }
    }
}

/// Gravity used when none is configured (standard gravity rounded as in the convention).
pub const DEFAULT_GRAVITY_MPS2: f64 = 9.81;

impl Params {
    /// The paper's plain method: constant R, no gates (alignment and health as default).
    pub fn paper() -> Self {
        let mut p = Self::default();
        p.filter.adaptive_r = false;
        p.filter.gate_norm_difference = false;
        p.filter.gate_gravity = false;
        p.filter.nis_gate = None;
        p
    }

    /// Parses and validates a TOML string; missing keys take their defaults, unknown keys fail.
    pub fn from_toml_str(s: &str) -> Result<Self, ParamsError> {
        let p: Params = toml::from_str(s).map_err(|e| ParamsError::Toml(e.to_string()))?;
        p.validate()?;
        Ok(p)
    }

    /// Serialises to TOML (every key written, so the file documents the values used).
    pub fn to_toml_string(&self) -> Result<String, ParamsError> {
        toml::to_string(self).map_err(|e| ParamsError::Toml(e.to_string()))
    }

    /// Checks ranges; the filter and alignment assume a validated set.
    pub fn validate(&self) -> Result<(), ParamsError> {
        crate::validate::positive("gravity_mps2", self.gravity_mps2)?;
        self.filter.validate()?;
        self.alignment.validate()?;
        self.health.validate()?;
        self.kneelog.validate()?;
        self.detect.validate()?;
        self.realign.validate()?;
        self.seel.validate()?;
        self.joint_position.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        Params::default().validate().expect("defaults valid");
        Params::paper().validate().expect("paper valid");
    }

    #[test]
    fn toml_round_trip() {
        let mut p = Params::default();
        p.filter.r0_mps2 = 0.25;
        p.filter.nis_gate = Some(13.8);
        p.alignment.grid_step_deg = 3.0;
        p.health.window_s = 4.5;
        let s = p.to_toml_string().expect("serialise");
        let back = Params::from_toml_str(&s).expect("parse");
        assert_eq!(back, p);
        let s = Params::paper().to_toml_string().expect("serialise");
        assert_eq!(Params::from_toml_str(&s).expect("parse"), Params::paper());
    }

    #[test]
    fn partial_toml_takes_defaults() {
        let p = Params::from_toml_str("[filter]\nr0_mps2 = 0.3\n").expect("parse");
        assert_eq!(p.filter.r0_mps2, 0.3);
        assert_eq!(p.alignment, AlignmentParams::default());
        assert_eq!(Params::from_toml_str("").expect("empty"), Params::default());
    }

    #[test]
    fn operator_free_and_gyro_sections() {
        let p = Params::from_toml_str(
            "[detect]\nstatic_min_s = 3.0\n[realign]\nthreshold_tilt_deg = 4.0\n[seel]\nweight = 0.02\n",
        )
        .expect("parse");
        assert_eq!(p.detect.static_min_s, 3.0);
        assert_eq!(p.realign.threshold_tilt_deg, 4.0);
        assert_eq!(p.seel.weight, 0.02);
        for bad in [
            "[detect]\nstatic_max_s = 1.0\n",
            "[realign]\nconsecutive_blocks = 0\n",
            "[seel]\nweight = 1.5\n",
            "[detect]\nwindow_s = -1.0\n",
        ] {
            assert!(
                matches!(Params::from_toml_str(bad), Err(ParamsError::Invalid { .. })),
                "{bad}"
            );
        }
    }

    #[test]
    fn unknown_keys_rejected() {
        assert!(matches!(
            Params::from_toml_str("[filter]\nr0 = 0.3\n"),
            Err(ParamsError::Toml(_))
        ));
        assert!(matches!(
            Params::from_toml_str("bogus = 1\n"),
            Err(ParamsError::Toml(_))
        ));
        assert!(matches!(
            Params::from_toml_str("[filter]\nr0_mps2 = -1.0\n"),
            Err(ParamsError::Invalid {
                field: "filter.r0_mps2",
                ..
            })
        ));
    }
}
