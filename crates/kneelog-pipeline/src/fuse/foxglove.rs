//! The derived channels that tools other than kneelog draw (docs/format.md, "Channels for
//! Foxglove and Rerun"): the leg's moving frames per fused frame (`/fusion/tf`) and its
//! fixed ones once (`/fusion/tf_static`), the angles as a ROS 2 JointState
//! (`/fusion/angles`) and the filter state as a ROS 2 Float64MultiArray (`/fusion/filter`),
//! the events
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
/// What the `/fusion/filter` values are, in order: the label of its one array dimension.
pub const FILTER_LABEL: &str = "c1_deg_per_ohm,c2_deg,nis,acc_weight";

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

/// The ROS 2 message definition of `std_msgs/msg/Float64MultiArray` with its dependencies.
const FLOAT64_MULTI_ARRAY_DEFINITION: &str = "std_msgs/MultiArrayLayout layout\n\
float64[] data\n\
================================================================================\n\
MSG: std_msgs/MultiArrayLayout\n\
std_msgs/MultiArrayDimension[] dim\n\
uint32 data_offset\n\
================================================================================\n\
MSG: std_msgs/MultiArrayDimension\n\
string label\n\
uint32 size\n\
uint32 stride\n";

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
    /// The model and the fixed transforms are written (before the first frame's).
    model_written: bool,
    /// The previous frame's time and angles: the angle rates are backward differences.
    previous: Option<(u64, [f64; 5])>,
    cdr: Vec<u8>,
}

impl ToolChannels {
    /// Channels for a leg of `lengths`; `events` are the input's `/events`, in time order.
    pub fn new(lengths: LegLengths, events: Vec<(u64, schema::SessionEvent)>) -> Self {
        Self {
            lengths,
            angles: Arc::new(ros2_channel(
                derived::ANGLES,
                kneelog_mcap::topics::JOINT_STATE_SCHEMA,
                JOINT_STATE_DEFINITION,
            )),
            filter: Arc::new(ros2_channel(
                derived::FILTER,
                kneelog_mcap::topics::FLOAT64_MULTI_ARRAY_SCHEMA,
                FLOAT64_MULTI_ARRAY_DEFINITION,
            )),
            pending_log: events.into(),
            model_written: false,
            previous: None,
            cdr: Vec::with_capacity(256),
        }
    }

    /// Writes one fused frame's transforms, angles and filter state, the model and the fixed
    /// transforms before the first, and the `/events` lines up to `row.t_ns`.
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
            w.write(derived::TF_STATIC, t, &fixed_transforms(&self.lengths, t))?;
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
        ]
        .map(f32_precision);
        let rates = angle_rates(self.previous, t, &a).map(f32_precision);
        self.previous = Some((t, a));
        encode_joint_state(&mut self.cdr, t, &ANGLE_NAMES, &a, &rates);
        w.write_raw(&self.angles, t, t, &self.cdr)?;
        let f = [row.c1, row.c2, row.nis, row.acc_weight].map(f32_precision);
        encode_float64_multi_array(&mut self.cdr, FILTER_LABEL, &f);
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

/// `x` rounded to float32 precision (kept a double, as the schemas have it). What these
/// channels show needs no more: 1e-7 relative is 1e-5 deg of a knee angle and 0.1 um of a
/// leg; the low 29 mantissa bits of every value are then zero, which zstd stores for next to
/// nothing (docs/format.md). `/fusion/frames` keeps full precision for programs.
fn f32_precision(x: f64) -> f64 {
    f64::from(x as f32)
}

/// A transform stamped `t_ns`: the child frame's origin `p` and rotation `r` in the parent.
fn transform(
    t_ns: u64,
    parent: &str,
    child: &str,
    p: Vector3<f64>,
    r: UnitQuaternion<f64>,
) -> FrameTransform {
    FrameTransform {
        timestamp: Some(schema::timestamp_from_ns(t_ns)),
        parent_frame_id: parent.into(),
        child_frame_id: child.into(),
        translation: Some(schema::Vector3 {
            x: f32_precision(p.x),
            y: f32_precision(p.y),
            z: f32_precision(p.z),
        }),
        rotation: Some(schema::Quaternion {
            x: f32_precision(r.i),
            y: f32_precision(r.j),
            z: f32_precision(r.k),
            w: f32_precision(r.w),
        }),
    }
}

/// The leg's fixed frames, stamped `t_ns`: the knee joint centre in the thigh, for the
/// fused and the reference leg (`/fusion/tf_static`, once: a tool keeps a frame's last
/// transform until a newer one comes).
pub fn fixed_transforms(l: &LegLengths, t_ns: u64) -> schema::FrameTransforms {
    let knee_in_thigh = Vector3::new(-l.thigh_m, 0.0, 0.0);
    let id = UnitQuaternion::identity();
    schema::FrameTransforms {
        transforms: vec![
            transform(t_ns, THIGH, KNEE, knee_in_thigh, id),
            transform(t_ns, REF_THIGH, REF_KNEE, knee_in_thigh, id),
        ],
    }
}

