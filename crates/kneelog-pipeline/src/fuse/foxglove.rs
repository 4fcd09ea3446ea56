//! The derived channels that tools other than kneelog draw (docs/format.md, "Channels for
//! Foxglove and Rerun"): the leg's frames per fused frame (`/fusion/tf`), the angles and
//! the filter state as ROS 2 JointStates (`/fusion/angles`, `/fusion/filter`), the events
//! as `foxglove.Log` (`/fusion/log`), and the leg model once, as a `foxglove.SceneUpdate`
//! (`/fusion/scene`, Foxglove) and as point clouds (`/fusion/model/*`, which Rerun's
//! importer draws; it ignores SceneUpdate).

use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;

use kneelog_mcap::{ChannelSpec, SessionWriter, meta};
use kneelog_schema as schema;
use kneelog_schema::FrameTransform;
use kneelog_schema::foxglove::{log::Level, packed_element_field::NumericType};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::{Result, derived};

/// Frame ids of the fused leg: `world -> thigh -> knee -> shank`.
pub const WORLD: &str = "world";
/// The thigh segment, origin at the hip, axes of docs/fusion.md (x proximal, z the knee axis).
pub const THIGH: &str = "thigh";
/// The knee joint centre: fixed in the thigh, the thigh's axes.
pub const KNEE: &str = "knee";
/// The shank segment: origin at the knee, the knee frame turned by the fused angle about z.
pub const SHANK: &str = "shank";
/// The reference leg's frames (the same chain, driven by theta_r).
pub const REF_THIGH: &str = "reference_thigh";
/// Reference knee joint centre.
pub const REF_KNEE: &str = "reference_knee";
/// Reference shank.
pub const REF_SHANK: &str = "reference_shank";

/// Segment lengths when the session metadata has none: a 1.75 m adult (Winter's
/// anthropometric fractions 0.245 and 0.246 of the height).
const DEFAULT_HEIGHT_M: f64 = 1.75;
/// Thigh length as a fraction of the height (Winter 2009, Table 4.1).
const THIGH_FRACTION: f64 = 0.245;
/// Shank length as a fraction of the height.
const SHANK_FRACTION: f64 = 0.246;
/// The reference leg stands this far to the fused leg's right (world -y), m.
const REFERENCE_OFFSET_M: f64 = 0.35;
/// Points per segment of the `/fusion/model/*` point clouds.
const MODEL_POINTS: usize = 24;

/// Names of the `/fusion/angles` positions, degrees.
pub const ANGLE_NAMES: [&str; 5] = [
    "theta_hy_deg",
    "theta_g_deg",
    "theta_acc_deg",
    "theta_r_deg",
    "theta_gyro_deg",
];
/// Names of the `/fusion/filter` positions.
pub const FILTER_NAMES: [&str; 4] = ["c1_deg_per_ohm", "c2_deg", "nis", "acc_weight"];

/// The ROS 2 message definition of `sensor_msgs/msg/JointState` with its dependencies, as
/// ROS 2 bag writers store it (`ros2msg` schema encoding).
const JOINT_STATE_DEFINITION: &str = "std_msgs/Header header\n\
string[] name\n\
float64[] position\n\
float64[] velocity\n\
float64[] effort\n\
================================================================================\n\
MSG: std_msgs/Header\n\
builtin_interfaces/Time stamp\n\
string frame_id\n\
================================================================================\n\
MSG: builtin_interfaces/Time\n\
int32 sec\n\
uint32 nanosec\n";

/// Segment lengths of the leg model, m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LegLengths {
    /// Hip to knee centre, m.
    pub thigh_m: f64,
    /// Knee centre to ankle, m.
    pub shank_m: f64,
    /// False when a length came from the default height, not the session.
    pub from_session: bool,
}

