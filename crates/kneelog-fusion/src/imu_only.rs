//! IMU-only knee angle, for sessions without a goniometer (docs/fusion.md, "IMU-only path").
//!
//! Everything the goniometer gives the paper's method is taken from the IMUs instead:
//! - the joint axes `j1, j2` from the gyros (Seel et al. 2014's criterion, each axis kept
//!   horizontal in the zero pose); the pairing of their signs, which a sagittal movement
//!   cannot show (the two pairings are mirror images), from the knee's range (the wrong one
//!   hyperextends far as the shank swings) or, when that does not decide, from the units
//!   being strapped alike (like axes);
//! - the zero (standing) pose from a calm stretch in which the two units read gravity most
//!   alike (Eq. 5's upright assumption; units strapped alike read the same axis along their
//!   segment when the knee is straight), a quiet stand preferred over a calm instant of gait;
//! - the flexion sign from the knee's range: it flexes far (sitting, swing) and hardly
//!   hyperextends, so the angle's larger excursion from the zero pose is positive.
//!
//! The angle is then Seel's: the gyro flexion rate `g2 . j2 - g1 . j1` integrated, drift-
//! corrected towards the accelerometer angle `theta_acc` (gravity in the joint planes) in
//! frames where both units read about `g` ([`SeelBaseline`]). Pure math: frames in, angles out.

use nalgebra::{Matrix3, Vector3};

use crate::frame::SensorFrame;
use crate::seel::{IdentifySample, JointAxes, SeelBaseline, SeelError, SeelParams};

/// Length of the windows searched for the zero pose, s.
pub const POSE_WINDOW_S: f64 = 0.25;
/// A window can be the zero pose when its mean `|g1| + |g2|` is below this, rad/s.
pub const POSE_MAX_RATE_RAD_S: f64 = 2.0;
/// ... and the norm of each unit's mean acceleration is within this of gravity, m/s^2.
pub const POSE_MAX_GRAVITY_DEVIATION_MPS2: f64 = 1.0;
/// Pose score added per rad/s of mean gyro rate, degrees: a still stand is preferred to a
/// calm instant of gait whose readings are a little more alike.
pub const POSE_RATE_PENALTY_DEG: f64 = 10.0;
/// A pose window whose mean `|g1| + |g2|` is below this is quiet: its mean gyro readings are
/// taken as the gyros' biases, rad/s.
pub const QUIET_RATE_RAD_S: f64 = 0.15;
/// The zero pose is doubtful when the units' gravity readings there differ by more than this
/// (the units may not be strapped alike, or the session holds no straight-knee moment), deg.
pub const MAX_POSE_ALIKE_DEG: f64 = 35.0;
/// Largest offset the percentile rule may apply, degrees.
pub const MAX_OFFSET_DEG: f64 = 30.0;
/// Hyperextension a knee reaches without a wrong pairing, degrees.
pub const HYPEREXTENSION_FREE_DEG: f64 = 10.0;
/// The knee's range decides the pairing when one pairing's hyperextension (mean square
/// beyond [`HYPEREXTENSION_FREE_DEG`]) exceeds this, deg^2 ...
pub const MIN_HYPEREXTENSION_DEG2: f64 = 1.0;
/// ... and is this many times the other's.
pub const HYPEREXTENSION_CONTRAST: f64 = 3.0;
/// Grid step of the constrained joint-axis fit, degrees (then refined tenfold finer).
pub const AXIS_GRID_DEG: f64 = 2.0;
/// Seel's axis of a segment is replaced by the segment's dominant horizontal rotation axis
/// (horizontal in the zero pose, as a knee axis is when standing) when the gyro energy about
/// it is below this fraction of the energy about that axis (the segment hardly rotated about
/// the knee, and the fit is ill-conditioned for it).
pub const MIN_AXIS_ENERGY_RATIO: f64 = 0.5;
/// Fewest frames with both accelerometers and both gyros.
pub const MIN_FRAMES: usize = 100;
/// Spread of `| |a_i| - g |` in the per-frame quality, m/s^2.
pub const QUALITY_GRAVITY_SD_MPS2: f64 = 1.0;
/// Spread of the gyro angle's disagreement with `theta_acc` in the per-frame quality, deg.
pub const QUALITY_AGREEMENT_SD_DEG: f64 = 10.0;

/// Why no IMU-only angle could be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImuOnlyError {
    /// Too few frames hold both accelerometers and both gyroscopes.
    #[error(
        "imu-only: {frames} frames with both accelerometers and both gyroscopes, need at least {min}; the IMU-only angle needs gyroscopes on both segments"
    )]
    TooFewFrames {
        /// Usable frames.
        frames: usize,
        /// Required.
        min: usize,
    },
    /// No calm stretch to take the zero pose from.
    #[error(
        "imu-only: no {window_s} s stretch in which both units are calm (mean gyro rate < {max_rate} rad/s, acceleration within {max_dev} m/s^2 of g): the zero pose needs one"
    )]
    NoPose {
        /// Window length, s.
        window_s: f64,
        /// Rate limit, rad/s.
        max_rate: f64,
        /// Gravity deviation limit, m/s^2.
        max_dev: f64,
    },
    /// The joint axes could not be identified or define no joint plane.
    #[error("imu-only: {0}")]
    Seel(#[from] SeelError),
}