/// The fused and the reference leg's moving frames at one frame (the reference shank only
/// when theta_r is known: a tool then keeps its last pose); with [`fixed_transforms`] they
/// make one tree rooted at `world`. Without a thigh pose the thigh stands upright.
pub fn leg_transforms(l: &LegLengths, row: &schema::FusedRow) -> schema::FrameTransforms {
    let t = row.t_ns;
    let q = row.thigh_q;
    let thigh = if q.iter().all(|v| v.is_finite()) {
        UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
    } else {
        upright()
    };
    let hip_z = l.thigh_m + l.shank_m;
    let reference_hip = Vector3::new(0.0, -REFERENCE_OFFSET_M, hip_z);
    let mut transforms = vec![
        transform(t, WORLD, THIGH, Vector3::new(0.0, 0.0, hip_z), thigh),
        transform(
            t,
            KNEE,
            SHANK,
            Vector3::zeros(),
            knee_rotation(row.theta_hy_deg),
        ),
        transform(t, WORLD, REF_THIGH, reference_hip, thigh),
    ];
    if row.theta_r_deg.is_finite() {
        let shank = knee_rotation(row.theta_r_deg);
        transforms.push(transform(t, REF_KNEE, REF_SHANK, Vector3::zeros(), shank));
    }
    schema::FrameTransforms { transforms }
}

/// The angles' rates, deg/s: backward differences against the previous frame, NaN on the
/// first frame and wherever either angle is unknown (a rate over a gap would be made up).
fn angle_rates(previous: Option<(u64, [f64; 5])>, t_ns: u64, a: &[f64; 5]) -> [f64; 5] {
    let mut rates = [f64::NAN; 5];
    if let Some((t0, a0)) = previous
        && t_ns > t0
    {
        let dt_s = (t_ns - t0) as f64 * 1e-9;
        for ((r, x), x0) in rates.iter_mut().zip(a).zip(a0) {
            *r = (x - x0) / dt_s;
        }
    }
    rates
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

/// The channel of a ROS 2 topic: `schema` named, its definition text, CDR messages.
fn ros2_channel(topic: &str, schema: &str, definition: &str) -> ChannelSpec {
    ChannelSpec {
        topic: topic.into(),
        message_encoding: "cdr".into(),
        schema_name: schema.into(),
        schema_encoding: "ros2msg".into(),
        schema_data: Arc::from(definition.as_bytes()),
        metadata: BTreeMap::new(),
    }
}

/// A CDR buffer (little endian, XCDR1). CDR aligns each primitive to its size, counted from
/// after the 4-byte encapsulation header.
struct Cdr<'a>(&'a mut Vec<u8>);

impl<'a> Cdr<'a> {
    /// Clears `out` and starts it with the encapsulation header.
    fn start(out: &'a mut Vec<u8>) -> Self {
        out.clear();
        out.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
        Self(out)
    }

    fn align(&mut self, n: usize) {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
    }

    fn u32(&mut self, v: u32) {
        self.align(4);
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.0.extend_from_slice(s.as_bytes());
        self.0.push(0);
    }

    /// A `float64[]`: its length, then the values aligned to 8.
    fn f64s(&mut self, v: &[f64]) {
        self.u32(v.len() as u32);
        if !v.is_empty() {
            self.align(8);
        }
        for x in v {
            self.0.extend_from_slice(&x.to_le_bytes());
        }
    }
}

/// Encodes a `sensor_msgs/msg/JointState` in CDR: stamp `t_ns`, an empty frame id, one
/// position and one velocity per name, no efforts.
pub fn encode_joint_state(
    out: &mut Vec<u8>,
    t_ns: u64,
    names: &[&str],
    positions: &[f64],
    velocities: &[f64],
) {
    let mut c = Cdr::start(out);
    c.u32((t_ns / 1_000_000_000) as u32);
    c.u32((t_ns % 1_000_000_000) as u32);
    c.string("");
    c.u32(names.len() as u32);
    for n in names {
        c.string(n);
    }
    c.f64s(positions);
    c.f64s(velocities);
    c.f64s(&[]);
}