impl LegLengths {
    /// Lengths from the `kneelog.session` record: `thigh_length_m`/`shank_length_m`, else
    /// Winter's fractions of `height_m`, else of a 1.75 m adult (`from_session` false).
    pub fn from_session(fields: Option<&BTreeMap<String, String>>) -> Self {
        let num = |k: &str| {
            fields
                .and_then(|f| f.get(k))
                .and_then(|v| v.trim().parse::<f64>().ok())
                .filter(|v| v.is_finite() && *v > 0.0 && *v < 5.0)
        };
        let height = num(meta::session::HEIGHT_M);
        let h = height.unwrap_or(DEFAULT_HEIGHT_M);
        let thigh = num(meta::session::THIGH_LENGTH_M);
        let shank = num(meta::session::SHANK_LENGTH_M);
        Self {
            thigh_m: thigh.unwrap_or(h * THIGH_FRACTION),
            shank_m: shank.unwrap_or(h * SHANK_FRACTION),
            from_session: (thigh.is_some() && shank.is_some()) || height.is_some(),
        }
    }
}

/// Writes the Foxglove/Rerun channels of a fused session; owned by the derived writer.
pub(super) struct ToolChannels {
    lengths: LegLengths,
    angles: Arc<ChannelSpec>,
    filter: Arc<ChannelSpec>,
    /// `/events` entries not yet written as `/fusion/log` lines, in time order.
    pending_log: VecDeque<(u64, schema::SessionEvent)>,
    model_written: bool,
    cdr: Vec<u8>,
}

impl ToolChannels {
    /// Channels for a leg of `lengths`; `events` are the input's `/events`, in time order.
    pub fn new(lengths: LegLengths, events: Vec<(u64, schema::SessionEvent)>) -> Self {
        Self {
            lengths,
            angles: Arc::new(joint_state_channel(derived::ANGLES)),
            filter: Arc::new(joint_state_channel(derived::FILTER)),
            pending_log: events.into(),
            model_written: false,
            cdr: Vec::with_capacity(256),
        }
    }

    /// Writes one fused frame's transforms and JointStates, the model before the first, and
    /// the `/events` lines up to `row.t_ns`.
    pub fn frame<W: std::io::Write>(
        &mut self,
        w: &mut SessionWriter<W>,
        row: &schema::FusedRow,
    ) -> Result<()> {
        let t = row.t_ns;
        self.log_until(w, t)?;
        if !self.model_written {
            self.model_written = true;
            self.model(w, t)?;
        }
        if row.theta_hy_deg.is_finite() {
            let tf = leg_transforms(&self.lengths, row);
            w.write(derived::TF, t, &tf)?;
        }
        let a = [
            row.theta_hy_deg,
            row.theta_g_deg,
            row.theta_acc_deg,
            row.theta_r_deg,
            row.theta_gyro_deg,
        ];
        encode_joint_state(&mut self.cdr, t, &ANGLE_NAMES, &a);
        w.write_raw(&self.angles, t, t, &self.cdr)?;
        let f = [row.c1, row.c2, row.nis, row.acc_weight];
        encode_joint_state(&mut self.cdr, t, &FILTER_NAMES, &f);
        w.write_raw(&self.filter, t, t, &self.cdr)?;
        Ok(())
    }

    /// Writes the `/events` lines stamped at or before `t_ns`.
    pub fn log_until<W: std::io::Write>(
        &mut self,
        w: &mut SessionWriter<W>,
        t_ns: u64,
    ) -> Result<()> {
        while self.pending_log.front().is_some_and(|(t, _)| *t <= t_ns) {
            if let Some((t, e)) = self.pending_log.pop_front() {
                w.write(derived::LOG, t, &event_log(&e, "events", Level::Info))?;
            }
        }
        Ok(())
    }

    /// Writes the `/events` lines left after the last frame.
    pub fn finish<W: std::io::Write>(&mut self, w: &mut SessionWriter<W>) -> Result<()> {
        self.log_until(w, u64::MAX)
    }

