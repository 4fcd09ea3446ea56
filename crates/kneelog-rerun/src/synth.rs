//! A deterministic synthetic [`SessionData`] (no MCAP, no simulator), for the viewer's own
//! tests and the `send_columns` vs `log` benchmark.

use glam::{DMat3, DVec3};

use crate::model;
use crate::session::{AlignmentInfo, Event, EventKind, SessionData, innovation_col as ic};

const G: f64 = 9.81;

/// Shape of the synthetic session.
#[derive(Debug, Clone, Copy)]
pub struct SynthOptions {
    /// Length, seconds.
    pub duration_s: f64,
    /// Rate of every channel, Hz.
    pub rate_hz: f64,
    /// Include the `kneelog fuse` channels.
    pub fused: bool,
    /// Include the reference channel.
    pub reference: bool,
}

impl Default for SynthOptions {
    fn default() -> Self {
        Self {
            duration_s: 60.0,
            rate_hz: 100.0,
            fused: true,
            reference: true,
        }
    }
}

/// Flexion of the synthetic subject at `t` seconds: standing for 5 s, then flexions
/// 0-60 degrees at 0.5 Hz.
pub fn flexion_deg(t: f64) -> f64 {
    if t < 5.0 {
        0.0
    } else {
        30.0 - 30.0 * (std::f64::consts::PI * (t - 5.0)).cos()
    }
}

