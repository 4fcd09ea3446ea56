//! Where each IMU sits relative to the knee joint centre, from its gyroscope and
//! accelerometer (Seel, Schauer, Raisch 2012; Seel et al. 2014), and the accelerations moved
//! there. A hinge only rotates the segments about a common point, so the acceleration of the
//! joint centre, `a_i - Gamma_i o_i` with `Gamma_i = [w_i]x^2 + [dw_i]x`, has the same norm
//! seen from either sensor; moved there, the two readings differ by the hinge rotation alone,
//! which is what Eq. 6, `theta_acc` and the filter's observation assume.
//!
//! `o_i` (sensor frame, from the joint centre to the sensor) is known only up to a common
//! shift along the joint axis (every point of the axis is shared by both segments): the
//! estimate is the point of the axis closest to the two sensors.

use nalgebra::{Matrix3, SMatrix, SVector, SymmetricEigen, Vector3};
use serde::{Deserialize, Serialize};

use crate::frame::SensorFrame;
use crate::validate::{ParamsError, at_least, positive, require};

/// Settings of the joint-centre estimate and compensation (`[joint_position]` TOML section).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JointPositionParams {
    /// Estimate the sensor positions and compensate the accelerations (needs both gyros).
    pub enabled: bool,
    /// Also compensate for `--method tognetti2015` (off: the paper's method stays the paper's).
    pub paper_method: bool,
    /// Seconds from the session start whose motion enters the estimate.
    pub estimate_s: f64,
    /// A frame counts as motion when `|w1| + |w2|` exceeds this, rad/s.
    pub min_rate_rad_s: f64,
    /// Fewest motion frames for an estimate; fewer: no compensation.
    pub min_frames: usize,
    /// Most frames entering the estimate (evenly thinned beyond).
    pub max_frames: usize,
    /// Half width of the local line fitted to the gyro for its derivative, s.
    pub deriv_half_s: f64,
    /// Frames with either reading above this are impacts, left out of the estimate, m/s^2.
    pub max_accel_mps2: f64,
    /// Gauss-Newton iteration cap.
    pub max_iter: usize,
    /// Huber threshold of the residual (IRLS weight `huber / |e|` beyond), m/s^2.
    pub huber_mps2: f64,
    /// A sensor estimated farther than this from the joint is implausible: no compensation, m.
    pub max_lever_m: f64,
    /// Largest standard error of a lever-arm component accepted, m.
    pub max_sd_m: f64,
    /// Compensate only when a sensor sits at least this far from the joint, m: a band's
    /// pockets (5-8 cm) are left to the kneelog filter's own lever model, whose gates and
    /// noise were set on uncompensated readings.
    pub min_lever_m: f64,
}

impl Default for JointPositionParams {
    fn default() -> Self {
        Self {
            enabled: true,
            paper_method: false,
            estimate_s: 300.0,
            min_rate_rad_s: 1.0,
            min_frames: 300,
            max_frames: 20_000,
            deriv_half_s: 0.01,
            max_accel_mps2: 40.0,
            max_iter: 30,
            huber_mps2: 1.0,
            max_lever_m: 0.6,
            max_sd_m: 0.02,
            min_lever_m: 0.12,
        }
    }
}

impl JointPositionParams {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), ParamsError> {
        positive("joint_position.estimate_s", self.estimate_s)?;
        require(
            self.min_rate_rad_s.is_finite() && self.min_rate_rad_s >= 0.0,
            "joint_position.min_rate_rad_s",
            self.min_rate_rad_s,
            "must be finite and >= 0",
        )?;
        at_least(
            "joint_position.min_frames",
            self.min_frames,
            12,
            "must be >= 12",
        )?;
        at_least(
            "joint_position.max_frames",
            self.max_frames,
            self.min_frames,
            "must be >= joint_position.min_frames",
        )?;
        positive("joint_position.deriv_half_s", self.deriv_half_s)?;
        positive("joint_position.max_accel_mps2", self.max_accel_mps2)?;
        at_least("joint_position.max_iter", self.max_iter, 1, "must be >= 1")?;
        positive("joint_position.huber_mps2", self.huber_mps2)?;
        positive("joint_position.max_lever_m", self.max_lever_m)?;
        positive("joint_position.max_sd_m", self.max_sd_m)?;
        require(
            self.min_lever_m.is_finite()
                && self.min_lever_m >= 0.0
                && self.min_lever_m < self.max_lever_m,
            "joint_position.min_lever_m",
            self.min_lever_m,
            "must be >= 0 and below joint_position.max_lever_m",
        )
    }
}

