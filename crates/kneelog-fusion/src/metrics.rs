//! Evaluation metrics: the misalignment map of Eq. 7 and the RMSE of Eq. 28-29.

use nalgebra::Matrix3;

/// Why a metric could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricError {
    /// The two series differ in length.
    #[error("rmse: series lengths differ ({a} vs {b})")]
    LengthMismatch {
        /// Length of the first series.
        a: usize,
        /// Length of the second series.
        b: usize,
    },
    /// There is nothing to average.
    #[error("rmse: empty series")]
    Empty,
    /// A value is NaN or infinite.
    #[error("rmse: non-finite value at index {index}")]
    NonFinite {
        /// First offending index.
        index: usize,
    },
}

/// Eq. 7: `mis_S(R) = ||R S^T - I||_2` with the spectral norm (largest singular value).
///
/// For exact rotations it equals `2 sin(phi/2)`, phi the angle between the two frames.
pub fn mis_s(r: &Matrix3<f64>, s: &Matrix3<f64>) -> f64 {
    let m = r * s.transpose() - Matrix3::identity();
    // Largest eigenvalue of the symmetric M^T M (3x3): avoids an iterative SVD.
    let ata = m.transpose() * m;
    let eig = ata.symmetric_eigenvalues();
    eig.iter().copied().fold(0.0f64, f64::max).max(0.0).sqrt()
}

/// Rotation angle in degrees that a misalignment value corresponds to (`2 asin(mis/2)`).
pub fn mis_s_to_deg(mis: f64) -> f64 {
    (2.0 * (mis / 2.0).clamp(-1.0, 1.0).asin()).to_degrees()
}

/// Ordinary root-mean-square error `sqrt(mean((a - b)^2))` (Eq. 28 without its misplaced 1/K).
pub fn rmse(a: &[f64], b: &[f64]) -> Result<f64, MetricError> {
    if a.len() != b.len() {
        return Err(MetricError::LengthMismatch {
            a: a.len(),
            b: b.len(),
        });
    }
    if a.is_empty() {
        return Err(MetricError::Empty);
    }
    let mut acc = 0.0;
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let e = x - y;
        if !e.is_finite() {
            return Err(MetricError::NonFinite { index: i });
        }
        acc += e * e;
    }
    Ok((acc / a.len() as f64).sqrt())
}

/// Eq. 29: the mean of per-subject RMSEs of one trial.
pub fn mean_rmse(per_subject: &[f64]) -> Result<f64, MetricError> {
    if per_subject.is_empty() {
        return Err(MetricError::Empty);
    }
    if let Some(index) = per_subject.iter().position(|v| !v.is_finite()) {
        return Err(MetricError::NonFinite { index });
    }
    Ok(per_subject.iter().sum::<f64>() / per_subject.len() as f64)
}

/// Streaming RMSE accumulator for long sessions (no series held in memory).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RmseAccumulator {
    sum_sq: f64,
    n: u64,
}

impl RmseAccumulator {
    /// Adds one pair; non-finite pairs are ignored and reported by returning false.
    pub fn push(&mut self, a: f64, b: f64) -> bool {
        let e = a - b;
        if !e.is_finite() {
            return false;
        }
        self.sum_sq += e * e;
        self.n += 1;
        true
    }
    /// Number of pairs accumulated.
    pub fn count(&self) -> u64 {
        self.n
    }
    /// The RMSE so far, `None` before the first pair.
    pub fn rmse(&self) -> Option<f64> {
        (self.n > 0).then(|| (self.sum_sq / self.n as f64).sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn paper_s() -> Matrix3<f64> {
        Matrix3::new(
            0.9770, 0.0313, -0.2108, -0.0221, 0.9987, 0.0462, 0.2120, -0.0405, 0.9764,
        )
    }
    fn paper_r() -> Matrix3<f64> {
        Matrix3::new(
            0.9766, 0.0356, -0.2120, -0.0224, 0.9977, 0.0645, 0.2138, -0.0583, 0.9751,
        )
    }

    #[test]
    fn paper_numbers_eq10_eq11() {
        // The paper prints 0.214 and 0.016; its own 4-decimal matrices give 0.219 and 0.018
        // with the spectral norm (see docs/fusion.md).
        let m10 = mis_s(&Matrix3::identity(), &paper_s());
        let m11 = mis_s(&paper_r(), &paper_s());
        assert!((m10 - 0.219).abs() < 5e-4, "mis_S(I) = {m10}");
        assert!((m11 - 0.018).abs() < 5e-4, "mis_S(R) = {m11}");
    }

    #[test]
    fn rmse_basic_and_errors() {
        let v = rmse(&[1.0, 2.0, 3.0], &[1.0, 0.0, 6.0]).expect("ok");
        assert!((v - (13.0f64 / 3.0).sqrt()).abs() < 1e-15);
        assert_eq!(rmse(&[], &[]), Err(MetricError::Empty));
        assert!(matches!(
            rmse(&[1.0], &[1.0, 2.0]),
            Err(MetricError::LengthMismatch { .. })
        ));
        assert_eq!(
            rmse(&[1.0, f64::NAN], &[1.0, 2.0]),
            Err(MetricError::NonFinite { index: 1 })
        );
        let mut acc = RmseAccumulator::default();
        for (a, b) in [(1.0, 1.0), (2.0, 0.0), (3.0, 6.0)] {
            acc.push(a, b);
        }
        assert!((acc.rmse().expect("some") - v).abs() < 1e-15);
        assert!((mean_rmse(&[1.0, 2.0, 6.0]).expect("ok") - 3.0).abs() < 1e-15);
    }

    fn axis_angle(axis: [f64; 3], angle: f64) -> Matrix3<f64> {
        let v = nalgebra::Vector3::from(axis);
        let u = nalgebra::Unit::new_normalize(v);
        *nalgebra::Rotation3::from_axis_angle(&u, angle).matrix()
    }

    proptest! {
        #[test]
        fn mis_s_is_two_sin_half_angle(
            ax in prop::array::uniform3(-1.0f64..1.0),
            bx in prop::array::uniform3(-1.0f64..1.0),
            phi in 0.0f64..3.1,
            psi in -3.1f64..3.1,
        ) {
            prop_assume!(ax.iter().map(|v| v * v).sum::<f64>() > 1e-3);
            prop_assume!(bx.iter().map(|v| v * v).sum::<f64>() > 1e-3);
            let s = axis_angle(bx, psi);
            let r = axis_angle(ax, phi) * s;
            let m = mis_s(&r, &s);
            prop_assert!((m - 2.0 * (phi / 2.0).sin()).abs() < 1e-9, "{} vs {}", m, phi);
            prop_assert!((mis_s_to_deg(m) - phi.to_degrees()).abs() < 1e-4);
        }
    }
}
