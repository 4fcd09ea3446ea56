//! Hinge kinematics and the sensor-to-segment rotations of the alignment (paper Eq. 5, 6, 24).
//!
//! All angles here are radians. See docs/fusion.md, "Frames and signs", for the convention and
//! "Discrepancies with the paper" for why `rx` and the static step differ from the printed
//! equations.

use nalgebra::{Matrix3, Vector3};

/// Thigh-to-shank coordinate map `v_2 = R21(theta) v_1` of paper Eq. 24 (theta in radians).
pub fn r21(theta_rad: f64) -> Matrix3<f64> {
    let (s, c) = theta_rad.sin_cos();
    Matrix3::new(c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0)
}

/// Derivative `dR21/dtheta` (per radian), used by the filter's observation matrix.
pub fn dr21_dtheta(theta_rad: f64) -> Matrix3<f64> {
    let (s, c) = theta_rad.sin_cos();
    Matrix3::new(-s, c, 0.0, -c, -s, 0.0, 0.0, 0.0, 0.0)
}

/// Rotation about the segment x axis used in Eq. 6, `[[1,0,0],[0,c,s],[0,-s,c]]`.
///
/// The paper prints a z-rotation pattern here; a rotation about x needs the pattern in the
/// y-z block (same sign layout as R21, so `rx(a)` is a coordinate change by `+a` about x).
pub fn rx(alpha_rad: f64) -> Matrix3<f64> {
    let (s, c) = alpha_rad.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, s, 0.0, -s, c)
}

/// Derivative `d rx / d alpha` (per radian).
pub fn drx_dalpha(alpha_rad: f64) -> Matrix3<f64> {
    let (s, c) = alpha_rad.sin_cos();
    Matrix3::new(0.0, 0.0, 0.0, 0.0, -s, c, 0.0, -c, -s)
}

/// Static-step rotation `R_s(beta, gamma) = Rz(gamma) Ry(beta)` (active rotations), Eq. 5
/// with the axes relabelled so that gravity is brought onto +x.
///
/// `Ry(b) = [[cb,0,sb],[0,1,0],[-sb,0,cb]]`, `Rz(g) = [[cg,-sg,0],[sg,cg,0],[0,0,1]]`.
pub fn rs(beta_rad: f64, gamma_rad: f64) -> Matrix3<f64> {
    let (sb, cb) = beta_rad.sin_cos();
    let (sg, cg) = gamma_rad.sin_cos();
    let ry = Matrix3::new(cb, 0.0, sb, 0.0, 1.0, 0.0, -sb, 0.0, cb);
    let rz = Matrix3::new(cg, -sg, 0.0, sg, cg, 0.0, 0.0, 0.0, 1.0);
    rz * ry
}

/// Eq. 5 (relabelled): `(beta, gamma)` in radians such that `rs(beta, gamma) eta = |eta| e_x`.
///
/// `beta = atan2(eta_z, eta_x)` (kills z by a rotation about y), then
/// `gamma = atan(-eta_y / sqrt(eta_x^2 + eta_z^2))` (kills y by a rotation about z).
/// Well conditioned while the sensor's gravity reading is not along its y axis.
pub fn static_angles(eta: &Vector3<f64>) -> (f64, f64) {
    let beta = eta.z.atan2(eta.x);
    let h = (eta.x * eta.x + eta.z * eta.z).sqrt();
    let gamma = (-eta.y).atan2(h);
    (beta, gamma)
}

/// Full sensor-to-segment rotation `R_i = Rx(alpha) R_s(beta, gamma)` (radians).
pub fn sensor_to_segment(alpha_rad: f64, beta_rad: f64, gamma_rad: f64) -> Matrix3<f64> {
    rx(alpha_rad) * rs(beta_rad, gamma_rad)
}

/// Inverse of [`sensor_to_segment`]: `(alpha, beta, gamma)` in radians, with
/// alpha, beta in (-pi, pi] and gamma in [-pi/2, pi/2].
///
/// The sensor-frame direction that `R` maps onto the segment x axis is `R^T e_x`; the static
/// step applied to it gives beta, gamma, and the rest `R R_s^T` is a rotation about x.
pub fn decompose(r: &Matrix3<f64>) -> (f64, f64, f64) {
    let u = r.transpose() * Vector3::x();
    let (beta, gamma) = static_angles(&u);
    let m = r * rs(beta, gamma).transpose();
    let alpha = m[(1, 2)].atan2(m[(1, 1)]);
    (alpha, beta, gamma)
}