/// Why no joint position was estimated (the accelerations are then left as measured).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JointPositionError {
    /// Too few frames with both gyroscopes turning.
    #[error(
        "joint position: {frames} frames of motion with both gyroscopes in the first {seconds} s, at least {needed} needed"
    )]
    TooLittleMotion {
        /// Motion frames found.
        frames: usize,
        /// `min_frames`.
        needed: usize,
        /// `estimate_s`.
        seconds: f64,
    },
    /// The fit diverged or its normal equations were singular.
    #[error("joint position: the fit did not converge")]
    NotConverged,
    /// A sensor came out implausibly far from the joint.
    #[error(
        "joint position: the {segment} sensor came out {distance_m:.2} m from the joint (at most {max_m} m)"
    )]
    Implausible {
        /// "thigh" or "shank".
        segment: &'static str,
        /// Estimated distance, m.
        distance_m: f64,
        /// `max_lever_m`.
        max_m: f64,
    },
    /// Both sensors sit close to the joint: left to the filter's own lever model.
    #[error(
        "joint position: the sensors sit {thigh_m:.3} / {shank_m:.3} m from the joint (thigh / shank), below {min_m} m"
    )]
    Small {
        /// Thigh distance, m.
        thigh_m: f64,
        /// Shank distance, m.
        shank_m: f64,
        /// `min_lever_m`.
        min_m: f64,
    },
    /// The motion does not define a lever arm well enough.
    #[error(
        "joint position: the {segment} lever arm is poorly defined by the motion (sd {sd_m:.3} m, at most {max_m} m)"
    )]
    PoorlyDefined {
        /// "thigh" or "shank".
        segment: &'static str,
        /// Largest standard error of its components, m.
        sd_m: f64,
        /// `max_sd_m`.
        max_m: f64,
    },
}

/// One instant of both rigid bodies: specific force, angular rate and angular acceleration
/// of each sensor, all in its own frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidSample {
    /// Thigh specific force, m/s^2.
    pub a1: Vector3<f64>,
    /// Thigh angular rate, rad/s.
    pub w1: Vector3<f64>,
    /// Thigh angular acceleration, rad/s^2.
    pub dw1: Vector3<f64>,
    /// Shank specific force, m/s^2.
    pub a2: Vector3<f64>,
    /// Shank angular rate, rad/s.
    pub w2: Vector3<f64>,
    /// Shank angular acceleration, rad/s^2.
    pub dw2: Vector3<f64>,
}

/// The estimated sensor positions and how well the data defined them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointPosition {
    /// Thigh sensor relative to the joint centre, thigh sensor frame, m.
    pub thigh_m: [f64; 3],
    /// Shank sensor relative to the joint centre, shank sensor frame, m.
    pub shank_m: [f64; 3],
    /// Largest standard error of a component, thigh then shank, m.
    pub sd_m: [f64; 2],
    /// Robust RMS of the norm residual with no lever arms, m/s^2.
    pub residual_rms_zero_mps2: f64,
    /// Robust RMS of the norm residual at the estimate, m/s^2.
    pub residual_rms_mps2: f64,
    /// Samples the estimate used.
    pub samples: usize,
}

impl JointPosition {
    /// Positions that change nothing (sensors at the joint centre).
    pub fn zero() -> Self {
        Self {
            thigh_m: [0.0; 3],
            shank_m: [0.0; 3],
            sd_m: [0.0; 2],
            residual_rms_zero_mps2: 0.0,
            residual_rms_mps2: 0.0,
            samples: 0,
        }
    }
}

impl JointPosition {
    /// The positions projected onto the knee plane (normal to each segment's z axis, given
    /// the sensor-to-segment rotations): the lever arms of the hinge's own rotation, without
    /// the part along the axis, which the motion defines least.
    pub fn in_knee_plane(&self, thigh: &Matrix3<f64>, shank: &Matrix3<f64>) -> Self {
        let project = |o: [f64; 3], r: &Matrix3<f64>| {
            let j = r.transpose() * Vector3::z();
            let o = Vector3::from(o);
            let p = o - j * j.dot(&o);
            [p.x, p.y, p.z]
        };
        Self {
            thigh_m: project(self.thigh_m, thigh),
            shank_m: project(self.shank_m, shank),
            ..*self
        }
    }
}

