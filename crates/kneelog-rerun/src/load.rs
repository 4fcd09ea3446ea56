//! MCAP session -> [`SessionData`], through kneelog-mcap's reader. Payloads are decoded
//! here with prost, so both timelines are available: the MCAP log time (session time) and
//! the message's own timestamp (sensor time).

use std::path::Path;

use kneelog_mcap::{Filter, RawMessage, SessionReader, meta, topics};
use kneelog_schema::{
    Acceleration, Alignment, FrameTransform, FusedFrames, GoniometerSample, KneeAngle,
    Misalignment, SessionEvent, Timestamp, prost::Message, session_event, timestamp_to_ns,
};

use crate::ViewError;
use crate::session::{AlignmentInfo, Event, EventKind, Series, SessionData, innovation_col as ic};

/// Loading knobs.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// Skip messages that fail to decode instead of failing (counted in the log).
    pub skip_bad_messages: bool,
    /// Reduce the series to the overview while reading (a long session; see
    /// [`crate::prereduce`]).
    pub reduce: Option<crate::prereduce::Plan>,
}

/// Every topic the viewer reads.
const TOPICS: &[&str] = &[
    topics::GONIOMETER,
    topics::THIGH_ACCEL,
    topics::SHANK_ACCEL,
    topics::THIGH_ORIENTATION,
    topics::SHANK_ORIENTATION,
    topics::REFERENCE_KNEE_ANGLE,
    topics::EVENTS,
    topics::FUSION_THETA_HY,
    topics::FUSION_FRAMES,
    topics::FUSION_ALIGNMENT,
    topics::FUSION_MISALIGNMENT,
];

fn decode<M: Message + Default>(m: &RawMessage) -> Result<M, ViewError> {
    M::decode(m.data.as_slice()).map_err(|source| ViewError::Decode {
        topic: m.channel.topic.clone(),
        log_time_ns: m.log_time_ns,
        source,
    })
}

fn ns_i64(ns: u64) -> i64 {
    i64::try_from(ns).unwrap_or(i64::MAX)
}

/// Reads `path` into a [`SessionData`].
pub fn load_session(path: &Path, opts: &LoadOptions) -> Result<SessionData, ViewError> {
    let read_err = |source| ViewError::Read {
        path: path.to_owned(),
        source,
    };
    let reader = SessionReader::open(path).map_err(read_err)?;
    let mut d = SessionData::empty();
    d.metadata = reader
        .metadata_record(meta::SESSION)
        .map_err(read_err)?
        .unwrap_or_default();
    // Reference-IMU mountings, so the reference orientation becomes a segment orientation.
    let reference = reader
        .metadata_record(meta::REFERENCE_ALIGNMENT)
        .map_err(read_err)?
        .and_then(|f| meta::ReferenceAlignment::from_fields(&f).ok());
    let flat = |m: [[f64; 3]; 3]| -> [f64; 9] { *m.as_flattened().as_array().expect("9 numbers") };
    let (s_thigh, s_shank) = (
        reference.map(|r| flat(r.thigh_s)),
        reference.map(|r| flat(r.shank_s)),
    );

    let filter = Filter::topics(TOPICS.iter().copied());
    let mut origin: Option<u64> = None;
    let mut last = 0_i64;
    let mut raw_alignment: Option<(u64, u64, Alignment)> = None;
    let mut reducer = opts.reduce.map(crate::prereduce::Prereducer::new);
    for m in reader.messages(&filter).map_err(read_err)? {
        let m = m.map_err(read_err)?;
        let o = *origin.get_or_insert(m.log_time_ns);
        // Log times before the first one (unsorted files) stay negative, not wrapped.
        let t = m.log_time_ns as i128 - o as i128;
        let t = t.clamp(i64::MIN as i128 / 2, i64::MAX as i128 / 2) as i64;
        last = last.max(t);
        match apply(
            &mut d,
            &m,
            t,
            s_thigh.as_ref(),
            s_shank.as_ref(),
            &mut raw_alignment,
        ) {
            Ok(()) => {}
            Err(ViewError::Decode { .. } | ViewError::Frames { .. }) if opts.skip_bad_messages => {}
            Err(e) => return Err(e),
        }
        if let Some(r) = reducer.as_mut() {
            r.advance(&mut d, t);
        }
    }
    if let Some(r) = reducer {
        r.finish(&mut d);
    }
    let origin = origin.ok_or(ViewError::Empty)?;
    d.origin_ns = origin;
    d.duration_ns = last;
    if let Some((log_ns, sensor_ns, al)) = raw_alignment {
        d.alignment = alignment_info(
            &al,
            ns_i64(log_ns) - ns_i64(origin),
            ns_i64(sensor_ns),
            origin,
        );
    }
    for s in [
        &mut d.delta_r,
        &mut d.thigh_accel,
        &mut d.shank_accel,
        &mut d.thigh_orientation,
        &mut d.shank_orientation,
        &mut d.reference_knee_angle,
        &mut d.theta_hy,
        &mut d.theta_g,
        &mut d.theta_acc,
        &mut d.theta_r,
        &mut d.calibration,
        &mut d.innovation,
        &mut d.misalignment,
        &mut d.thigh_segment,
        &mut d.shank_segment,
    ] {
        s.sort_by_session_time();
    }
    d.events.sort_by_key(|e| e.session_ns);
    d.validate()?;
    Ok(d)
}

