//! Small synthetic knee-band generator for the fusion tests (independent of kneelog-sim).
//!
//! A hinge knee with known theta(t), a thigh that pitches by hip(t) about the knee axis,
//! sensors at known positions and mountings, gravity, optional rigid-body (linear plus
//! rotational) accelerations from finite differences of the sensor positions, white noise.
#![allow(dead_code)]

use kneelog_fusion::hinge::r21;
use kneelog_fusion::{SensorFrame, TwoPointCalibration};
use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

pub const G: f64 = 9.81;

/// xorshift64* with Box-Muller normals: deterministic, no dependency.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    pub fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
    pub fn random_rotation(&mut self, max_deg: f64) -> Matrix3<f64> {
        let axis = Vector3::new(self.normal(), self.normal(), self.normal());
        let angle = max_deg.to_radians() * self.uniform();
        *Rotation3::from_axis_angle(&Unit::new_normalize(axis), angle).matrix()
    }
}

pub fn axis_rotation(axis: Vector3<f64>, deg: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Unit::new_normalize(axis), deg.to_radians()).matrix()
}

/// Standing thigh: x1 = up (z_W), y1 = forward (x_W), z1 = left (y_W).
pub fn stand() -> Matrix3<f64> {
    Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0)
}

/// Subject and sensor set-up.
#[derive(Clone)]
pub struct Rig {
    /// Sensor-to-segment rotations (truth).
    pub ra1: Matrix3<f64>,
    pub ra2: Matrix3<f64>,
    /// Sensor positions in their segment frames, m (knee at the origin).
    pub pos1: Vector3<f64>,
    pub pos2: Vector3<f64>,
    pub thigh_len: f64,
    /// Whole-body orientation in the world (identity = standing; lying on the side otherwise).
    pub base: Matrix3<f64>,
    /// Include rigid-body accelerations (else gravity only).
    pub dynamic: bool,
    pub acc_noise: f64,
    pub dr_noise: f64,
    /// Reference IMU sensor-to-segment matrices (for theta_r).
    pub s1: Matrix3<f64>,
    pub s2: Matrix3<f64>,
}

impl Rig {
    pub fn new(rng: &mut Rng, max_mount_deg: f64) -> Self {
        Self {
            ra1: rng.random_rotation(max_mount_deg),
            ra2: rng.random_rotation(max_mount_deg),
            pos1: Vector3::new(0.10, 0.06, 0.01),
            pos2: Vector3::new(-0.10, 0.05, -0.01),
            thigh_len: 0.43,
            base: Matrix3::identity(),
            dynamic: false,
            acc_noise: 0.0,
            dr_noise: 0.0,
            s1: rng.random_rotation(15.0),
            s2: rng.random_rotation(15.0),
        }
    }
}

/// Goniometer truth: `dR = s(t) theta + r0(t)`.
#[derive(Clone, Copy)]
pub struct Gonio {
    pub s0: f64,
    pub s_rate_per_s: f64,
    pub r0: f64,
    pub r0_rate_per_s: f64,
}

impl Gonio {
    pub fn constant(s: f64, r0: f64) -> Self {
        Self {
            s0: s,
            s_rate_per_s: 0.0,
            r0,
            r0_rate_per_s: 0.0,
        }
    }
    pub fn s(&self, t: f64) -> f64 {
        self.s0 + self.s_rate_per_s * t
    }
    pub fn r0(&self, t: f64) -> f64 {
        self.r0 + self.r0_rate_per_s * t
    }
    /// True coefficients (c1, c2) at time t.
    pub fn coeffs(&self, t: f64) -> (f64, f64) {
        (1.0 / self.s(t), -self.r0(t) / self.s(t))
    }
    /// A two-point calibration that yields (c1, c2) exactly.
    pub fn calibration_for(c1: f64, c2: f64) -> TwoPointCalibration {
        TwoPointCalibration {
            theta1_deg: 0.0,
            delta_r1: -c2 / c1,
            theta2_deg: 90.0,
            delta_r2: (90.0 - c2) / c1,
        }
    }
}

/// A motion: knee angle and hip pitch (degrees) as functions of time, plus events.
pub struct Motion {
    pub theta: Box<dyn Fn(f64) -> f64>,
    pub hip: Box<dyn Fn(f64) -> f64>,
    /// Extra specific force added to the shank sensor (sensor frame), e.g. impacts.
    pub shank_extra: Box<dyn Fn(f64) -> Vector3<f64>>,
    /// Change of the thigh mounting from time t (a slip): `ra1' = slip * ra1`.
    pub thigh_slip: Option<(f64, Matrix3<f64>)>,
}

impl Motion {
    pub fn new(theta: impl Fn(f64) -> f64 + 'static, hip: impl Fn(f64) -> f64 + 'static) -> Self {
        Self {
            theta: Box::new(theta),
            hip: Box::new(hip),
            shank_extra: Box::new(|_| Vector3::zeros()),
            thigh_slip: None,
        }
    }
}

/// Slow flexions `amp/2 (1 - cos(2 pi t / period))` with the hip following a fraction.
pub fn flexions(amp: f64, period: f64, hip_frac: f64) -> Motion {
    Motion::new(
        move |t| 0.5 * amp * (1.0 - (std::f64::consts::TAU * t / period).cos()),
        move |t| hip_frac * 0.5 * amp * (1.0 - (std::f64::consts::TAU * t / period).cos()),
    )
}

