//! The comparison angles: goniometer only (theta_g), accelerometers only (theta_acc) and the
//! reference IMUs (theta_r). All in degrees.

use nalgebra::{Matrix3, Vector3};

use crate::goniometer::Coefficients;
use crate::hinge::quat_to_matrix;

/// theta_g: the goniometer with the nominal calibration only (Eq. 3 with c1_0, c2_0).
pub fn theta_g_deg(nominal: &Coefficients, delta_r: f64) -> f64 {
    nominal.theta_deg(delta_r)
}

/// theta_acc: accelerometer-only angle from aligned accelerations, `phi1 - phi2` with
/// `phi_i = atan2(eta_i,y, eta_i,x)`, i.e. `atan2((eta2 x eta1).z, eta1_xy . eta2_xy)`.
///
/// `None` when either in-plane component vanishes (gravity along the knee axis).
pub fn theta_acc_deg(eta1: &Vector3<f64>, eta2: &Vector3<f64>) -> Option<f64> {
    let cross_z = eta2.x * eta1.y - eta2.y * eta1.x;
    let dot = eta1.x * eta2.x + eta1.y * eta2.y;
    if !(cross_z.is_finite() && dot.is_finite()) || (cross_z == 0.0 && dot == 0.0) {
        return None;
    }
    Some(cross_z.atan2(dot).to_degrees())
}

/// Thigh-to-shank rotation from the reference IMUs: `(R(q2) S2^T)^T R(q1) S1^T`,
/// `q_i = [w, x, y, z]` sensor-to-world, `S_i` sensor-to-segment.
pub fn reference_r21(
    q1: &[f64; 4],
    q2: &[f64; 4],
    s1: &Matrix3<f64>,
    s2: &Matrix3<f64>,
) -> Option<Matrix3<f64>> {
    let w1 = quat_to_matrix(q1)? * s1.transpose();
    let w2 = quat_to_matrix(q2)? * s2.transpose();
    Some(w2.transpose() * w1)
}

/// theta_r: the reference knee angle, `atan2(R21[0][1], R21[0][0])` of [`reference_r21`].
pub fn theta_r_deg(
    q1: &[f64; 4],
    q2: &[f64; 4],
    s1: &Matrix3<f64>,
    s2: &Matrix3<f64>,
) -> Option<f64> {
    let r = reference_r21(q1, q2, s1, s2)?;
    let v = r[(0, 1)].atan2(r[(0, 0)]).to_degrees();
    v.is_finite().then_some(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hinge::r21;
    use nalgebra::{Rotation3, UnitQuaternion};

    #[test]
    fn theta_acc_sign_matches_convention() {
        for th in [-30.0f64, 0.0, 10.0, 60.0, 110.0] {
            // Thigh pitched by 20 deg, arbitrary z leak: angle must still come out right.
            let eta1 = Vector3::new(
                9.81 * 20f64.to_radians().cos(),
                -9.81 * 20f64.to_radians().sin(),
                0.4,
            );
            let eta2 = r21(th.to_radians()) * eta1;
            let got = theta_acc_deg(&eta1, &eta2).expect("defined");
            assert!((got - th).abs() < 1e-9, "{got} vs {th}");
        }
        assert!(
            theta_acc_deg(&Vector3::new(0.0, 0.0, 9.8), &Vector3::new(0.0, 0.0, 9.8)).is_none()
        );
    }

    #[test]
    fn theta_r_recovers_hinge_angle() {
        // Standing thigh: segment axes x1 = up, y1 = forward, z1 = left in a z-up, x-forward world.
        let w1_seg = Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0);
        let s1 = *Rotation3::from_euler_angles(0.1, -0.2, 0.3).matrix();
        let s2 = *Rotation3::from_euler_angles(-0.3, 0.1, 0.05).matrix();
        for th in [0.0f64, 25.0, 80.0] {
            let w2_seg = w1_seg * r21(th.to_radians()).transpose();
            // Sensor-to-world = segment-to-world * sensor-to-segment.
            let q1 = UnitQuaternion::from_matrix(&(w1_seg * s1));
            let q2 = UnitQuaternion::from_matrix(&(w2_seg * s2));
            let q1a = [q1.w, q1.i, q1.j, q1.k];
            let q2a = [q2.w, q2.i, q2.j, q2.k];
            let got = theta_r_deg(&q1a, &q2a, &s1, &s2).expect("defined");
            assert!((got - th).abs() < 1e-9, "{got} vs {th}");
        }
    }
}
