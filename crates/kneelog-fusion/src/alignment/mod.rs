//! Sensor-to-segment alignment of the two accelerometers (paper Section 2.2, Eq. 5-6).
//!
//! Step 1 (static, Eq. 5 relabelled): the mean static reading of each sensor gives
//! `R_s(beta, gamma)` that brings gravity onto the segment x axis.
//! Step 2 (flexions, Eq. 6): `alpha1, alpha2` minimise
//! `f = sum_k || Rx(a2) eta2*_k - R21(theta_g,k) Rx(a1) eta1*_k ||^2` (squared norms: a least-
//! squares version of the paper's sum of norms). Writing `Rx(a) = B0 + cos(a) B1 + sin(a) B2`
//! makes `f = S0 - 2 u(a2)^T M u(a1)` with `u(a) = (1, cos a, sin a)` and a 3x3 `M` summed once
//! over the frames, so the global grid search and the Newton refinement cost O(1) per point.

use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

use crate::frame::SensorFrame;
use crate::goniometer::{CalibrationError, TwoPointCalibration};
use crate::hinge::{decompose, r21, rs, rx, sensor_to_segment, static_angles};
use crate::validate::{ParamsError, at_least, non_negative, positive, require};

use serde::{Deserialize, Serialize};

pub mod axis;
pub mod robust;
pub mod session;

pub use robust::RobustParams;
pub use session::{SessionFit, StaticPose, calibrate};

/// Accelerometer alignment settings and failure thresholds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AlignmentParams {
    /// Fewest frames with an acceleration in the static window, per segment.
    pub min_static_frames: usize,
    /// Largest allowed accelerometer std in the static window (norm of per-axis std), m/s^2.
    pub max_static_std_mps2: f64,
    /// Largest allowed | |mean acceleration| - g | in the static window, m/s^2.
    pub max_static_gravity_deviation_mps2: f64,
    /// Fewest usable calibration-flexion frames.
    pub min_flexion_frames: usize,
    /// Smallest goniometer range (max - min of theta_g) over the flexions, degrees.
    pub min_flexion_range_deg: f64,
    /// Largest allowed RMS residual of Eq. 6 at the minimum, m/s^2.
    pub max_residual_rms_mps2: f64,
    /// Smallest mean |eta_xy| / |eta| over the flexion frames after alignment (dimensionless).
    pub min_xy_fraction: f64,
    /// Grid step of the global search over (-180, 180]^2, degrees.
    pub grid_step_deg: f64,
    /// Iteration cap of the local (damped Newton) refinement.
    pub refine_max_iter: usize,
    /// Noise floor used in the standard errors when the residual is smaller, m/s^2.
    pub noise_floor_mps2: f64,
    /// Largest allowed curvature-based standard error of alpha1 or alpha2, degrees (inf = off).
    pub max_alpha_sd_deg: f64,
    /// Minimum distance of the reported second local minimum from the best one, degrees.
    pub min_separation_deg: f64,
    /// The robust fit over a session's movement (`alignment::calibrate`).
    pub robust: RobustParams,
}

impl Default for AlignmentParams {
    fn default() -> Self {
        Self {
            min_static_frames: 50,
            max_static_std_mps2: 0.3,
            max_static_gravity_deviation_mps2: 1.0,
            min_flexion_frames: 100,
            min_flexion_range_deg: 30.0,
            max_residual_rms_mps2: 3.0,
            min_xy_fraction: 0.5,
            grid_step_deg: 2.0,
            refine_max_iter: 50,
            noise_floor_mps2: 0.1,
            max_alpha_sd_deg: 3.0,
            min_separation_deg: 20.0,
            robust: RobustParams::default(),
        }
    }
}

impl AlignmentParams {
    /// Checks ranges (called by `Params::validate`).
    pub fn validate(&self) -> Result<(), ParamsError> {
        at_least(
            "alignment.min_static_frames",
            self.min_static_frames,
            1,
            "must be >= 1",
        )?;
        at_least(
            "alignment.min_flexion_frames",
            self.min_flexion_frames,
            3,
            "must be >= 3",
        )?;
        positive("alignment.max_static_std_mps2", self.max_static_std_mps2)?;
        positive(
            "alignment.max_static_gravity_deviation_mps2",
            self.max_static_gravity_deviation_mps2,
        )?;
        non_negative(
            "alignment.min_flexion_range_deg",
            self.min_flexion_range_deg,
        )?;
        positive(
            "alignment.max_residual_rms_mps2",
            self.max_residual_rms_mps2,
        )?;
        non_negative("alignment.min_xy_fraction", self.min_xy_fraction)?;
        let g = self.grid_step_deg;
        require(
            g.is_finite() && (0.1..=30.0).contains(&g),
            "alignment.grid_step_deg",
            g,
            "must be in [0.1, 30]",
        )?;
        positive("alignment.noise_floor_mps2", self.noise_floor_mps2)?;
        // inf is allowed here: it disables the check (an unidentifiable alpha then passes).
        let sd = self.max_alpha_sd_deg;
        require(
            !sd.is_nan() && sd > 0.0,
            "alignment.max_alpha_sd_deg",
            sd,
            "must be > 0 (inf disables the check)",
        )?;
        non_negative("alignment.min_separation_deg", self.min_separation_deg)?;
        self.robust.validate()
    }
}

/// Which leg segment a sensor sits on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Segment {
    /// Upper leg (sensor 1).
    Thigh,
    /// Lower leg (sensor 2).
    Shank,
}

impl std::fmt::Display for Segment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Segment::Thigh => "thigh",
            Segment::Shank => "shank",
        })
    }
}