/// What the IMU-only path took from the session before the first angle.
#[derive(Debug, Clone, PartialEq)]
pub struct ImuOnlySetup {
    /// Joint axes in the sensor frames, signs fixed (flexion positive, pairing from the knee's
    /// range or the mounting).
    pub axes: JointAxes,
    /// Mean raw readings of the thigh and shank accelerometers in the zero pose, m/s^2.
    pub up: [[f64; 3]; 2],
    /// Subtracted from the angle, degrees: 0 after a quiet stand; otherwise the angle's 5th
    /// percentile over the frames with motion (the knee's most extended moments of the
    /// movement are taken as straight).
    pub offset_deg: f64,
    /// Gyro biases subtracted before integration (zero unless the zero pose is quiet), rad/s.
    pub gyro_bias: [[f64; 3]; 2],
    /// First and last frame time of the zero pose, ns.
    pub pose_ns: (u64, u64),
    /// The zero pose is a quiet stand (not a calm instant of movement).
    pub pose_quiet: bool,
    /// Angle between the two units' gravity readings in the zero pose, degrees.
    pub pose_alike_deg: f64,
    /// `1 - h_right / h_wrong` of the two pairings' hyperextensions when the knee's range
    /// decided the pairing; 0 when the mounting prior did.
    pub pairing_contrast: f64,
    /// Sensor-to-segment rotations (thigh, shank): rows `x` (up in the zero pose), `y`
    /// (`z x x`), `z` (the joint axis).
    pub rotations: [Matrix3<f64>; 2],
    /// What is doubtful about this setup, one sentence each.
    pub warnings: Vec<String>,
}

/// One frame of the IMU-only path.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ImuOnlyFrame {
    /// Frame time, ns.
    pub t_ns: u64,
    /// The IMU-only knee angle (gyro integration with accelerometer drift correction), deg.
    pub theta_deg: Option<f64>,
    /// The accelerometer angle alone (gravity in the joint planes), degrees.
    pub theta_acc_deg: Option<f64>,
    /// How well the accelerometers back this frame's angle, 0..1: both read about `g` and
    /// `theta_acc` agrees with the gyro angle (0 without the data).
    pub quality: f64,
    /// Thigh acceleration in the segment frame, m/s^2.
    pub acc_thigh_segment: Option<[f64; 3]>,
    /// Shank acceleration in the segment frame, m/s^2.
    pub acc_shank_segment: Option<[f64; 3]>,
}

/// Per-frame estimator once the setup is known.
#[derive(Debug, Clone)]
pub struct ImuOnlyEstimator {
    base: SeelBaseline,
    bias: [Vector3<f64>; 2],
    rotations: [Matrix3<f64>; 2],
    gravity: f64,
    offset: f64,
}

fn finite3(v: Option<[f64; 3]>) -> Option<Vector3<f64>> {
    v.filter(|a| a.iter().all(|x| x.is_finite()))
        .map(Vector3::from)
}

/// The frame's four IMU vectors, when all are there and finite.
fn imu4(f: &SensorFrame) -> Option<[Vector3<f64>; 4]> {
    Some([
        finite3(f.acc_thigh)?,
        finite3(f.acc_shank)?,
        finite3(f.gyro_thigh)?,
        finite3(f.gyro_shank)?,
    ])
}

fn wrap180(a: f64) -> f64 {
    (a + 180.0).rem_euclid(360.0) - 180.0
}

/// The baseline's settings for this path: always on, whatever `seel.enabled` says (the
/// IMU-only angle is the only angle such a session gets).
fn seel_params(p: &SeelParams) -> SeelParams {
    SeelParams {
        enabled: true,
        ..p.clone()
    }
}

impl ImuOnlyEstimator {
    /// An estimator for a session whose setup was found by [`setup`].
    pub fn new(
        s: &ImuOnlySetup,
        params: &SeelParams,
        gravity_mps2: f64,
    ) -> Result<Self, ImuOnlyError> {
        let base =
            SeelBaseline::with_axes(&seel_params(params), gravity_mps2, s.up[0], s.up[1], s.axes)?;
        Ok(Self {
            base,
            bias: [Vector3::from(s.gyro_bias[0]), Vector3::from(s.gyro_bias[1])],
            rotations: s.rotations,
            gravity: gravity_mps2,
            offset: s.offset_deg,
        })
    }

