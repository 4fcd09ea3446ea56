//! Gyro baseline (Seel et al. 2014) on the simulated tognetti2015 protocol, 5 subjects:
//! identified joint axes vs the true mountings' z axes, and RMSE of theta_gyro per trial.

use crate::simio;

use kneelog_fusion::baselines::theta_r_deg;
use kneelog_fusion::{SeelBaseline, SeelParams, SensorFrame};
use kneelog_sim::{Protocol, SimConfig, Simulator};
use nalgebra::{Matrix3, Vector3};

const TRIALS: [&str; 6] = [
    "trial:slow_flexion",
    "trial:fast_flexion",
    "trial:walking_1",
    "trial:walking_2",
    "trial:walking_3",
    "trial:walking_4",
];

fn mean3(frames: &[SensorFrame], thigh: bool) -> [f64; 3] {
    let mut m = Vector3::zeros();
    for f in frames {
        m += Vector3::from(if thigh { f.acc_thigh } else { f.acc_shank }.expect("acc"));
    }
    m /= frames.len() as f64;
    [m.x, m.y, m.z]
}

struct SubjectResult {
    axis_err_deg: [f64; 2],
    rmse_truth: [f64; 6],
    rmse_ref: [f64; 6],
}

fn subject(n: u32, weight: f64) -> SubjectResult {
    let sim = Simulator::new(SimConfig {
        protocol: Protocol::Tognetti2015,
        subject: n,
        ..Default::default()
    })
    .expect("sim");
    let s_ref = sim.subject().reference_s;
    let m3 = |a: &[[f64; 3]; 3]| Matrix3::from_fn(|i, j| a[i][j]);
    let (s1, s2) = (m3(&s_ref[0]), m3(&s_ref[1]));
    let (c1, c2) = sim.nominal_calibration();
    let s = simio::run(sim);
    let stat = s.frames_in(s.interval("static_stand").expect("static"));
    let (u1, u2) = (mean3(&stat, true), mean3(&stat, false));
    let params = SeelParams {
        weight,
        ..SeelParams::default()
    };
    // Pass 1: stream until the axes are identified on the first minute of motion.
    let mut b = SeelBaseline::new(&params, 9.81, u1, u2).expect("params");
    for f in &s.frames {
        b.push(f, Some(c1 * f.delta_r + c2));
        if b.axes().is_some() {
            break;
        }
    }
    let axes = *b.axes().expect("identified");
    let t1 = s.thigh_mount.transpose() * Vector3::z();
    let t2 = s.shank_mount.transpose() * Vector3::z();
    let axis_err_deg = [
        Vector3::from(axes.j1).angle(&t1).to_degrees(),
        Vector3::from(axes.j2).angle(&t2).to_degrees(),
    ];
    // Pass 2: the angle from the session start with those axes.
    let mut b = SeelBaseline::with_axes(&params, 9.81, u1, u2, axes).expect("axes");
    let mut acc = [[0.0f64; 4]; 6];
    let ivs: Vec<(u64, u64)> = TRIALS
        .iter()
        .map(|t| s.interval(t).expect("trial"))
        .collect();
    for (f, truth) in s.frames.iter().zip(&s.truth) {
        let o = b.push(f, Some(c1 * f.delta_r + c2));
        let Some(th) = o.theta_gyro_deg else { continue };
        let Some(i) = ivs.iter().position(|&(a, e)| f.t_ns >= a && f.t_ns < e) else {
            continue;
        };
        acc[i][0] += (th - truth).powi(2);
        acc[i][1] += 1.0;
        if let Some(r) = theta_r_deg(&f.q_thigh.expect("q"), &f.q_shank.expect("q"), &s1, &s2) {
            acc[i][2] += (th - r).powi(2);
            acc[i][3] += 1.0;
        }
    }
    let rmse_truth = std::array::from_fn(|i| (acc[i][0] / acc[i][1]).sqrt());
    let rmse_ref = std::array::from_fn(|i| (acc[i][2] / acc[i][3]).sqrt());
    SubjectResult {
        axis_err_deg,
        rmse_truth,
        rmse_ref,
    }
}