/// Encodes a `std_msgs/msg/Float64MultiArray` in CDR: one dimension labelled `label` over
/// `data`, no data offset.
pub fn encode_float64_multi_array(out: &mut Vec<u8>, label: &str, data: &[f64]) {
    let mut c = Cdr::start(out);
    c.u32(1);
    c.string(label);
    c.u32(data.len() as u32);
    c.u32(data.len() as u32);
    c.u32(0);
    c.f64s(data);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joint_state_cdr_layout() {
        let mut b = Vec::new();
        encode_joint_state(&mut b, 1_500_000_000, &["a"], &[2.5], &[-4.0]);
        // header, sec 1, nanosec 5e8, frame_id "" (len 1, NUL, 3 bytes padding), 1 name,
        // "a" (len 2, "a", NUL, padding), the position count (ending at offset 32 after the
        // header, so no padding before the double), the velocity count (ending at 44, so 4
        // bytes pad its double to 48), then empty efforts.
        let mut want = vec![0, 1, 0, 0];
        want.extend_from_slice(&1u32.to_le_bytes());
        want.extend_from_slice(&500_000_000u32.to_le_bytes());
        want.extend_from_slice(&[1, 0, 0, 0, 0, 0, 0, 0]);
        want.extend_from_slice(&1u32.to_le_bytes());
        want.extend_from_slice(&[2, 0, 0, 0, b'a', 0, 0, 0]);
        want.extend_from_slice(&1u32.to_le_bytes());
        want.extend_from_slice(&2.5f64.to_le_bytes());
        want.extend_from_slice(&1u32.to_le_bytes());
        want.extend_from_slice(&[0; 4]);
        want.extend_from_slice(&(-4.0f64).to_le_bytes());
        want.extend_from_slice(&[0; 4]);
        assert_eq!(b, want);
        // "abcd" takes 12 bytes: the position count ends at offset 36 after the header, so
        // 4 bytes pad the double to 40.
        encode_joint_state(&mut b, 0, &["abcd"], &[1.0], &[]);
        assert_eq!(&b[40..44], &[0; 4]);
        assert_eq!(&b[44..52], &1.0f64.to_le_bytes());
    }

    #[test]
    fn float64_multi_array_cdr_layout() {
        let mut b = Vec::new();
        encode_float64_multi_array(&mut b, "ab", &[1.5, 2.0]);
        // header; one dimension: label "ab" (len 3, "ab", NUL, 1 byte padding), size 2,
        // stride 2; data offset 0; 2 values (the count ends at offset 28 after the header:
        // 4 bytes pad the first double to 32).
        let mut want = vec![0, 1, 0, 0];
        for v in [1u32, 3] {
            want.extend_from_slice(&v.to_le_bytes());
        }
        want.extend_from_slice(&[b'a', b'b', 0, 0]);
        for v in [2u32, 2, 0, 2, 0] {
            want.extend_from_slice(&v.to_le_bytes());
        }
        want.extend_from_slice(&1.5f64.to_le_bytes());
        want.extend_from_slice(&2.0f64.to_le_bytes());
        assert_eq!(b, want);
    }

    #[test]
    fn angle_rates_are_backward_differences_unknown_across_gaps() {
        let nan = f64::NAN;
        assert!(angle_rates(None, 10, &[1.0; 5]).iter().all(|r| r.is_nan()));
        let a0 = [10.0, 0.0, nan, 5.0, 1.0];
        let r = angle_rates(Some((0, a0)), 10_000_000, &[11.0, -0.5, 3.0, nan, 1.0]);
        assert_eq!((r[0], r[1], r[4]), (100.0, -50.0, 0.0));
        assert!(r[2].is_nan() && r[3].is_nan());
    }

    #[test]
    fn the_fixed_transforms_hang_each_knee_below_its_thigh() {
        let l = LegLengths {
            thigh_m: 0.4,
            shank_m: 0.38,
            from_session: true,
        };
        let f = fixed_transforms(&l, 7);
        let pairs: Vec<_> = f
            .transforms
            .iter()
            .map(|x| (x.parent_frame_id.as_str(), x.child_frame_id.as_str()))
            .collect();
        assert_eq!(pairs, [(THIGH, KNEE), (REF_THIGH, REF_KNEE)]);
        for x in &f.transforms {
            assert_eq!(x.translation.expect("translation").x, f64::from(-0.4f32));
            assert_eq!(x.timestamp, Some(schema::timestamp_from_ns(7)));
        }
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
        assert_eq!(tf.transforms.len(), 3, "no reference shank without theta_r");
        // Upright thigh; a 90 deg flexion points the shank's distal end (-x_2) backwards.
        let q = |t: &FrameTransform| {
            let r = t.rotation.expect("rotation");
            UnitQuaternion::from_quaternion(Quaternion::new(r.w, r.x, r.y, r.z))
        };
        let shank_to_world = q(&tf.transforms[0]) * q(&tf.transforms[1]);
        let foot = shank_to_world * Vector3::new(-1.0, 0.0, 0.0);
        assert!(
            (foot - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-6,
            "{foot}"
        );
    }
}