/// Why the alignment failed; each message says which check failed, the numbers, and what to do.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AlignmentError {
    /// The goniometer calibration is unusable.
    #[error("alignment: {0}")]
    Calibration(#[from] CalibrationError),
    /// Fewer static samples than required.
    #[error(
        "alignment: static window too short for the {segment} accelerometer: {frames} samples, need >= {min}; \
         record a longer quiet standing window (a few seconds)"
    )]
    StaticTooShort {
        /// Segment.
        segment: Segment,
        /// Samples found.
        frames: usize,
        /// Required.
        min: usize,
    },
    /// The static window moves too much.
    #[error(
        "alignment: static window is not static for the {segment} accelerometer: std {std_mps2:.3} m/s^2 > {max_mps2} m/s^2; \
         stand still during the static window or choose a quieter part"
    )]
    NotStatic {
        /// Segment.
        segment: Segment,
        /// Norm of the per-axis standard deviations, m/s^2.
        std_mps2: f64,
        /// Threshold.
        max_mps2: f64,
    },
    /// The static mean is not gravity-sized.
    #[error(
        "alignment: static mean of the {segment} accelerometer has magnitude {norm_mps2:.3} m/s^2, expected {gravity_mps2} +- {max_dev_mps2}; \
         check the accelerometer units/scale and that the sensor was at rest"
    )]
    StaticGravityMismatch {
        /// Segment.
        segment: Segment,
        /// |mean|, m/s^2.
        norm_mps2: f64,
        /// Expected gravity.
        gravity_mps2: f64,
        /// Allowed deviation.
        max_dev_mps2: f64,
    },
    /// A NaN or infinity in a calibration window.
    #[error(
        "alignment: non-finite {what} in the {window} window at frame {index} (t = {t_ns} ns); \
         repair or cut the data before aligning"
    )]
    NonFinite {
        /// `static` or `flexion`.
        window: &'static str,
        /// Index of the frame in its slice.
        index: usize,
        /// Time of the frame.
        t_ns: u64,
        /// Which quantity.
        what: &'static str,
    },
    /// Too few flexion frames with a goniometer reading and both accelerations.
    #[error(
        "alignment: {frames} usable calibration-flexion frames, need >= {min}; \
         record the three slow flexions with both accelerometers and the goniometer running"
    )]
    FlexionTooShort {
        /// Usable frames.
        frames: usize,
        /// Required.
        min: usize,
    },
    /// The flexions did not cover enough range.
    #[error(
        "alignment: calibration flexions cover only {range_deg:.1} deg of goniometer range, need >= {min_deg} deg; \
         flex the knee further (the paper uses about 0-90 deg)"
    )]
    FlexionTooSmall {
        /// max - min of theta_g, degrees.
        range_deg: f64,
        /// Required.
        min_deg: f64,
    },
    /// The hinge model does not explain the flexion data.
    #[error(
        "alignment: Eq. 6 residual at the best (alpha1, alpha2) = ({alpha1_deg:.1}, {alpha2_deg:.1}) deg is {rms_mps2:.3} m/s^2 RMS > {max_mps2} m/s^2; \
         flex more slowly, check the goniometer calibration sign/scale, and that the sensors did not move"
    )]
    ResidualTooLarge {
        /// RMS residual per frame, m/s^2.
        rms_mps2: f64,
        /// Threshold.
        max_mps2: f64,
        /// Best alpha1, degrees.
        alpha1_deg: f64,
        /// Best alpha2, degrees.
        alpha2_deg: f64,
    },
    /// Gravity stayed along the knee axis: the flexions carry no angle information.
    #[error(
        "alignment: gravity lies along the knee axis during the flexions (mean in-plane fraction {xy_fraction:.3} < {min}); \
         perform the calibration flexions standing (knee axis horizontal), not lying on the side"
    )]
    GravityAlongKneeAxis {
        /// Mean |eta_xy| / |eta| over the flexion frames, both segments.
        xy_fraction: f64,
        /// Threshold.
        min: f64,
    },
    /// The minimum is too flat in some direction, and that moves theta.
    #[error(
        "alignment: the minimum of Eq. 6 is poorly defined: sd(alpha1) = {alpha1_sd_deg:.2} deg, sd(alpha2) = {alpha2_sd_deg:.2} deg, max {max_deg} deg, \
         and that uncertainty moves theta_acc by {theta_effect_deg:.2} deg RMS (at most 1 deg is harmless); \
         a segment hardly tilted during the flexions (move the thigh too, e.g. a slight hip flexion or a one-leg squat)"
    )]
    PoorlyDefined {
        /// Standard error of alpha1, degrees (inf when unidentifiable).
        alpha1_sd_deg: f64,
        /// Standard error of alpha2, degrees.
        alpha2_sd_deg: f64,
        /// Threshold.
        max_deg: f64,
        /// RMS change of theta_acc over the flexions that the uncertainty causes, degrees.
        theta_effect_deg: f64,
    },
}

/// The alignment of one accelerometer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentAlignment {
    /// Rotation about the segment x axis from the flexion step (Eq. 6), degrees.
    pub alpha_deg: f64,
    /// Static-step angle about y (Eq. 5 relabelled), degrees.
    pub beta_deg: f64,
    /// Static-step angle about z (Eq. 5 relabelled), degrees.
    pub gamma_deg: f64,
    /// Sensor-to-segment rotation `Rx(alpha) R_s(beta, gamma)`.
    pub rotation: Matrix3<f64>,
    /// Mean raw static reading, m/s^2 (sensor frame).
    pub static_mean: [f64; 3],
    /// Norm of the per-axis std of the static reading, m/s^2.
    pub static_std_mps2: f64,
    /// Static samples used.
    pub static_frames: usize,
}

