//! Streaming fusion: one raw frame in, one fused frame out (no session held in memory).

use nalgebra::{Matrix3, Vector3};

use crate::baselines::{theta_acc_deg, theta_r_deg};
use crate::goniometer::{CalibrationError, Coefficients, TwoPointCalibration};
use crate::health::{HealthMonitor, HealthReport};
use crate::kalman::{CalibrationState, InnovationRecord, KalmanFilter};
use crate::params::{Params, ParamsError};
use crate::realign::Realigner;
use crate::seel::SeelBaseline;

pub use crate::alignment::{Aligned, AlignmentError, AlignmentResult, Checks};
pub use crate::frame::SensorFrame;

/// The paper's two-step accelerometer alignment from a static window and the calibration
/// flexions (raw sensor-frame accelerations; frames lacking data are skipped).
pub fn align(
    static_frames: &[SensorFrame],
    flexion_frames: &[SensorFrame],
    calib: &TwoPointCalibration,
    params: &Params,
) -> Result<AlignmentResult, AlignmentError> {
    align_with(static_frames, flexion_frames, calib, params, Checks::Strict).map(|a| a.result)
}

/// [`align`] with the quality checks strict or lenient (see [`Checks`]).
pub fn align_with(
    static_frames: &[SensorFrame],
    flexion_frames: &[SensorFrame],
    calib: &TwoPointCalibration,
    params: &Params,
    checks: Checks,
) -> Result<Aligned, AlignmentError> {
    crate::alignment::two_step(
        static_frames,
        flexion_frames,
        calib,
        &params.alignment,
        params.gravity_mps2,
        checks,
    )
}

impl Realigner {
    /// A realigner using `params.realign` (trigger), `params.alignment` and gravity (for the
    /// full re-alignment) and the goniometer's nominal calibration (Eq. 6 uses theta_g).
    pub fn new(params: &Params, calib: &TwoPointCalibration) -> Result<Self, ParamsError> {
        params.validate()?;
        Realigner::from_sections(
            &params.realign,
            &params.alignment,
            params.gravity_mps2,
            calib,
        )
    }
}

/// Why a [`Fuser`] could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FusionError {
    /// The goniometer calibration is unusable.
    #[error("fusion: {0}")]
    Calibration(#[from] CalibrationError),
    /// The parameters are invalid.
    #[error("fusion: {0}")]
    Params(#[from] ParamsError),
    /// A sensor-to-segment matrix is not a rotation.
    #[error(
        "fusion: {what} is not a rotation matrix (||R R^T - I|| = {err:.2e}, det = {det:.4}); check the alignment/metadata"
    )]
    NotARotation {
        /// Which matrix.
        what: &'static str,
        /// Orthogonality error.
        err: f64,
        /// Determinant.
        det: f64,
    },
}

/// Input problems seen in one frame (the frame is still answered, never a panic).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameFlags {
    /// delta_r was NaN/inf: no angle this frame.
    pub non_finite_goniometer: bool,
    /// An acceleration was NaN/inf: treated as missing.
    pub non_finite_accel: bool,
    /// A quaternion was NaN/inf/zero: no theta_r this frame.
    pub non_finite_quat: bool,
    /// The time went backwards: no filter update, no health, time not advanced.
    pub out_of_order: bool,
}

impl FrameFlags {
    /// True if any problem was flagged.
    pub fn any(&self) -> bool {
        self.non_finite_goniometer
            || self.non_finite_accel
            || self.non_finite_quat
            || self.out_of_order
    }
}

/// Everything the fusion produces for one frame (what `kneelog fuse` writes to /fusion/*).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedFrame {
    /// Frame time, ns.
    pub t_ns: u64,
    /// Fused angle, posterior (Eq. 21), degrees; `None` without a finite goniometer reading.
    pub theta_hy_deg: Option<f64>,
    /// Prior angle (Eq. 12), degrees.
    pub theta_prior_deg: Option<f64>,
    /// Goniometer with the nominal calibration only, degrees.
    pub theta_g_deg: Option<f64>,
    /// Accelerometer-only angle, degrees (needs both accelerations).
    pub theta_acc_deg: Option<f64>,
    /// Reference-IMU angle, degrees (needs both quaternions and the reference S matrices).
    pub theta_r_deg: Option<f64>,
    /// Gyro baseline (Seel et al. 2014, `seel`), degrees: needs both gyroscopes and comes
    /// only after the joint axes were identified on the first `seel.identify_motion_s` of
    /// motion.
    pub theta_gyro_deg: Option<f64>,
    /// Coefficients and covariance after this frame.
    pub calibration: CalibrationState,
    /// The measurement step, when both accelerations were present.
    pub innovation: Option<InnovationRecord>,
    /// Weight (0..1) of the accelerometer correction of `--method kneelog` (`consistency`),
    /// or how well the accelerometers back the angle on the IMU-only path (`imu_only`);
    /// `None` without an accelerometer step or with the paper's filter.
    pub acc_weight: Option<f64>,
    /// A completed health window, when this frame closed one.
    pub health: Option<HealthReport>,
    /// Thigh acceleration in the segment frame, m/s^2.
    pub acc_thigh_segment: Option<[f64; 3]>,
    /// Shank acceleration in the segment frame, m/s^2.
    pub acc_shank_segment: Option<[f64; 3]>,
    /// Input problems in this frame.
    pub flags: FrameFlags,
}