    /// One frame (in time order) in, its angles out.
    pub fn push(&mut self, f: &SensorFrame) -> ImuOnlyFrame {
        let mut g = *f;
        let unbias = |v: Option<[f64; 3]>, b: &Vector3<f64>| {
            finite3(v).map(|x| {
                let y = x - b;
                [y.x, y.y, y.z]
            })
        };
        g.gyro_thigh = unbias(f.gyro_thigh, &self.bias[0]);
        g.gyro_shank = unbias(f.gyro_shank, &self.bias[1]);
        let o = self.base.push(&g, None);
        let (a1, a2) = (finite3(f.acc_thigh), finite3(f.acc_shank));
        let seg = |a: Option<Vector3<f64>>, r: &Matrix3<f64>| {
            a.map(|a| {
                let s = r * a;
                [s.x, s.y, s.z]
            })
        };
        let quality = match (a1, a2, o.theta_gyro_deg, o.theta_acc_deg) {
            (Some(a1), Some(a2), Some(th), Some(ta)) => {
                let w = |a: &Vector3<f64>| {
                    let d = (a.norm() - self.gravity) / QUALITY_GRAVITY_SD_MPS2;
                    (-0.5 * d * d).exp()
                };
                let d = wrap180(ta - th) / QUALITY_AGREEMENT_SD_DEG;
                w(&a1) * w(&a2) * (-0.5 * d * d).exp()
            }
            _ => 0.0,
        };
        ImuOnlyFrame {
            t_ns: f.t_ns,
            theta_deg: o.theta_gyro_deg.map(|t| wrap180(t - self.offset)),
            theta_acc_deg: o.theta_acc_deg.map(|t| wrap180(t - self.offset)),
            quality,
            acc_thigh_segment: seg(a1, &self.rotations[0]),
            acc_shank_segment: seg(a2, &self.rotations[1]),
        }
    }
}

/// A frame with all four IMU vectors: its time and acc thigh, acc shank, gyro thigh, gyro shank.
type Usable = (u64, [Vector3<f64>; 4]);

/// The calm window whose two gravity readings are most alike: (start, end) indices into
/// `usable`, its score parts and mean vectors.
struct Pose {
    range: (usize, usize),
    alike_deg: f64,
    rate: f64,
    mean: [Vector3<f64>; 4],
}

/// The zero pose: over every [`POSE_WINDOW_S`] window of calm frames, the smallest
/// `angle(a1, a2) + POSE_RATE_PENALTY_DEG * mean rate`.
fn find_pose(usable: &[Usable], gravity: f64, max_rate: f64, max_dev: f64) -> Option<Pose> {
    let n = usable.len();
    // Prefix sums of the four vectors and of the rate: every window's means in O(1).
    let mut pre = vec![([Vector3::<f64>::zeros(); 4], 0.0f64); n + 1];
    for (k, (_, v)) in usable.iter().enumerate() {
        let (mut s, mut r) = pre[k];
        for q in 0..4 {
            s[q] += v[q];
        }
        r += v[2].norm() + v[3].norm();
        pre[k + 1] = (s, r);
    }
    let win = (POSE_WINDOW_S * 1e9).round() as u64;
    let mut best: Option<(f64, Pose)> = None;
    let mut j = 0;
    for i in 0..n {
        j = j.max(i);
        while j < n && usable[j].0 < usable[i].0.saturating_add(win) {
            j += 1;
        }
        let m = j - i;
        // A window cut short by a gap is not a pose.
        if m < 5 || usable[j - 1].0 - usable[i].0 < win / 2 {
            continue;
        }
        let mf = m as f64;
        let mean: [Vector3<f64>; 4] = std::array::from_fn(|q| (pre[j].0[q] - pre[i].0[q]) / mf);
        let rate = (pre[j].1 - pre[i].1) / mf;
        let dev = |a: &Vector3<f64>| (a.norm() - gravity).abs();
        if rate >= max_rate || dev(&mean[0]) > max_dev || dev(&mean[1]) > max_dev {
            continue;
        }
        let alike_deg = mean[0].angle(&mean[1]).to_degrees();
        let score = alike_deg + POSE_RATE_PENALTY_DEG * rate;
        if best.as_ref().is_none_or(|(b, _)| score < *b) {
            best = Some((
                score,
                Pose {
                    range: (i, j),
                    alike_deg,
                    rate,
                    mean,
                },
            ));
        }
    }
    best.map(|(_, p)| p)
}

/// The unit axis perpendicular to `up` about which the gyro readings `g` have the most
/// energy (principal eigenvector of `sum g g^T` in that plane), and that energy.
fn dominant_horizontal_axis(g: &[Vector3<f64>], up: &Vector3<f64>) -> (Vector3<f64>, f64) {
    let (b1, b2) = horizontal_basis(up);
    let (mut s11, mut s12, mut s22) = (0.0, 0.0, 0.0);
    for w in g {
        let (p, q) = (w.dot(&b1), w.dot(&b2));
        s11 += p * p;
        s12 += p * q;
        s22 += q * q;
    }
    let e = nalgebra::Matrix2::new(s11, s12, s12, s22).symmetric_eigen();
    let k = e.eigenvalues.imax();
    let v = e.eigenvectors.column(k);
    ((b1 * v[0] + b2 * v[1]).normalize(), e.eigenvalues[k])
}

/// An orthonormal basis of the plane perpendicular to `up`.
fn horizontal_basis(up: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let u = up.normalize();
    // Any vector not along `up` starts the basis.
    let seed = if u.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let b1 = (seed - u * u.dot(&seed)).normalize();
    (b1, u.cross(&b1))
}

