//! The sport protocol: labelled trials, knee ranges, free fall, impacts and the rated range.

use kneelog_sim::quant::{Adc, IMU_ADC_BITS};
use kneelog_sim::{
    EPOCH_NS, EventKind, ImuErrorModel, Protocol, Sample, Segment, SimConfig, Simulator,
};

const G: f64 = 9.81;

fn sport(subject: u32, rate_hz: f64, imu_errors: ImuErrorModel) -> Simulator {
    Simulator::new(SimConfig {
        protocol: Protocol::Sport,
        subject,
        rate_hz,
        imu_errors,
        ..SimConfig::default()
    })
    .expect("sim")
}

/// Labelled intervals (label, t0, t1) in seconds from the session start.
fn trials(s: &Simulator) -> Vec<(String, f64, f64)> {
    let mut out: Vec<(String, f64, f64)> = Vec::new();
    for r in s.clone() {
        if let Sample::Event {
            t_ns, kind, label, ..
        } = r
        {
            let t = (t_ns - EPOCH_NS) as f64 * 1e-9;
            match kind {
                EventKind::Begin => out.push((label, t, f64::NAN)),
                EventKind::End => out.iter_mut().rfind(|x| x.0 == label).expect("begin").2 = t,
                EventKind::Mark => {}
            }
        }
    }
    out
}

/// Shank accelerometer samples (t_s, v) of a stream.
fn shank_accel(s: &Simulator) -> Vec<(f64, [f64; 3])> {
    s.clone()
        .filter_map(|r| match r {
            Sample::Accel {
                segment: Segment::Shank,
                t_ns,
                v,
                ..
            } => Some(((t_ns - EPOCH_NS) as f64 * 1e-9, v)),
            _ => None,
        })
        .collect()
}

fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

#[test]
fn trials_are_labelled_and_knee_ranges_follow_the_literature() {
    let s = sport(1, 100.0, ImuErrorModel::basic());
    let t = trials(&s);
    let labels: Vec<&str> = t.iter().map(|x| x.0.as_str()).collect();
    assert_eq!(
        labels,
        [
            "static_stand",
            "calibration_flexions",
            "trial:drop_landing",
            "trial:cutting",
            "trial:jumps",
            "trial:running"
        ]
    );
    assert!(s.duration_s() > 150.0 && s.duration_s() < 240.0);
    let peak = |label: &str| {
        let (_, t0, t1) = t.iter().find(|x| x.0 == label).expect("trial");
        let mut m = f64::MIN;
        let mut u = *t0;
        while u < *t1 {
            m = m.max(s.kinematics_at(u).knee_angle_deg);
            u += 0.005;
        }
        m
    };
    let drop = peak("trial:drop_landing");
    assert!((80.0..=102.0).contains(&drop), "drop landing peak {drop}");
    let run = peak("trial:running");
    assert!((88.0..=112.0).contains(&run), "running swing peak {run}");
    let cut = peak("trial:cutting");
    assert!((50.0..=100.0).contains(&cut), "cutting peak {cut}");

    // Without calibration: no opening marks, the same trials.
    let nc = Simulator::new(SimConfig {
        protocol: Protocol::Sport,
        calibration: false,
        ..SimConfig::default()
    })
    .expect("sim");
    let labels: Vec<String> = trials(&nc).into_iter().map(|x| x.0).collect();
    assert_eq!(labels[0], "trial:drop_landing");
    assert_eq!(labels.len(), 4);
}

#[test]
fn the_drop_is_a_free_fall() {
    // In flight the accelerometers read (almost) no specific force: only the rotational
    // terms of the sensor's own segment remain.
    let s = sport(2, 100.0, ImuErrorModel::basic());
    let (_, t0, t1) = trials(&s)
        .into_iter()
        .find(|x| x.0 == "trial:drop_landing")
        .expect("trial");
    let mut low = 0;
    let mut u = t0;
    while u < t1 {
        if norm(&s.kinematics_at(u).shank.specific_force) < 0.35 * G {
            low += 1;
        }
        u += 0.002;
    }
    // Five falls of about 0.2 s each in 2 ms steps; the leg swinging forward about the hip
    // keeps part of each above the threshold. Standing or walking never gets below 0.5 g.
    assert!(low > 5 * 25, "{low} samples near free fall");
}

/// Peaks of |a| at the shank (g) around each touch-down, found where the raw accelerometer
/// departs from the rigid-body specific force by more than 2 g.
fn impact_peaks(s: &Simulator, t0: f64, t1: f64) -> Vec<f64> {
    let imu = &s.subject().shank_imu;
    let mut peaks: Vec<(f64, f64)> = Vec::new();
    for (t, v) in shank_accel(s) {
        if t < t0 || t > t1 {
            continue;
        }
        let f = s.kinematics_at(t).shank.specific_force;
        let expected: [f64; 3] =
            std::array::from_fn(|i| imu.accel_scale[i] * f[i] + imu.accel_bias[i]);
        let d = [v[0] - expected[0], v[1] - expected[1], v[2] - expected[2]];
        if norm(&d) < 2.0 * G {
            continue;
        }
        let a = norm(&v) / G;
        match peaks.last_mut() {
            Some((tl, p)) if t - *tl < 0.1 => {
                *tl = t;
                *p = p.max(a);
            }
            _ => peaks.push((t, a)),
        }
    }
    peaks.into_iter().map(|p| p.1).collect()
}

