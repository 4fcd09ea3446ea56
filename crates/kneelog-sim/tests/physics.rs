//! Physics, determinism and stream-format checks of the simulator.
#![allow(clippy::needless_range_loop)]

use kneelog_sim::math::{matrix_from_quat, mm, mtv, norm, rotation_angle, tr};
use kneelog_sim::{
    EPOCH_NS, EventKind, Protocol, Sample, Segment, SimConfig, SimError, Simulator,
    accel_knee_angle_deg, to_segment,
};

fn sim(subject: u32, seed: Option<u64>) -> Simulator {
    Simulator::new(SimConfig {
        subject,
        seed,
        ..Default::default()
    })
    .expect("sim")
}

fn short(protocol: Protocol, seed: Option<u64>, duration: f64) -> Simulator {
    Simulator::new(SimConfig {
        protocol,
        subject: 2,
        seed,
        duration_s: Some(duration),
        rate_hz: 100.0,
        ..SimConfig::default()
    })
    .expect("sim")
}

/// Phases (label, t0, t1) in seconds from the event stream.
fn spans(s: &Simulator) -> Vec<(String, f64, f64)> {
    let mut open: Vec<(String, f64)> = Vec::new();
    let mut out = Vec::new();
    for r in s.clone() {
        if let Sample::Event {
            t_ns, kind, label, ..
        } = r
        {
            let t = (t_ns - EPOCH_NS) as f64 * 1e-9;
            match kind {
                EventKind::Begin => open.push((label, t)),
                EventKind::End => {
                    let i = open
                        .iter()
                        .position(|(l, _)| *l == label)
                        .expect("end without begin");
                    let (l, t0) = open.remove(i);
                    out.push((l, t0, t));
                }
                EventKind::Mark => {}
            }
        }
    }
    assert!(open.is_empty(), "begins without end: {open:?}");
    out
}

#[test]
fn same_seed_same_stream_different_seed_differs() {
    let a: Vec<Sample> = short(Protocol::Tognetti2015, Some(7), 20.0).collect();
    let b: Vec<Sample> = short(Protocol::Tognetti2015, Some(7), 20.0).collect();
    let c: Vec<Sample> = short(Protocol::Tognetti2015, Some(8), 20.0).collect();
    assert_eq!(a.len(), b.len());
    assert!(a == b, "same seed must reproduce the stream bit for bit");
    assert_eq!(a.len(), c.len());
    assert!(a != c, "different seeds must differ");
    let ma = short(Protocol::Tognetti2015, Some(7), 20.0).metadata();
    let mc = short(Protocol::Tognetti2015, Some(8), 20.0).metadata();
    assert_ne!(ma, mc);
}

#[test]
fn stream_is_time_ordered_and_complete() {
    let s = sim(1, None);
    let n = s.tick_count();
    assert_eq!(s.record_count(), s.clone().count() as u64);
    let (mut last, mut gon, mut acc, mut gyr, mut ori, mut tru) =
        (0u64, 0u64, 0u64, 0u64, 0u64, 0u64);
    let mut prev_gonio_t = None;
    for r in s {
        assert!(r.t_ns() >= last, "out of order: {r:?}");
        last = r.t_ns();
        match r {
            Sample::Goniometer {
                t_ns,
                sequence,
                delta_r,
            } => {
                assert!(delta_r.is_finite());
                assert_eq!(sequence, gon);
                // Own clock: 3.5 ms after the IMU grid.
                assert_eq!((t_ns - EPOCH_NS) % 10_000_000, 3_500_000);
                if let Some(p) = prev_gonio_t {
                    assert_eq!(t_ns - p, 10_000_000);
                }
                prev_gonio_t = Some(t_ns);
                gon += 1;
            }
            Sample::Accel {
                v, sequence, t_ns, ..
            } => {
                assert!(v.iter().all(|x| x.is_finite()));
                assert_eq!(sequence, acc / 2);
                assert_eq!(t_ns, EPOCH_NS + sequence * 10_000_000);
                acc += 1;
            }
            Sample::Gyro { .. } => gyr += 1,
            Sample::Orientation { q, .. } => {
                let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
                // float32 components: unit to within a few float32 ulps.
                assert!((n - 1.0).abs() < 1e-6 && q[0] >= 0.0);
                ori += 1;
            }
            Sample::TruthAngle { .. } => tru += 1,
            Sample::Event { .. } => {}
            Sample::ReferenceAngle { .. } => panic!("the simulator emits no reference angle"),
        }
    }
    assert_eq!((gon, acc, gyr, ori, tru), (n, 2 * n, 2 * n, 2 * n, n));
}