    /// The leg model, once: a SceneUpdate of both legs and one point cloud per segment.
    fn model<W: std::io::Write>(&mut self, w: &mut SessionWriter<W>, t: u64) -> Result<()> {
        let l = self.lengths;
        let segments = [
            (THIGH, l.thigh_m, FUSED_COLOR),
            (SHANK, l.shank_m, FUSED_COLOR),
            (REF_THIGH, l.thigh_m, REFERENCE_COLOR),
            (REF_SHANK, l.shank_m, REFERENCE_COLOR),
        ];
        let scene = schema::SceneUpdate {
            deletions: Vec::new(),
            entities: segments
                .iter()
                .map(|(frame, len, color)| segment_entity(t, frame, *len, *color))
                .collect(),
        };
        w.write(derived::SCENE, t, &scene)?;
        for (frame, len, _) in segments {
            let topic = format!("{}{frame}", derived::MODEL_PREFIX);
            w.write(&topic, t, &segment_points(t, frame, len))?;
        }
        Ok(())
    }
}

/// The channels of the session `reader` holds: its segment lengths and its `/events`.
pub(super) fn for_session(reader: &kneelog_mcap::SessionReader) -> Result<ToolChannels> {
    use kneelog_mcap::EventKindProto;
    let lengths = LegLengths::from_session(reader.metadata_record(meta::SESSION)?.as_ref());
    let events = kneelog_mcap::events(reader)?
        .into_iter()
        .map(|e| {
            let msg = schema::SessionEvent {
                timestamp: Some(schema::timestamp_from_ns(e.t_ns)),
                kind: e.kind.to_proto() as i32,
                label: e.label,
                detail: e.detail,
            };
            (e.t_ns, msg)
        })
        .collect();
    Ok(ToolChannels::new(lengths, events))
}

/// A `/fusion/events` or `/events` entry as a log line: `begin trial:walk`, `mark x: detail`.
pub fn event_log(e: &schema::SessionEvent, name: &str, level: Level) -> schema::Log {
    use schema::session_event::Kind;
    let kind = match Kind::try_from(e.kind) {
        Ok(Kind::Begin) => "begin",
        Ok(Kind::End) => "end",
        _ => "mark",
    };
    let mut message = format!("{kind} {}", e.label);
    if !e.detail.is_empty() {
        message.push_str(": ");
        message.push_str(&e.detail);
    }
    schema::Log {
        timestamp: e.timestamp,
        level: level as i32,
        message,
        name: name.into(),
        file: String::new(),
        line: 0,
    }
}

/// The fused and the reference leg's transforms at one frame (the reference chain only
/// when theta_r is known). Without a thigh pose the thigh stands upright.
pub fn leg_transforms(l: &LegLengths, row: &schema::FusedRow) -> schema::FrameTransforms {
    let stamp = Some(schema::timestamp_from_ns(row.t_ns));
    let q = row.thigh_q;
    let thigh = if q.iter().all(|v| v.is_finite()) {
        UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
    } else {
        upright()
    };
    let hip_z = l.thigh_m + l.shank_m;
    let tf = |parent: &str, child: &str, p: Vector3<f64>, r: UnitQuaternion<f64>| FrameTransform {
        timestamp: stamp,
        parent_frame_id: parent.into(),
        child_frame_id: child.into(),
        translation: Some(schema::Vector3 {
            x: p.x,
            y: p.y,
            z: p.z,
        }),
        rotation: Some(schema::Quaternion {
            x: r.i,
            y: r.j,
            z: r.k,
            w: r.w,
        }),
    };
    let knee_in_thigh = Vector3::new(-l.thigh_m, 0.0, 0.0);
    let id = UnitQuaternion::identity();
    let mut transforms = vec![
        tf(WORLD, THIGH, Vector3::new(0.0, 0.0, hip_z), thigh),
        tf(THIGH, KNEE, knee_in_thigh, id),
        tf(
            KNEE,
            SHANK,
            Vector3::zeros(),
            knee_rotation(row.theta_hy_deg),
        ),
    ];
    if row.theta_r_deg.is_finite() {
        let hip = Vector3::new(0.0, -REFERENCE_OFFSET_M, hip_z);
        transforms.push(tf(WORLD, REF_THIGH, hip, thigh));
        transforms.push(tf(REF_THIGH, REF_KNEE, knee_in_thigh, id));
        transforms.push(tf(
            REF_KNEE,
            REF_SHANK,
            Vector3::zeros(),
            knee_rotation(row.theta_r_deg),
        ));
    }
    schema::FrameTransforms { transforms }
}