/// `Gamma = [w]x^2 + [dw]x`: the acceleration of a body-fixed point `r` relative to the
/// body's origin is `Gamma r = w x (w x r) + dw x r`.
pub fn gamma(w: &Vector3<f64>, dw: &Vector3<f64>) -> Matrix3<f64> {
    let ww = w.cross_matrix();
    ww * ww + dw.cross_matrix()
}

/// Specific force at the joint centre seen by a sensor at `o` from it: `a - Gamma o`.
pub fn at_joint_centre(
    a: &Vector3<f64>,
    w: &Vector3<f64>,
    dw: &Vector3<f64>,
    o: &Vector3<f64>,
) -> Vector3<f64> {
    a - gamma(w, dw) * o
}

/// Seel's residual `e = |a1 - Gamma1 o1| - |a2 - Gamma2 o2|`, `x = [o1; o2]`.
pub fn residual(s: &RigidSample, x: &SVector<f64, 6>) -> f64 {
    let o1 = x.fixed_rows::<3>(0).into_owned();
    let o2 = x.fixed_rows::<3>(3).into_owned();
    at_joint_centre(&s.a1, &s.w1, &s.dw1, &o1).norm()
        - at_joint_centre(&s.a2, &s.w2, &s.dw2, &o2).norm()
}

/// Gradient of [`residual`]: `de/do1 = -Gamma1^T u1`, `de/do2 = Gamma2^T u2`, `u_i` the unit
/// vector of `a_i - Gamma_i o_i`. `None` where a joint-centre acceleration vanishes (the norm
/// is not differentiable there).
pub fn residual_gradient(s: &RigidSample, x: &SVector<f64, 6>) -> Option<SVector<f64, 6>> {
    let o1 = x.fixed_rows::<3>(0).into_owned();
    let o2 = x.fixed_rows::<3>(3).into_owned();
    let (g1, g2) = (gamma(&s.w1, &s.dw1), gamma(&s.w2, &s.dw2));
    let (c1, c2) = (s.a1 - g1 * o1, s.a2 - g2 * o2);
    let (n1, n2) = (c1.norm(), c2.norm());
    if !(n1 > 1e-9 && n2 > 1e-9) {
        return None;
    }
    let d1 = -(g1.transpose() * c1) / n1;
    let d2 = (g2.transpose() * c2) / n2;
    Some(SVector::<f64, 6>::from_iterator(
        d1.iter().chain(d2.iter()).copied(),
    ))
}

/// Slope of the best line through `(t, v)` points (time-centred least squares); `None` with
/// fewer than two distinct times.
fn slope(points: &[(f64, Vector3<f64>)]) -> Option<Vector3<f64>> {
    if points.len() < 2 {
        return None;
    }
    let n = points.len() as f64;
    let tm = points.iter().map(|p| p.0).sum::<f64>() / n;
    let mut stt = 0.0;
    let mut stv = Vector3::zeros();
    for (t, v) in points {
        stt += (t - tm) * (t - tm);
        stv += v * (t - tm);
    }
    (stt > 0.0).then(|| stv / stt)
}

fn finite3(v: Option<[f64; 3]>) -> Option<Vector3<f64>> {
    v.filter(|v| v.iter().all(|x| x.is_finite()))
        .map(Vector3::from)
}