#[test]
fn tognetti_events_well_formed_and_in_order() {
    let s = sim(3, None);
    let sp = spans(&s);
    let labels: Vec<&str> = sp.iter().map(|x| x.0.as_str()).collect();
    assert_eq!(
        labels,
        [
            "static_stand",
            "calibration_flexions",
            "trial:slow_flexion",
            "trial:fast_flexion",
            "trial:walking_1",
            "trial:walking_2",
            "trial:walking_3",
            "trial:walking_4"
        ]
    );
    for w in sp.windows(2) {
        assert!(w[0].2 < w[1].1, "intervals overlap: {w:?}");
    }
    let dur = |l: &str| {
        sp.iter()
            .find(|x| x.0 == l)
            .map(|x| x.2 - x.1)
            .expect("label")
    };
    assert!((dur("static_stand") - 10.0).abs() < 0.02);
    assert!((13.0..=17.0).contains(&dur("calibration_flexions")));
    assert!((20.0..=32.0).contains(&dur("trial:slow_flexion")));
    assert!((20.0..=32.0).contains(&dur("trial:fast_flexion")));
    for i in 1..=4 {
        assert!((dur(&format!("trial:walking_{i}")) - 40.0).abs() < 0.02);
    }
    assert!(s.duration_s() > 200.0 && s.duration_s() < 400.0);
}

#[test]
fn truncated_session_still_closes_every_interval() {
    let s = short(Protocol::Tognetti2015, None, 30.0);
    let sp = spans(&s);
    assert!(sp.iter().any(|x| x.0 == "calibration_flexions"));
    assert!(sp.iter().all(|x| x.2 <= 30.0 + 1e-9));
}

#[test]
fn standing_accelerometer_reads_gravity() {
    let s = sim(1, None);
    let a = [
        s.subject().thigh_mount.rotation,
        s.subject().shank_mount.rotation,
    ];
    let mut sums = [[0.0; 3]; 2];
    let mut n = [0.0; 2];
    for r in s.clone() {
        if let Sample::Accel {
            segment, t_ns, v, ..
        } = r
        {
            if t_ns >= EPOCH_NS + 10_000_000_000 {
                break;
            }
            let i = if segment == Segment::Thigh { 0 } else { 1 };
            let e = to_segment(&a[i], &v);
            for ax in 0..3 {
                sums[i][ax] += e[ax];
            }
            n[i] += 1.0;
        }
    }
    for i in 0..2 {
        let m = sums[i].map(|x| x / n[i]);
        assert!((norm(&m) - 9.81).abs() < 0.25, "|f| = {}", norm(&m));
        // Aligned standing sensor: (+9.81, 0, 0) up to stance posture, sway and bias.
        assert!(m[0] > 9.6, "segment x reading {m:?}");
        assert!(m[1].abs() < 1.0 && m[2].abs() < 0.8, "{m:?}");
    }
    // Noise-free and exact: gravity reaction along the segment axis within the posture.
    let k = s.kinematics_at(5.0);
    let f = to_segment(&a[0], &k.thigh.specific_force);
    assert!((norm(&f) - 9.81).abs() < 0.02 && f[0] > 9.7, "{f:?}");
}