impl SegmentAlignment {
    /// Builds an alignment from a known sensor-to-segment rotation (e.g. the simulator's truth).
    pub fn from_rotation(rotation: Matrix3<f64>) -> Self {
        let (a, b, g) = decompose(&rotation);
        Self {
            alpha_deg: a.to_degrees(),
            beta_deg: b.to_degrees(),
            gamma_deg: g.to_degrees(),
            rotation,
            static_mean: [f64::NAN; 3],
            static_std_mps2: f64::NAN,
            static_frames: 0,
        }
    }
}

/// A separated local minimum of Eq. 6 other than the best one (ambiguity diagnosis).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SecondMinimum {
    /// alpha1 there, degrees.
    pub alpha1_deg: f64,
    /// alpha2 there, degrees.
    pub alpha2_deg: f64,
    /// RMS residual there, m/s^2.
    pub rms_mps2: f64,
    /// best RMS / this RMS (0 = clearly separated, near 1 = ambiguous).
    pub ratio: f64,
}

/// Result of the two-step alignment.
#[derive(Debug, Clone, PartialEq)]
pub struct AlignmentResult {
    /// Thigh accelerometer.
    pub thigh: SegmentAlignment,
    /// Shank accelerometer.
    pub shank: SegmentAlignment,
    /// RMS residual of Eq. 6 per flexion frame at the minimum, m/s^2.
    pub residual_rms_mps2: f64,
    /// Curvature-based standard error of alpha1, degrees.
    pub alpha1_sd_deg: f64,
    /// Curvature-based standard error of alpha2, degrees.
    pub alpha2_sd_deg: f64,
    /// The best separated other local minimum, if the grid has one.
    pub second_minimum: Option<SecondMinimum>,
    /// |change| of (alpha1, alpha2), degrees, if theta_g were 1% larger (row 0) or 1 deg
    /// larger (row 1): the alignment's sensitivity to the nominal goniometer calibration.
    pub gonio_sensitivity_deg: [[f64; 2]; 2],
    /// Flexion frames used.
    pub flexion_frames: usize,
    /// Goniometer range over the flexions, degrees.
    pub flexion_range_deg: f64,
    /// Mean in-plane fraction |eta_xy|/|eta| over the flexions after alignment.
    pub xy_fraction: f64,
    /// First static frame time used, ns.
    pub static_start_ns: u64,
    /// Last static frame time used, ns.
    pub static_end_ns: u64,
    /// First flexion frame time used, ns.
    pub flexion_start_ns: u64,
    /// Last flexion frame time used, ns.
    pub flexion_end_ns: u64,
    /// When sd(alpha) passed its limit: the RMS change of theta_acc over the flexions that
    /// the uncertainty causes, degrees (see [`MAX_ALPHA_EFFECT_DEG`]).
    pub alpha_effect_deg: Option<f64>,
}

impl AlignmentResult {
    /// An alignment from known rotations (no calibration statistics; times zero).
    pub fn from_rotations(thigh: Matrix3<f64>, shank: Matrix3<f64>) -> Self {
        Self {
            thigh: SegmentAlignment::from_rotation(thigh),
            shank: SegmentAlignment::from_rotation(shank),
            residual_rms_mps2: f64::NAN,
            alpha1_sd_deg: f64::NAN,
            alpha2_sd_deg: f64::NAN,
            second_minimum: None,
            gonio_sensitivity_deg: [[f64::NAN; 2]; 2],
            flexion_frames: 0,
            flexion_range_deg: f64::NAN,
            xy_fraction: f64::NAN,
            static_start_ns: 0,
            static_end_ns: 0,
            flexion_start_ns: 0,
            flexion_end_ns: 0,
            alpha_effect_deg: None,
        }
    }
}

/// Running sums of Eq. 6 so the objective, gradient and Hessian cost O(1) for any (a1, a2).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FlexionSums {
    /// `M[i][j] = sum_k (B_i eta2*)^T R21(theta_k) (B_j eta1*)`.
    pub m: Matrix3<f64>,
    /// `sum_k |eta1*|^2 + |eta2*|^2`.
    pub s0: f64,
    /// Frames accumulated.
    pub n: usize,
}

fn basis(e: &Vector3<f64>) -> [Vector3<f64>; 3] {
    [
        Vector3::new(e.x, 0.0, 0.0),
        Vector3::new(0.0, e.y, e.z),
        Vector3::new(0.0, e.z, -e.y),
    ]
}

fn u(a: f64) -> Vector3<f64> {
    Vector3::new(1.0, a.cos(), a.sin())
}
fn du(a: f64) -> Vector3<f64> {
    Vector3::new(0.0, -a.sin(), a.cos())
}
fn ddu(a: f64) -> Vector3<f64> {
    Vector3::new(0.0, -a.cos(), -a.sin())
}

impl FlexionSums {
    /// Adds one frame: goniometer angle (degrees) and the static-step-aligned accelerations.
    pub fn push(&mut self, theta_g_deg: f64, eta1s: &Vector3<f64>, eta2s: &Vector3<f64>) {
        // A weight of exactly 1 leaves every term as it was.
        self.push_weighted(theta_g_deg, eta1s, eta2s, 1.0);
    }