fn table(weight: f64) -> ([f64; 6], [f64; 6], f64) {
    let mut mean_t = [0.0; 6];
    let mut mean_r = [0.0; 6];
    let mut worst_axis: f64 = 0.0;
    for n in 1..=5 {
        let r = subject(n, weight);
        println!(
            "  S{n}: axis err thigh {:.2} shank {:.2} deg | RMSE vs truth {:?} | vs theta_r {:?}",
            r.axis_err_deg[0],
            r.axis_err_deg[1],
            r.rmse_truth.map(|x| (x * 100.0).round() / 100.0),
            r.rmse_ref.map(|x| (x * 100.0).round() / 100.0)
        );
        worst_axis = worst_axis.max(r.axis_err_deg[0]).max(r.axis_err_deg[1]);
        for i in 0..6 {
            mean_t[i] += r.rmse_truth[i] / 5.0;
            mean_r[i] += r.rmse_ref[i] / 5.0;
        }
    }
    (mean_t, mean_r, worst_axis)
}

#[test]
fn seel_baseline_on_the_simulated_protocol() {
    let (mean_t, mean_r, worst_axis) = table(SeelParams::default().weight);
    let overall = mean_t.iter().sum::<f64>() / 6.0;
    let overall_r = mean_r.iter().sum::<f64>() / 6.0;
    println!(
        "default weight: mean vs truth {mean_t:.2?} = {overall:.2}; vs theta_r {mean_r:.2?} = {overall_r:.2}; worst axis error {worst_axis:.2} deg"
    );
    assert!(worst_axis < 2.0, "axis error {worst_axis}");
    assert!(overall < 2.5, "overall {overall}");
    assert!(mean_t.iter().all(|&x| x < 3.5), "{mean_t:?}");
    // The complementary weight matters: gyro only drifts, accelerometer only sees the
    // rotational accelerations.
    for w in [0.0, 0.002, 0.05, 1.0] {
        let (t, r, _) = table(w);
        let o = t.iter().sum::<f64>() / 6.0;
        let orr = r.iter().sum::<f64>() / 6.0;
        println!("weight {w}: mean vs truth {t:.2?} = {o:.2}; vs theta_r = {orr:.2}");
        if w == 1.0 || w == 0.0 {
            assert!(o > overall, "weight {w} should be worse: {o} vs {overall}");
        }
    }
}

/// The fuser carries the baseline: `FusedFrame::theta_gyro_deg` is the streaming baseline
/// with the alignment's static means as the zero, and is `None` until identification.
#[test]
fn fuser_outputs_theta_gyro() {
    use kneelog_fusion::{Fuser, Params, align};
    let sim = Simulator::new(SimConfig {
        protocol: Protocol::Tognetti2015,
        subject: 2,
        ..Default::default()
    })
    .expect("sim");
    let (c1, c2) = sim.nominal_calibration();
    let s = simio::run(sim);
    let p = Params::default();
    let st = s.frames_in(s.interval("static_stand").expect("static"));
    let fl = s.frames_in(s.interval("calibration_flexions").expect("cal"));
    let a = align(&st, &fl, &s.calib, &p).expect("align");
    let mut fuser = Fuser::new(&a, &s.calib, &p, None).expect("fuser");
    let mut alone = SeelBaseline::new(
        &p.seel,
        p.gravity_mps2,
        a.thigh.static_mean,
        a.shank.static_mean,
    )
    .expect("seel");
    let (mut some, mut none) = (0, 0);
    let mut sq = 0.0;
    for (f, truth) in s.frames.iter().zip(&s.truth) {
        let o = fuser.push(f);
        let b = alone.push(f, Some(c1 * f.delta_r + c2));
        assert_eq!(o.theta_gyro_deg, b.theta_gyro_deg);
        match o.theta_gyro_deg {
            Some(t) => {
                some += 1;
                sq += (t - truth).powi(2);
            }
            None => none += 1,
        }
    }
    let rmse = (sq / some as f64).sqrt();
    println!("{none} frames before identification, {some} after, RMSE vs truth {rmse:.2} deg");
    assert!(none > 1000 && some > 10000, "{none} {some}");
    assert!(rmse < 3.0);
    assert!(fuser.joint_axes().is_some());
    // Without gyros there is no gyro angle.
    let mut fuser = Fuser::new(&a, &s.calib, &p, None).expect("fuser");
    for f in s.frames.iter().take(20000) {
        let g = SensorFrame {
            gyro_thigh: None,
            ..*f
        };
        assert!(fuser.push(&g).theta_gyro_deg.is_none());
    }
}