#[test]
fn impacts_reach_5_to_10_g_at_the_shank() {
    // 1 kHz so that the sampled peaks are the shocks' (20 ms half-sines at 100 Hz are
    // sampled anywhere on their flanks).
    let s = sport(3, 1000.0, ImuErrorModel::basic());
    let t = trials(&s);
    for (label, n) in [
        ("trial:drop_landing", 5),
        ("trial:cutting", 6),
        ("trial:jumps", 5),
    ] {
        let (_, t0, t1) = t.iter().find(|x| x.0 == label).expect("trial");
        let p = impact_peaks(&s, *t0, *t1);
        assert_eq!(p.len(), n, "{label}: touch-downs {p:?}");
        for a in &p {
            assert!((5.0..=10.5).contains(a), "{label}: peak {a} g in {p:?}");
        }
    }
    let (_, t0, t1) = t.iter().find(|x| x.0 == "trial:running").expect("trial");
    // Away from the ramps, where the strides are at full speed.
    let p = impact_peaks(&s, t0 + 3.0, t1 - 3.0);
    assert!(p.len() > 25, "{} foot strikes", p.len());
    let mean = p.iter().sum::<f64>() / p.len() as f64;
    assert!((4.5..=9.0).contains(&mean), "running shock mean {mean} g");
}

#[test]
fn readings_clip_at_the_rated_range() {
    // With an 8 g accelerometer and a 300 deg/s gyroscope the impacts and the swings clip;
    // with the default 16 g and 2000 deg/s the same session exceeds both on some axis.
    let narrow = ImuErrorModel {
        accel_range_g: 8.0,
        gyro_range_deg_s: 300.0,
        ..ImuErrorModel::basic()
    };
    let limits = (8.0 * G, 300.0_f64.to_radians());
    // A clipped reading is one of the 16-bit converter's end codes: -range or range - step.
    let steps = (
        Adc::new(IMU_ADC_BITS, limits.0).step(),
        Adc::new(IMU_ADC_BITS, limits.1).step(),
    );
    let mut max = [(0.0_f64, 0.0_f64); 2];
    let mut at_limit = [(0, 0); 2];
    for (k, model) in [ImuErrorModel::basic(), narrow].into_iter().enumerate() {
        for r in sport(4, 100.0, model) {
            let (a, w) = match r {
                Sample::Accel { v, .. } => (v.iter().fold(0.0_f64, |m, x| m.max(x.abs())), 0.0),
                Sample::Gyro { v, .. } => (0.0, v.iter().fold(0.0_f64, |m, x| m.max(x.abs()))),
                _ => continue,
            };
            max[k].0 = max[k].0.max(a);
            max[k].1 = max[k].1.max(w);
            at_limit[k].0 += usize::from(a >= limits.0 - steps.0);
            at_limit[k].1 += usize::from(w >= limits.1 - steps.1);
        }
    }
    assert!(max[0].0 > limits.0 && max[0].1 > limits.1, "{:?}", max[0]);
    assert!(
        max[1].0 <= limits.0 && max[1].0 >= limits.0 - steps.0,
        "{:?}",
        max[1]
    );
    assert!(
        max[1].1 <= limits.1 && max[1].1 >= limits.1 - steps.1,
        "{:?}",
        max[1]
    );
    assert!(at_limit[1].0 > 0 && at_limit[1].1 > 10, "{:?}", at_limit[1]);
}

#[test]
fn same_seed_same_sport_session() {
    let a: Vec<Sample> = sport(5, 100.0, ImuErrorModel::typical()).collect();
    let b: Vec<Sample> = sport(5, 100.0, ImuErrorModel::typical()).collect();
    assert!(a == b, "same seed, different records");
    let s = sport(5, 100.0, ImuErrorModel::typical());
    assert_eq!(
        s.metadata(),
        sport(5, 100.0, ImuErrorModel::typical()).metadata()
    );
    let other = Simulator::new(SimConfig {
        protocol: Protocol::Sport,
        subject: 5,
        seed: Some(7),
        imu_errors: ImuErrorModel::typical(),
        ..SimConfig::default()
    })
    .expect("sim");
    let c: Vec<Sample> = other.collect();
    assert!(a != c, "another seed gave the same records");
    // The IMU error model draws from its own stream: the subject's knee, goniometer and
    // timeline are the basic session's.
    let basic: Vec<f64> = sport(5, 100.0, ImuErrorModel::basic())
        .filter_map(|r| match r {
            Sample::TruthAngle { degrees, .. } => Some(degrees),
            _ => None,
        })
        .collect();
    let typical: Vec<f64> = a
        .iter()
        .filter_map(|r| match r {
            Sample::TruthAngle { degrees, .. } => Some(*degrees),
            _ => None,
        })
        .collect();
    assert_eq!(basic, typical);
}