    /// [`FlexionSums::push`] with the frame's terms scaled by `weight` (>= 0): the objective,
    /// gradient and Hessian become the weighted sums, with the same closed forms.
    pub fn push_weighted(
        &mut self,
        theta_g_deg: f64,
        eta1s: &Vector3<f64>,
        eta2s: &Vector3<f64>,
        weight: f64,
    ) {
        let r = r21(theta_g_deg.to_radians());
        let b1 = basis(eta1s);
        let b2 = basis(eta2s);
        for (i, b2i) in b2.iter().enumerate() {
            for (j, b1j) in b1.iter().enumerate() {
                self.m[(i, j)] += weight * b2i.dot(&(r * b1j));
            }
        }
        self.s0 += weight * (eta1s.norm_squared() + eta2s.norm_squared());
        self.n += 1;
    }

    /// Eq. 6 objective (sum of squared residual norms) at (a1, a2) radians.
    pub fn objective(&self, a1: f64, a2: f64) -> f64 {
        (self.s0 - 2.0 * u(a2).dot(&(self.m * u(a1)))).max(0.0)
    }

    /// Analytic gradient of [`FlexionSums::objective`].
    pub fn gradient(&self, a1: f64, a2: f64) -> Vector2<f64> {
        Vector2::new(
            -2.0 * u(a2).dot(&(self.m * du(a1))),
            -2.0 * du(a2).dot(&(self.m * u(a1))),
        )
    }

    /// Analytic Hessian of [`FlexionSums::objective`].
    pub fn hessian(&self, a1: f64, a2: f64) -> Matrix2<f64> {
        let h11 = -2.0 * u(a2).dot(&(self.m * ddu(a1)));
        let h12 = -2.0 * du(a2).dot(&(self.m * du(a1)));
        let h22 = -2.0 * ddu(a2).dot(&(self.m * u(a1)));
        Matrix2::new(h11, h12, h12, h22)
    }
}

/// The minimiser found by [`fit_alphas`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlphaFit {
    /// alpha1, radians in (-pi, pi].
    pub alpha1: f64,
    /// alpha2, radians in (-pi, pi].
    pub alpha2: f64,
    /// Objective at the minimum.
    pub f_min: f64,
    /// Hessian at the minimum.
    pub hessian: Matrix2<f64>,
    /// Separated second local minimum (alpha1, alpha2, objective), radians.
    pub second: Option<(f64, f64, f64)>,
}

fn wrap_pi(a: f64) -> f64 {
    let mut w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w -= std::f64::consts::TAU;
    }
    w
}

fn torus_dist(a: (f64, f64), b: (f64, f64)) -> f64 {
    let d1 = wrap_pi(a.0 - b.0);
    let d2 = wrap_pi(a.1 - b.1);
    (d1 * d1 + d2 * d2).sqrt()
}

/// Damped-Newton (Levenberg-Marquardt) refinement from a starting point.
fn refine(s: &FlexionSums, start: (f64, f64), max_iter: usize) -> (f64, f64, f64) {
    let (mut a1, mut a2) = start;
    let mut f = s.objective(a1, a2);
    let mut lambda = 1e-3 * (s.s0 / s.n.max(1) as f64).max(1e-12);
    for _ in 0..max_iter {
        let g = s.gradient(a1, a2);
        let h = s.hessian(a1, a2);
        let mut accepted = false;
        for _ in 0..30 {
            let damped = h + Matrix2::identity() * lambda;
            let Some(inv) = damped.try_inverse() else {
                lambda *= 10.0;
                continue;
            };
            let step = -(inv * g);
            let (n1, n2) = (a1 + step.x, a2 + step.y);
            let fn_ = s.objective(n1, n2);
            if fn_ <= f && damped.determinant() > 0.0 && damped[(0, 0)] > 0.0 {
                let small = step.norm() < 1e-13;
                a1 = n1;
                a2 = n2;
                f = fn_;
                lambda = (lambda / 3.0).max(1e-15);
                accepted = !small;
                break;
            }
            lambda *= 10.0;
        }
        if !accepted {
            break;
        }
    }
    (wrap_pi(a1), wrap_pi(a2), f)
}

/// Global grid search over (-180, 180]^2 then local refinement of Eq. 6.
pub fn fit_alphas(s: &FlexionSums, p: &AlignmentParams) -> AlphaFit {
    let n = ((360.0 / p.grid_step_deg).round() as usize).max(8);
    let step = std::f64::consts::TAU / n as f64;
    let angles: Vec<f64> = (0..n)
        .map(|i| -std::f64::consts::PI + (i + 1) as f64 * step)
        .collect();
    let us: Vec<Vector3<f64>> = angles.iter().map(|&a| u(a)).collect();
    // grid[i2 * n + i1]; M u(a1) is shared by a whole column.
    let mut grid = vec![0.0; n * n];
    for (i1, u1) in us.iter().enumerate() {
        let mu1 = s.m * u1;
        for (i2, u2) in us.iter().enumerate() {
            grid[i2 * n + i1] = s.s0 - 2.0 * u2.dot(&mu1);
        }
    }
    let at = |i1: usize, i2: usize| grid[i2 * n + i1];
    let mut minima: Vec<(f64, usize, usize)> = Vec::new();
    for i2 in 0..n {
        for i1 in 0..n {
            let v = at(i1, i2);
            let idx = i2 * n + i1;
            let mut is_min = true;
            'nb: for d2 in [n - 1, 0, 1] {
                for d1 in [n - 1, 0, 1] {
                    if d1 == 0 && d2 == 0 {
                        continue;
                    }
                    let (j1, j2) = ((i1 + d1) % n, (i2 + d2) % n);
                    let w = at(j1, j2);
                    let jdx = j2 * n + j1;
                    if w < v || (w == v && jdx < idx) {
                        is_min = false;
                        break 'nb;
                    }
                }
            }
            if is_min {
                minima.push((v, i1, i2));
            }
        }
    }
    // Deterministic order: by value, then index.
    minima.sort_by(|a, b| a.0.total_cmp(&b.0).then((a.2, a.1).cmp(&(b.2, b.1))));
    let (_, b1, b2) = minima.first().copied().unwrap_or((0.0, n - 1, n - 1));
    let (a1, a2, f_min) = refine(s, (angles[b1], angles[b2]), p.refine_max_iter);
    let sep = p.min_separation_deg.to_radians();
    let mut second = None;
    for &(_, i1, i2) in minima.iter().skip(1).take(16) {
        let cand = (angles[i1], angles[i2]);
        if torus_dist(cand, (a1, a2)) < sep {
            continue;
        }
        let (c1, c2, fc) = refine(s, cand, p.refine_max_iter);
        if torus_dist((c1, c2), (a1, a2)) >= sep {
            second = Some((c1, c2, fc));
            break;
        }
    }
    AlphaFit {
        alpha1: a1,
        alpha2: a2,
        f_min,
        hessian: s.hessian(a1, a2),
        second,
    }
}

