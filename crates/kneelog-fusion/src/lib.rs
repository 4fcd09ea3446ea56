//! kneelog-fusion: the pure math of Tognetti et al. 2015 (Sensors 15:28435) for a knee band
//! with a textile goniometer and two accelerometers.
//!
//! Conventions (frames, signs, units) are defined once in docs/fusion.md, "Frames and signs".
//! No I/O: callers feed [`pipeline::SensorFrame`]s and read [`pipeline::FusedFrame`]s.

pub mod alignment;
pub mod baselines;
pub mod detect;
pub mod goniometer;
pub mod health;
pub mod hinge;
pub mod kalman;
pub mod method;
pub mod metrics;
pub mod params;
pub mod pipeline;
pub mod realign;
pub mod seel;

pub use alignment::{AlignmentError, AlignmentResult, Segment, SegmentAlignment, align};
pub use detect::{CalibrationChoice, DetectParams, DetectedWindow, Detector, WindowKind};
pub use goniometer::{CalibrationError, Coefficients, TwoPointCalibration};
pub use health::{HealthFigures, HealthMonitor, HealthReport};
pub use kalman::{CalibrationState, GateReason, InnovationRecord, KalmanFilter};
pub use method::{KneelogFuser, KneelogParams, Method, MethodFuser};
pub use params::{Params, ParamsError};
pub use pipeline::{FrameFlags, FusedFrame, Fuser, FuserStats, FusionError, SensorFrame};
pub use realign::{RealignParams, RealignReason, Realigner, RealignmentEvent};
pub use seel::{JointAxes, SeelBaseline, SeelError, SeelOutput, SeelParams};
