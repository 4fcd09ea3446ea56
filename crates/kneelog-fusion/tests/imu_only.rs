//! The IMU-only path on simulated sessions with the goniometer dropped: its angle against the
//! simulator's truth.

use kneelog_fusion::imu_only;
use kneelog_fusion::seel::SeelParams;
use kneelog_sim::{Protocol, SimConfig, Simulator};

use crate::simio;

/// RMSE of the IMU-only angle against the truth over one simulated session, degrees.
fn imu_only_rmse(protocol: Protocol, subject: u32) -> f64 {
    let sim = Simulator::new(SimConfig {
        protocol,
        subject,
        ..Default::default()
    })
    .expect("sim");
    let mut s = simio::run(sim);
    for f in &mut s.frames {
        f.delta_r = f64::NAN;
    }
    let (_, out) = imu_only::estimate(&s.frames, &SeelParams::default(), 9.81).expect("estimated");
    let e: Vec<f64> = out
        .iter()
        .zip(&s.truth)
        .filter_map(|(o, t)| o.theta_deg.map(|th| th - t))
        .collect();
    assert!(
        e.len() * 10 > s.frames.len() * 9,
        "angles in {} of {} frames",
        e.len(),
        s.frames.len()
    );
    (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt()
}

#[test]
fn imu_only_angle_of_simulated_sessions_without_goniometer_follows_the_truth() {
    let mut all = Vec::new();
    for subject in 1..=3 {
        let r = imu_only_rmse(Protocol::Tognetti2015, subject);
        println!("tognetti2015 subject {subject}: IMU-only RMSE {r:.2} deg");
        all.push(r);
    }
    let mean = all.iter().sum::<f64>() / all.len() as f64;
    println!("mean IMU-only RMSE {mean:.2} deg");
    // A wrong sign, pairing or zero pose is tens of degrees off.
    assert!(all.iter().all(|r| *r < 10.0), "{all:?}");
}
