//! Hinge-model kinematics in the frames of docs/fusion.md ("Frames and signs"): world z up,
//! x forward, y left; segment x proximal, z the knee axis (left), y forward; the shank frame
//! is the thigh frame rotated by +theta about z.

use glam::{DMat3, DQuat, DVec3};

/// Rotation from a segment frame standing upright to world: x_i = z_W, y_i = x_W, z_i = y_W.
pub fn upright_segment_to_world() -> DMat3 {
    DMat3::from_cols(DVec3::Z, DVec3::X, DVec3::Y)
}

/// Segment-to-world rotation of a segment inclined by `phi` (rad) about its knee axis:
/// `R0 Rz(phi)`. Positive `phi` tilts the segment's proximal axis forward.
pub fn inclined_segment_to_world(phi: f64) -> DQuat {
    DQuat::from_mat3(&upright_segment_to_world()) * DQuat::from_rotation_z(phi)
}

/// Inclination `phi` (rad) of a segment from a quasi-static specific force in its frame:
/// the sensor reads world up, `R^T z_W = (cos phi, -sin phi, 0)`, so `phi = atan2(-y, x)`.
pub fn inclination_from_specific_force(eta_seg: DVec3) -> Option<f64> {
    if !eta_seg.is_finite() || eta_seg.x.hypot(eta_seg.y) < 1e-6 {
        return None;
    }
    Some((-eta_seg.y).atan2(eta_seg.x))
}

/// Orientation of the shank frame in the thigh frame for flexion `theta_deg`: `Rz(+theta)`
/// (the transpose of the paper's R21, which maps coordinates from thigh to shank).
pub fn shank_in_thigh(theta_deg: f64) -> DQuat {
    DQuat::from_rotation_z(theta_deg.to_radians())
}

/// A row-major 3x3 matrix as a glam matrix (glam stores columns).
pub fn mat_from_row_major(m: &[f64; 9]) -> DMat3 {
    DMat3::from_cols_array(m).transpose()
}

/// A (w, x, y, z) quaternion as glam's, normalised; `None` when degenerate.
pub fn quat_from_wxyz(q: &[f64]) -> Option<DQuat> {
    let [w, x, y, z] = <[f64; 4]>::try_from(q).ok()?;
    let q = DQuat::from_xyzw(x, y, z, w);
    let n = q.length();
    (n.is_finite() && n > 1e-9).then(|| q / n)
}

/// True when `m` is a rotation (orthonormal, det +1) to within `tol`.
pub fn is_rotation(m: &DMat3, tol: f64) -> bool {
    let e = (*m * m.transpose() - DMat3::IDENTITY).to_cols_array();
    m.is_finite() && e.iter().all(|v| v.abs() < tol) && (m.determinant() - 1.0).abs() < tol
}

/// Moving average over `half` samples either side, so the accelerometer inclination of the
/// 3D model does not jitter with sensor noise (edges use the samples they have).
pub fn smooth(values: &[f64], half: usize) -> Vec<f64> {
    let n = values.len();
    let mut prefix = Vec::with_capacity(n + 1);
    prefix.push(0.0);
    for v in values {
        prefix.push(prefix[prefix.len() - 1] + v);
    }
    (0..n)
        .map(|i| {
            let a = i.saturating_sub(half);
            let b = (i + half + 1).min(n);
            (prefix[b] - prefix[a]) / (b - a) as f64
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const G: f64 = 9.81;

    #[test]
    fn standing_segment_reads_plus_g_on_x() {
        // A standing, aligned accelerometer reads (+9.81, 0, 0) (docs/fusion.md).
        let r = DMat3::from_quat(inclined_segment_to_world(0.0));
        let eta = r.transpose() * DVec3::new(0.0, 0.0, G);
        assert!((eta - DVec3::new(G, 0.0, 0.0)).length() < 1e-12);
        assert_eq!(inclination_from_specific_force(eta), Some(0.0));
    }

    #[test]
    fn inclination_round_trips() {
        for deg in [-80.0_f64, -30.0, 0.0, 15.0, 60.0, 100.0] {
            let phi = deg.to_radians();
            let r = DMat3::from_quat(inclined_segment_to_world(phi));
            let eta = r.transpose() * DVec3::new(0.0, 0.0, G);
            let back = inclination_from_specific_force(eta).unwrap();
            assert!((back - phi).abs() < 1e-9, "{deg}: {back}");
        }
        assert_eq!(
            inclination_from_specific_force(DVec3::new(0.0, 0.0, G)),
            None
        );
        assert_eq!(inclination_from_specific_force(DVec3::NAN), None);
    }

    #[test]
    fn flexion_tilts_shank_forward() {
        // Thigh upright, knee flexed 90 degrees: the shank's proximal axis x_2 points forward
        // (the foot goes back), its knee axis stays left.
        let thigh = inclined_segment_to_world(0.0);
        let shank = thigh * shank_in_thigh(90.0);
        let x2 = shank * DVec3::X;
        assert!((x2 - DVec3::X).length() < 1e-12, "{x2}");
        assert!((shank * DVec3::Z - DVec3::Y).length() < 1e-12);
    }

    #[test]
    fn shank_rotation_is_transpose_of_r21() {
        // v_2 = R21 v_1 with R21 = [[c, s, 0], [-s, c, 0], [0, 0, 1]] (paper Eq. 24).
        let t = 0.7_f64;
        let r21 =
            mat_from_row_major(&[t.cos(), t.sin(), 0.0, -t.sin(), t.cos(), 0.0, 0.0, 0.0, 1.0]);
        let r12 = DMat3::from_quat(shank_in_thigh(t.to_degrees()));
        let e = (r12 - r21.transpose()).to_cols_array();
        assert!(e.iter().all(|v| v.abs() < 1e-12));
    }

    #[test]
    fn relative_inclination_is_flexion() {
        // phi_2 = phi_1 + theta: the accelerometer-only knee angle the 3D model uses.
        let (phi1, theta) = (0.3_f64, 1.1_f64);
        let r2 =
            DMat3::from_quat(inclined_segment_to_world(phi1) * shank_in_thigh(theta.to_degrees()));
        let eta2 = r2.transpose() * DVec3::new(0.0, 0.0, G);
        let phi2 = inclination_from_specific_force(eta2).unwrap();
        assert!((phi2 - phi1 - theta).abs() < 1e-9);
    }

    #[test]
    fn row_major_and_rotation_check() {
        let m = mat_from_row_major(&[0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(m * DVec3::X, DVec3::Y);
        assert!(is_rotation(&m, 1e-9));
        assert!(!is_rotation(&(m * 2.0), 1e-3));
        assert!(quat_from_wxyz(&[0.0, 0.0, 0.0, 0.0]).is_none());
        let q = quat_from_wxyz(&[2.0, 0.0, 0.0, 0.0]).unwrap();
        assert!((q.length() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn smoothing_averages_neighbours() {
        assert_eq!(smooth(&[0.0, 3.0, 0.0, 3.0], 1), vec![1.5, 1.0, 2.0, 1.5]);
        assert!(smooth(&[], 2).is_empty());
    }
}
