//! Measures the per-frame cost of `Fuser::push` on a synthetic stream (run with --release),
//! then the same with gyros (the Seel baseline running) plus the calibration-window detector.

use std::time::Instant;

use kneelog_fusion::hinge::r21;
use kneelog_fusion::{AlignmentResult, Detector, Fuser, Params, SensorFrame, TwoPointCalibration};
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
            gyro_thigh: None,
            gyro_shank: None,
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

    let params = Params::default();
    let mut fuser = Fuser::new(&align, &cal, &params, None)?;
    let mut det = Detector::new(
        &params.detect,
        params.gravity_mps2,
        cal.coefficients()?,
        Some((Matrix3::identity(), Matrix3::identity())),
    )?;
    let mut windows = Vec::new();
    let (mut n_windows, mut checksum) = (0usize, 0.0);
    let start = Instant::now();
    for k in 0..n {
        let t = k as f64 * 0.01;
        // Flexions with pauses (so both kinds of window occur), thigh swaying.
        let th = if (t % 60.0) < 30.0 {
            45.0 * (1.0 - (t * 1.2566).cos())
        } else {
            0.0
        };
        let rate = if (t % 60.0) < 30.0 {
            (45.0 * 1.2566 * (t * 1.2566).sin()).to_radians()
        } else {
            0.0
        };
        let e2 = r21(th.to_radians()) * up;
        let g1 = [
            0.05 * (0.7 * t).sin(),
            0.04 * (0.3 * t).cos(),
            0.3 * (0.5 * t).sin(),
        ];
        let f = SensorFrame {
            t_ns: k * 10_000_000,
            delta_r: 2.0 * th + 15.0,
            acc_thigh: Some([up.x, up.y, up.z]),
            acc_shank: Some([e2.x, e2.y, e2.z]),
            q_thigh: None,
            q_shank: None,
            gyro_thigh: Some(g1),
            gyro_shank: Some([g1[0], g1[1], g1[2] + rate]),
        };
        let o = fuser.push(&f);
        windows.clear();
        det.push(&f, &mut windows);
        n_windows += windows.len();
        checksum += o.theta_gyro_deg.unwrap_or(0.0);
    }
    let dt = start.elapsed().as_secs_f64();
    println!(
        "with gyros + detector: {n} frames in {dt:.3} s: {:.0} ns/frame; {n_windows} windows; checksum {checksum:.3}",
        dt * 1e9 / n as f64,
    );
    Ok(())
}