struct StaticStats {
    mean: Vector3<f64>,
    std_norm: f64,
    n: usize,
    t0: u64,
    t1: u64,
}

/// Under Strict the first failed quality check is the error; under Lenient it is kept.
struct Checker {
    checks: Checks,
    warnings: Vec<AlignmentError>,
}

impl Checker {
    fn new(checks: Checks) -> Self {
        Self {
            checks,
            warnings: Vec::new(),
        }
    }

    fn check(&mut self, e: AlignmentError) -> Result<(), AlignmentError> {
        match self.checks {
            Checks::Strict => Err(e),
            Checks::Lenient => {
                self.warnings.push(e);
                Ok(())
            }
        }
    }

    /// The Eq. 6 residual RMS over `nf` frames, checked against `max_residual_rms_mps2`.
    fn residual(
        &mut self,
        fit: &AlphaFit,
        nf: f64,
        a: &AlignmentParams,
    ) -> Result<f64, AlignmentError> {
        let rms = (fit.f_min / nf).sqrt();
        if rms > a.max_residual_rms_mps2 {
            self.check(AlignmentError::ResidualTooLarge {
                rms_mps2: rms,
                max_mps2: a.max_residual_rms_mps2,
                alpha1_deg: fit.alpha1.to_degrees(),
                alpha2_deg: fit.alpha2.to_degrees(),
            })?;
        }
        Ok(rms)
    }
}

/// Both segments' static statistics and the tilts (Eq. 5) from their mean gravity.
struct StaticTilts {
    st1: StaticStats,
    st2: StaticStats,
    beta1: f64,
    gamma1: f64,
    beta2: f64,
    gamma2: f64,
    rs1: Matrix3<f64>,
    rs2: Matrix3<f64>,
}

/// The static window's statistics and tilts, shared by both procedures.
fn static_tilts(
    static_frames: &[SensorFrame],
    a: &AlignmentParams,
    gravity_mps2: f64,
) -> Result<StaticTilts, AlignmentError> {
    let st1 = static_stats(static_frames, Segment::Thigh, a, gravity_mps2)?;
    let st2 = static_stats(static_frames, Segment::Shank, a, gravity_mps2)?;
    let (beta1, gamma1) = static_angles(&st1.mean);
    let (beta2, gamma2) = static_angles(&st2.mean);
    let rs1 = rs(beta1, gamma1);
    let rs2 = rs(beta2, gamma2);
    Ok(StaticTilts {
        st1,
        st2,
        beta1,
        gamma1,
        beta2,
        gamma2,
        rs1,
        rs2,
    })
}