/// Counters over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FuserStats {
    /// Frames pushed.
    pub frames: u64,
    /// Measurement updates applied.
    pub updates: u64,
    /// Updates skipped by a gate.
    pub gated: u64,
    /// Frames without both accelerations.
    pub no_accel: u64,
    /// Frames with any flag set.
    pub flagged: u64,
}

/// The streaming fusion: alignment + error-state Kalman filter + baselines + health.
#[derive(Debug, Clone)]
pub struct Fuser {
    r1: Matrix3<f64>,
    r2: Matrix3<f64>,
    nominal: Coefficients,
    kf: KalmanFilter,
    reference_s: Option<(Matrix3<f64>, Matrix3<f64>)>,
    last_t: Option<u64>,
    health: HealthMonitor,
    stats: FuserStats,
    seel: Option<SeelBaseline>,
}

fn check_rotation(what: &'static str, r: &Matrix3<f64>) -> Result<(), FusionError> {
    let err = (r * r.transpose() - Matrix3::identity()).norm();
    let det = r.determinant();
    if !(err.is_finite() && err < 1e-6 && (det - 1.0).abs() < 1e-6) {
        return Err(FusionError::NotARotation { what, err, det });
    }
    Ok(())
}

fn finite3(v: Option<[f64; 3]>, flag: &mut bool) -> Option<Vector3<f64>> {
    let v = v?;
    if v.iter().all(|x| x.is_finite()) {
        Some(Vector3::from(v))
    } else {
        *flag = true;
        None
    }
}

impl Fuser {
    /// Builds the fusion from an alignment, the goniometer's two-point calibration, the
    /// parameters and, optionally, the reference IMUs' sensor-to-segment matrices (S1, S2).
    pub fn new(
        alignment: &AlignmentResult,
        calib: &TwoPointCalibration,
        params: &Params,
        reference_s: Option<(Matrix3<f64>, Matrix3<f64>)>,
    ) -> Result<Self, FusionError> {
        params.validate()?;
        let nominal = calib.coefficients()?;
        check_rotation("thigh alignment", &alignment.thigh.rotation)?;
        check_rotation("shank alignment", &alignment.shank.rotation)?;
        if let Some((s1, s2)) = &reference_s {
            check_rotation("reference S1", s1)?;
            check_rotation("reference S2", s2)?;
        }
        // theta = 0 of the gyro baseline: the static window's raw readings (or, for an
        // alignment given as rotations, the sensor-frame direction of the segment x axis).
        let up = |sa: &crate::alignment::SegmentAlignment| {
            if sa.static_mean.iter().all(|v| v.is_finite()) {
                sa.static_mean
            } else {
                let v = sa.rotation.transpose() * Vector3::x();
                [v.x, v.y, v.z]
            }
        };
        let seel = if params.seel.enabled {
            Some(SeelBaseline::new(
                &params.seel,
                params.gravity_mps2,
                up(&alignment.thigh),
                up(&alignment.shank),
            )?)
        } else {
            None
        };
        Ok(Self {
            seel,
            r1: alignment.thigh.rotation,
            r2: alignment.shank.rotation,
            nominal,
            kf: KalmanFilter::new(nominal, &params.filter, params.gravity_mps2),
            reference_s,
            last_t: None,
            health: HealthMonitor::new(&params.health, params.gravity_mps2),
            stats: FuserStats::default(),
        })
    }

    /// Nominal (Eq. 4) coefficients the filter started from.
    pub fn nominal(&self) -> Coefficients {
        self.nominal
    }