/// Seel's joint-axis criterion `sum_k (|g1 x j1| - |g2 x j2|)^2` with each axis constrained to
/// the plane perpendicular to its unit's zero-pose gravity (a knee axis is horizontal when
/// standing, and in any sagittal pose): `j_i = cos(psi_i) b_i1 + sin(psi_i) b_i2`, minimised
/// over a grid of `(psi1, psi2)` in `[0, 180)^2` and refined around the best point. Signs are
/// arbitrary (the criterion cannot see them).
fn fit_horizontal_axes(
    samples: &[IdentifySample],
    up1: &Vector3<f64>,
    up2: &Vector3<f64>,
) -> Result<JointAxes, ImuOnlyError> {
    const MIN: usize = 20;
    if samples.len() < MIN {
        return Err(SeelError::TooFewFrames {
            frames: samples.len(),
            min: MIN,
        }
        .into());
    }
    let (b1, b2) = (horizontal_basis(up1), horizontal_basis(up2));
    // Per frame: |g|^2 and g's coordinates in the plane, so |g x j|^2 = |g|^2 - (g . j)^2.
    let pre = |g: [f64; 3], b: &(Vector3<f64>, Vector3<f64>)| {
        let g = Vector3::from(g);
        (g.norm_squared(), g.dot(&b.0), g.dot(&b.1))
    };
    let p1: Vec<_> = samples.iter().map(|s| pre(s.g1, &b1)).collect();
    let p2: Vec<_> = samples.iter().map(|s| pre(s.g2, &b2)).collect();
    let cross = |p: &[(f64, f64, f64)], psi: f64| -> Vec<f64> {
        let (s, c) = psi.sin_cos();
        p.iter()
            .map(|(n, x, y)| (n - (c * x + s * y).powi(2)).max(0.0).sqrt())
            .collect()
    };
    let cost = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
    let search = |c1: f64, c2: f64, half: f64, step: f64| -> (f64, f64, f64) {
        let n = (2.0 * half / step).round() as usize;
        let grid = |c: f64| (0..n).map(move |k| c - half + k as f64 * step);
        let v2: Vec<(f64, Vec<f64>)> = grid(c2).map(|p| (p, cross(&p2, p))).collect();
        let mut best = (c1, c2, f64::INFINITY);
        for q in grid(c1) {
            let v1 = cross(&p1, q);
            for (p, v) in &v2 {
                let f = cost(&v1, v);
                if f < best.2 {
                    best = (q, *p, f);
                }
            }
        }
        best
    };
    let h = std::f64::consts::FRAC_PI_2;
    let step = AXIS_GRID_DEG.to_radians();
    let (q, p, _) = search(h, h, h, step);
    let (q, p, f) = search(q, p, 2.0 * step, step / 10.0);
    let j1 = b1.0 * q.cos() + b1.1 * q.sin();
    let j2 = b2.0 * p.cos() + b2.1 * p.sin();
    Ok(JointAxes {
        j1: j1.into(),
        j2: j2.into(),
        rms_rad_s: (f / samples.len() as f64).sqrt(),
        frames: samples.len(),
        sign_correlation: f64::NAN,
    })
}

/// The IMU-only angle over the session with `axes`, and whether the flexion sign must flip:
/// the knee flexes far (sitting, swing) and hardly hyperextends, so the larger excursion from
/// the zero pose (2nd and 98th percentiles) is flexion. Returns the flip, the angle (sign
/// fixed) and the angle in the frames with motion (gyro rate above `seel.min_rate_rad_s`).
fn flexion_sign(
    frames: &[SensorFrame],
    axes: &JointAxes,
    up: &[Vector3<f64>; 2],
    bias: &[Vector3<f64>; 2],
    params: &SeelParams,
    gravity: f64,
) -> Result<(bool, Vec<f64>, Vec<f64>), ImuOnlyError> {
    let s = ImuOnlySetup {
        axes: *axes,
        up: [up[0].into(), up[1].into()],
        gyro_bias: [bias[0].into(), bias[1].into()],
        offset_deg: 0.0,
        pose_ns: (0, 0),
        pose_quiet: false,
        pose_alike_deg: f64::NAN,
        pairing_contrast: f64::NAN,
        rotations: [Matrix3::identity(); 2],
        warnings: Vec::new(),
    };
    let mut est = ImuOnlyEstimator::new(&s, params, gravity)?;
    let (mut theta, mut moving) = (Vec::new(), Vec::new());
    for f in frames {
        let Some(t) = est.push(f).theta_deg else {
            continue;
        };
        theta.push(t);
        if imu4(f).is_some_and(|v| {
            (v[2] - bias[0]).norm() + (v[3] - bias[1]).norm() > params.min_rate_rad_s
        }) {
            moving.push(t);
        }
    }
    let mut sorted = theta.clone();
    let (lo, hi) = (quantile(&mut sorted, 0.02), quantile(&mut sorted, 0.98));
    let flip = hi + lo < 0.0;
    if flip {
        theta.iter_mut().for_each(|t| *t = -*t);
        moving.iter_mut().for_each(|t| *t = -*t);
    }
    Ok((flip, theta, moving))
}

