//! Operator-free calibration (detector + chooser) and slip handling (realigner) on
//! simulated sessions.

use crate::simio;

use kneelog_fusion::detect::{choice_frames, choose};
use kneelog_fusion::{
    Coefficients, DetectedWindow, Detector, Fuser, Params, Realigner, RealignmentEvent, WindowKind,
    align,
};
use kneelog_sim::{Protocol, Segment, SimConfig, Simulator};
use nalgebra::Matrix3;

fn rot_angle_deg(r: &Matrix3<f64>) -> f64 {
    ((r.trace() - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

fn detect_all(s: &simio::Session, nominal: Coefficients, p: &Params) -> Vec<DetectedWindow> {
    let mut d = Detector::new(&p.detect, p.gravity_mps2, nominal, None).expect("params");
    let mut out = Vec::new();
    for f in &s.frames {
        d.push(f, &mut out);
    }
    d.finish(&mut out);
    out
}

#[test]
fn detector_finds_the_calibration_of_the_protocol() {
    let p = Params::default();
    for n in 1..=5 {
        let sim = Simulator::new(SimConfig {
            protocol: Protocol::Tognetti2015,
            subject: n,
            ..Default::default()
        })
        .expect("sim");
        let s = simio::run(sim);
        let nominal = s.calib.coefficients().expect("calib");
        let wins = detect_all(&s, nominal, &p);
        let n_static = wins
            .iter()
            .filter(|w| w.kind == WindowKind::StaticStanding)
            .count();
        let n_flex = wins.len() - n_static;
        let c = choose(&wins, p.detect.max_gap_s).expect("a choice");
        let st = &wins[c.static_index];
        let (st_iv, cal_iv) = (
            s.interval("static_stand").expect("static"),
            s.interval("calibration_flexions").expect("cal"),
        );
        let flex_span: Vec<(f64, f64)> = c
            .flexion_indices
            .iter()
            .map(|&k| {
                (
                    (wins[k].t_start_ns - s.frames[0].t_ns) as f64 * 1e-9,
                    (wins[k].t_end_ns - s.frames[0].t_ns) as f64 * 1e-9,
                )
            })
            .collect();
        let (sf, ff) = choice_frames(&wins, &c);
        let a = align(&sf, &ff, &s.calib, &p).expect("align on detected windows");
        let e_auto = [
            rot_angle_deg(&(a.thigh.rotation * s.thigh_mount.transpose())),
            rot_angle_deg(&(a.shank.rotation * s.shank_mount.transpose())),
        ];
        let b = align(&s.frames_in(st_iv), &s.frames_in(cal_iv), &s.calib, &p).expect("align");
        let e_ev = [
            rot_angle_deg(&(b.thigh.rotation * s.thigh_mount.transpose())),
            rot_angle_deg(&(b.shank.rotation * s.shank_mount.transpose())),
        ];
        let t0 = s.frames[0].t_ns;
        println!(
            "S{n}: {n_static} static, {n_flex} flexion windows; chosen static {:.1}-{:.1} s (score {:.2}), flexions {flex_span:.1?}; mounting error auto {e_auto:.2?} vs events {e_ev:.2?} deg",
            (st.t_start_ns - t0) as f64 * 1e-9,
            (st.t_end_ns - t0) as f64 * 1e-9,
            st.score
        );
        // The chosen static window lies in the protocol's static stand.
        assert!(st.t_start_ns >= st_iv.0 && st.t_end_ns <= st_iv.1 + 1_000_000_000);
        assert!(!c.flexion_indices.is_empty());
        for k in 0..2 {
            assert!(
                e_auto[k] < e_ev[k] + 2.0,
                "S{n} segment {k}: auto {} vs events {}",
                e_auto[k],
                e_ev[k]
            );
        }
    }
}

struct SlipRun {
    events: Vec<RealignmentEvent>,
    /// (t_s, |theta_hy - truth|) per frame.
    err: Vec<(f64, f64)>,
    /// (t_start_s, tilt_deg) per health window.
    tilt: Vec<(f64, f64)>,
    slip_s: f64,
    /// When the realigner first became pending, s.
    triggered_s: Option<f64>,
}

fn slip_session(realign: bool) -> SlipRun {
    let slip_s = 600.0;
    let sim = Simulator::new(SimConfig {
        protocol: Protocol::Daily,
        subject: 1,
        seed: Some(7),
        duration_s: Some(1600.0),
        ..Default::default()
    })
    .expect("sim")
    // 15 deg about an axis with forward (y) and knee-axis (z) parts: tilts the thigh
    // sensor sideways and rotates it in the sagittal plane.
    .with_sensor_slip(Segment::Thigh, slip_s, [0.0, 12.0, 9.0])
    .expect("slip");
    let s = simio::run(sim);
    let p = Params::default();
    let nominal = s.calib.coefficients().expect("calib");
    // Initial alignment from the first minute, operator-free.
    let head: Vec<_> = s.frames.iter().take(6000).copied().collect();
    let mut d0 = Detector::new(&p.detect, p.gravity_mps2, nominal, None).expect("detector");
    let mut wins = Vec::new();
    for f in &head {
        d0.push(f, &mut wins);
    }
    d0.finish(&mut wins);
    let c = choose(&wins, p.detect.max_gap_s).expect("choice");
    let (sf, ff) = choice_frames(&wins, &c);
    let a = align(&sf, &ff, &s.calib, &p).expect("align");
    let mut fuser = Fuser::new(&a, &s.calib, &p, None).expect("fuser");
    let mut det = Detector::new(
        &p.detect,
        p.gravity_mps2,
        nominal,
        Some((a.thigh.rotation, a.shank.rotation)),
    )
    .expect("detector");
    let mut re = Realigner::new(&p, &s.calib).expect("realigner");
    let t0 = s.frames[0].t_ns;
    let mut out = SlipRun {
        events: Vec::new(),
        err: Vec::new(),
        tilt: Vec::new(),
        slip_s,
        triggered_s: None,
    };
    let mut w = Vec::new();
    for (f, truth) in s.frames.iter().zip(&s.truth) {
        let o = fuser.push(f);
        w.clear();
        det.push(f, &mut w);
        if let Some(h) = &o.health
            && let Some(fig) = h.figures
        {
            out.tilt
                .push(((h.t_start_ns - t0) as f64 * 1e-9, fig.tilt_deg));
        }
        if realign && let Some(ev) = re.push(f.t_ns, o.health.as_ref(), &w, fuser.alignment()) {
            fuser.set_alignment(ev.new.0, ev.new.1).expect("rotation");
            det.set_alignment(Some(ev.new));
            out.events.push(ev);
        }
        if re.pending() && out.triggered_s.is_none() {
            out.triggered_s = Some((f.t_ns - t0) as f64 * 1e-9);
        }
        if let Some(th) = o.theta_hy_deg {
            out.err
                .push(((f.t_ns - t0) as f64 * 1e-9, (th - truth).abs()));
        }
    }
    out
}

fn rmse_between(err: &[(f64, f64)], a: f64, b: f64) -> f64 {
    let v: Vec<f64> = err
        .iter()
        .filter(|(t, _)| *t >= a && *t < b)
        .map(|(_, e)| e * e)
        .collect();
    (v.iter().sum::<f64>() / v.len().max(1) as f64).sqrt()
}

#[test]
fn slip_is_detected_and_repaired() {
    let r = slip_session(true);
    let ctl = slip_session(false);
    let rel = |t_ns: u64| (t_ns - kneelog_sim::EPOCH_NS) as f64 * 1e-9;
    let end = r.err.last().map_or(0.0, |e| e.0);
    let window_max = |tilt: &[(f64, f64)], a: f64, b: f64| {
        tilt.iter()
            .filter(|(t, _)| *t >= a && *t + 10.0 <= b)
            .map(|x| x.1)
            .fold(0.0, f64::max)
    };
    let window_min = |tilt: &[(f64, f64)], a: f64, b: f64| {
        tilt.iter()
            .filter(|(t, _)| *t >= a && *t + 10.0 <= b)
            .map(|x| x.1)
            .fold(f64::INFINITY, f64::min)
    };
    for ev in &r.events {
        println!(
            "realigned at {:.1} s (flagged since {:.1} s, stand {:.1}-{:.1} s): segments {:?}, change {:.2?} deg, {:?}, figures {:.2?}",
            rel(ev.t_ns),
            rel(ev.flagged_since_ns),
            rel(ev.static_window_ns.0),
            rel(ev.static_window_ns.1),
            ev.segments,
            ev.change_deg,
            ev.reason,
            ev.mis_tilt_deg
        );
    }
    println!("triggered at {:?} s", r.triggered_s);
    assert_eq!(r.events.len(), 1, "exactly one re-alignment");
    let ev = &r.events[0];
    let t_re = rel(ev.t_ns);
    let pre_tilt = window_max(&r.tilt, 30.0, r.slip_s);
    let slip_tilt = window_min(&r.tilt, r.slip_s, t_re);
    let post_tilt = window_max(&r.tilt, t_re, end);
    let pre = rmse_between(&r.err, 60.0, r.slip_s);
    let during = rmse_between(&r.err, r.slip_s, t_re);
    let post = rmse_between(&r.err, t_re + 60.0, end);
    let ctl_post = rmse_between(&ctl.err, t_re + 60.0, end);
    println!(
        "tilt: max {pre_tilt:.2} before the slip, min {slip_tilt:.2} between slip and re-alignment, max {post_tilt:.2} after"
    );
    println!(
        "theta_hy RMSE vs truth: before {pre:.2}, slip..realign {during:.2}, realign+60 s..end {post:.2} (without re-alignment {ctl_post:.2}) deg"
    );
    assert!(pre_tilt < 3.0 && slip_tilt > 3.0 && post_tilt < 3.0);
    assert!(
        t_re > r.slip_s && t_re < r.slip_s + 300.0,
        "re-aligned at {t_re}"
    );
    assert_eq!(ev.segments, vec![kneelog_fusion::Segment::Thigh]);
    assert!((ev.change_deg[0] - 15.0).abs() < 2.0, "{:?}", ev.change_deg);
    assert!(post < pre + 0.5, "post {post} vs pre {pre}");
    assert!(ctl_post > pre + 5.0, "control {ctl_post}");
}

use crate::common;

/// A slip with a large part about the thigh's long axis (invisible to the static step):
/// the static step repairs what the stand sees at once, the next flexion episode gives the
/// full alignment.
#[test]
fn full_realignment_after_a_slip_about_the_long_axis() {
    use common::{Gonio, Motion, Rig, Rng, axis_rotation, flexions, generate};
    use kneelog_fusion::{AlignmentResult, RealignReason};
    use nalgebra::Vector3;
    let mut rng = Rng::new(41);
    let mut rig = Rig::new(&mut rng, 20.0);
    rig.dynamic = true;
    rig.acc_noise = 0.03;
    let gonio = Gonio::constant(2.0, 15.0);
    let (c1, c2) = gonio.coeffs(0.0);
    let calib = Gonio::calibration_for(c1, c2);
    let slip = axis_rotation(Vector3::new(1.0, 0.5, 0.0), 15.0);
    let stand = |t_slip: f64| {
        let mut m = Motion::new(|_| 0.0, |_| 0.0);
        m.thigh_slip = Some((t_slip, slip));
        m
    };
    let flex = |t_slip: f64| {
        let mut m = flexions(90.0, 5.0, 0.3);
        m.thigh_slip = Some((t_slip, slip));
        m
    };
    let mut frames = Vec::new();
    for (m, t0, d) in [
        (flex(30.0), 0.0, 60.0),
        (stand(0.0), 60.0, 20.0),
        (flex(0.0), 80.0, 30.0),
        (stand(0.0), 110.0, 20.0),
    ] {
        frames.extend(generate(&rig, &m, &gonio, t0, d, 100.0, &mut rng).frames);
    }
    let p = Params::default();
    let a0 = AlignmentResult::from_rotations(rig.ra1, rig.ra2);
    let mut fuser = Fuser::new(&a0, &calib, &p, None).expect("fuser");
    let nominal = calib.coefficients().expect("calib");
    let mut det =
        Detector::new(&p.detect, p.gravity_mps2, nominal, Some((rig.ra1, rig.ra2))).expect("det");
    let mut re = Realigner::new(&p, &calib).expect("realigner");
    let mut events = Vec::new();
    let mut w = Vec::new();
    for f in &frames {
        let o = fuser.push(f);
        w.clear();
        det.push(f, &mut w);
        if let Some(ev) = re.push(f.t_ns, o.health.as_ref(), &w, fuser.alignment()) {
            fuser.set_alignment(ev.new.0, ev.new.1).expect("rotation");
            det.set_alignment(Some(ev.new));
            events.push(ev);
        }
    }
    let truth1 = slip * rig.ra1;
    for ev in &events {
        println!(
            "{:.1} s: {:?} {:?} change {:.2?}; thigh error vs slipped truth {:.2} deg, shank {:.2} deg",
            ev.t_ns as f64 * 1e-9,
            ev.reason,
            ev.segments,
            ev.change_deg,
            rot_angle_deg(&(ev.new.0 * truth1.transpose())),
            rot_angle_deg(&(ev.new.1 * rig.ra2.transpose()))
        );
    }
    assert_eq!(events.len(), 2, "static step then full alignment");
    assert_eq!(events[0].reason, RealignReason::StaticOnly);
    assert!(matches!(
        events[1].reason,
        RealignReason::FullAlignment { .. }
    ));
    let e_static = rot_angle_deg(&(events[0].new.0 * truth1.transpose()));
    let e_full = rot_angle_deg(&(events[1].new.0 * truth1.transpose()));
    assert!(
        e_static > 5.0,
        "the long-axis part remains after the static step: {e_static}"
    );
    assert!(e_full < 1.5, "full alignment error {e_full}");
    assert!(rot_angle_deg(&(events[1].new.1 * rig.ra2.transpose())) < 1.5);
}
