//! Textile goniometer model and its two-point calibration (paper Eq. 3-4).

use serde::{Deserialize, Serialize};

/// Why a two-point calibration could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// A calibration number is NaN or infinite.
    #[error(
        "goniometer calibration: {field} is not finite ({value}); re-run the two-point calibration"
    )]
    NonFinite {
        /// Which field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// Both calibration poses gave the same resistance difference, so the slope is undefined.
    #[error(
        "goniometer calibration: delta_r1 == delta_r2 ({delta_r}) at {theta1_deg} and {theta2_deg} deg; \
         the two poses must give different readings (check the goniometer is connected)"
    )]
    SameReading {
        /// The common reading.
        delta_r: f64,
        /// First pose angle, degrees.
        theta1_deg: f64,
        /// Second pose angle, degrees.
        theta2_deg: f64,
    },
    /// Both poses have the same angle, so the calibration carries no slope information.
    #[error(
        "goniometer calibration: theta1 == theta2 ({theta_deg} deg); use two different poses (e.g. 0 and 90 deg)"
    )]
    SameAngle {
        /// The common angle, degrees.
        theta_deg: f64,
    },
}

/// The two known poses of the goniometer calibration (Eq. 4): angles in degrees and the
/// resistance differences read there (ohm, or whatever unit the goniometer reports).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TwoPointCalibration {
    /// First pose angle, degrees (the paper uses 0).
    pub theta1_deg: f64,
    /// Reading at the first pose.
    pub delta_r1: f64,
    /// Second pose angle, degrees (the paper uses 90).
    pub theta2_deg: f64,
    /// Reading at the second pose.
    pub delta_r2: f64,
}

/// Linear goniometer coefficients of Eq. 3: `theta_deg = c1 * delta_r + c2`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Coefficients {
    /// Sensitivity coefficient, degrees per unit of delta_r.
    pub c1: f64,
    /// Offset coefficient, degrees.
    pub c2: f64,
}

impl Coefficients {
    /// Eq. 3: the angle in degrees for a reading `delta_r`.
    pub fn theta_deg(&self, delta_r: f64) -> f64 {
        self.c1 * delta_r + self.c2
    }
}

impl TwoPointCalibration {
    /// Eq. 4: the nominal coefficients `(c1_0, c2_0)`.
    pub fn coefficients(&self) -> Result<Coefficients, CalibrationError> {
        for (field, value) in [
            ("theta1_deg", self.theta1_deg),
            ("delta_r1", self.delta_r1),
            ("theta2_deg", self.theta2_deg),
            ("delta_r2", self.delta_r2),
        ] {
            if !value.is_finite() {
                return Err(CalibrationError::NonFinite { field, value });
            }
        }
        let den = self.delta_r1 - self.delta_r2;
        if den == 0.0 {
            return Err(CalibrationError::SameReading {
                delta_r: self.delta_r1,
                theta1_deg: self.theta1_deg,
                theta2_deg: self.theta2_deg,
            });
        }
        if self.theta1_deg == self.theta2_deg {
            return Err(CalibrationError::SameAngle {
                theta_deg: self.theta1_deg,
            });
        }
        let c1 = (self.theta1_deg - self.theta2_deg) / den;
        let c2 = (self.delta_r1 * self.theta2_deg - self.delta_r2 * self.theta1_deg) / den;
        if !c1.is_finite() || !c2.is_finite() {
            return Err(CalibrationError::NonFinite {
                field: "c1/c2 (overflow)",
                value: if c1.is_finite() { c2 } else { c1 },
            });
        }
        Ok(Coefficients { c1, c2 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq4_round_trip() {
        // Goniometer with sensitivity 1.7 ohm/deg and offset 12 ohm (Eq. 2).
        let (s, r0) = (1.7, 12.0);
        let cal = TwoPointCalibration {
            theta1_deg: 0.0,
            delta_r1: r0,
            theta2_deg: 90.0,
            delta_r2: s * 90.0 + r0,
        };
        let c = cal.coefficients().expect("valid");
        for th in [-10.0, 0.0, 33.3, 90.0, 120.0] {
            assert!((c.theta_deg(s * th + r0) - th).abs() < 1e-12);
        }
        assert!((c.c1 - 1.0 / s).abs() < 1e-15);
        assert!((c.c2 + r0 / s).abs() < 1e-12);
    }

    #[test]
    fn degenerate_calibrations_fail() {
        let cal = TwoPointCalibration {
            theta1_deg: 0.0,
            delta_r1: 5.0,
            theta2_deg: 90.0,
            delta_r2: 5.0,
        };
        assert!(matches!(
            cal.coefficients(),
            Err(CalibrationError::SameReading { .. })
        ));
        let cal = TwoPointCalibration {
            delta_r2: f64::NAN,
            ..cal
        };
        assert!(matches!(
            cal.coefficients(),
            Err(CalibrationError::NonFinite {
                field: "delta_r2",
                ..
            })
        ));
        let cal = TwoPointCalibration {
            theta1_deg: 90.0,
            delta_r1: 1.0,
            theta2_deg: 90.0,
            delta_r2: 2.0,
        };
        assert!(matches!(
            cal.coefficients(),
            Err(CalibrationError::SameAngle { .. })
        ));
    }
}