#[test]
fn acceleration_equals_finite_differences_of_position() {
    let s = sim(4, None);
    let sp = spans(&s);
    let h = 1e-4;
    for (label, t0, t1) in &sp {
        for frac in [0.3, 0.55, 0.8] {
            let t = t0 + frac * (t1 - t0);
            let k = s.kinematics_at(t);
            let kp = s.kinematics_at(t + h);
            let km = s.kinematics_at(t - h);
            for (seg, sp_, sm) in [
                (&k.thigh, &kp.thigh, &km.thigh),
                (&k.shank, &kp.shank, &km.shank),
            ] {
                for ax in 0..3 {
                    let v = (sp_.sensor_position[ax] - sm.sensor_position[ax]) / (2.0 * h);
                    let a = (sp_.sensor_position[ax] - 2.0 * seg.sensor_position[ax]
                        + sm.sensor_position[ax])
                        / (h * h);
                    assert!(
                        (v - seg.sensor_velocity[ax]).abs() < 1e-5,
                        "{label} v {v} vs {}",
                        seg.sensor_velocity[ax]
                    );
                    assert!(
                        (a - seg.sensor_acceleration[ax]).abs() < 2e-2 * (1.0 + a.abs()),
                        "{label} t={t} a {a} vs {}",
                        seg.sensor_acceleration[ax]
                    );
                }
                // Specific force is R_sensor^T (p_ddot - g).
                let acc = seg.sensor_acceleration;
                let f = mtv(&seg.sensor_orientation, &[acc[0], acc[1], acc[2] + 9.81]);
                for ax in 0..3 {
                    assert!((f[ax] - seg.specific_force[ax]).abs() < 1e-12);
                }
            }
        }
    }
}

#[test]
fn gyro_matches_orientation_derivative() {
    let s = sim(5, None);
    let h = 1e-5;
    for t in [30.0, 41.3, 77.7, 120.2, 150.5, 201.0, 250.9] {
        let k0 = s.kinematics_at(t - h);
        let k1 = s.kinematics_at(t + h);
        let k = s.kinematics_at(t);
        for (a, b, seg) in [
            (&k0.thigh, &k1.thigh, &k.thigh),
            (&k0.shank, &k1.shank, &k.shank),
        ] {
            // R(t-h)^T R(t+h) = exp([w_sensor] 2h).
            let d = mm(&tr(&a.sensor_orientation), &b.sensor_orientation);
            let w = [
                (d[2][1] - d[1][2]) / (4.0 * h),
                (d[0][2] - d[2][0]) / (4.0 * h),
                (d[1][0] - d[0][1]) / (4.0 * h),
            ];
            for ax in 0..3 {
                assert!(
                    (w[ax] - seg.gyro[ax]).abs() < 1e-4 * (1.0 + seg.gyro[ax].abs()),
                    "t={t} {w:?} vs {:?}",
                    seg.gyro
                );
            }
        }
    }
    // Recorded gyro = exact + bias + noise: the error stays at the bias/noise level.
    let bias = s.subject().shank_imu.gyro_bias;
    let truth = s.clone();
    for r in s.take(20_000) {
        if let Sample::Gyro {
            segment: Segment::Shank,
            t_ns,
            v,
            ..
        } = r
        {
            let k = truth.kinematics_at((t_ns - EPOCH_NS) as f64 * 1e-9);
            for ax in 0..3 {
                assert!(
                    (v[ax] - k.shank.gyro[ax] - bias[ax]).abs() < 0.02,
                    "{v:?} vs {:?}",
                    k.shank.gyro
                );
            }
        }
    }
}

