//! Second-order jets: a value with its exact first and second time derivatives.
//!
//! Every trajectory is written once as a function of time on jets, so positions,
//! velocities and accelerations (hence specific force and angular velocity) come from
//! the same smooth function, exactly, with no finite differences.

use crate::math::M3;
use std::ops::{Add, Mul, Neg, Sub};

/// A scalar with its first (`d`) and second (`dd`) derivative with respect to time.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct J {
    /// Value.
    pub v: f64,
    /// First derivative.
    pub d: f64,
    /// Second derivative.
    pub dd: f64,
}

impl J {
    /// A constant.
    pub const fn c(v: f64) -> Self {
        Self { v, d: 0.0, dd: 0.0 }
    }
    /// The independent variable (time) at `t`.
    pub const fn var(t: f64) -> Self {
        Self {
            v: t,
            d: 1.0,
            dd: 0.0,
        }
    }
    /// Sine and cosine together.
    pub fn sin_cos(self) -> (Self, Self) {
        let (s, c) = self.v.sin_cos();
        let d2 = self.d * self.d;
        (
            Self {
                v: s,
                d: c * self.d,
                dd: -s * d2 + c * self.dd,
            },
            Self {
                v: c,
                d: -s * self.d,
                dd: -c * d2 - s * self.dd,
            },
        )
    }
    /// Sine.
    pub fn sin(self) -> Self {
        self.sin_cos().0
    }
    /// Cosine.
    pub fn cos(self) -> Self {
        self.sin_cos().1
    }
    /// Scales by a constant.
    pub fn scale(self, k: f64) -> Self {
        Self {
            v: self.v * k,
            d: self.d * k,
            dd: self.dd * k,
        }
    }
    /// Adds a constant.
    pub fn offset(self, k: f64) -> Self {
        Self {
            v: self.v + k,
            ..self
        }
    }
}

impl Add for J {
    type Output = J;
    fn add(self, o: J) -> J {
        J {
            v: self.v + o.v,
            d: self.d + o.d,
            dd: self.dd + o.dd,
        }
    }
}
impl Sub for J {
    type Output = J;
    fn sub(self, o: J) -> J {
        J {
            v: self.v - o.v,
            d: self.d - o.d,
            dd: self.dd - o.dd,
        }
    }
}
impl Neg for J {
    type Output = J;
    fn neg(self) -> J {
        J {
            v: -self.v,
            d: -self.d,
            dd: -self.dd,
        }
    }
}
impl Mul for J {
    type Output = J;
    fn mul(self, o: J) -> J {
        J {
            v: self.v * o.v,
            d: self.d * o.v + self.v * o.d,
            dd: self.dd * o.v + 2.0 * self.d * o.d + self.v * o.dd,
        }
    }
}

/// A 3-vector of jets.
pub type JV3 = [J; 3];
/// A 3x3 matrix of jets, row-major.
pub type JM3 = [[J; 3]; 3];

/// Matrix product of jet matrices.
pub fn mm(a: &JM3, b: &JM3) -> JM3 {
    let mut r = [[J::c(0.0); 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, cell) in row.iter_mut().enumerate() {
            *cell = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    r
}

/// Jet matrix times constant vector.
pub fn mv_const(a: &JM3, v: &[f64; 3]) -> JV3 {
    let mut r = [J::c(0.0); 3];
    for (i, cell) in r.iter_mut().enumerate() {
        *cell = a[i][0].scale(v[0]) + a[i][1].scale(v[1]) + a[i][2].scale(v[2]);
    }
    r
}

/// Rotation about a world-frame axis (0 = x, 1 = y, 2 = z) by a jet angle.
pub fn rot_axis(axis: usize, ang: J) -> JM3 {
    let (s, c) = ang.sin_cos();
    let one = J::c(1.0);
    let zero = J::c(0.0);
    match axis {
        0 => [[one, zero, zero], [zero, c, -s], [zero, s, c]],
        1 => [[c, zero, s], [zero, one, zero], [-s, zero, c]],
        _ => [[c, -s, zero], [s, c, zero], [zero, zero, one]],
    }
}

/// Value, first- and second-derivative parts of a jet matrix.
pub fn parts(m: &JM3) -> (M3, M3, M3) {
    let mut v = [[0.0; 3]; 3];
    let mut d = [[0.0; 3]; 3];
    let mut dd = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            v[i][j] = m[i][j].v;
            d[i][j] = m[i][j].d;
            dd[i][j] = m[i][j].dd;
        }
    }
    (v, d, dd)
}

/// Quintic smoothstep 6u^5 - 15u^4 + 10u^3 on [0, 1] (C2 joins), clamped outside.
pub fn smootherstep(u: J) -> J {
    if u.v <= 0.0 {
        return J::c(0.0);
    }
    if u.v >= 1.0 {
        return J::c(1.0);
    }
    let u2 = u * u;
    let u3 = u2 * u;
    u3 * (u * (u.scale(6.0).offset(-15.0))).offset(10.0)
}

/// Integral of [`smootherstep`] from 0 to u (u^6 - 3u^5 + 2.5u^4), linear beyond 1.
pub fn smootherstep_integral(u: J) -> J {
    if u.v <= 0.0 {
        return J::c(0.0);
    }
    if u.v >= 1.0 {
        return u.offset(-0.5);
    }
    let u2 = u * u;
    let u4 = u2 * u2;
    u4 * (u * (u.offset(-3.0))).offset(2.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fd_check(f: impl Fn(J) -> J, t: f64) {
        let h = 1e-4;
        let j = f(J::var(t));
        let fp = f(J::c(t + h)).v;
        let fm = f(J::c(t - h)).v;
        let d = (fp - fm) / (2.0 * h);
        let dd = (fp - 2.0 * j.v + fm) / (h * h);
        assert!((d - j.d).abs() < 1e-6 * (1.0 + d.abs()), "d {d} vs {}", j.d);
        assert!(
            (dd - j.dd).abs() < 1e-3 * (1.0 + dd.abs()),
            "dd {dd} vs {}",
            j.dd
        );
    }

    #[test]
    fn derivatives_match_finite_differences() {
        fd_check(|t| (t * t).sin() * t.cos().scale(3.0), 0.7);
        fd_check(|t| smootherstep(t.scale(0.5)), 0.9);
        fd_check(|t| smootherstep_integral(t.scale(0.5)), 1.3);
        fd_check(
            |t| rot_axis(1, t)[0][2] * rot_axis(0, t.scale(2.0))[1][1],
            0.4,
        );
    }
}
