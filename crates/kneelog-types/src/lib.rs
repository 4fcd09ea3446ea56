//! The session's words, shared by every crate that makes, stores or reads a session (the
//! simulator, the importers and recorders, session I/O, the fusion pipeline, the viewer):
//! the [`Sample`] of a kneelog input channel, the [`Segment`] it belongs to, the
//! [`EventKind`] of a protocol event, the event [`labels`], the channel [`topics`] and the
//! [`meta`]data records. No I/O and no encoding: the protobuf mapping lives in kneelog-mcap, so the simulator can speak these words
//! without depending on MCAP. Its only dependency is serde (for JSON output of samples).

use serde::Serialize;

pub mod labels;
pub mod meta;

/// Which leg segment a sensor is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Segment {
    /// Thigh (segment 1).
    Thigh,
    /// Shank (segment 2).
    Shank,
}

/// Kind of a session event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// Start of a labelled window.
    Begin,
    /// End of a labelled window.
    End,
    /// A free mark.
    Mark,
}

impl Segment {
    /// Lower-case name (`thigh`, `shank`).
    pub fn as_str(self) -> &'static str {
        match self {
            Segment::Thigh => "thigh",
            Segment::Shank => "shank",
        }
    }
}

/// One decoded sample of a kneelog input channel. Times are the message's own (sensor)
/// timestamp, or the log time when the message has none.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum Sample {
    /// `/goniometer`.
    Goniometer {
        /// Time, ns.
        t_ns: u64,
        /// Resistance difference, ohm.
        delta_r: f64,
        /// Device sequence number.
        sequence: u64,
    },
    /// `/thigh/accel`, `/shank/accel`.
    Accel {
        /// Segment.
        segment: Segment,
        /// Time, ns.
        t_ns: u64,
        /// Specific force, m/s^2, sensor frame.
        v: [f64; 3],
        /// Device sequence number.
        sequence: u64,
    },
    /// `/thigh/gyro`, `/shank/gyro`.
    Gyro {
        /// Segment.
        segment: Segment,
        /// Time, ns.
        t_ns: u64,
        /// Angular velocity, rad/s, sensor frame.
        v: [f64; 3],
        /// Device sequence number.
        sequence: u64,
    },
    /// `/thigh/orientation`, `/shank/orientation`.
    Orientation {
        /// Segment.
        segment: Segment,
        /// Time, ns.
        t_ns: u64,
        /// Unit quaternion `[w, x, y, z]`, sensor to world.
        q: [f64; 4],
    },
    /// `/reference/knee_angle` (only valid angles are yielded).
    ReferenceAngle {
        /// Time, ns.
        t_ns: u64,
        /// Flexion, degrees.
        degrees: f64,
    },
    /// `/truth/knee_angle` (only valid angles are yielded).
    TruthAngle {
        /// Time, ns.
        t_ns: u64,
        /// Flexion, degrees.
        degrees: f64,
    },
    /// `/events`.
    Event {
        /// Time, ns.
        t_ns: u64,
        /// Begin, end or mark.
        kind: EventKind,
        /// Window label.
        label: String,
        /// Free detail.
        detail: String,
    },
}

impl Sample {
    /// The sample's time, ns.
    pub fn t_ns(&self) -> u64 {
        match self {
            Sample::Goniometer { t_ns, .. }
            | Sample::Accel { t_ns, .. }
            | Sample::Gyro { t_ns, .. }
            | Sample::Orientation { t_ns, .. }
            | Sample::ReferenceAngle { t_ns, .. }
            | Sample::TruthAngle { t_ns, .. }
            | Sample::Event { t_ns, .. } => *t_ns,
        }
    }