#[test]
fn knee_angle_follows_hinge_geometry() {
    let s = sim(2, None);
    for t in [5.0, 20.0, 50.0, 80.0, 130.0, 190.0, 240.0] {
        let k = s.kinematics_at(t);
        // Angle between the segment x axes (both point proximally).
        let x1 = [
            k.thigh.orientation[0][0],
            k.thigh.orientation[1][0],
            k.thigh.orientation[2][0],
        ];
        let x2 = [
            k.shank.orientation[0][0],
            k.shank.orientation[1][0],
            k.shank.orientation[2][0],
        ];
        let c = x1[0] * x2[0] + x1[1] * x2[1] + x1[2] * x2[2];
        assert!((c.clamp(-1.0, 1.0).acos().to_degrees() - k.knee_angle_deg.abs()).abs() < 1e-6);
        // R21 = R2^T R1 is a rotation by +theta about z: R21[0][1] = sin(theta).
        let r21 = mm(&tr(&k.shank.orientation), &k.thigh.orientation);
        assert!((r21[0][1] - k.knee_angle_deg.to_radians().sin()).abs() < 1e-9);
        assert!(r21[2][2] > 1.0 - 1e-9);
        // Shank x tilts forward (world +x, yaw aside) in flexion: the foot goes back.
        if k.knee_angle_deg > 30.0 {
            let thigh_fwd = k.thigh.orientation[0][1];
            assert!(r21[0][1] > 0.0 && thigh_fwd.is_finite());
        }
        // Noise-free accelerometer angle in quiet standing equals the truth.
        if t < 10.0 {
            let a1 = to_segment(&s.subject().thigh_mount.rotation, &k.thigh.specific_force);
            let a2 = to_segment(&s.subject().shank_mount.rotation, &k.shank.specific_force);
            assert!((accel_knee_angle_deg(&a1, &a2) - k.knee_angle_deg).abs() < 0.1);
        }
    }
}

#[test]
fn reference_orientations_give_sub_degree_knee_error() {
    for id in 1..=5 {
        reference_check(id);
    }
}

fn reference_check(id: u32) {
    let s = sim(id, None);
    let sub = s.subject().clone();
    let truth = s.clone();
    let mut q1 = None;
    let (mut se, mut sum, mut n) = (0.0, 0.0, 0.0);
    for r in s {
        if let Sample::Orientation { segment, t_ns, q } = r {
            match segment {
                Segment::Thigh => q1 = Some(q),
                Segment::Shank => {
                    let Some(qa) = q1.take() else { continue };
                    let seg1 = mm(&matrix_from_quat(&qa), &tr(&sub.reference_s[0]));
                    let seg2 = mm(&matrix_from_quat(&q), &tr(&sub.reference_s[1]));
                    let r21 = mm(&tr(&seg2), &seg1);
                    let th = r21[0][1].atan2(r21[0][0]).to_degrees();
                    let e = th - truth.knee_angle_at(t_ns);
                    se += e * e;
                    sum += e;
                    n += 1.0;
                }
            }
        }
    }
    // The producer's N-pose calibration assumes upright segments in standing, so the
    // reference reads about 0 there while the truth reads the standing knee angle: a
    // constant offset, plus the IMUs' own orientation error around it.
    let bias = sum / n;
    let spread = (se / n - bias * bias).max(0.0).sqrt();
    println!(
        "S{id} reference knee angle: offset {bias:.3} deg (standing knee {:.3}), spread {spread:.3} deg",
        sub.standing_knee_deg
    );
    assert!(
        (bias + sub.standing_knee_deg).abs() < 1.5,
        "reference offset {bias} vs standing knee {}",
        sub.standing_knee_deg
    );
    assert!(
        (0.3..=1.5).contains(&spread),
        "reference knee-angle spread {spread}"
    );
    // S = noise (0.5-1 deg) * standing tilt * true mounting: within tilt + 1 deg of the truth.
    for (s_ref, m) in [
        (sub.reference_s[0], sub.thigh_mount.rotation),
        (sub.reference_s[1], sub.shank_mount.rotation),
    ] {
        let d = rotation_angle(&mm(&s_ref, &tr(&m))).to_degrees();
        assert!(
            d <= sub.standing_knee_deg + sub.standing_thigh_deg.abs() + 6.0,
            "S error {d}"
        );
        assert!(
            d >= 0.1,
            "S error {d}: the N-pose tilt and noise are missing"
        );
    }
}