/// Builds the session. The accelerometers read gravity through a known mounting rotation,
/// the goniometer is `delta_r = (theta - c2) / c1`, and the fused channels are the truth
/// plus small deterministic offsets, so every plot has something recognisable.
pub fn session(o: &SynthOptions) -> SessionData {
    let mut d = SessionData::empty();
    d.metadata.insert("subject".into(), "synthetic".into());
    d.metadata.insert("height_m".into(), "1.75".into());
    d.metadata
        .insert("thigh_sensor_offset_m".into(), "0.12".into());
    d.metadata
        .insert("shank_sensor_offset_m".into(), "0.10".into());
    let n = (o.duration_s * o.rate_hz).round() as i64;
    let dt = (1e9 / o.rate_hz).round() as i64;
    d.duration_ns = (n - 1).max(0) * dt;
    let sensor0 = 7_000_000_000_i64; // device clock started before the recording
    // Mounting rotations (sensor -> segment): the sensors sit a few degrees off.
    let ra1 = DMat3::from_rotation_x(0.15) * DMat3::from_rotation_y(-0.05);
    let ra2 = DMat3::from_rotation_x(-0.2) * DMat3::from_rotation_z(0.04);
    let (c1, c2) = (0.9, -3.0);
    for i in 0..n {
        let ts = i * dt;
        let tsen = sensor0 + ts;
        let t = ts as f64 * 1e-9;
        let theta = flexion_deg(t);
        let phi1 = 0.2 * (0.3 * t).sin();
        let r1 = glam::DMat3::from_quat(model::inclined_segment_to_world(phi1));
        let r2 = glam::DMat3::from_quat(
            model::inclined_segment_to_world(phi1) * model::shank_in_thigh(theta),
        );
        let up = DVec3::new(0.0, 0.0, G);
        // eta_seg = R_a eta_sensor  =>  eta_sensor = R_a^T eta_seg.
        let e1 = ra1.transpose() * (r1.transpose() * up);
        let e2 = ra2.transpose() * (r2.transpose() * up);
        let ok = |r: Result<(), crate::ViewError>| debug_assert!(r.is_ok());
        ok(d.thigh_accel.push(ts, tsen, &e1.to_array()));
        ok(d.shank_accel.push(ts, tsen, &e2.to_array()));
        ok(d.delta_r.push(ts, tsen, &[(theta - c2) / c1]));
        if o.reference {
            ok(d.reference_knee_angle.push(ts, tsen, &[theta]));
        }
        if o.fused {
            let wobble = 1.5 * (1.7 * t).sin();
            ok(d.theta_hy.push(ts, tsen, &[theta + 0.3 * wobble]));
            ok(d.theta_g.push(ts, tsen, &[theta + wobble]));
            ok(d.theta_acc.push(ts, tsen, &[theta - 2.0 * wobble]));
            if o.reference {
                ok(d.theta_r.push(ts, tsen, &[theta]));
            }
            let conv = (-t / 10.0).exp();
            ok(d.calibration
                .push(ts, tsen, &[c1 * (1.0 + 0.2 * conv), c2 * (1.0 - conv)]));
            let mut row = [0.0; ic::WIDTH];
            row[ic::ZETA_X] = 0.2 * (2.3 * t).sin();
            row[ic::ZETA_Y] = 0.2 * (3.1 * t).cos();
            row[ic::ZETA_Z] = 0.05;
            row[ic::NIS] = 2.0 + 1.5 * (0.9 * t).sin() + if i % 250 == 0 { 12.0 } else { 0.0 };
            row[ic::GATED] = if i % 250 == 0 { 1.0 } else { 0.0 };
            row[ic::NORM_DIFFERENCE] = 0.1 * (1.1 * t).sin().abs();
            row[ic::R_USED] = 0.01;
            ok(d.innovation.push(ts, tsen, &row));
            // Untrusted for a second around each gated update.
            let w = if i % 250 < 50 { 0.2 } else { 1.0 };
            ok(d.acc_weight.push(ts, tsen, &[w]));
            if i % (o.rate_hz as i64).max(1) == 0 {
                ok(d.misalignment
                    .push(ts, tsen, &[0.01 + 0.002 * t.sqrt(), 0.5]));
            }
        }
    }
    let at = |s: f64| (s * 1e9) as i64;
    let ev = |s: f64, kind, label: &str| Event {
        session_ns: at(s),
        sensor_ns: sensor0 + at(s),
        kind,
        label: label.into(),
        detail: String::new(),
    };
    d.events = vec![
        ev(0.5, EventKind::Begin, "static_stand"),
        ev(4.5, EventKind::End, "static_stand"),
        ev(5.0, EventKind::Begin, "calibration_flexions"),
        ev(15.0, EventKind::End, "calibration_flexions"),
        ev(20.0, EventKind::Begin, "trial:flexions"),
        ev(
            (o.duration_s - 1.0).min(50.0),
            EventKind::End,
            "trial:flexions",
        ),
    ];
    d.events.retain(|e| e.session_ns <= d.duration_ns);
    if o.fused && o.duration_s >= 15.0 {
        let row = |m: DMat3| {
            let c = m.transpose().to_cols_array(); // columns of M^T = rows of M
            [c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8]]
        };
        d.alignment = Some(AlignmentInfo {
            session_ns: at(15.0),
            sensor_ns: sensor0 + at(15.0),
            thigh: row(ra1),
            shank: row(ra2),
            static_window: Some((at(0.5), at(4.5))),
            flexion_window: Some((at(5.0), at(15.0))),
        });
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_accelerometers_recover_flexion() {
        let d = session(&SynthOptions::default());
        let al = d.alignment.as_ref().unwrap();
        let ra1 = model::mat_from_row_major(&al.thigh);
        let ra2 = model::mat_from_row_major(&al.shank);
        for i in [0usize, 800, 2345, 5999] {
            let a1 = d.thigh_accel.row(i);
            let a2 = d.shank_accel.row(i);
            let p1 = model::inclination_from_specific_force(ra1 * DVec3::from_slice(a1)).unwrap();
            let p2 = model::inclination_from_specific_force(ra2 * DVec3::from_slice(a2)).unwrap();
            let t = d.shank_accel.session_ns[i] as f64 * 1e-9;
            assert!(((p2 - p1).to_degrees() - flexion_deg(t)).abs() < 1e-9);
        }
        d.validate().unwrap();
    }
}
