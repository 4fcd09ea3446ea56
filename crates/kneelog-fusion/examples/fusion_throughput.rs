//! Measures the per-frame cost of `Fuser::push` on a synthetic stream (run with --release).

use std::time::Instant;

use kneelog_fusion::hinge::r21;
use kneelog_fusion::{AlignmentResult, Fuser, Params, SensorFrame, TwoPointCalibration};
use nalgebra::{Matrix3, Vector3};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let n: u64 = 2_000_000;
    let align = AlignmentResult::from_rotations(Matrix3::identity(), Matrix3::identity());
    let cal = TwoPointCalibration {
        theta1_deg: 0.0,
        delta_r1: 15.0,
        theta2_deg: 90.0,
        delta_r2: 195.0,
    };
    let mut fuser = Fuser::new(
        &align,
        &cal,
        &Params::default(),
        Some((Matrix3::identity(), Matrix3::identity())),
    )?;
    let up = Vector3::new(9.81, 0.0, 0.0);
    let mut checksum = 0.0;
    let start = Instant::now();
    for k in 0..n {
        let t = k as f64 * 0.01;
        let th = 45.0 * (1.0 - (t * 1.2566).cos());
        let e2 = r21(th.to_radians()) * up;
        let f = SensorFrame {
            t_ns: k * 10_000_000,
            delta_r: 2.0 * th + 15.0,
            acc_thigh: Some([up.x, up.y, up.z]),
            acc_shank: Some([e2.x, e2.y, e2.z]),
            q_thigh: Some([1.0, 0.0, 0.0, 0.0]),
            q_shank: Some([1.0, 0.0, 0.0, 0.0]),
        };
        let o = fuser.push(&f);
        checksum += o.theta_hy_deg.unwrap_or(0.0);
    }
    let dt = start.elapsed().as_secs_f64();
    println!(
        "{n} frames in {dt:.3} s: {:.0} ns/frame ({:.1} M frames/s); checksum {checksum:.3}",
        dt * 1e9 / n as f64,
        n as f64 / dt / 1e6
    );
    Ok(())
}