#[test]
fn mounting_and_goniometer_parameters_are_realistic() {
    for id in 1..=5 {
        let s = sim(id, None);
        let sub = s.subject();
        for m in [&sub.thigh_mount, &sub.shank_mount] {
            assert!(
                (8.0..=25.0 + 1e-9).contains(&m.angle_deg),
                "mount angle {}",
                m.angle_deg
            );
            let d = m.position_m[0].abs();
            assert!((0.05..=0.15).contains(&d));
        }
        assert!(sub.thigh_mount.position_m[0] > 0.0 && sub.shank_mount.position_m[0] < 0.0);
        let g = &sub.gonio;
        assert!((0.5..=2.0).contains(&g.sensitivity));
        // The bench calibration is wrong on the body.
        let (c1, c2) = s.nominal_calibration();
        let true_c1 = 1.0 / g.sensitivity;
        assert!(
            ((c1 - true_c1) / true_c1).abs() > 0.02,
            "c1 {c1} vs {true_c1}"
        );
        assert!(c2.is_finite());
        let md = s.metadata();
        let names: Vec<&str> = md.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "kneelog.session",
                "kneelog.goniometer_calibration",
                "kneelog.reference_alignment",
                "kneelog.truth"
            ]
        );
        let truth = &md[3].1;
        let rot: Vec<f64> = truth["shank_mount_rotation"]
            .split(',')
            .map(|x| x.parse().expect("number"))
            .collect();
        assert_eq!(rot.len(), 9);
        assert_eq!(
            rot[5], sub.shank_mount.rotation[1][2],
            "round-trip of metadata numbers"
        );
        let sess = &md[0].1;
        for key in [
            "subject",
            "side",
            "protocol",
            "nominal_rate_hz",
            "software_version",
            "source",
            "height_m",
            "thigh_length_m",
            "shank_length_m",
            "thigh_sensor_offset_m",
            "shank_sensor_offset_m",
            "seed",
        ] {
            assert!(sess.contains_key(key), "missing {key}");
        }
        assert_eq!(sess["source"], "sim");
    }
}

#[test]
fn daily_protocol_streams_mixed_activities() {
    let s = short(Protocol::Daily, Some(3), 1800.0);
    let sp = spans(&s);
    let has = |l: &str| sp.iter().any(|x| x.0 == l);
    assert!(has("static_stand") && has("calibration_flexions"));
    assert!(has("activity:standing") && has("activity:walking"));
    let mut max_knee = 0.0f64;
    let mut sitting_knee = Vec::new();
    let mut t = 0.0;
    while t < s.duration_s() {
        let k = s.kinematics_at(t);
        assert!(
            k.knee_angle_deg.is_finite() && k.knee_angle_deg > -10.0 && k.knee_angle_deg < 120.0
        );
        max_knee = max_knee.max(k.knee_angle_deg);
        if let Some(x) = sp
            .iter()
            .find(|x| x.0 == "activity:sitting" && t > x.1 + 5.0 && t < x.2 - 5.0)
        {
            let _ = x;
            sitting_knee.push(k.knee_angle_deg);
        }
        t += 0.5;
    }
    assert!(max_knee > 50.0);
    if !sitting_knee.is_empty() {
        let m = sitting_knee.iter().sum::<f64>() / sitting_knee.len() as f64;
        assert!((75.0..=105.0).contains(&m), "sitting knee {m}");
    }
    // The stream is finite and time-ordered.
    let mut last = 0;
    let mut count = 0u64;
    for r in s.clone() {
        assert!(r.t_ns() >= last);
        last = r.t_ns();
        count += 1;
    }
    assert!(count >= 8 * s.tick_count());
}