    /// Current coefficients and covariance.
    pub fn calibration(&self) -> CalibrationState {
        self.kf.state()
    }

    /// Counters so far.
    pub fn stats(&self) -> FuserStats {
        self.stats
    }

    /// Current sensor-to-segment rotations (thigh, shank).
    pub fn alignment(&self) -> (Matrix3<f64>, Matrix3<f64>) {
        (self.r1, self.r2)
    }

    /// The gyro baseline's identified joint axes, once available.
    pub fn joint_axes(&self) -> Option<crate::seel::JointAxes> {
        self.seel.as_ref().and_then(|s| s.axes().copied())
    }

    /// Replaces the sensor-to-segment rotations mid-stream (a re-alignment after a sensor
    /// slip, see `realign`). The filter state is kept: a slip that the filter absorbed as a
    /// goniometer offset is then pulled back by the following updates.
    pub fn set_alignment(
        &mut self,
        thigh: Matrix3<f64>,
        shank: Matrix3<f64>,
    ) -> Result<(), FusionError> {
        check_rotation("thigh alignment", &thigh)?;
        check_rotation("shank alignment", &shank)?;
        self.r1 = thigh;
        self.r2 = shank;
        Ok(())
    }

    /// Processes one frame: time update, prior (Eq. 12), measurement and angle update
    /// (Eq. 17-21) when both accelerations are present, baselines and health.
    pub fn push(&mut self, f: &SensorFrame) -> FusedFrame {
        let mut flags = FrameFlags::default();
        self.stats.frames += 1;
        let out_of_order = self.last_t.is_some_and(|l| f.t_ns < l);
        flags.out_of_order = out_of_order;
        if !out_of_order {
            let dt = self.last_t.map_or(0.0, |l| (f.t_ns - l) as f64 * 1e-9);
            self.kf.time_update(dt);
            self.last_t = Some(f.t_ns);
        }
        let e1 = finite3(f.acc_thigh, &mut flags.non_finite_accel).map(|v| self.r1 * v);
        let e2 = finite3(f.acc_shank, &mut flags.non_finite_accel).map(|v| self.r2 * v);
        let both = e1.zip(e2);
        if both.is_none() {
            self.stats.no_accel += 1;
        }
        let gonio_ok = f.delta_r.is_finite();
        flags.non_finite_goniometer = !gonio_ok;
        let mut innovation = None;
        let (mut theta_hy, mut theta_prior, mut theta_g) = (None, None, None);
        if gonio_ok {
            theta_g = Some(self.nominal.theta_deg(f.delta_r));
            theta_prior = Some(self.kf.prior_deg(f.delta_r));
            if let (Some((a, b)), false) = (both, out_of_order) {
                let rec = self.kf.measurement_update(f.delta_r, &a, &b);
                if rec.gated {
                    self.stats.gated += 1;
                } else {
                    self.stats.updates += 1;
                }
                innovation = Some(rec);
            }
            theta_hy = Some(self.kf.prior_deg(f.delta_r));
        }
        let theta_acc = both.and_then(|(a, b)| theta_acc_deg(&a, &b));
        let mut theta_r = None;
        if let (Some((s1, s2)), Some(q1), Some(q2)) = (&self.reference_s, f.q_thigh, f.q_shank) {
            theta_r = theta_r_deg(&q1, &q2, s1, s2);
            flags.non_finite_quat = theta_r.is_none();
        }
        let theta_gyro = self
            .seel
            .as_mut()
            .and_then(|s| s.push(f, theta_g).theta_gyro_deg);
        let mut health = None;
        if let (Some((a, b)), Some(th), false) = (both, theta_hy, out_of_order) {
            health = self.health.push(f.t_ns, &a, &b, th);
        }
        if flags.any() {
            self.stats.flagged += 1;
        }
        FusedFrame {
            t_ns: f.t_ns,
            theta_hy_deg: theta_hy,
            theta_prior_deg: theta_prior,
            theta_g_deg: theta_g,
            theta_acc_deg: theta_acc,
            theta_r_deg: theta_r,
            theta_gyro_deg: theta_gyro,
            calibration: self.kf.state(),
            innovation,
            acc_weight: None,
            health,
            acc_thigh_segment: e1.map(|v| [v.x, v.y, v.z]),
            acc_shank_segment: e2.map(|v| [v.x, v.y, v.z]),
            flags,
        }
    }

    /// Ends the run: the health report of the last, partial window.
    pub fn finish(&mut self) -> Option<HealthReport> {
        self.health.flush()
    }
}