/// Sensor time of a message: its own timestamp, or the log time when it has none.
fn sensor_time(ts: Option<&Timestamp>, log_time_ns: u64) -> i64 {
    ns_i64(ts.and_then(timestamp_to_ns).unwrap_or(log_time_ns))
}

fn apply(
    d: &mut SessionData,
    m: &RawMessage,
    t: i64,
    s_thigh: Option<&[f64; 9]>,
    s_shank: Option<&[f64; 9]>,
    alignment: &mut Option<(u64, u64, Alignment)>,
) -> Result<(), ViewError> {
    let topic = m.channel.topic.as_str();
    let angle = |s: &mut Series| -> Result<(), ViewError> {
        let a: KneeAngle = decode(m)?;
        // An angle its producer marked invalid is not drawn (a gap, not a wrong value).
        if a.valid && a.degrees.is_finite() {
            s.push(
                t,
                sensor_time(a.timestamp.as_ref(), m.log_time_ns),
                &[a.degrees],
            )?;
        }
        Ok(())
    };
    match topic {
        topics::GONIOMETER => {
            let g: GoniometerSample = decode(m)?;
            d.delta_r.push(
                t,
                sensor_time(g.timestamp.as_ref(), m.log_time_ns),
                &[g.delta_r],
            )?;
        }
        topics::THIGH_ACCEL | topics::SHANK_ACCEL => {
            let a: Acceleration = decode(m)?;
            let s = if topic == topics::THIGH_ACCEL {
                &mut d.thigh_accel
            } else {
                &mut d.shank_accel
            };
            s.push(
                t,
                sensor_time(a.timestamp.as_ref(), m.log_time_ns),
                &[a.x, a.y, a.z],
            )?;
        }
        topics::THIGH_ORIENTATION | topics::SHANK_ORIENTATION => {
            let f: FrameTransform = decode(m)?;
            let (s, mount) = if topic == topics::THIGH_ORIENTATION {
                (&mut d.thigh_orientation, s_thigh)
            } else {
                (&mut d.shank_orientation, s_shank)
            };
            if let Some(q) = segment_quat(&f, mount) {
                s.push(t, sensor_time(f.timestamp.as_ref(), m.log_time_ns), &q)?;
            }
        }
        topics::REFERENCE_KNEE_ANGLE => angle(&mut d.reference_knee_angle)?,
        topics::FUSION_THETA_HY => angle(&mut d.theta_hy)?,
        topics::FUSION_FRAMES => {
            let block: FusedFrames = decode(m)?;
            let rows = block.rows().map_err(|e| ViewError::Frames {
                log_time_ns: m.log_time_ns,
                reason: e.to_string(),
            })?;
            for r in rows {
                // Frame times are on the session clock, like the block's log time.
                let rt = t.saturating_add(ns_i64(r.t_ns) - ns_i64(m.log_time_ns));
                let st = ns_i64(r.t_ns);
                let put = |s: &mut Series, v: f64| -> Result<(), ViewError> {
                    if v.is_finite() {
                        s.push(rt, st, &[v])?;
                    }
                    Ok(())
                };
                put(&mut d.theta_g, r.theta_g_deg)?;
                put(&mut d.theta_acc, r.theta_acc_deg)?;
                put(&mut d.theta_r, r.theta_r_deg)?;
                if r.c1.is_finite() && r.c2.is_finite() {
                    d.calibration.push(rt, st, &[r.c1, r.c2])?;
                }
                if r.zeta[0].is_finite() {
                    let mut row = [0.0; ic::WIDTH];
                    row[ic::ZETA_X] = r.zeta[0];
                    row[ic::ZETA_Y] = r.zeta[1];
                    row[ic::ZETA_Z] = r.zeta[2];
                    row[ic::NIS] = r.nis;
                    row[ic::GATED] = if r.gated { 1.0 } else { 0.0 };
                    row[ic::NORM_DIFFERENCE] = r.norm_difference;
                    row[ic::R_USED] = r.r_used;
                    d.innovation.push(rt, st, &row)?;
                }
                if r.acc_weight.is_finite() {
                    d.acc_weight.push(rt, st, &[r.acc_weight])?;
                }
                if r.theta_hy_deg.is_finite()
                    && let Some(q) = crate::model::quat_from_wxyz(&r.thigh_q)
                {
                    d.thigh_segment.push(rt, st, &[q.w, q.x, q.y, q.z])?;
                    let s = crate::model::shank_in_thigh(r.theta_hy_deg);
                    d.shank_segment.push(rt, st, &[s.w, s.x, s.y, s.z])?;
                }
            }
        }
        topics::FUSION_MISALIGNMENT => {
            let x: Misalignment = decode(m)?;
            d.misalignment.push(
                t,
                sensor_time(x.timestamp.as_ref(), m.log_time_ns),
                &[x.value, x.tilt_deg],
            )?;
        }
        topics::FUSION_ALIGNMENT => {
            let a: Alignment = decode(m)?;
            let sensor = sensor_time(a.timestamp.as_ref(), m.log_time_ns);
            // The last alignment in the file is the one the fused channels used.
            *alignment = Some((m.log_time_ns, sensor.max(0) as u64, a));
        }
        topics::EVENTS => {
            let e: SessionEvent = decode(m)?;
            let kind = match session_event::Kind::try_from(e.kind) {
                Ok(session_event::Kind::Begin) => EventKind::Begin,
                Ok(session_event::Kind::End) => EventKind::End,
                _ => EventKind::Mark,
            };
            d.events.push(Event {
                session_ns: t,
                sensor_ns: sensor_time(e.timestamp.as_ref(), m.log_time_ns),
                kind,
                label: e.label,
                detail: e.detail,
            });
        }
        _ => {}
    }
    Ok(())
}

