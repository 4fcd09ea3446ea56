//! The error-state Kalman filter on synthetic sessions: convergence, drift, gating, NIS.

use crate::common;

use common::*;
use kneelog_fusion::{AlignmentResult, Fuser, GateReason, Params};
use nalgebra::Vector3;

struct Run {
    hy: Vec<f64>,
    g: Vec<f64>,
    truth: Vec<f64>,
    nis: Vec<f64>,
    last_c: (f64, f64),
    gated: usize,
    updates: usize,
}

fn run(rig: &Rig, data: &Generated, c0: (f64, f64), params: &Params) -> Run {
    let align = AlignmentResult::from_rotations(rig.ra1, rig.ra2);
    let cal = Gonio::calibration_for(c0.0, c0.1);
    let mut fuser = Fuser::new(&align, &cal, params, None).expect("fuser");
    let mut out = Run {
        hy: vec![],
        g: vec![],
        truth: data.theta_true.clone(),
        nis: vec![],
        last_c: c0,
        gated: 0,
        updates: 0,
    };
    for f in &data.frames {
        let o = fuser.push(f);
        out.hy.push(o.theta_hy_deg.expect("finite goniometer"));
        out.g.push(o.theta_g_deg.expect("finite goniometer"));
        if let Some(i) = o.innovation {
            if i.gated {
                out.gated += 1;
            } else {
                out.updates += 1;
                out.nis.push(i.nis);
            }
        }
        out.last_c = (o.calibration.c1, o.calibration.c2);
    }
    out
}

fn tail(v: &[f64], n: usize) -> &[f64] {
    &v[v.len() - n..]
}

#[test]
fn converges_from_wrong_calibration() {
    let mut rng = Rng::new(21);
    let mut rig = Rig::new(&mut rng, 20.0);
    rig.dynamic = true;
    rig.acc_noise = 0.03;
    rig.dr_noise = 0.1;
    let gonio = Gonio::constant(2.0, 15.0);
    let (c1, c2) = gonio.coeffs(0.0);
    let data = generate(
        &rig,
        &flexions(90.0, 5.0, 0.2),
        &gonio,
        0.0,
        60.0,
        100.0,
        &mut rng,
    );
    rig.dynamic = false;
    let ideal = generate(
        &rig,
        &flexions(90.0, 5.0, 0.2),
        &gonio,
        0.0,
        60.0,
        100.0,
        &mut rng,
    );
    // Gravity only: the estimate must reach the truth closely.
    let r = run(&rig, &ideal, (c1 * 1.08, c2 + 4.0), &Params::default());
    println!(
        "ideal: c1 {:.5} (truth {c1:.5}), c2 {:.3} (truth {c2:.3})",
        r.last_c.0, r.last_c.1
    );
    assert!(
        (r.last_c.0 / c1 - 1.0).abs() < 0.002,
        "ideal c1 {}",
        r.last_c.0
    );
    assert!((r.last_c.1 - c2).abs() < 0.1, "ideal c2 {}", r.last_c.1);
    // With rigid-body accelerations (unmodelled by Eq. 23) c1 and c2 trade off slightly.
    for (name, params) in [("default", Params::default()), ("paper", Params::paper())] {
        let r = run(&rig, &data, (c1 * 1.08, c2 + 4.0), &params);
        let n = 2000;
        let e_hy = rmse(tail(&r.hy, n), tail(&r.truth, n));
        let e_g = rmse(tail(&r.g, n), tail(&r.truth, n));
        println!(
            "{name}: c1 {:.5} (truth {c1:.5}), c2 {:.3} (truth {c2:.3}); last 20 s RMSE hy {e_hy:.3} deg, g {e_g:.3} deg",
            r.last_c.0, r.last_c.1
        );
        assert!(
            (r.last_c.0 / c1 - 1.0).abs() < 0.02,
            "{name}: c1 {}",
            r.last_c.0
        );
        assert!((r.last_c.1 - c2).abs() < 1.0, "{name}: c2 {}", r.last_c.1);
        assert!(e_hy < 0.5, "{name}: theta_hy RMSE {e_hy}");
        assert!(
            e_g > 3.0,
            "{name}: theta_g RMSE {e_g} (the test needs a wrong nominal)"
        );
    }
}