fn check_finite3(v: &[f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn static_stats(
    frames: &[SensorFrame],
    segment: Segment,
    a: &AlignmentParams,
    gravity_mps2: f64,
) -> Result<StaticStats, AlignmentError> {
    let mut sum = Vector3::zeros();
    let mut n = 0usize;
    let (mut t0, mut t1) = (u64::MAX, 0u64);
    let pick = |f: &SensorFrame| match segment {
        Segment::Thigh => f.acc_thigh,
        Segment::Shank => f.acc_shank,
    };
    for (index, f) in frames.iter().enumerate() {
        let Some(v) = pick(f) else { continue };
        if !check_finite3(&v) {
            return Err(AlignmentError::NonFinite {
                window: "static",
                index,
                t_ns: f.t_ns,
                what: match segment {
                    Segment::Thigh => "thigh acceleration",
                    Segment::Shank => "shank acceleration",
                },
            });
        }
        sum += Vector3::from(v);
        n += 1;
        t0 = t0.min(f.t_ns);
        t1 = t1.max(f.t_ns);
    }
    if n < a.min_static_frames {
        return Err(AlignmentError::StaticTooShort {
            segment,
            frames: n,
            min: a.min_static_frames,
        });
    }
    let mean = sum / n as f64;
    let mut var = Vector3::zeros();
    for v in frames.iter().filter_map(pick) {
        let d = Vector3::from(v) - mean;
        var += d.component_mul(&d);
    }
    let std_norm = (var.sum() / n as f64).sqrt();
    if std_norm > a.max_static_std_mps2 {
        return Err(AlignmentError::NotStatic {
            segment,
            std_mps2: std_norm,
            max_mps2: a.max_static_std_mps2,
        });
    }
    let norm = mean.norm();
    if (norm - gravity_mps2).abs() > a.max_static_gravity_deviation_mps2 {
        return Err(AlignmentError::StaticGravityMismatch {
            segment,
            norm_mps2: norm,
            gravity_mps2,
            max_dev_mps2: a.max_static_gravity_deviation_mps2,
        });
    }
    Ok(StaticStats {
        mean,
        std_norm,
        n,
        t0,
        t1,
    })
}

type Accumulated = (FlexionSums, f64, f64, u64, u64);

fn accumulate(
    flexion_frames: &[SensorFrame],
    theta_of: &dyn Fn(f64) -> f64,
    rs1: &Matrix3<f64>,
    rs2: &Matrix3<f64>,
) -> Result<Accumulated, AlignmentError> {
    let mut sums = FlexionSums::default();
    let (mut tmin, mut tmax) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut f0, mut f1) = (u64::MAX, 0u64);
    for (index, f) in flexion_frames.iter().enumerate() {
        let nonfinite = |what| AlignmentError::NonFinite {
            window: "flexion",
            index,
            t_ns: f.t_ns,
            what,
        };
        if !f.delta_r.is_finite() {
            return Err(nonfinite("goniometer delta_r"));
        }
        let (Some(e1), Some(e2)) = (f.acc_thigh, f.acc_shank) else {
            continue;
        };
        if !check_finite3(&e1) {
            return Err(nonfinite("thigh acceleration"));
        }
        if !check_finite3(&e2) {
            return Err(nonfinite("shank acceleration"));
        }
        let th = theta_of(f.delta_r);
        sums.push(th, &(rs1 * Vector3::from(e1)), &(rs2 * Vector3::from(e2)));
        tmin = tmin.min(th);
        tmax = tmax.max(th);
        f0 = f0.min(f.t_ns);
        f1 = f1.max(f.t_ns);
    }
    Ok((sums, tmin, tmax, f0, f1))
}

/// The largest RMS change of theta_acc, degrees, over the flexion frames that moving
/// (alpha1, alpha2) by their standard errors may cause before a poorly defined minimum of
/// Eq. 6 counts as a failure: an angle the data hardly fix is harmless when it hardly moves
/// theta (a thigh that stayed upright: gravity along its x axis, which Rx leaves alone).
pub const MAX_ALPHA_EFFECT_DEG: f64 = 1.0;

/// The largest perturbation of an alpha used to judge that effect, degrees (an
/// unidentifiable alpha has an infinite standard error).
const MAX_ALPHA_PERTURBATION_DEG: f64 = 30.0;

/// How [`two_step`] treats the quality checks of the alignment (Eq. 6 residual, gravity's
/// in-plane fraction, conditioning); too little or non-finite data is an error either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Checks {
    /// A failed quality check is an error (the paper's procedure, `fuse --strict`).
    Strict,
    /// A failed quality check is reported with the alignment, which is still computed.
    Lenient,
}

/// An alignment and the quality checks it failed (always empty under [`Checks::Strict`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Aligned {
    /// The alignment.
    pub result: AlignmentResult,
    /// Failed quality checks, in the order they were made.
    pub warnings: Vec<AlignmentError>,
    /// What the fit chose and why, when that is worth saying (not a failed check).
    pub notes: Vec<String>,
}

/// RMS change of theta_acc (degrees) over `frames` when the flexion-step angles move from
/// (`alpha1`, `alpha2`) by (`d1`, `d2`) radians, both signs, the larger of the two.
pub fn alpha_effect_deg(
    frames: &[SensorFrame],
    rs1: &Matrix3<f64>,
    rs2: &Matrix3<f64>,
    (alpha1, alpha2): (f64, f64),
    (d1, d2): (f64, f64),
) -> f64 {
    let angle = |a1: f64, a2: f64, e1: &[f64; 3], e2: &[f64; 3]| {
        let v1 = rx(a1) * rs1 * Vector3::from(*e1);
        let v2 = rx(a2) * rs2 * Vector3::from(*e2);
        crate::baselines::theta_acc_deg(&v1, &v2)
    };
    let mut worst: f64 = 0.0;
    for sign in [1.0, -1.0] {
        let (mut sum, mut n) = (0.0, 0usize);
        for f in frames {
            let (Some(e1), Some(e2)) = (f.acc_thigh, f.acc_shank) else {
                continue;
            };
            if let (Some(t0), Some(t1)) = (
                angle(alpha1, alpha2, &e1, &e2),
                angle(alpha1 + sign * d1, alpha2 + sign * d2, &e1, &e2),
            ) {
                let d = (t1 - t0 + 180.0).rem_euclid(360.0) - 180.0;
                sum += d * d;
                n += 1;
            }
        }
        if n > 0 {
            worst = worst.max((sum / n as f64).sqrt());
        }
    }
    worst
}

/// The note for an alpha whose spread passed its limit but whose effect on theta is within
/// [`MAX_ALPHA_EFFECT_DEG`]: no failed check, said and gone on with.
fn harmless_note(r: &AlignmentResult, a: &AlignmentParams) -> Option<String> {
    let effect = r.alpha_effect_deg?;
    (effect <= MAX_ALPHA_EFFECT_DEG).then(|| {
        format!(
            "sd(alpha) {:.1} / {:.1} deg is above {} deg, but moves theta_acc by only {effect:.2} deg RMS: harmless, going on",
            r.alpha1_sd_deg, r.alpha2_sd_deg, a.max_alpha_sd_deg
        )
    })
}