/// The segment-to-world quaternion (w, x, y, z) of an orientation message: `R(q) S^T` with
/// the reference IMU's mounting `S` (identity when unknown).
fn segment_quat(f: &FrameTransform, mount: Option<&[f64; 9]>) -> Option<[f64; 4]> {
    let r = f.rotation.as_ref()?;
    let q = crate::model::quat_from_wxyz(&[r.w, r.x, r.y, r.z])?;
    let q = match mount {
        Some(s) => {
            let s = crate::model::mat_from_row_major(s);
            if !crate::model::is_rotation(&s, 1e-3) {
                return None;
            }
            q * glam::DQuat::from_mat3(&s.transpose())
        }
        None => q,
    };
    Some([q.w, q.x, q.y, q.z])
}

fn alignment_info(
    a: &Alignment,
    session_ns: i64,
    sensor_ns: i64,
    origin: u64,
) -> Option<AlignmentInfo> {
    let rot = |seg: &str| -> Option<[f64; 9]> {
        let s = a.segments.iter().find(|s| s.segment == seg)?;
        <[f64; 9]>::try_from(s.rotation.as_slice()).ok()
    };
    // The window bounds are log times in ns like the messages (taken as already
    // session-relative when they precede the first message); 0 means "not recorded".
    let base = if a.static_start_ns.max(a.flexion_start_ns) >= origin {
        ns_i64(origin)
    } else {
        0
    };
    let win =
        |a0: u64, b0: u64| (b0 > 0 && b0 >= a0).then(|| (ns_i64(a0) - base, ns_i64(b0) - base));
    Some(AlignmentInfo {
        session_ns,
        sensor_ns,
        thigh: rot("thigh")?,
        shank: rot("shank")?,
        static_window: win(a.static_start_ns, a.static_end_ns),
        flexion_window: win(a.flexion_start_ns, a.flexion_end_ns),
    })
}