    /// The topic this sample belongs to.
    pub fn topic(&self) -> &'static str {
        match self {
            Sample::Goniometer { .. } => topics::GONIOMETER,
            Sample::Accel {
                segment: Segment::Thigh,
                ..
            } => topics::THIGH_ACCEL,
            Sample::Accel {
                segment: Segment::Shank,
                ..
            } => topics::SHANK_ACCEL,
            Sample::Gyro {
                segment: Segment::Thigh,
                ..
            } => topics::THIGH_GYRO,
            Sample::Gyro {
                segment: Segment::Shank,
                ..
            } => topics::SHANK_GYRO,
            Sample::Orientation {
                segment: Segment::Thigh,
                ..
            } => topics::THIGH_ORIENTATION,
            Sample::Orientation {
                segment: Segment::Shank,
                ..
            } => topics::SHANK_ORIENTATION,
            Sample::ReferenceAngle { .. } => topics::REFERENCE_KNEE_ANGLE,
            Sample::TruthAngle { .. } => topics::TRUTH_KNEE_ANGLE,
            Sample::Event { .. } => topics::EVENTS,
        }
    }

    /// True when every numeric value is finite.
    pub fn is_finite(&self) -> bool {
        match self {
            Sample::Goniometer { delta_r, .. } => delta_r.is_finite(),
            Sample::Accel { v, .. } | Sample::Gyro { v, .. } => v.iter().all(|x| x.is_finite()),
            Sample::Orientation { q, .. } => q.iter().all(|x| x.is_finite()),
            Sample::ReferenceAngle { degrees, .. } | Sample::TruthAngle { degrees, .. } => {
                degrees.is_finite()
            }
            Sample::Event { .. } => true,
        }
    }
}

/// Topic names of the kneelog channel contract (docs/format.md, "Channels").
pub mod topics {
    /// Goniometer resistance difference (`kneelog.v1.GoniometerSample`).
    pub const GONIOMETER: &str = "/goniometer";
    /// Thigh accelerometer (`kneelog.v1.Acceleration`).
    pub const THIGH_ACCEL: &str = "/thigh/accel";
    /// Shank accelerometer (`kneelog.v1.Acceleration`).
    pub const SHANK_ACCEL: &str = "/shank/accel";
    /// Thigh gyroscope, optional (`kneelog.v1.AngularVelocity`).
    pub const THIGH_GYRO: &str = "/thigh/gyro";
    /// Shank gyroscope, optional (`kneelog.v1.AngularVelocity`).
    pub const SHANK_GYRO: &str = "/shank/gyro";
    /// Thigh reference IMU orientation, optional (`foxglove.FrameTransform`).
    pub const THIGH_ORIENTATION: &str = "/thigh/orientation";
    /// Shank reference IMU orientation, optional (`foxglove.FrameTransform`).
    pub const SHANK_ORIENTATION: &str = "/shank/orientation";
    /// External reference knee angle, optional (`kneelog.v1.KneeAngle`).
    pub const REFERENCE_KNEE_ANGLE: &str = "/reference/knee_angle";
    /// Simulator ground truth (`kneelog.v1.KneeAngle`).
    pub const TRUTH_KNEE_ANGLE: &str = "/truth/knee_angle";
    /// Session annotations (`kneelog.v1.SessionEvent`).
    pub const EVENTS: &str = "/events";
    /// Fused angle, hybrid (Kalman) estimate (`kneelog.v1.KneeAngle`).
    pub const FUSION_THETA_HY: &str = "/fusion/theta_hy";
    /// Every other per-frame output of `kneelog fuse`, columnar, about one message per
    /// second (`kneelog.v1.FusedFrames`): theta_g, theta_acc, theta_r, theta_gyro, c1, c2,
    /// P, innovations and gates, the thigh pose.
    pub const FUSION_FRAMES: &str = "/fusion/frames";
    /// What `kneelog fuse` decided on its own, e.g. an automatic re-alignment after a sensor
    /// slipped (`kneelog.v1.SessionEvent`; kept apart from the recorder's `/events`).
    pub const FUSION_EVENTS: &str = "/fusion/events";
    /// Accelerometer alignment result (`kneelog.v1.Alignment`).
    pub const FUSION_ALIGNMENT: &str = "/fusion/alignment";
    /// Alignment health over time (`kneelog.v1.Misalignment`).
    pub const FUSION_MISALIGNMENT: &str = "/fusion/misalignment";
    /// The leg's segment frames per fused frame, world -> thigh -> knee -> shank and the
    /// reference leg beside it (`foxglove.FrameTransforms`).
    pub const FUSION_TF: &str = "/fusion/tf";
    /// The leg's fixed frames (thigh -> knee, reference_thigh -> reference_knee), once
    /// (`foxglove.FrameTransforms`): a channel of its own, so that the latest message of
    /// each channel (what Foxglove loads after a seek) gives the whole tree.
    pub const FUSION_TF_STATIC: &str = "/fusion/tf_static";
    /// The knee angles per frame as a ROS 2 `sensor_msgs/msg/JointState` (CDR), one
    /// position (degrees) and velocity (deg/s) per angle: what Foxglove's Plot panel and
    /// Rerun's importer draw.
    pub const FUSION_ANGLES: &str = "/fusion/angles";
    /// The filter's state per frame (c1, c2, NIS, accelerometer weight) as a ROS 2
    /// `std_msgs/msg/Float64MultiArray` (CDR): plottable like the angles, with no empty
    /// velocity and effort series.
    pub const FUSION_FILTER: &str = "/fusion/filter";
    /// `/events` and `/fusion/events` as `foxglove.Log` lines.
    pub const FUSION_LOG: &str = "/fusion/log";
    /// The 3D leg model for Foxglove (`foxglove.SceneUpdate`), once.
    pub const FUSION_SCENE: &str = "/fusion/scene";
    /// Prefix of the leg model as points (`foxglove.PointCloud`, once per segment), which
    /// Rerun's importer draws: `/fusion/model/<frame>`.
    pub const FUSION_MODEL_PREFIX: &str = "/fusion/model/";
    /// Schema name of the JointState channels (ROS 2 `ros2msg` schema, CDR messages).
    pub const JOINT_STATE_SCHEMA: &str = "sensor_msgs/msg/JointState";
    /// Schema name of `/fusion/filter` (ROS 2 `ros2msg` schema, CDR messages).
    pub const FLOAT64_MULTI_ARRAY_SCHEMA: &str = "std_msgs/msg/Float64MultiArray";