/// In-plane fraction after alignment: the mean |eta_xy| / |eta| of both sensors over the
/// flexion frames (a second pass over the borrowed frames).
fn xy_fraction(flexion_frames: &[SensorFrame], r1: &Matrix3<f64>, r2: &Matrix3<f64>) -> f64 {
    let mut frac = 0.0;
    let mut nfrac = 0usize;
    for f in flexion_frames {
        let (Some(e1), Some(e2)) = (f.acc_thigh, f.acc_shank) else {
            continue;
        };
        for (r, e) in [(r1, e1), (r2, e2)] {
            let v = r * Vector3::from(e);
            let n = v.norm();
            if n > 0.0 {
                frac += (v.x * v.x + v.y * v.y).sqrt() / n;
                nfrac += 1;
            }
        }
    }
    if nfrac > 0 { frac / nfrac as f64 } else { 0.0 }
}

/// Standard errors of (alpha1, alpha2), degrees, from the curvature at the minimum; infinite
/// when the Hessian is not positive definite.
fn alpha_sds(fit: &AlphaFit, nf: f64, a: &AlignmentParams) -> (f64, f64) {
    // Covariance of (a1, a2) ~ 2 sigma^2 H^-1 for a least-squares objective (H ~ 2 J^T J).
    let dof = (3.0 * nf - 2.0).max(1.0);
    let sigma2 = (fit.f_min / dof).max(a.noise_floor_mps2 * a.noise_floor_mps2);
    let h = fit.hessian;
    let det = h[(0, 0)] * h[(1, 1)] - h[(0, 1)] * h[(1, 0)];
    if det > 0.0 && h[(0, 0)] > 0.0 {
        let v1 = 2.0 * sigma2 * h[(1, 1)] / det;
        let v2 = 2.0 * sigma2 * h[(0, 0)] / det;
        (v1.sqrt().to_degrees(), v2.sqrt().to_degrees())
    } else {
        // A flat (or rounding-negative) direction: the alpha it mostly moves is undefined,
        // the other keeps its conditional spread, so the effect on theta is judged per angle.
        let e = nalgebra::SymmetricEigen::new(h);
        let k = if e.eigenvalues[0] <= e.eigenvalues[1] {
            0
        } else {
            1
        };
        let flat = e.eigenvectors.column(k);
        let cond = |i: usize| {
            if h[(i, i)] > 0.0 {
                (2.0 * sigma2 / h[(i, i)]).sqrt().to_degrees()
            } else {
                f64::INFINITY
            }
        };
        if flat[0].abs() >= flat[1].abs() {
            (f64::INFINITY, cond(1))
        } else {
            (cond(0), f64::INFINITY)
        }
    }
}

/// How far the alphas would move if the nominal goniometer were off by 1% in scale or
/// 1 deg in offset (refits from the minimum): large values mean Eq. 6 trades goniometer
/// error against alignment, e.g. when the thigh tilt is proportional to the knee angle.
fn gonio_sensitivity(
    flexion_frames: &[SensorFrame],
    coeffs: &crate::goniometer::Coefficients,
    (rs1, rs2): (&Matrix3<f64>, &Matrix3<f64>),
    fit: &AlphaFit,
    a: &AlignmentParams,
) -> Result<[[f64; 2]; 2], AlignmentError> {
    let mut sens = [[0.0; 2]; 2];
    for (row, k, o) in [(0usize, 1.01f64, 0.0f64), (1, 1.0, 1.0)] {
        let (ps, ..) = accumulate(flexion_frames, &|dr| k * coeffs.theta_deg(dr) + o, rs1, rs2)?;
        let (p1, p2, _) = refine(&ps, (fit.alpha1, fit.alpha2), a.refine_max_iter);
        sens[row] = [
            wrap_pi(p1 - fit.alpha1).to_degrees().abs(),
            wrap_pi(p2 - fit.alpha2).to_degrees().abs(),
        ];
    }
    Ok(sens)
}