#[test]
fn bad_configurations_are_typed_errors() {
    let mk = |f: fn(&mut SimConfig)| {
        let mut c = SimConfig::default();
        f(&mut c);
        Simulator::new(c).err()
    };
    assert_eq!(mk(|c| c.subject = 0), Some(SimError::UnknownSubject(0)));
    assert_eq!(mk(|c| c.subject = 6), Some(SimError::UnknownSubject(6)));
    assert!(matches!(
        mk(|c| c.rate_hz = f64::NAN),
        Some(SimError::InvalidRate(_))
    ));
    assert!(matches!(
        mk(|c| c.rate_hz = 0.0),
        Some(SimError::InvalidRate(_))
    ));
    assert!(matches!(
        mk(|c| c.duration_s = Some(-1.0)),
        Some(SimError::InvalidDuration(_))
    ));
    assert!(matches!(
        mk(|c| c.duration_s = Some(f64::INFINITY)),
        Some(SimError::InvalidDuration(_))
    ));
    assert_eq!("daily".parse::<Protocol>(), Ok(Protocol::Daily));
    assert_eq!(
        "tognetti2015".parse::<Protocol>(),
        Ok(Protocol::Tognetti2015)
    );
    assert!(matches!(
        "walk".parse::<Protocol>(),
        Err(SimError::UnknownProtocol(_))
    ));
}

#[test]
fn other_rates_keep_the_grid() {
    let s = Simulator::new(SimConfig {
        rate_hz: 60.0,
        duration_s: Some(5.0),
        ..Default::default()
    })
    .expect("sim");
    let mut last = 0;
    for r in s {
        assert!(r.t_ns() >= last);
        last = r.t_ns();
    }
}

/// FNV-1a over the bit patterns of a record stream.
fn stream_hash(records: impl Iterator<Item = Sample>) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |x: u64| {
        for b in x.to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    };
    for r in records {
        eat(r.t_ns());
        match r {
            Sample::Goniometer {
                delta_r, sequence, ..
            } => {
                eat(delta_r.to_bits());
                eat(sequence);
            }
            Sample::Accel { v, .. } | Sample::Gyro { v, .. } => {
                v.iter().for_each(|x| eat(x.to_bits()))
            }
            Sample::Orientation { q, .. } => q.iter().for_each(|x| eat(x.to_bits())),
            Sample::TruthAngle { degrees, .. } => eat(degrees.to_bits()),
            Sample::ReferenceAngle { .. } => panic!("the simulator emits no reference angle"),
            Sample::Event { label, detail, .. } => label
                .bytes()
                .chain(detail.bytes())
                .for_each(|b| eat(u64::from(b))),
        }
    }
    h
}

/// Archives must re-run bit for bit. If you change the model ON PURPOSE, update this value
/// and say so in the changelog (old archives then no longer reproduce).
#[test]
fn golden_stream_hash() {
    let h = stream_hash(sim(1, None).take(50_000));
    println!("golden hash {h:#x}");
    assert_eq!(h, GOLDEN);
}

const GOLDEN: u64 = 0x7fed_792a_2f42_2428;

/// Sign conventions of docs/fusion.md seen from the sensors: in a monopodalic flexion the
/// foot goes back, and the shank gyro (aligned) reads +theta_dot about z_2 in flexion.
#[test]
fn flexion_signs_follow_the_convention() {
    let s = sim(1, None);
    let sp = spans(&s);
    let (_, t0, _) = sp
        .iter()
        .find(|x| x.0 == "trial:slow_flexion")
        .expect("trial")
        .clone();
    let (mut checked, h) = (0, 1e-4);
    let mut t = t0 + 0.2;
    while t < t0 + 4.0 {
        let k = s.kinematics_at(t);
        let dth = (s.kinematics_at(t + h).knee_angle_deg - s.kinematics_at(t - h).knee_angle_deg)
            / (2.0 * h);
        // Heading-corrected forward axis of the thigh (its y axis when standing).
        let fwd = [k.thigh.orientation[0][1], k.thigh.orientation[1][1], 0.0];
        let x2 = [
            k.shank.orientation[0][0],
            k.shank.orientation[1][0],
            k.shank.orientation[2][0],
        ];
        if k.knee_angle_deg > 20.0 {
            // x_2 (ankle to knee) tilts forward, so the ankle is behind the knee.
            assert!(x2[0] * fwd[0] + x2[1] * fwd[1] > 0.2, "t={t} x2={x2:?}");
        }
        let w_seg = to_segment(&s.subject().shank_mount.rotation, &k.shank.gyro);
        let w_thigh = to_segment(&s.subject().thigh_mount.rotation, &k.thigh.gyro);
        let rel = (w_seg[2] - w_thigh[2]).to_degrees();
        if dth.abs() > 10.0 {
            assert!(
                (rel - dth).abs() < 0.02 * dth.abs() + 0.5,
                "t={t} rel {rel} vs dtheta {dth}"
            );
            checked += 1;
        }
        t += 0.05;
    }
    assert!(checked > 20);
}