/// Mean square of the hyperextension beyond [`HYPEREXTENSION_FREE_DEG`], deg^2.
fn hyperextension(theta: &[f64]) -> f64 {
    if theta.is_empty() {
        return 0.0;
    }
    theta
        .iter()
        .map(|t| (-t - HYPEREXTENSION_FREE_DEG).max(0.0).powi(2))
        .sum::<f64>()
        / theta.len() as f64
}

/// Sensor-to-segment rotation of a unit: rows `x` = `up` in the joint plane, `y = j x x`, `j`.
fn segment_rotation(up: &Vector3<f64>, j: &Vector3<f64>) -> Matrix3<f64> {
    let x = (up - j * up.dot(j)).normalize();
    let y = j.cross(&x);
    Matrix3::from_rows(&[x.transpose(), y.transpose(), j.transpose()])
}

/// Value at quantile `q` (0..1) of `v` (sorted in place), NaN when empty.
fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// The frames with all four IMU vectors, as (time, vectors); too few of them is an error.
fn usable_frames(frames: &[SensorFrame]) -> Result<Vec<Usable>, ImuOnlyError> {
    let usable: Vec<Usable> = frames
        .iter()
        .filter_map(|f| imu4(f).map(|v| (f.t_ns, v)))
        .collect();
    if usable.len() < MIN_FRAMES {
        return Err(ImuOnlyError::TooFewFrames {
            frames: usable.len(),
            min: MIN_FRAMES,
        });
    }
    Ok(usable)
}

/// The zero pose: the strict calm window if its readings are alike enough, else the relaxed
/// one if that is, else whichever was found.
fn zero_pose(usable: &[Usable], gravity_mps2: f64) -> Result<Pose, ImuOnlyError> {
    let strict = find_pose(
        usable,
        gravity_mps2,
        POSE_MAX_RATE_RAD_S,
        POSE_MAX_GRAVITY_DEVIATION_MPS2,
    );
    // No straight-knee moment among the calm ones (a TUG's only rests are seated): a livelier
    // instant of gait with the knee straight is the better zero.
    let relaxed = || {
        find_pose(
            usable,
            gravity_mps2,
            2.0 * POSE_MAX_RATE_RAD_S,
            2.0 * POSE_MAX_GRAVITY_DEVIATION_MPS2,
        )
    };
    let pose = match strict {
        Some(p) if p.alike_deg <= MAX_POSE_ALIKE_DEG => Some(p),
        other => match relaxed() {
            Some(r) if r.alike_deg <= MAX_POSE_ALIKE_DEG => Some(r),
            _ => other,
        },
    };
    pose.ok_or(ImuOnlyError::NoPose {
        window_s: POSE_WINDOW_S,
        max_rate: POSE_MAX_RATE_RAD_S,
        max_dev: POSE_MAX_GRAVITY_DEVIATION_MPS2,
    })
}

/// The warnings about a doubtful (unlike readings) or restless (`quiet` false) zero pose.
fn zero_pose_warnings(pose: &Pose, quiet: bool) -> Vec<String> {
    let mut warnings = Vec::new();
    if pose.alike_deg > MAX_POSE_ALIKE_DEG {
        warnings.push(format!(
            "imu-only: the zero pose is doubtful: the units' gravity readings differ by {:.0} deg there (> {MAX_POSE_ALIKE_DEG}); the angle's offset may be off",
            pose.alike_deg
        ));
    }
    if !quiet {
        warnings.push(
            "imu-only: no quiet stand: the zero pose is a calm instant of movement (a few degrees of flexion may remain in the offset)"
                .to_string(),
        );
    }
    warnings
}

/// The frames with motion (bias-corrected gyro rate above `params.min_rate_rad_s`), thinned
/// evenly to the baseline's frame budget: the input of the axis identification.
fn motion_samples(
    usable: &[Usable],
    bias: &[Vector3<f64>; 2],
    params: &SeelParams,
) -> Vec<IdentifySample> {
    let motion: Vec<IdentifySample> = usable
        .iter()
        .filter_map(|(t, v)| {
            let (g1, g2) = (v[2] - bias[0], v[3] - bias[1]);
            (g1.norm() + g2.norm() > params.min_rate_rad_s).then_some(IdentifySample {
                t_ns: *t,
                g1: [g1.x, g1.y, g1.z],
                g2: [g2.x, g2.y, g2.z],
                theta_g_deg: None,
            })
        })
        .collect();
    let step = motion.len().div_ceil(params.max_identify_frames).max(1);
    motion.iter().copied().step_by(step).collect()
}