/// The shank in the knee frame: `Rz(+theta)` (docs/fusion.md: the transpose of R21).
fn knee_rotation(theta_deg: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta_deg.to_radians())
}

/// A segment standing upright in the world: x_i = z_W, y_i = x_W, z_i = y_W.
fn upright() -> UnitQuaternion<f64> {
    let m = nalgebra::Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0);
    UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(m))
}

/// RGBA of the fused leg (blue, the colour of theta_hy in the viewer).
const FUSED_COLOR: [f64; 4] = [0.12, 0.47, 0.71, 0.9];
/// RGBA of the reference leg (grey).
const REFERENCE_COLOR: [f64; 4] = [0.6, 0.6, 0.6, 0.6];
/// Cross-section of a segment box, m.
const SEGMENT_WIDTH_M: f64 = 0.1;

/// A box along the segment's -x (from its proximal origin to its distal end), locked to
/// `frame`, shown for the whole session.
fn segment_entity(t: u64, frame: &str, len: f64, rgba: [f64; 4]) -> schema::SceneEntity {
    schema::SceneEntity {
        timestamp: Some(schema::timestamp_from_ns(t)),
        frame_id: frame.into(),
        id: frame.into(),
        frame_locked: true,
        cubes: vec![schema::CubePrimitive {
            pose: Some(pose_at(-len / 2.0)),
            size: Some(schema::Vector3 {
                x: len,
                y: SEGMENT_WIDTH_M,
                z: SEGMENT_WIDTH_M,
            }),
            color: Some(schema::Color {
                r: rgba[0],
                g: rgba[1],
                b: rgba[2],
                a: rgba[3],
            }),
        }],
        ..schema::SceneEntity::default()
    }
}