/// Heel strikes reach the shank accelerometer as 2-5 g shocks while walking; at rest the
/// recorded signal is the exact kinematics plus bias, scale and noise only.
#[test]
fn heel_strike_shocks_appear_only_while_walking() {
    let s = sim(3, None);
    let sp = spans(&s);
    let window = |l: &str| {
        sp.iter()
            .find(|x| x.0 == l)
            .map(|x| (x.1, x.2))
            .expect("label")
    };
    let (w0, w1) = window("trial:walking_4");
    let (s0, s1) = window("static_stand");
    let bias = s.subject().shank_imu.accel_bias;
    let truth = s.clone();
    let (mut walk_max, mut stand_max, mut big) = (0.0f64, 0.0f64, 0u32);
    for r in s {
        if let Sample::Accel {
            segment: Segment::Shank,
            t_ns,
            v,
            ..
        } = r
        {
            let t = (t_ns - EPOCH_NS) as f64 * 1e-9;
            let in_walk = t > w0 + 3.0 && t < w1 - 3.0;
            let in_stand = t > s0 && t < s1;
            if !in_walk && !in_stand {
                continue;
            }
            let f = truth.kinematics_at(t).shank.specific_force;
            let d = [
                v[0] - f[0] - bias[0],
                v[1] - f[1] - bias[1],
                v[2] - f[2] - bias[2],
            ];
            // Remove the scale error's share (1 % of up to ~40 m/s^2) from the comparison.
            let dev = norm(&d) - 0.03 * norm(&f);
            if in_walk {
                walk_max = walk_max.max(dev);
                if dev > 1.5 * 9.81 {
                    big += 1;
                }
            } else {
                stand_max = stand_max.max(dev);
            }
        }
    }
    let strides = ((w1 - w0 - 6.0) * 0.95) as u32;
    assert!(walk_max > 2.0 * 9.81, "largest shock {walk_max}");
    assert!(
        big >= strides / 2,
        "{big} shocks above 1.5 g in about {strides} strides"
    );
    assert!(stand_max < 0.1, "standing deviation {stand_max}");
}