/// Seel's identification of the joint axes over `thinned`, each unit's most horizontal axis
/// (with a warning) when too little moved.
fn identify_axes(
    thinned: &[IdentifySample],
    pose: &Pose,
    warnings: &mut Vec<String>,
) -> Result<JointAxes, ImuOnlyError> {
    match fit_horizontal_axes(thinned, &pose.mean[0], &pose.mean[1]) {
        Ok(a) => Ok(a),
        Err(ImuOnlyError::Seel(SeelError::TooFewFrames { frames, .. })) => {
            // Nothing moved: any horizontal axis gives the same (constant) angle.
            warnings.push(format!(
                "imu-only: {frames} frames of motion, too few to identify the joint axes: each unit's most horizontal axis is taken"
            ));
            let h = |up: &Vector3<f64>| {
                let u = up.normalize();
                let e = [Vector3::x(), Vector3::y(), Vector3::z()]
                    .into_iter()
                    .min_by(|a, b| a.dot(&u).abs().total_cmp(&b.dot(&u).abs()))
                    .unwrap_or_else(Vector3::z);
                let j = (e - u * u.dot(&e)).normalize();
                [j.x, j.y, j.z]
            };
            Ok(JointAxes {
                j1: h(&pose.mean[0]),
                j2: h(&pose.mean[1]),
                rms_rad_s: f64::NAN,
                frames,
                sign_correlation: f64::NAN,
            })
        }
        Err(e) => Err(e),
    }
}

/// Replaces a unit's fitted axis by its dominant horizontal rotation axis (with a warning)
/// when the unit hardly rotated about the fitted one.
fn prefer_dominant_axes(
    thinned: &[IdentifySample],
    pose: &Pose,
    axes: &mut JointAxes,
    warnings: &mut Vec<String>,
) {
    for (i, name) in [(0, "thigh"), (1, "shank")] {
        let g: Vec<Vector3<f64>> = thinned
            .iter()
            .map(|s| Vector3::from(if i == 0 { s.g1 } else { s.g2 }))
            .collect();
        let fitted = Vector3::from(if i == 0 { axes.j1 } else { axes.j2 });
        let (dominant, e_dom) = dominant_horizontal_axis(&g, &pose.mean[i]);
        let e_fit = g.iter().map(|w| w.dot(&fitted).powi(2)).sum::<f64>();
        if e_dom > 0.0 && e_fit < MIN_AXIS_ENERGY_RATIO * e_dom {
            warnings.push(format!(
                "imu-only: the {name}'s joint axis is its dominant horizontal rotation axis, {:.0} deg from Seel's fit, about which it hardly rotated ({:.0} % of that axis's gyro energy)",
                fitted.angle(&dominant).min(fitted.angle(&-dominant)).to_degrees(),
                100.0 * e_fit / e_dom
            ));
            let d = [dominant.x, dominant.y, dominant.z];
            if i == 0 {
                axes.j1 = d;
            } else {
                axes.j2 = d;
            }
        }
    }
}

/// The axes' signs paired and flexion-oriented (warning when the pairing rests on the
/// mounting alone), with the pairing's contrast and the 5th percentile of the moving angle.
fn pair_signs(
    frames: &[SensorFrame],
    axes: JointAxes,
    up: &[Vector3<f64>; 2],
    bias: &[Vector3<f64>; 2],
    params: &SeelParams,
    gravity_mps2: f64,
    warnings: &mut Vec<String>,
) -> Result<(JointAxes, f64, f64), ImuOnlyError> {
    // In a sagittal movement the two pairings are mirror images (the angle is phi1 - phi2 or
    // phi1 + phi2 from the zero pose), so the kinematics cannot tell them apart: the knee's
    // range does (the wrong one hyperextends far as the shank swings), and where the shank
    // hardly moves, units strapped alike have like axes.
    let mut candidates = Vec::with_capacity(2);
    for sign in [1.0, -1.0] {
        let mut a = axes;
        a.j2 = (Vector3::from(axes.j2) * sign).into();
        let (flip, theta, mut moving) = flexion_sign(frames, &a, up, bias, params, gravity_mps2)?;
        let h = hyperextension(&theta);
        let p5 = quantile(&mut moving, 0.05);
        candidates.push((h, flip, a, p5));
    }
    let prior = Vector3::from(axes.j1).dot(&Vector3::from(axes.j2)) >= 0.0;
    let (h_same, h_other) = (candidates[0].0, candidates[1].0);
    let decisive = h_same.max(h_other) > MIN_HYPEREXTENSION_DEG2
        && h_same.max(h_other) > HYPEREXTENSION_CONTRAST * h_same.min(h_other);
    let pick = match (decisive, h_same <= h_other, prior) {
        (true, true, _) | (false, _, true) => 0,
        _ => 1,
    };
    let (_, flip, mut chosen, p5) = candidates[pick];
    if flip {
        chosen.j1 = (-Vector3::from(chosen.j1)).into();
        chosen.j2 = (-Vector3::from(chosen.j2)).into();
    }
    let pairing = if decisive {
        1.0 - h_same.min(h_other) / h_same.max(h_other)
    } else {
        0.0
    };
    if !decisive {
        warnings.push(format!(
            "imu-only: the pairing of the joint axes' signs rests on the units being strapped alike (the knee's range does not decide it: hyperextension {h_same:.1} vs {h_other:.1} deg^2)"
        ));
    }
    Ok((chosen, pairing, p5))
}