#[test]
fn tracks_slow_drift() {
    let mut rng = Rng::new(22);
    let mut rig = Rig::new(&mut rng, 20.0);
    rig.dynamic = true;
    rig.acc_noise = 0.03;
    rig.dr_noise = 0.1;
    // Sensitivity +5% and offset +6 ohm (3 deg) over 10 minutes.
    let gonio = Gonio {
        s0: 2.0,
        s_rate_per_s: 0.1 / 600.0,
        r0: 15.0,
        r0_rate_per_s: 6.0 / 600.0,
    };
    let c0 = gonio.coeffs(0.0);
    let data = generate(
        &rig,
        &flexions(90.0, 5.0, 0.2),
        &gonio,
        0.0,
        600.0,
        100.0,
        &mut rng,
    );
    let r = run(&rig, &data, c0, &Params::default());
    let n = 30000;
    let e_hy = rmse(tail(&r.hy, n), tail(&r.truth, n));
    let e_g = rmse(tail(&r.g, n), tail(&r.truth, n));
    let c_end = gonio.coeffs(599.99);
    println!(
        "drift: last 5 min RMSE hy {e_hy:.3} deg, g {e_g:.3} deg; c end {:?} truth {:?}",
        r.last_c, c_end
    );
    assert!(e_hy < 1.0, "theta_hy RMSE {e_hy}");
    assert!(e_g > 2.0, "theta_g RMSE {e_g}");
    assert!((r.last_c.0 / c_end.0 - 1.0).abs() < 0.02, "{:?}", r.last_c);
    assert!(
        (r.last_c.0 / c0.0 - 1.0).abs() > 0.03,
        "c1 must have moved with the drift"
    );
}

#[test]
fn gating_skips_impacts() {
    let mut rng = Rng::new(23);
    let mut rig = Rig::new(&mut rng, 20.0);
    rig.dynamic = true;
    rig.acc_noise = 0.03;
    let gonio = Gonio::constant(2.0, 15.0);
    let (c1, c2) = gonio.coeffs(0.0);
    let mut m = flexions(90.0, 5.0, 0.2);
    // 40 ms, 25 m/s^2 shank impacts every 1.3 s.
    m.shank_extra = Box::new(|t: f64| {
        if t.rem_euclid(1.3) < 0.04 {
            Vector3::new(25.0, -10.0, 5.0)
        } else {
            Vector3::zeros()
        }
    });
    let data = generate(&rig, &m, &gonio, 0.0, 60.0, 100.0, &mut rng);
    let align = AlignmentResult::from_rotations(rig.ra1, rig.ra2);
    let mut fuser = Fuser::new(
        &align,
        &Gonio::calibration_for(c1, c2),
        &Params::default(),
        None,
    )
    .expect("fuser");
    let mut impacts = 0;
    for (k, f) in data.frames.iter().enumerate() {
        let before = fuser.calibration();
        let o = fuser.push(f);
        let inn = o.innovation.expect("both accelerations");
        let t = k as f64 / 100.0;
        if t.rem_euclid(1.3) < 0.04 {
            impacts += 1;
            assert!(
                inn.gated,
                "impact frame {k} not gated: d = {}",
                inn.norm_difference
            );
            assert!(matches!(
                inn.gate,
                Some(GateReason::NormDifference | GateReason::Gravity)
            ));
            assert_eq!((o.calibration.c1, o.calibration.c2), (before.c1, before.c2));
        }
        if inn.norm_difference > 1.5 {
            assert!(inn.gated);
        }
    }
    assert!(impacts > 150, "{impacts}");
    let gated = run(&rig, &data, (c1 * 1.08, c2 + 4.0), &Params::default());
    let plain = run(&rig, &data, (c1 * 1.08, c2 + 4.0), &Params::paper());
    let n = 3000;
    let e_gated = rmse(tail(&gated.hy, n), tail(&gated.truth, n));
    let e_plain = rmse(tail(&plain.hy, n), tail(&plain.truth, n));
    println!(
        "impacts: gated {} frames; RMSE gated {e_gated:.3} deg vs paper plain {e_plain:.3} deg",
        gated.gated
    );
    assert!(e_gated < 0.5, "{e_gated}");
    assert!(
        e_gated < e_plain,
        "gating must help: {e_gated} vs {e_plain}"
    );
}

#[test]
fn nis_is_chi_square_2_on_consistent_data() {
    let mut rng = Rng::new(24);
    let mut rig = Rig::new(&mut rng, 20.0);
    rig.acc_noise = 0.05;
    let gonio = Gonio::constant(2.0, 15.0);
    let c = gonio.coeffs(0.0);
    let data = generate(
        &rig,
        &flexions(90.0, 5.0, 0.2),
        &gonio,
        0.0,
        80.0,
        100.0,
        &mut rng,
    );
    let mut p = Params::paper();
    // zeta = n2 - R21 n1 has per-axis variance 2 sigma^2.
    p.filter.r0_mps2 = (2.0f64).sqrt() * 0.05;
    p.filter.q_c1_rel2_per_s = 0.0;
    p.filter.q_c2_deg2_per_s = 0.0;
    p.filter.p0_c1_rel = 0.001;
    p.filter.p0_c2_deg = 0.1;
    let r = run(&rig, &data, c, &p);
    let mean = r.nis.iter().sum::<f64>() / r.nis.len() as f64;
    println!("mean NIS {mean:.3} over {} updates", r.nis.len());
    assert!((mean - 2.0).abs() < 0.15, "mean NIS {mean}");
    // An R four times too small must show up (mean NIS ~ 8): the check can fail.
    p.filter.r0_mps2 = 0.05 / (2.0f64).sqrt();
    let r = run(&rig, &data, c, &p);
    let mean_bad = r.nis.iter().sum::<f64>() / r.nis.len() as f64;
    assert!(mean_bad > 6.0, "{mean_bad}");
}