/// Angular accelerations (thigh, shank) at `frames[k]` from a line fitted to each gyro over
/// the frames within `half_ns`; when fewer than one neighbour lies that close on either side
/// (thinned frames), the nearest neighbour on each side within four times that.
fn gyro_derivatives(frames: &[SensorFrame], k: usize, half_ns: u64) -> Option<[Vector3<f64>; 2]> {
    let f = frames.get(k)?;
    let t0 = f.t_ns;
    let dt = |g: &SensorFrame| g.t_ns.wrapping_sub(t0) as i64 as f64 * 1e-9;
    let mut out = [Vector3::zeros(); 2];
    for (i, pick) in [
        (|g: &SensorFrame| g.gyro_thigh) as fn(&SensorFrame) -> Option<[f64; 3]>,
        |g: &SensorFrame| g.gyro_shank,
    ]
    .into_iter()
    .enumerate()
    {
        let mut pts: Vec<(f64, Vector3<f64>)> = Vec::with_capacity(16);
        let mut lo = k;
        while lo > 0 && t0.saturating_sub(frames[lo - 1].t_ns) <= half_ns {
            lo -= 1;
        }
        let mut hi = k;
        while hi + 1 < frames.len() && frames[hi + 1].t_ns.saturating_sub(t0) <= half_ns {
            hi += 1;
        }
        for g in &frames[lo..=hi] {
            if let Some(w) = finite3(pick(g)) {
                pts.push((dt(g), w));
            }
        }
        let (has_before, has_after) =
            (pts.iter().any(|p| p.0 < 0.0), pts.iter().any(|p| p.0 > 0.0));
        if !(has_before && has_after) {
            let reach = half_ns.saturating_mul(4);
            pts.clear();
            pts.extend(finite3(pick(f)).map(|w| (0.0, w)));
            if let Some(b) = k.checked_sub(1).and_then(|b| frames.get(b))
                && t0.saturating_sub(b.t_ns) <= reach
                && let Some(w) = finite3(pick(b))
            {
                pts.push((dt(b), w));
            }
            if let Some(a) = frames.get(k + 1)
                && a.t_ns.saturating_sub(t0) <= reach
                && let Some(w) = finite3(pick(a))
            {
                pts.push((dt(a), w));
            }
        }
        out[i] = slope(&pts)?;
    }
    Some(out)
}

/// The frames of `frames` (in time order) that can enter the estimate: both gyros and both
/// accelerations finite, moving (`|w1| + |w2| > min_rate_rad_s`), no reading above
/// `max_accel_mps2`; evenly thinned to `max_frames`.
pub fn samples_from_frames(frames: &[SensorFrame], p: &JointPositionParams) -> Vec<RigidSample> {
    let half_ns = (p.deriv_half_s * 1e9).round() as u64;
    let mut out = Vec::new();
    for (k, f) in frames.iter().enumerate() {
        let (Some(a1), Some(a2), Some(w1), Some(w2)) = (
            finite3(f.acc_thigh),
            finite3(f.acc_shank),
            finite3(f.gyro_thigh),
            finite3(f.gyro_shank),
        ) else {
            continue;
        };
        if w1.norm() + w2.norm() <= p.min_rate_rad_s
            || a1.norm() > p.max_accel_mps2
            || a2.norm() > p.max_accel_mps2
        {
            continue;
        }
        let Some([dw1, dw2]) = gyro_derivatives(frames, k, half_ns) else {
            continue;
        };
        out.push(RigidSample {
            a1,
            w1,
            dw1,
            a2,
            w2,
            dw2,
        });
    }
    let step = out.len().div_ceil(p.max_frames.max(1)).max(1);
    if step > 1 {
        out = out.into_iter().step_by(step).collect();
    }
    out
}

/// Huber-weighted RMS of the residuals at `x`, and the weights.
fn robust_rms(samples: &[RigidSample], x: &SVector<f64, 6>, huber: f64) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for s in samples {
        let e = residual(s, x);
        let w = if e.abs() > huber {
            huber / e.abs()
        } else {
            1.0
        };
        num += w * e * e;
        den += w;
    }
    if den > 0.0 { (num / den).sqrt() } else { 0.0 }
}