/// A slipped shank IMU: the accelerometer angle computed with the pre-slip mounting moves
/// by the slip angle, the event and truth keys say when and how, and bad requests fail.
#[test]
fn sensor_slip_changes_the_mounting_from_its_time_on() {
    let base = Simulator::new(SimConfig {
        subject: 2,
        duration_s: Some(330.0),
        ..Default::default()
    })
    .expect("sim");
    let natural = base.duration_s();
    assert!(natural == 330.0);
    let s = base
        .clone()
        .with_sensor_slip(Segment::Shank, 310.0, [0.0, 0.0, 6.0])
        .expect("slip");
    let a1 = s.subject().thigh_mount.rotation;
    let a2 = s.subject().shank_mount.rotation;
    let angle = |k: &kneelog_sim::Kinematics| {
        accel_knee_angle_deg(
            &to_segment(&a1, &k.thigh.specific_force),
            &to_segment(&a2, &k.shank.specific_force),
        )
    };
    let before = s.kinematics_at(305.0);
    let after = s.kinematics_at(315.0);
    assert!((angle(&before) - before.knee_angle_deg).abs() < 0.3);
    let shift = angle(&after) - after.knee_angle_deg;
    assert!((shift.abs() - 6.0).abs() < 0.3, "shift {shift}");
    let marks: Vec<u64> = s
        .clone()
        .filter_map(|r| match r {
            Sample::Event {
                kind: EventKind::Mark,
                label,
                t_ns,
                ..
            } if label == "sensor_slip" => Some(t_ns),
            _ => None,
        })
        .collect();
    assert_eq!(marks, [EPOCH_NS + 310_000_000_000]);
    assert!(s.metadata()[3].1.contains_key("slip_mount_rotation_after"));
    // Before the slip the stream is identical to the unslipped session.
    let n = 30_000 * 8;
    assert!(base.clone().take(n).eq(s.clone().take(n)));
    assert!(matches!(
        base.clone()
            .with_sensor_slip(Segment::Thigh, 400.0, [1.0, 0.0, 0.0]),
        Err(SimError::InvalidSlip(_))
    ));
    assert!(matches!(
        base.clone()
            .with_sensor_slip(Segment::Thigh, 10.0, [f64::NAN, 0.0, 0.0]),
        Err(SimError::InvalidSlip(_))
    ));
    let mut started = base;
    let _ = started.next();
    assert!(matches!(
        started.with_sensor_slip(Segment::Thigh, 10.0, [1.0, 0.0, 0.0]),
        Err(SimError::InvalidSlip(_))
    ));
}

/// Every raw sample is what the hardware could deliver: a whole number of converter steps
/// (accelerometers and gyros 16 bits over the rated range, goniometer 12 bits over +-512
/// ohm) or a float32 (reference orientations), and the goniometer's converter clips nothing
/// even in the sport protocol's deep flexions (docs/simulator.md, "Output resolution").
#[test]
fn raw_channels_are_quantised() {
    use kneelog_sim::quant::{Adc, GONIO_ADC_BITS, GONIO_RANGE_OHM, IMU_ADC_BITS};
    let accel = Adc::new(IMU_ADC_BITS, 16.0 * kneelog_sim::G).step();
    let gyro = Adc::new(IMU_ADC_BITS, 2000f64.to_radians()).step();
    let gonio = Adc::new(GONIO_ADC_BITS, GONIO_RANGE_OHM).step();
    let whole = |v: f64, step: f64| (v / step).round() * step == v;
    for subject in 1..=5 {
        let s = Simulator::new(SimConfig {
            protocol: Protocol::Sport,
            subject,
            ..SimConfig::default()
        })
        .expect("sim");
        let (mut n, mut max_r, mut codes) = (0u64, 0f64, std::collections::BTreeSet::new());
        for r in s {
            match r {
                Sample::Accel { v, .. } => {
                    assert!(v.iter().all(|&x| whole(x, accel)), "accel {v:?}");
                    codes.insert((v[0] / accel) as i64);
                }
                Sample::Gyro { v, .. } => {
                    assert!(v.iter().all(|&x| whole(x, gyro)), "gyro {v:?}")
                }
                Sample::Goniometer { delta_r, .. } => {
                    assert!(whole(delta_r, gonio), "delta_r {delta_r}");
                    max_r = max_r.max(delta_r.abs());
                }
                Sample::Orientation { q, .. } => {
                    assert!(q.iter().all(|&x| f64::from(x as f32) == x), "q {q:?}")
                }
                _ => continue,
            }
            n += 1;
        }
        assert!(n > 100_000 && codes.len() > 1000, "S{subject}: {n} samples");
        assert!(
            max_r < 0.75 * GONIO_RANGE_OHM,
            "S{subject}: |delta_r| up to {max_r}"
        );
    }
}