/// A pose on the segment axis, `x` m from the frame's origin, unrotated.
fn pose_at(x: f64) -> schema::Pose {
    schema::Pose {
        position: Some(schema::Vector3 { x, y: 0.0, z: 0.0 }),
        orientation: Some(schema::Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    }
}

/// Points along the segment's -x axis, in `frame` (float32 x, y, z).
fn segment_points(t: u64, frame: &str, len: f64) -> schema::PointCloud {
    let field = |name: &str, offset: u32| schema::PackedElementField {
        name: name.into(),
        offset,
        r#type: NumericType::Float32 as i32,
    };
    let mut data = Vec::with_capacity(MODEL_POINTS * 12);
    for i in 0..MODEL_POINTS {
        let x = -len * i as f64 / (MODEL_POINTS - 1) as f64;
        for v in [x as f32, 0.0, 0.0] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    schema::PointCloud {
        timestamp: Some(schema::timestamp_from_ns(t)),
        frame_id: frame.into(),
        pose: Some(pose_at(0.0)),
        point_stride: 12,
        fields: vec![field("x", 0), field("y", 4), field("z", 8)],
        data,
    }
}

/// The channel of a JointState topic: ROS 2 schema text, CDR messages.
fn joint_state_channel(topic: &str) -> ChannelSpec {
    ChannelSpec {
        topic: topic.into(),
        message_encoding: "cdr".into(),
        schema_name: kneelog_mcap::topics::JOINT_STATE_SCHEMA.into(),
        schema_encoding: "ros2msg".into(),
        schema_data: Arc::from(JOINT_STATE_DEFINITION.as_bytes()),
        metadata: BTreeMap::new(),
    }
}

/// Encodes a `sensor_msgs/msg/JointState` in CDR (little endian, XCDR1): stamp `t_ns`, an
/// empty frame id, one position per name, no velocities or efforts. CDR aligns each
/// primitive to its size, counted from after the 4-byte encapsulation header.
pub fn encode_joint_state(out: &mut Vec<u8>, t_ns: u64, names: &[&str], positions: &[f64]) {
    out.clear();
    out.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
    let align = |out: &mut Vec<u8>, n: usize| {
        while !(out.len() - 4).is_multiple_of(n) {
            out.push(0);
        }
    };
    let u32_ = |out: &mut Vec<u8>, v: u32| {
        align(out, 4);
        out.extend_from_slice(&v.to_le_bytes());
    };
    let string = |out: &mut Vec<u8>, s: &str| {
        u32_(out, s.len() as u32 + 1);
        out.extend_from_slice(s.as_bytes());
        out.push(0);
    };
    u32_(out, (t_ns / 1_000_000_000) as u32);
    u32_(out, (t_ns % 1_000_000_000) as u32);
    string(out, "");
    u32_(out, names.len() as u32);
    for n in names {
        string(out, n);
    }
    u32_(out, positions.len() as u32);
    align(out, 8);
    for p in positions {
        out.extend_from_slice(&p.to_le_bytes());
    }
    u32_(out, 0);
    u32_(out, 0);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joint_state_cdr_layout() {
        let mut b = Vec::new();
        encode_joint_state(&mut b, 1_500_000_000, &["a"], &[2.5]);
        // header, sec 1, nanosec 5e8, frame_id "" (len 1, NUL, 3 bytes padding), 1 name,
        // "a" (len 2, "a", NUL, padding), the position count (ending at offset 32 after the
        // header, so no padding before the double), then empty velocities and efforts.
        let mut want = vec![0, 1, 0, 0];
        want.extend_from_slice(&1u32.to_le_bytes());
        want.extend_from_slice(&500_000_000u32.to_le_bytes());
        want.extend_from_slice(&[1, 0, 0, 0, 0, 0, 0, 0]);
        want.extend_from_slice(&1u32.to_le_bytes());
        want.extend_from_slice(&[2, 0, 0, 0, b'a', 0, 0, 0]);
        want.extend_from_slice(&1u32.to_le_bytes());
        want.extend_from_slice(&2.5f64.to_le_bytes());
        want.extend_from_slice(&[0; 8]);
        assert_eq!(b, want);
        // "abcd" takes 12 bytes: the position count ends at offset 36 after the header, so
        // 4 bytes pad the double to 40.
        encode_joint_state(&mut b, 0, &["abcd"], &[1.0]);
        assert_eq!(&b[40..44], &[0; 4]);
        assert_eq!(&b[44..52], &1.0f64.to_le_bytes());
    }

    #[test]
    fn lengths_come_from_the_session_then_the_height() {
        let mut f = BTreeMap::new();
        assert!(!LegLengths::from_session(Some(&f)).from_session);
        f.insert(meta::session::HEIGHT_M.into(), "2.0".into());
        let l = LegLengths::from_session(Some(&f));
        assert!((l.thigh_m - 0.49).abs() < 1e-12 && l.from_session);
        f.insert(meta::session::THIGH_LENGTH_M.into(), "0.4".into());
        f.insert(meta::session::SHANK_LENGTH_M.into(), "0.38".into());
        let l = LegLengths::from_session(Some(&f));
        assert_eq!((l.thigh_m, l.shank_m), (0.4, 0.38));
    }

    #[test]
    fn the_shank_turns_forward_by_the_fused_angle() {
        let l = LegLengths {
            thigh_m: 0.4,
            shank_m: 0.4,
            from_session: true,
        };
        let row = schema::FusedRow {
            theta_hy_deg: 90.0,
            ..schema::FusedRow::default()
        };
        let tf = leg_transforms(&l, &row);
        assert_eq!(tf.transforms.len(), 3, "no reference chain without theta_r");
        // Upright thigh; a 90 deg flexion points the shank's distal end (-x_2) backwards.
        let q = |t: &FrameTransform| {
            let r = t.rotation.expect("rotation");
            UnitQuaternion::from_quaternion(Quaternion::new(r.w, r.x, r.y, r.z))
        };
        let shank_to_world = q(&tf.transforms[0]) * q(&tf.transforms[2]);
        let foot = shank_to_world * Vector3::new(-1.0, 0.0, 0.0);
        assert!(
            (foot - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-9,
            "{foot}"
        );
    }
}