/// Estimates both sensor positions from `samples` by Gauss-Newton with Huber weights (IRLS,
/// from `o = 0`, steps halved while the robust cost rises), then removes the common shift
/// along the joint axis (the Hessian's near-null direction) so the result is the point of
/// the axis closest to the sensors.
pub fn estimate(
    samples: &[RigidSample],
    p: &JointPositionParams,
) -> Result<JointPosition, JointPositionError> {
    if samples.len() < p.min_frames {
        return Err(JointPositionError::TooLittleMotion {
            frames: samples.len(),
            needed: p.min_frames,
            seconds: p.estimate_s,
        });
    }
    type M6 = SMatrix<f64, 6, 6>;
    type V6 = SVector<f64, 6>;
    let normal = |x: &V6| -> (M6, V6, f64) {
        let (mut h, mut g, mut cost) = (M6::zeros(), V6::zeros(), 0.0);
        for s in samples {
            let e = residual(s, x);
            let Some(j) = residual_gradient(s, x) else {
                continue;
            };
            let w = if e.abs() > p.huber_mps2 {
                p.huber_mps2 / e.abs()
            } else {
                1.0
            };
            h += j * j.transpose() * w;
            g += j * (w * e);
            cost += w * e * e;
        }
        (h, g, cost)
    };
    let rcost = |x: &V6| {
        samples
            .iter()
            .map(|s| {
                let e = residual(s, x).abs();
                if e > p.huber_mps2 {
                    p.huber_mps2 * (2.0 * e - p.huber_mps2)
                } else {
                    e * e
                }
            })
            .sum::<f64>()
    };
    let mut x = V6::zeros();
    let mut cost = rcost(&x);
    for _ in 0..p.max_iter {
        let (h, g, _) = normal(&x);
        // A tiny ridge keeps the solve defined along the joint axis, where the cost is flat.
        let ridge = 1e-9 * h.trace().max(1e-12);
        let Some(step) = (h + M6::identity() * ridge)
            .try_inverse()
            .map(|hi| -(hi * g))
        else {
            return Err(JointPositionError::NotConverged);
        };
        let mut lambda = 1.0;
        let mut accepted = false;
        while lambda > 1e-4 {
            let cand = x + step * lambda;
            let c = rcost(&cand);
            if c.is_finite() && c <= cost {
                let small = (cand - x).norm() < 1e-7;
                x = cand;
                cost = c;
                accepted = true;
                if small {
                    lambda = 0.0;
                }
                break;
            }
            lambda *= 0.5;
        }
        if !accepted || lambda == 0.0 {
            break;
        }
    }
    if !x.iter().all(|v| v.is_finite()) {
        return Err(JointPositionError::NotConverged);
    }
    let (h, _, wcost) = normal(&x);
    let eig = SymmetricEigen::new(h);
    let mut order: Vec<usize> = (0..6).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    // The axis direction: moving both points along it leaves the residual unchanged.
    let null = eig.eigenvectors.column(order[0]).into_owned();
    x -= null * null.dot(&x);
    let dof = samples.len().saturating_sub(5).max(1) as f64;
    let sigma2 = wcost / dof;
    let mut cov = M6::zeros();
    for &i in &order[1..] {
        let l = eig.eigenvalues[i];
        if l.is_nan() || l <= 0.0 {
            return Err(JointPositionError::NotConverged);
        }
        let v = eig.eigenvectors.column(i);
        cov += v * v.transpose() * (sigma2 / l);
    }
    let sd = |o: usize| {
        (0..3)
            .map(|i| cov[(o + i, o + i)])
            .fold(0.0f64, f64::max)
            .sqrt()
    };
    let thigh_m = [x[0], x[1], x[2]];
    let shank_m = [x[3], x[4], x[5]];
    let result = JointPosition {
        thigh_m,
        shank_m,
        sd_m: [sd(0), sd(3)],
        residual_rms_zero_mps2: robust_rms(samples, &V6::zeros(), p.huber_mps2),
        residual_rms_mps2: robust_rms(samples, &x, p.huber_mps2),
        samples: samples.len(),
    };
    for (segment, o, sd) in [
        ("thigh", thigh_m, result.sd_m[0]),
        ("shank", shank_m, result.sd_m[1]),
    ] {
        let d = Vector3::from(o).norm();
        if d > p.max_lever_m {
            return Err(JointPositionError::Implausible {
                segment,
                distance_m: d,
                max_m: p.max_lever_m,
            });
        }
        if sd.is_nan() || sd > p.max_sd_m {
            return Err(JointPositionError::PoorlyDefined {
                segment,
                sd_m: sd,
                max_m: p.max_sd_m,
            });
        }
    }
    let (d1, d2) = (Vector3::from(thigh_m).norm(), Vector3::from(shank_m).norm());
    if d1.max(d2) < p.min_lever_m {
        return Err(JointPositionError::Small {
            thigh_m: d1,
            shank_m: d2,
            min_m: p.min_lever_m,
        });
    }
    Ok(result)
}

/// Moves each frame's accelerations to the joint centre, streaming: a frame comes out once
/// the frames `deriv_half_s` after it have come in (the gyro derivative needs them), in
/// order. A frame without both gyros, or without its own reading, passes unchanged.
#[derive(Debug, Clone)]
pub struct Compensator {
    o1: Vector3<f64>,
    o2: Vector3<f64>,
    half_ns: u64,
    buf: Vec<SensorFrame>,
    /// `buf[next]` is the next frame out; those before it are look-back.
    next: usize,
}

/// Frames a [`Compensator`] holds at most beyond its look-ahead (stalled timestamps never
/// reach `deriv_half_s`).
const MAX_HELD_FRAMES: usize = 64;