    /// Parent frame id of the orientation channels.
    pub const WORLD_FRAME: &str = "world";
    /// Child frame id of `/thigh/orientation`.
    pub const THIGH_IMU_FRAME: &str = "thigh_imu";
    /// Child frame id of `/shank/orientation`.
    pub const SHANK_IMU_FRAME: &str = "shank_imu";

    /// Every topic of the contract with its schema name, in documentation order.
    pub const ALL: &[(&str, &str)] = &[
        (GONIOMETER, "kneelog.v1.GoniometerSample"),
        (THIGH_ACCEL, "kneelog.v1.Acceleration"),
        (SHANK_ACCEL, "kneelog.v1.Acceleration"),
        (THIGH_GYRO, "kneelog.v1.AngularVelocity"),
        (SHANK_GYRO, "kneelog.v1.AngularVelocity"),
        (THIGH_ORIENTATION, "foxglove.FrameTransform"),
        (SHANK_ORIENTATION, "foxglove.FrameTransform"),
        (REFERENCE_KNEE_ANGLE, "kneelog.v1.KneeAngle"),
        (TRUTH_KNEE_ANGLE, "kneelog.v1.KneeAngle"),
        (EVENTS, "kneelog.v1.SessionEvent"),
        (FUSION_THETA_HY, "kneelog.v1.KneeAngle"),
        (FUSION_FRAMES, "kneelog.v1.FusedFrames"),
        (FUSION_EVENTS, "kneelog.v1.SessionEvent"),
        (FUSION_ALIGNMENT, "kneelog.v1.Alignment"),
        (FUSION_MISALIGNMENT, "kneelog.v1.Misalignment"),
        (FUSION_TF, "foxglove.FrameTransforms"),
        (FUSION_TF_STATIC, "foxglove.FrameTransforms"),
        (FUSION_ANGLES, JOINT_STATE_SCHEMA),
        (FUSION_FILTER, FLOAT64_MULTI_ARRAY_SCHEMA),
        (FUSION_LOG, "foxglove.Log"),
        (FUSION_SCENE, "foxglove.SceneUpdate"),
    ];

    /// The schema name the contract assigns to `topic`, if it is one of kneelog's topics.
    pub fn schema_for(topic: &str) -> Option<&'static str> {
        ALL.iter().find(|(t, _)| *t == topic).map(|(_, s)| *s)
    }
}
