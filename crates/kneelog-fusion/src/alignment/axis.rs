//! The flexion-step angles from the gyros' joint axes (Seel et al. 2014) instead of Eq. 6:
//! the segment z axis is the knee axis, so once the static step has put gravity on x, the
//! rotation about x that brings the identified axis `j*_i = R_s,i j_i` onto +z is
//! `alpha_i = atan2(-j*_i,y, j*_i,z)` (no calibration flexions needed).

use nalgebra::{Matrix2, Matrix3, Matrix4, Vector2, Vector3, Vector4};

use crate::frame::SensorFrame;
use crate::goniometer::Coefficients;
use crate::seel::{
    IdentifySample, JointAxes, SeelError, SeelParams, identify_joint_axes, residual_gradient,
    spherical_axis,
};

/// Joint axes and the covariance of their spherical coordinates `(phi1, theta1, phi2,
/// theta2)` (Gauss-Newton: `rms^2 (J^T J)^-1` at the solution).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisEstimate {
    /// The axes.
    pub axes: JointAxes,
    /// Covariance of the spherical coordinates, rad^2 (infinite where singular).
    pub cov: Matrix4<f64>,
}

/// Spherical coordinates `(phi, theta)` of a unit vector (inverse of `spherical_axis`).
fn spherical(j: &[f64; 3]) -> (f64, f64) {
    (j[2].clamp(-1.0, 1.0).asin(), j[1].atan2(j[0]))
}

/// Standard errors (degrees) of the axis alphas of [`alpha_from_axis`] for both segments,
/// propagated from the axes' covariance.
pub fn axis_alpha_sds(rs1: &Matrix3<f64>, rs2: &Matrix3<f64>, est: &AxisEstimate) -> [f64; 2] {
    let mut out = [f64::INFINITY; 2];
    for (i, (rs, j)) in [(rs1, &est.axes.j1), (rs2, &est.axes.j2)]
        .into_iter()
        .enumerate()
    {
        let (phi, theta) = spherical(j);
        let at = |p: f64, t: f64| {
            let v = spherical_axis(p, t);
            alpha_from_axis(rs, &[v.x, v.y, v.z]).0
        };
        let h = 1e-6;
        let wrap = |d: f64| {
            (d + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
        };
        let g = Vector2::new(
            wrap(at(phi + h, theta) - at(phi - h, theta)) / (2.0 * h),
            wrap(at(phi, theta + h) - at(phi, theta - h)) / (2.0 * h),
        );
        let c: Matrix2<f64> = est.cov.fixed_view::<2, 2>(2 * i, 2 * i).into();
        let var = g.dot(&(c * g));
        if var.is_finite() && var >= 0.0 {
            out[i] = var.sqrt().to_degrees();
        }
    }
    out
}

/// `alpha` (radians) that turns the axis `j` (sensor frame) onto +z after the static-step
/// rotation `rs`, and the axis' component left along x (sin of its angle to the y-z plane).
pub fn alpha_from_axis(rs: &Matrix3<f64>, j: &[f64; 3]) -> (f64, f64) {
    let js = rs * Vector3::from(*j);
    let n = js.norm();
    if !(n > 0.0 && n.is_finite()) {
        return (f64::NAN, f64::NAN);
    }
    ((-js.y).atan2(js.z), js.x / n)
}

/// Joint axes identified from the moving frames of `frames` with both gyros (rate above
/// `seel.min_rate_rad_s` on either, evenly thinned to `seel.max_identify_frames`).
pub fn axes_from_frames(
    frames: &[SensorFrame],
    nominal: &Coefficients,
    seel: &SeelParams,
) -> Result<AxisEstimate, SeelError> {
    let fin = |v: Option<[f64; 3]>| v.filter(|v| v.iter().all(|x| x.is_finite()));
    let moving: Vec<IdentifySample> = frames
        .iter()
        .filter_map(|f| {
            let (g1, g2) = (fin(f.gyro_thigh)?, fin(f.gyro_shank)?);
            let rate = Vector3::from(g1).norm().max(Vector3::from(g2).norm());
            (rate > seel.min_rate_rad_s).then(|| IdentifySample {
                t_ns: f.t_ns,
                g1,
                g2,
                theta_g_deg: f.delta_r.is_finite().then(|| nominal.theta_deg(f.delta_r)),
            })
        })
        .collect();
    // Thinning keeps consecutive pairs for the sign check: take runs, not single frames.
    let cap = seel.max_identify_frames.max(20);
    let picked: Vec<IdentifySample> = if moving.len() <= cap {
        moving
    } else {
        let run = RUN;
        let runs = cap / run;
        let stride = moving.len() / runs.max(1);
        (0..runs)
            .flat_map(|r| moving.iter().skip(r * stride).take(run).copied())
            .collect()
    };
    let axes = identify_joint_axes(&picked, seel.max_iter)?;
    let (p1, t1) = spherical(&axes.j1);
    let (p2, t2) = spherical(&axes.j2);
    let x = [p1, t1, p2, t2];
    let mut jtj = Matrix4::zeros();
    for s in &picked {
        if let Some(r) = residual_gradient(&Vector3::from(s.g1), &Vector3::from(s.g2), &x) {
            let r = Vector4::from(r);
            jtj += r * r.transpose();
        }
    }
    // Neighbouring samples are correlated: count each run of frames once.
    let sigma2 = axes.rms_rad_s * axes.rms_rad_s * RUN as f64;
    let cov = jtj
        .try_inverse()
        .map_or(Matrix4::from_element(f64::INFINITY), |inv| inv * sigma2);
    Ok(AxisEstimate { axes, cov })
}

/// Consecutive moving frames kept together when thinning (the sign check needs pairs).
const RUN: usize = 10;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hinge::{rs, rx, static_angles};

    #[test]
    fn the_axis_alpha_undoes_a_rotation_about_x() {
        for alpha in [-2.8, -0.7, 0.0, 0.4, 1.9] {
            for (b, g) in [(0.3, -0.2), (-1.0, 0.5)] {
                // Truth: R = rx(alpha) rs(b, g); the knee axis is R^T e_z.
                let r = rx(alpha) * rs(b, g);
                let j = r.transpose() * Vector3::z();
                let gravity = r.transpose() * Vector3::x();
                let (bb, gg) = static_angles(&gravity);
                let (a, off) = alpha_from_axis(&rs(bb, gg), &[j.x, j.y, j.z]);
                let d = (a - alpha + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                    - std::f64::consts::PI;
                assert!(d.abs() < 1e-9 && off.abs() < 1e-9, "{alpha}: {a} {off}");
            }
        }
    }
}
