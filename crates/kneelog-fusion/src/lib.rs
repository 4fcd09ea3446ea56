//! kneelog-fusion: the pure math of Tognetti et al. 2015 (Sensors 15:28435) for a knee band
//! with a textile goniometer and two accelerometers.
//!
//! Conventions (frames, signs, units) are defined once in docs/fusion.md, "Frames and signs".
//! No I/O: callers feed [`pipeline::SensorFrame`]s and read [`pipeline::FusedFrame`]s.

pub mod alignment;
pub mod baselines;
pub mod consistency;
pub mod day;
pub mod detect;
pub mod forward;
pub mod frame;
pub mod gait;
pub mod goniometer;
pub mod gyro_rate;
pub mod health;
pub mod hinge;
pub mod imu_only;
pub mod joint_position;
pub mod kalman;
pub mod kneelog_fuser;
pub mod kneelog_params;
pub mod local_fit;
pub mod method;
pub mod metrics;
pub mod model;
pub mod params;
pub mod pipeline;
pub mod prior_check;
pub mod realign;
pub mod seel;
pub mod slip_step;
pub mod smoother;
pub mod validate;

pub use alignment::{AlignmentError, AlignmentResult, Segment, SegmentAlignment};
pub use consistency::{ConsistencyGuard, GuardParams};
pub use detect::{CalibrationChoice, DetectParams, DetectedWindow, Detector, WindowKind};
pub use goniometer::{CalibrationError, Coefficients, TwoPointCalibration};
pub use health::{HealthFigures, HealthMonitor, HealthReport};
pub use kalman::{CalibrationState, GateReason, InnovationRecord, KalmanFilter};
pub use kneelog_fuser::KneelogFuser;
pub use kneelog_params::KneelogParams;
pub use method::{Method, MethodFuser};
pub use params::Params;
pub use pipeline::{FrameFlags, FusedFrame, Fuser, FuserStats, FusionError, SensorFrame, align};
pub use realign::{RealignParams, RealignReason, Realigner, RealignmentEvent};
pub use seel::{JointAxes, SeelBaseline, SeelError, SeelOutput, SeelParams};
pub use validate::ParamsError;