/// Rotation matrix of a unit quaternion `[w, x, y, z]` (normalised here; `None` when the
/// norm is zero or not finite). Maps sensor to world for the reference IMUs.
pub fn quat_to_matrix(q: &[f64; 4]) -> Option<Matrix3<f64>> {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if !n.is_finite() || n < 1e-9 {
        return None;
    }
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    Some(Matrix3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assert_rotation(m: &Matrix3<f64>) {
        let e = m * m.transpose() - Matrix3::identity();
        assert!(e.norm() < 1e-12, "not orthonormal: {m}");
        assert!((m.determinant() - 1.0).abs() < 1e-12, "det != 1: {m}");
    }

    #[test]
    fn matrices_are_rotations() {
        for k in -20..=20 {
            let a = k as f64 * 0.37;
            assert_rotation(&r21(a));
            assert_rotation(&rx(a));
            assert_rotation(&rs(a, 0.5 * a.sin()));
        }
    }

    #[test]
    fn r21_convention_shank_tilts_forward() {
        let th = 30f64.to_radians();
        // The shank axes in thigh coordinates are the rows of R21.
        let x2_in_1 = r21(th).transpose() * Vector3::x();
        assert!(
            x2_in_1.y > 0.4,
            "x2 must tilt towards +y1 (forward): {x2_in_1}"
        );
        // Static hinge, upright thigh: shank reads gravity rotated into -y_2.
        let eta1 = Vector3::new(9.81, 0.0, 0.0);
        let eta2 = r21(th) * eta1;
        assert!((eta2.x - 9.81 * th.cos()).abs() < 1e-12);
        assert!((eta2.y + 9.81 * th.sin()).abs() < 1e-12);
    }

    #[test]
    fn rx_rotates_about_x() {
        let m = rx(0.7);
        assert!((m * Vector3::x() - Vector3::x()).norm() < 1e-15);
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let h = 1e-6;
        for k in -6..=6 {
            let a = k as f64 * 0.5;
            let fd = (r21(a + h) - r21(a - h)) / (2.0 * h);
            assert!((fd - dr21_dtheta(a)).norm() < 1e-8);
            let fd = (rx(a + h) - rx(a - h)) / (2.0 * h);
            assert!((fd - drx_dalpha(a)).norm() < 1e-8);
        }
    }

    #[test]
    fn static_step_brings_gravity_onto_x() {
        for v in [
            Vector3::new(9.0, 1.0, -2.0),
            Vector3::new(8.0, -3.0, 4.0),
            Vector3::new(-1.0, 2.0, 9.5),
            Vector3::new(0.3, 0.2, -9.7),
        ] {
            let (b, g) = static_angles(&v);
            let out = rs(b, g) * v;
            assert!((out - Vector3::x() * v.norm()).norm() < 1e-12, "{out}");
        }
    }

    #[test]
    fn decompose_inverts_sensor_to_segment() {
        for (a, b, g) in [(0.3, -0.2, 0.1), (-2.9, 1.0, -1.2), (1.5, 3.0, 0.4)] {
            let r = sensor_to_segment(a, b, g);
            let (a2, b2, g2) = decompose(&r);
            assert!((sensor_to_segment(a2, b2, g2) - r).norm() < 1e-12);
            assert!((a - a2).abs() < 1e-12 && (b - b2).abs() < 1e-12 && (g - g2).abs() < 1e-12);
        }
    }

    #[test]
    fn quaternion_matrix_is_rotation() {
        let m = quat_to_matrix(&[0.9, 0.1, -0.3, 0.2]).expect("finite");
        assert_rotation(&m);
        // 90 degrees about z maps x to y.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let m = quat_to_matrix(&[h, 0.0, 0.0, h]).expect("finite");
        assert!((m * Vector3::x() - Vector3::y()).norm() < 1e-12);
        assert!(quat_to_matrix(&[0.0; 4]).is_none());
        assert!(quat_to_matrix(&[f64::NAN, 0.0, 0.0, 1.0]).is_none());
    }
}
