//! All tunable numbers of the fusion, in one serde struct (read from a TOML string).
//!
//! The reasoning behind each default is in docs/fusion.md, "Parameters and defaults".

use serde::{Deserialize, Serialize};

/// Why a parameter set was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParamsError {
    /// The TOML text did not parse or had unknown keys / wrong types.
    #[error("fusion parameters: {0}")]
    Toml(String),
    /// A value is out of its allowed range.
    #[error("fusion parameters: {field} = {value} is invalid: {reason}")]
    Invalid {
        /// Dotted field path, e.g. `filter.r0_mps2`.
        field: &'static str,
        /// The rejected value.
        value: f64,
        /// What it must satisfy.
        reason: &'static str,
    },
}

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
    pub kneelog: crate::method::KneelogParams,
    /// Operator-free detection of static standing windows and flexion episodes.
    pub detect: crate::detect::DetectParams,
    /// Re-alignment after a sensor slip, driven by the health monitor.
    pub realign: crate::realign::RealignParams,
    /// Gyro baseline (Seel et al. 2014).
    pub seel: crate::seel::SeelParams,
}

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

/// Accelerometer alignment settings and failure thresholds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AlignmentParams {
    /// Fewest frames with an acceleration in the static window, per segment.
    pub min_static_frames: usize,
    /// Largest allowed accelerometer std in the static window (norm of per-axis std), m/s^2.
    pub max_static_std_mps2: f64,
    /// Largest allowed | |mean acceleration| - g | in the static window, m/s^2.
    pub max_static_gravity_deviation_mps2: f64,
    /// Fewest usable calibration-flexion frames.
    pub min_flexion_frames: usize,
    /// Smallest goniometer range (max - min of theta_g) over the flexions, degrees.
    pub min_flexion_range_deg: f64,
    /// Largest allowed RMS residual of Eq. 6 at the minimum, m/s^2.
    pub max_residual_rms_mps2: f64,
    /// Smallest mean |eta_xy| / |eta| over the flexion frames after alignment (dimensionless).
    pub min_xy_fraction: f64,
    /// Grid step of the global search over (-180, 180]^2, degrees.
    pub grid_step_deg: f64,
    /// Iteration cap of the local (damped Newton) refinement.
    pub refine_max_iter: usize,
    /// Noise floor used in the standard errors when the residual is smaller, m/s^2.
    pub noise_floor_mps2: f64,
    /// Largest allowed curvature-based standard error of alpha1 or alpha2, degrees (inf = off).
    pub max_alpha_sd_deg: f64,
    /// Minimum distance of the reported second local minimum from the best one, degrees.
    pub min_separation_deg: f64,
}

/// Alignment-health monitor settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HealthParams {
    /// Window length, seconds; one report per completed window.
    pub window_s: f64,
    /// A frame is quasi-static when d is below this, m/s^2.
    pub max_norm_difference_mps2: f64,
    /// ... and each | |eta_i| - g | is below this, m/s^2.
    pub max_gravity_deviation_mps2: f64,
    /// Fewest quasi-static frames for a window's figures to be reported.
    pub min_frames: u32,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            gravity_mps2: DEFAULT_GRAVITY_MPS2,
            filter: FilterParams::default(),
            alignment: AlignmentParams::default(),
            health: HealthParams::default(),
            kneelog: crate::method::KneelogParams::default(),
            detect: crate::detect::DetectParams::default(),
            realign: crate::realign::RealignParams::default(),
            seel: crate::seel::SeelParams::default(),
        }
    }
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

impl Default for AlignmentParams {
    fn default() -> Self {
        Self {
            min_static_frames: 50,
            max_static_std_mps2: 0.3,
            max_static_gravity_deviation_mps2: 1.0,
            min_flexion_frames: 100,
            min_flexion_range_deg: 30.0,
            max_residual_rms_mps2: 3.0,
            min_xy_fraction: 0.5,
            grid_step_deg: 2.0,
            refine_max_iter: 50,
            noise_floor_mps2: 0.1,
            max_alpha_sd_deg: 3.0,
            min_separation_deg: 20.0,
        }
    }
}