/// Finds the zero pose, the joint axes and their signs from the session's frames (time
/// order): the alignment without a goniometer.
pub fn setup(
    frames: &[SensorFrame],
    params: &SeelParams,
    gravity_mps2: f64,
) -> Result<ImuOnlySetup, ImuOnlyError> {
    params.validate().map_err(SeelError::from)?;
    let usable = usable_frames(frames)?;
    let pose = zero_pose(&usable, gravity_mps2)?;
    let quiet = pose.rate < QUIET_RATE_RAD_S;
    let bias = if quiet {
        [pose.mean[2], pose.mean[3]]
    } else {
        [Vector3::zeros(); 2]
    };
    let mut warnings = zero_pose_warnings(&pose, quiet);

    let thinned = motion_samples(&usable, &bias, params);
    let mut axes = identify_axes(&thinned, &pose, &mut warnings)?;
    prefer_dominant_axes(&thinned, &pose, &mut axes, &mut warnings);

    let up = [pose.mean[0], pose.mean[1]];
    let (axes, pairing, p5) = pair_signs(
        frames,
        axes,
        &up,
        &bias,
        params,
        gravity_mps2,
        &mut warnings,
    )?;

    let mut s = ImuOnlySetup {
        axes,
        up: [up[0].into(), up[1].into()],
        gyro_bias: [bias[0].into(), bias[1].into()],
        offset_deg: 0.0,
        pose_ns: (usable[pose.range.0].0, usable[pose.range.1 - 1].0),
        pose_quiet: quiet,
        pose_alike_deg: pose.alike_deg,
        pairing_contrast: pairing,
        rotations: [Matrix3::identity(); 2],
        warnings,
    };
    if !quiet && p5.is_finite() {
        s.offset_deg = p5.clamp(-MAX_OFFSET_DEG, MAX_OFFSET_DEG);
    }
    s.rotations = [
        segment_rotation(&up[0], &Vector3::from(s.axes.j1)),
        segment_rotation(&up[1], &Vector3::from(s.axes.j2)),
    ];
    Ok(s)
}