impl Compensator {
    /// A compensator for sensors at `jp`, the gyro derivative over `+-deriv_half_s`.
    pub fn new(jp: &JointPosition, p: &JointPositionParams) -> Self {
        Self {
            o1: Vector3::from(jp.thigh_m),
            o2: Vector3::from(jp.shank_m),
            half_ns: (p.deriv_half_s * 1e9).round() as u64,
            buf: Vec::new(),
            next: 0,
        }
    }

    /// Pushes one frame; appends to `out` every frame whose look-ahead is complete.
    pub fn push(&mut self, f: &SensorFrame, out: &mut Vec<SensorFrame>) {
        self.buf.push(*f);
        while self.next < self.buf.len() {
            let t = self.buf[self.next].t_ns;
            let newest = self.buf[self.buf.len() - 1].t_ns;
            let ready = newest > t.saturating_add(self.half_ns)
                || self.buf.len() - self.next > MAX_HELD_FRAMES;
            if !ready {
                break;
            }
            self.emit_next(out);
        }
    }

    /// Ends the stream: the remaining frames (their derivatives from what there is).
    pub fn finish(&mut self, out: &mut Vec<SensorFrame>) {
        while self.next < self.buf.len() {
            self.emit_next(out);
        }
        self.buf.clear();
        self.next = 0;
    }

    fn emit_next(&mut self, out: &mut Vec<SensorFrame>) {
        let k = self.next;
        out.push(self.compensated(k));
        self.next += 1;
        // Keep the look-back the derivative of the next frame needs.
        let t = self.buf.get(self.next).map_or(u64::MAX, |f| f.t_ns);
        let mut drop = 0;
        while drop + 1 < self.next
            && self.buf[drop + 1]
                .t_ns
                .saturating_add(self.half_ns.saturating_mul(4))
                < t
        {
            drop += 1;
        }
        if drop > 0 {
            self.buf.drain(..drop);
            self.next -= drop;
        }
    }

    fn compensated(&self, k: usize) -> SensorFrame {
        let mut f = self.buf[k];
        let (Some(w1), Some(w2)) = (finite3(f.gyro_thigh), finite3(f.gyro_shank)) else {
            return f;
        };
        let Some([dw1, dw2]) = gyro_derivatives(&self.buf, k, self.half_ns) else {
            return f;
        };
        let move_to = |a: Option<[f64; 3]>, w: &Vector3<f64>, dw: &Vector3<f64>, o| {
            finite3(a).map(|a| {
                let c = at_joint_centre(&a, w, dw, o);
                [c.x, c.y, c.z]
            })
        };
        if let Some(a) = move_to(f.acc_thigh, &w1, &dw1, &self.o1) {
            f.acc_thigh = Some(a);
        }
        if let Some(a) = move_to(f.acc_shank, &w2, &dw2, &self.o2) {
            f.acc_shank = Some(a);
        }
        f
    }
}