impl Default for HealthParams {
    fn default() -> Self {
        Self {
            window_s: 10.0,
            max_norm_difference_mps2: 0.5,
            max_gravity_deviation_mps2: 0.5,
            min_frames: 50,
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
        fn pos(field: &'static str, v: f64) -> Result<(), ParamsError> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ParamsError::Invalid {
                    field,
                    value: v,
                    reason: "must be finite and > 0",
                })
            }
        }
        fn nonneg(field: &'static str, v: f64) -> Result<(), ParamsError> {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(ParamsError::Invalid {
                    field,
                    value: v,
                    reason: "must be finite and >= 0",
                })
            }
        }
        let f = &self.filter;
        pos("gravity_mps2", self.gravity_mps2)?;
        nonneg("filter.p0_c1_rel", f.p0_c1_rel)?;
        nonneg("filter.p0_c2_deg", f.p0_c2_deg)?;
        nonneg("filter.q_c1_rel2_per_s", f.q_c1_rel2_per_s)?;
        nonneg("filter.q_c2_deg2_per_s", f.q_c2_deg2_per_s)?;
        pos("filter.r0_mps2", f.r0_mps2)?;
        nonneg("filter.adapt_k", f.adapt_k)?;
        pos(
            "filter.max_norm_difference_mps2",
            f.max_norm_difference_mps2,
        )?;
        pos(
            "filter.max_gravity_deviation_mps2",
            f.max_gravity_deviation_mps2,
        )?;
        if let Some(g) = f.nis_gate {
            pos("filter.nis_gate", g)?;
        }
        nonneg("filter.max_dt_s", f.max_dt_s)?;
        let a = &self.alignment;
        if a.min_static_frames == 0 {
            return Err(ParamsError::Invalid {
                field: "alignment.min_static_frames",
                value: 0.0,
                reason: "must be >= 1",
            });
        }
        if a.min_flexion_frames < 3 {
            return Err(ParamsError::Invalid {
                field: "alignment.min_flexion_frames",
                value: a.min_flexion_frames as f64,
                reason: "must be >= 3",
            });
        }
        pos("alignment.max_static_std_mps2", a.max_static_std_mps2)?;
        pos(
            "alignment.max_static_gravity_deviation_mps2",
            a.max_static_gravity_deviation_mps2,
        )?;
        nonneg("alignment.min_flexion_range_deg", a.min_flexion_range_deg)?;
        pos("alignment.max_residual_rms_mps2", a.max_residual_rms_mps2)?;
        nonneg("alignment.min_xy_fraction", a.min_xy_fraction)?;
        if !(a.grid_step_deg.is_finite() && a.grid_step_deg >= 0.1 && a.grid_step_deg <= 30.0) {
            return Err(ParamsError::Invalid {
                field: "alignment.grid_step_deg",
                value: a.grid_step_deg,
                reason: "must be in [0.1, 30]",
            });
        }
        pos("alignment.noise_floor_mps2", a.noise_floor_mps2)?;
        // inf is allowed here: it disables the check (an unidentifiable alpha then passes).
        if a.max_alpha_sd_deg.is_nan() || a.max_alpha_sd_deg <= 0.0 {
            return Err(ParamsError::Invalid {
                field: "alignment.max_alpha_sd_deg",
                value: a.max_alpha_sd_deg,
                reason: "must be > 0 (inf disables the check)",
            });
        }
        nonneg("alignment.min_separation_deg", a.min_separation_deg)?;
        let h = &self.health;
        pos("health.window_s", h.window_s)?;
        pos(
            "health.max_norm_difference_mps2",
            h.max_norm_difference_mps2,
        )?;
        pos(
            "health.max_gravity_deviation_mps2",
            h.max_gravity_deviation_mps2,
        )?;
        self.kneelog.validate()?;
        self.detect.validate()?;
        self.realign.validate()?;
        self.seel.validate()?;
        Ok(())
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