pub struct Generated {
    pub frames: Vec<SensorFrame>,
    pub theta_true: Vec<f64>,
}

fn orientations(rig: &Rig, m: &Motion, t: f64) -> (Matrix3<f64>, Matrix3<f64>) {
    let w1 = rig.base * stand() * r21((m.hip)(t).to_radians());
    let w2 = w1 * r21((m.theta)(t).to_radians()).transpose();
    (w1, w2)
}

fn positions(rig: &Rig, m: &Motion, t: f64) -> (Vector3<f64>, Vector3<f64>) {
    let (w1, w2) = orientations(rig, m, t);
    let hip = Vector3::new(0.0, 0.0, 0.9);
    let knee = hip - w1 * Vector3::x() * rig.thigh_len;
    (knee + w1 * rig.pos1, knee + w2 * rig.pos2)
}

/// Generates frames at `fs` Hz for `duration` s starting at `t0` s.
pub fn generate(
    rig: &Rig,
    m: &Motion,
    gonio: &Gonio,
    t0: f64,
    duration: f64,
    fs: f64,
    rng: &mut Rng,
) -> Generated {
    let n = (duration * fs).round() as usize;
    let mut frames = Vec::with_capacity(n);
    let mut theta_true = Vec::with_capacity(n);
    let h = 1e-3;
    let up = Vector3::new(0.0, 0.0, G);
    for k in 0..n {
        let t = t0 + k as f64 / fs;
        // Motion functions see time since the start of this segment.
        let tl = k as f64 / fs;
        let (w1, w2) = orientations(rig, m, tl);
        let (mut a1, mut a2) = (Vector3::zeros(), Vector3::zeros());
        if rig.dynamic {
            let (p1m, p2m) = positions(rig, m, tl - h);
            let (p1, p2) = positions(rig, m, tl);
            let (p1p, p2p) = positions(rig, m, tl + h);
            a1 = (p1p - 2.0 * p1 + p1m) / (h * h);
            a2 = (p2p - 2.0 * p2 + p2m) / (h * h);
        }
        let seg1 = w1.transpose() * (a1 + up);
        let seg2 = w2.transpose() * (a2 + up);
        let ra1 = match m.thigh_slip {
            Some((ts, slip)) if tl >= ts => slip * rig.ra1,
            _ => rig.ra1,
        };
        let noise =
            |rng: &mut Rng| Vector3::new(rng.normal(), rng.normal(), rng.normal()) * rig.acc_noise;
        let raw1 = ra1.transpose() * seg1 + noise(rng);
        let raw2 = rig.ra2.transpose() * seg2 + noise(rng) + (m.shank_extra)(tl);
        let th = (m.theta)(tl);
        let dr = gonio.s(t) * th + gonio.r0(t) + rig.dr_noise * rng.normal();
        let q = |w: Matrix3<f64>, s: &Matrix3<f64>| {
            let q = nalgebra::UnitQuaternion::from_rotation_matrix(
                &Rotation3::from_matrix_unchecked(w * s),
            );
            [q.w, q.i, q.j, q.k]
        };
        frames.push(SensorFrame {
            t_ns: (t * 1e9).round() as u64,
            delta_r: dr,
            acc_thigh: Some([raw1.x, raw1.y, raw1.z]),
            acc_shank: Some([raw2.x, raw2.y, raw2.z]),
            q_thigh: Some(q(w1, &rig.s1)),
            q_shank: Some(q(w2, &rig.s2)),
            gyro_thigh: None,
            gyro_shank: None,
        });
        theta_true.push(th);
    }
    Generated { frames, theta_true }
}

/// Static standing window + three slow 0-90 deg flexions with a hip flexion that follows
/// the knee (thigh tilt proportional to theta).
pub fn calibration_windows(
    rig: &Rig,
    gonio: &Gonio,
    rng: &mut Rng,
) -> (Vec<SensorFrame>, Vec<SensorFrame>) {
    let stat = generate(
        rig,
        &Motion::new(|_| 0.0, |_| 0.0),
        gonio,
        0.0,
        3.0,
        100.0,
        rng,
    );
    let flex = generate(
        rig,
        &flexions(90.0, 5.0, 0.25),
        gonio,
        3.0,
        15.0,
        100.0,
        rng,
    );
    (stat.frames, flex.frames)
}

/// Same, but the thigh tilt varies independently of the knee angle (hip swings at its own
/// pace), which makes Eq. 6 insensitive to errors of the nominal goniometer calibration.
pub fn calibration_windows_independent_hip(
    rig: &Rig,
    gonio: &Gonio,
    rng: &mut Rng,
) -> (Vec<SensorFrame>, Vec<SensorFrame>) {
    let stat = generate(
        rig,
        &Motion::new(|_| 0.0, |_| 0.0),
        gonio,
        0.0,
        3.0,
        100.0,
        rng,
    );
    let m = Motion::new(
        |t| 45.0 * (1.0 - (std::f64::consts::TAU * t / 5.0).cos()),
        |t| 15.0 * (std::f64::consts::TAU * t / 3.3).sin(),
    );
    let flex = generate(rig, &m, gonio, 3.0, 15.0, 100.0, rng);
    (stat.frames, flex.frames)
}

pub fn rmse(a: &[f64], b: &[f64]) -> f64 {
    kneelog_fusion::metrics::rmse(a, b).expect("same non-empty lengths")
}