/// [`Compensator`] over a whole slice of frames in time order (e.g. the alignment windows).
pub fn compensate_frames(
    frames: &[SensorFrame],
    jp: &JointPosition,
    p: &JointPositionParams,
) -> Vec<SensorFrame> {
    let mut c = Compensator::new(jp, p);
    let mut out = Vec::with_capacity(frames.len());
    for f in frames {
        c.push(f, &mut out);
    }
    c.finish(&mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    const R1: [f64; 3] = [0.20, 0.06, 0.04];
    const R2: [f64; 3] = [-0.18, 0.05, 0.03];

    /// Sensor-to-segment rotations of the two synthetic mounts.
    fn mounts() -> (Matrix3<f64>, Matrix3<f64>) {
        (
            *Rotation3::from_euler_angles(0.3, -0.2, 0.5).matrix(),
            *Rotation3::from_euler_angles(-0.4, 0.25, -0.7).matrix(),
        )
    }

    /// World orientation of thigh and shank segments and the joint centre at `t`: the thigh
    /// turns about all three axes, the shank about the thigh's z (the hinge) on top.
    fn pose(t: f64) -> (Matrix3<f64>, Matrix3<f64>, Vector3<f64>) {
        let tau = std::f64::consts::TAU;
        let r1 = Rotation3::from_axis_angle(&Vector3::y_axis(), 0.3 * (tau * 0.4 * t).sin())
            * Rotation3::from_axis_angle(&Vector3::x_axis(), 0.25 * (tau * 0.55 * t + 1.0).sin())
            * Rotation3::from_axis_angle(&Vector3::z_axis(), 0.6 * (tau * 0.7 * t).sin());
        let theta = 0.7 + 0.6 * (tau * 1.1 * t).sin();
        let r2 = r1 * Rotation3::from_axis_angle(&Vector3::z_axis(), -theta);
        let p = Vector3::new(
            0.05 * (3.0 * t).sin(),
            0.03 * (2.0 * t).cos(),
            0.1 * (1.7 * t).sin(),
        );
        (*r1.matrix(), *r2.matrix(), p)
    }

    /// Exact (to finite-difference accuracy) specific force, rate and angular acceleration of
    /// both sensors at `t`, in their sensor frames.
    fn sample_at(t: f64) -> RigidSample {
        let (m1, m2) = mounts();
        let h = 1e-4;
        let vee = |m: Matrix3<f64>| Vector3::new(m[(2, 1)], m[(0, 2)], m[(1, 0)]);
        let sensor = |t: f64, i: usize| {
            let (a, b, p) = pose(t);
            let (r, m, pos) = if i == 0 {
                (a, m1, Vector3::from(R1))
            } else {
                (b, m2, Vector3::from(R2))
            };
            (r * m, p + r * pos)
        };
        let rate = |t: f64, i: usize| {
            let (rm, _) = sensor(t - h, i);
            let (rp, _) = sensor(t + h, i);
            let (r0, _) = sensor(t, i);
            vee(r0.transpose() * (rp - rm) / (2.0 * h))
        };
        let one = |i: usize| {
            let (r0, p0) = sensor(t, i);
            let (_, pm) = sensor(t - h, i);
            let (_, pp) = sensor(t + h, i);
            let acc = (pp - 2.0 * p0 + pm) / (h * h);
            let f = r0.transpose() * (acc + Vector3::new(0.0, 0.0, 9.81));
            let dw = (rate(t + h, i) - rate(t - h, i)) / (2.0 * h);
            (f, rate(t, i), dw)
        };
        let (a1, w1, dw1) = one(0);
        let (a2, w2, dw2) = one(1);
        RigidSample {
            a1,
            w1,
            dw1,
            a2,
            w2,
            dw2,
        }
    }

    /// The estimate's target: the true positions shifted along the joint axis to the point
    /// closest to both sensors (segment frame: z is the axis), in the sensor frames.
    fn expected() -> (Vector3<f64>, Vector3<f64>) {
        let (m1, m2) = mounts();
        let s = -(R1[2] + R2[2]) / 2.0;
        let r1 = Vector3::new(R1[0], R1[1], R1[2] + s);
        let r2 = Vector3::new(R2[0], R2[1], R2[2] + s);
        (m1.transpose() * r1, m2.transpose() * r2)
    }

    /// Deterministic standard normal draws (LCG + Box-Muller).
    struct Normal(u64);
    impl Normal {
        fn uniform(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        fn next(&mut self) -> f64 {
            let (u, v) = (self.uniform(), self.uniform());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        }
        fn v3(&mut self, sd: f64) -> [f64; 3] {
            [self.next() * sd, self.next() * sd, self.next() * sd]
        }
    }

    /// Frames at `rate_hz` for `seconds`, with accelerometer and gyro white noise.
    fn frames(rate_hz: f64, seconds: f64, acc_sd: f64, gyro_sd: f64) -> Vec<SensorFrame> {
        let mut rng = Normal(7);
        let add = |v: Vector3<f64>, n: [f64; 3]| [v.x + n[0], v.y + n[1], v.z + n[2]];
        (0..(rate_hz * seconds) as usize)
            .map(|k| {
                let t = k as f64 / rate_hz;
                let s = sample_at(t);
                SensorFrame {
                    t_ns: (t * 1e9).round() as u64,
                    acc_thigh: Some(add(s.a1, rng.v3(acc_sd))),
                    acc_shank: Some(add(s.a2, rng.v3(acc_sd))),
                    gyro_thigh: Some(add(s.w1, rng.v3(gyro_sd))),
                    gyro_shank: Some(add(s.w2, rng.v3(gyro_sd))),
                    ..SensorFrame::default()
                }
            })
            .collect()
    }

    fn err_cm(got: [f64; 3], want: &Vector3<f64>) -> f64 {
        (Vector3::from(got) - want).norm() * 100.0
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let s = sample_at(1.3);
        let x = SVector::<f64, 6>::from([0.1, -0.05, 0.02, -0.12, 0.04, 0.07]);
        let g = residual_gradient(&s, &x).expect("differentiable");
        for i in 0..6 {
            let h = 1e-6;
            let mut xp = x;
            let mut xm = x;
            xp[i] += h;
            xm[i] -= h;
            let fd = (residual(&s, &xp) - residual(&s, &xm)) / (2.0 * h);
            assert!(
                (fd - g[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                "{i}: {fd} vs {}",
                g[i]
            );
        }
    }

    #[test]
    fn exact_samples_give_the_true_lever_arms_and_zero_residual() {
        let samples: Vec<RigidSample> = (0..3000).map(|k| sample_at(k as f64 * 0.01)).collect();
        let p = JointPositionParams::default();
        let jp = estimate(&samples, &p).expect("estimate");
        let (o1, o2) = expected();
        assert!(err_cm(jp.thigh_m, &o1) < 0.05, "{:?} vs {o1:?}", jp.thigh_m);
        assert!(err_cm(jp.shank_m, &o2) < 0.05, "{:?} vs {o2:?}", jp.shank_m);
        assert!(jp.residual_rms_mps2 < 1e-3, "{}", jp.residual_rms_mps2);
        assert!(
            jp.residual_rms_zero_mps2 > 0.3,
            "{}",
            jp.residual_rms_zero_mps2
        );
    }

    #[test]
    fn noisy_frames_give_the_lever_arms_within_a_centimetre() {
        let f = frames(100.0, 60.0, 0.05, 0.01);
        let p = JointPositionParams::default();
        let samples = samples_from_frames(&f, &p);
        assert!(samples.len() > 1000, "{}", samples.len());
        let jp = estimate(&samples, &p).expect("estimate");
        let (o1, o2) = expected();
        assert!(err_cm(jp.thigh_m, &o1) < 1.0, "{:?} vs {o1:?}", jp.thigh_m);
        assert!(err_cm(jp.shank_m, &o2) < 1.0, "{:?} vs {o2:?}", jp.shank_m);
        assert!(jp.sd_m[0] < 0.01 && jp.sd_m[1] < 0.01, "{:?}", jp.sd_m);
    }

    #[test]
    fn compensation_makes_the_two_norms_agree() {
        let f = frames(100.0, 20.0, 0.0, 0.0);
        let (o1, o2) = expected();
        let jp = JointPosition {
            thigh_m: o1.into(),
            shank_m: o2.into(),
            ..JointPosition::zero()
        };
        let p = JointPositionParams::default();
        let out = compensate_frames(&f, &jp, &p);
        assert_eq!(out.len(), f.len());
        let rms = |fr: &[SensorFrame]| {
            let s: f64 = fr
                .iter()
                .map(|x| {
                    let n = |v: Option<[f64; 3]>| Vector3::from(v.expect("acc")).norm();
                    (n(x.acc_thigh) - n(x.acc_shank)).powi(2)
                })
                .sum();
            (s / fr.len() as f64).sqrt()
        };
        let (before, after) = (rms(&f), rms(&out));
        assert!(before > 0.3, "{before}");
        assert!(after < 0.05 * before, "{after} vs {before}");
        // Streaming gives the same frames as the batch.
        let mut c = Compensator::new(&jp, &p);
        let mut streamed = Vec::new();
        for x in &f {
            c.push(x, &mut streamed);
        }
        c.finish(&mut streamed);
        assert_eq!(streamed, out);
    }

    #[test]
    fn too_little_motion_is_refused() {
        let f: Vec<SensorFrame> = frames(100.0, 20.0, 0.0, 0.0)
            .into_iter()
            .map(|mut x| {
                x.gyro_thigh = Some([0.01, 0.0, 0.0]);
                x.gyro_shank = Some([0.0, 0.02, 0.0]);
                x
            })
            .collect();
        let p = JointPositionParams::default();
        let s = samples_from_frames(&f, &p);
        assert!(matches!(
            estimate(&s, &p),
            Err(JointPositionError::TooLittleMotion { frames: 0, .. })
        ));
    }

    #[test]
    fn params_validate() {
        JointPositionParams::default().validate().expect("defaults");
        let mut p = JointPositionParams::default();
        p.max_frames = p.min_frames - 1;
        assert!(p.validate().is_err());
        let p = JointPositionParams {
            deriv_half_s: 0.0,
            ..JointPositionParams::default()
        };
        assert!(p.validate().is_err());
    }
}