/// The paper's two-step accelerometer alignment from a static window and the calibration
/// flexions (raw sensor-frame accelerations; frames lacking data are skipped), with the
/// quality checks strict or lenient (see [`Checks`]). `pipeline::align` and
/// `pipeline::align_with` call it with the aggregate parameters.
pub fn two_step(
    static_frames: &[SensorFrame],
    flexion_frames: &[SensorFrame],
    calib: &TwoPointCalibration,
    a: &AlignmentParams,
    gravity_mps2: f64,
    checks: Checks,
) -> Result<Aligned, AlignmentError> {
    let mut checker = Checker::new(checks);
    let coeffs = calib.coefficients()?;
    let StaticTilts {
        st1,
        st2,
        beta1,
        gamma1,
        beta2,
        gamma2,
        rs1,
        rs2,
    } = static_tilts(static_frames, a, gravity_mps2)?;

    let (sums, tmin, tmax, f0, f1) =
        accumulate(flexion_frames, &|dr| coeffs.theta_deg(dr), &rs1, &rs2)?;
    if sums.n < a.min_flexion_frames {
        return Err(AlignmentError::FlexionTooShort {
            frames: sums.n,
            min: a.min_flexion_frames,
        });
    }
    let range = tmax - tmin;
    if range < a.min_flexion_range_deg {
        return Err(AlignmentError::FlexionTooSmall {
            range_deg: range,
            min_deg: a.min_flexion_range_deg,
        });
    }
    let fit = fit_alphas(&sums, a);
    let nf = sums.n as f64;
    let rms = checker.residual(&fit, nf, a)?;
    let r1 = rx(fit.alpha1) * rs1;
    let r2 = rx(fit.alpha2) * rs2;
    let xy_fraction = xy_fraction(flexion_frames, &r1, &r2);
    if xy_fraction < a.min_xy_fraction {
        checker.check(AlignmentError::GravityAlongKneeAxis {
            xy_fraction,
            min: a.min_xy_fraction,
        })?;
    }
    let (sd1, sd2) = alpha_sds(&fit, nf, a);
    // A spread beyond the limit fails only if it moves theta: judged by its effect on the
    // accelerometer angle over the same frames.
    let mut alpha_effect = 0.0;
    let mut judged = false;
    if !(sd1 <= a.max_alpha_sd_deg && sd2 <= a.max_alpha_sd_deg) {
        let d = |sd: f64| sd.min(MAX_ALPHA_PERTURBATION_DEG).to_radians();
        judged = true;
        alpha_effect = alpha_effect_deg(
            flexion_frames,
            &rs1,
            &rs2,
            (fit.alpha1, fit.alpha2),
            (d(sd1), d(sd2)),
        );
        if alpha_effect.is_nan() || alpha_effect > MAX_ALPHA_EFFECT_DEG {
            checker.check(AlignmentError::PoorlyDefined {
                alpha1_sd_deg: sd1,
                alpha2_sd_deg: sd2,
                max_deg: a.max_alpha_sd_deg,
                theta_effect_deg: alpha_effect,
            })?;
        }
    }
    let sens = gonio_sensitivity(flexion_frames, &coeffs, (&rs1, &rs2), &fit, a)?;
    let second_minimum = fit.second.map(|(s1, s2, fs)| {
        let rms2 = (fs / nf).sqrt();
        SecondMinimum {
            alpha1_deg: s1.to_degrees(),
            alpha2_deg: s2.to_degrees(),
            rms_mps2: rms2,
            ratio: if rms2 > 0.0 { rms / rms2 } else { 1.0 },
        }
    });
    let seg = |alpha: f64, beta: f64, gamma: f64, st: &StaticStats| SegmentAlignment {
        alpha_deg: alpha.to_degrees(),
        beta_deg: beta.to_degrees(),
        gamma_deg: gamma.to_degrees(),
        rotation: sensor_to_segment(alpha, beta, gamma),
        static_mean: [st.mean.x, st.mean.y, st.mean.z],
        static_std_mps2: st.std_norm,
        static_frames: st.n,
    };
    let result = AlignmentResult {
        thigh: seg(fit.alpha1, beta1, gamma1, &st1),
        shank: seg(fit.alpha2, beta2, gamma2, &st2),
        residual_rms_mps2: rms,
        alpha1_sd_deg: sd1,
        alpha2_sd_deg: sd2,
        second_minimum,
        gonio_sensitivity_deg: sens,
        flexion_frames: sums.n,
        flexion_range_deg: range,
        xy_fraction,
        static_start_ns: st1.t0.min(st2.t0),
        static_end_ns: st1.t1.max(st2.t1),
        flexion_start_ns: f0,
        flexion_end_ns: f1,
        alpha_effect_deg: judged.then_some(alpha_effect),
    };
    let notes = harmless_note(&result, a).into_iter().collect();
    Ok(Aligned {
        result,
        warnings: checker.warnings,
        notes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    type Frames = Vec<(f64, Vector3<f64>, Vector3<f64>)>;

    fn sums_fixture() -> (FlexionSums, Frames) {
        let mut s = FlexionSums::default();
        let mut data = Vec::new();
        for k in 0..200 {
            let t = k as f64 * 0.05;
            let th = 40.0 * (1.0 - t.cos());
            let e1 = Vector3::new(
                9.0 + 0.3 * t.sin(),
                2.0 * (0.7 * t).sin(),
                -1.0 + 0.2 * t.cos(),
            );
            let e2 = Vector3::new(8.0 * (0.3 * t).cos(), 3.0, 1.5 * t.sin());
            s.push(th, &e1, &e2);
            data.push((th, e1, e2));
        }
        (s, data)
    }

    #[test]
    fn closed_form_objective_matches_direct_sum() {
        let (s, data) = sums_fixture();
        for (a1, a2) in [(0.0, 0.0), (0.4, -1.2), (2.5, 3.0), (-3.0, 0.7)] {
            let direct: f64 = data
                .iter()
                .map(|(th, e1, e2)| {
                    (rx(a2) * e2 - r21(th.to_radians()) * rx(a1) * e1).norm_squared()
                })
                .sum();
            let got = s.objective(a1, a2);
            assert!(
                (got - direct).abs() < 1e-9 * direct.max(1.0),
                "{got} vs {direct}"
            );
        }
    }

    #[test]
    fn gradient_and_hessian_match_finite_differences() {
        let (s, _) = sums_fixture();
        let h = 1e-6;
        for (a1, a2) in [(0.1, 0.2), (-1.4, 2.2), (3.0, -2.9)] {
            let g = s.gradient(a1, a2);
            let fd1 = (s.objective(a1 + h, a2) - s.objective(a1 - h, a2)) / (2.0 * h);
            let fd2 = (s.objective(a1, a2 + h) - s.objective(a1, a2 - h)) / (2.0 * h);
            let scale = 1.0 + g.norm();
            assert!((g.x - fd1).abs() < 1e-5 * scale && (g.y - fd2).abs() < 1e-5 * scale);
            let hs = s.hessian(a1, a2);
            let gp = s.gradient(a1 + h, a2);
            let gm = s.gradient(a1 - h, a2);
            let col = (gp - gm) / (2.0 * h);
            assert!((col.x - hs[(0, 0)]).abs() < 1e-4 * (1.0 + hs.norm()));
            assert!((col.y - hs[(1, 0)]).abs() < 1e-4 * (1.0 + hs.norm()));
            let gp = s.gradient(a1, a2 + h);
            let gm = s.gradient(a1, a2 - h);
            let col = (gp - gm) / (2.0 * h);
            assert!((col.y - hs[(1, 1)]).abs() < 1e-4 * (1.0 + hs.norm()));
        }
    }
}