/// The whole IMU-only path over a session's frames: [`setup`], then one [`ImuOnlyFrame`]
/// per input frame.
pub fn estimate(
    frames: &[SensorFrame],
    params: &SeelParams,
    gravity_mps2: f64,
) -> Result<(ImuOnlySetup, Vec<ImuOnlyFrame>), ImuOnlyError> {
    let s = setup(frames, params, gravity_mps2)?;
    let mut est = ImuOnlyEstimator::new(&s, params, gravity_mps2)?;
    let out = frames.iter().map(|f| est.push(f)).collect();
    Ok((s, out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    fn rot(axis: Vector3<f64>, deg: f64) -> Matrix3<f64> {
        *Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), deg.to_radians()).matrix()
    }

    fn smooth(u: f64) -> f64 {
        let u = u.clamp(0.0, 1.0);
        u * u * (3.0 - 2.0 * u)
    }

    /// Hip pitch, knee angle, yaw and ab/adduction (degrees) at `t`: stand, sit down, sit,
    /// stand up, then gait with turns.
    fn pose_at(t: f64) -> (f64, f64, f64, f64) {
        let w = 2.0 * std::f64::consts::PI * 0.9;
        match t {
            t if t < 3.0 => (0.0, 0.0, 0.0, 0.0),
            t if t < 5.0 => {
                let u = smooth((t - 3.0) / 2.0);
                (-90.0 * u, 90.0 * u, 0.0, 0.0)
            }
            t if t < 8.0 => (-90.0, 90.0, 0.0, 0.0),
            t if t < 10.0 => {
                let u = smooth((t - 8.0) / 2.0);
                (-90.0 * (1.0 - u), 90.0 * (1.0 - u), 0.0, 0.0)
            }
            t => {
                let s = t - 10.0;
                let ramp = smooth(s);
                (
                    ramp * 20.0 * (w * s).sin(),
                    ramp * 30.0 * (1.0 - (w * s + 0.5).cos()),
                    40.0 * (0.3 * s).sin(),
                    ramp * 5.0 * (0.5 * w * s).sin(),
                )
            }
        }
    }

    /// Segment-to-world rotations of thigh and shank: `R1 = Rx(yaw) Ry(ad) Rz(pitch)`,
    /// `R2 = R1 Rz(theta)` (x up, y forward, z left; `R21(theta)^T = Rz(theta)`).
    fn segments(t: f64) -> (Matrix3<f64>, Matrix3<f64>, f64) {
        let (p, th, yaw, ad) = pose_at(t);
        let r1 = rot(Vector3::x(), yaw) * rot(Vector3::y(), ad) * rot(Vector3::z(), p);
        (r1, r1 * rot(Vector3::z(), th), th)
    }

    fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
        Vector3::new(
            m[(2, 1)] - m[(1, 2)],
            m[(0, 2)] - m[(2, 0)],
            m[(1, 0)] - m[(0, 1)],
        ) * 0.5
    }

    /// A 100 Hz session of sensors mounted with sensor-to-segment rotations `s1`, `s2`.
    fn session(s1: &Matrix3<f64>, s2: &Matrix3<f64>, bias: f64) -> (Vec<SensorFrame>, Vec<f64>) {
        let up = Vector3::new(9.81, 0.0, 0.0);
        let h = 1e-4;
        let mut frames = Vec::new();
        let mut truth = Vec::new();
        for k in 0..3000 {
            let t = k as f64 * 0.01;
            let (r1, r2, th) = segments(t);
            let (p1, p2, _) = segments(t + h);
            let (m1, m2, _) = segments(t - h);
            let w1 = vee(&(r1.transpose() * (p1 - m1))) / (2.0 * h);
            let w2 = vee(&(r2.transpose() * (p2 - m2))) / (2.0 * h);
            let arr = |v: Vector3<f64>| [v.x, v.y, v.z];
            let b = Vector3::new(bias, -bias, 0.5 * bias);
            frames.push(SensorFrame {
                t_ns: (t * 1e9).round() as u64,
                delta_r: f64::NAN,
                acc_thigh: Some(arr(s1.transpose() * (r1.transpose() * up))),
                acc_shank: Some(arr(s2.transpose() * (r2.transpose() * up))),
                gyro_thigh: Some(arr(s1.transpose() * w1 + b)),
                gyro_shank: Some(arr(s2.transpose() * w2 - b)),
                ..SensorFrame::default()
            });
            truth.push(th);
        }
        (frames, truth)
    }

    fn rmse(out: &[ImuOnlyFrame], truth: &[f64], from: usize) -> f64 {
        let e: Vec<f64> = out[from..]
            .iter()
            .zip(&truth[from..])
            .map(|(o, t)| o.theta_deg.expect("an angle") - t)
            .collect();
        (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt()
    }

    #[test]
    fn recovers_the_angle_with_its_sign_for_every_mounting() {
        let s1 = rot(Vector3::new(0.3, -1.0, 0.4), 15.0);
        let s2 = rot(Vector3::new(-0.5, 0.2, 1.0), 12.0);
        // Units turned over on their segment (180 deg about x): the fitted axes then come
        // with other signs, which the pairing and the flexion rule must fix.
        let flip = rot(Vector3::x(), 180.0);
        for (name, a, b) in [
            ("as mounted", s1, s2),
            ("shank turned over", s1, flip * s2),
            ("thigh turned over", flip * s1, s2),
            ("both turned over", flip * s1, flip * s2),
        ] {
            let (frames, truth) = session(&a, &b, 0.01);
            let (s, out) = estimate(&frames, &SeelParams::default(), 9.81).expect("estimated");
            assert!(
                s.pose_quiet && s.pose_ns.1 <= 3_000_000_000,
                "{name}: {s:?}"
            );
            assert!(s.pairing_contrast > 0.5, "{name}: {}", s.pairing_contrast);
            let seated = out[650].theta_deg.expect("angle");
            assert!((seated - 90.0).abs() < 2.0, "{name}: seated {seated}");
            let e = rmse(&out, &truth, 0);
            assert!(e < 2.0, "{name}: RMSE {e}");
            // The segment frames: the thigh's x is up when standing.
            let up = s.rotations[0] * Vector3::from(frames[10].acc_thigh.expect("acc"));
            assert!(up.x > 9.7 && up.y.abs() < 0.3, "{name}: {up:?}");
        }
    }

    /// The usable frames of `frames` and their zero pose under the strict calm limits.
    fn strict_pose(frames: &[SensorFrame]) -> (Vec<Usable>, Pose) {
        let usable: Vec<_> = frames
            .iter()
            .filter_map(|f| imu4(f).map(|v| (f.t_ns, v)))
            .collect();
        let p = find_pose(
            &usable,
            9.81,
            POSE_MAX_RATE_RAD_S,
            POSE_MAX_GRAVITY_DEVIATION_MPS2,
        )
        .expect("a pose");
        (usable, p)
    }

    #[test]
    fn the_zero_pose_is_the_stand_not_the_seat() {
        let s1 = rot(Vector3::new(0.3, -1.0, 0.4), 15.0);
        let s2 = rot(Vector3::new(-0.5, 0.2, 1.0), 12.0);
        let (mut frames, _) = session(&s1, &s2, 0.0);
        let (usable, p) = strict_pose(&frames);
        assert!(
            usable[p.range.1 - 1].0 < 3_000_000_000,
            "standing: {:?}",
            p.range
        );
        assert!(p.alike_deg < 30.0);
        // Without the stand (and the gait), the calm seat is all there is: still a pose,
        // but one whose readings differ by far more than a straight knee's.
        frames.truncate(850);
        frames.drain(..450);
        let (_, p) = strict_pose(&frames);
        assert!(p.alike_deg > MAX_POSE_ALIKE_DEG, "{}", p.alike_deg);
    }

    #[test]
    fn refuses_without_gyros() {
        let s1 = Matrix3::identity();
        let (mut frames, _) = session(&s1, &s1, 0.0);
        for f in &mut frames {
            f.gyro_shank = None;
        }
        assert!(matches!(
            setup(&frames, &SeelParams::default(), 9.81),
            Err(ImuOnlyError::TooFewFrames { frames: 0, .. })
        ));
    }
}
