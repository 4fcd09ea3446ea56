//! Quaternion series kept in one hemisphere: `q` and `-q` are the same rotation, and a
//! conversion from a rotation matrix picks either, so a series written as converted jumps
//! sign (every component at once) whenever the pick changes. Plotted or differenced, those
//! jumps look like motion. Each series written (`/fusion/frames`, `kneelog export`) is
//! passed through a [`Hemisphere`]: the first quaternion gets `w >= 0`, every later one the
//! sign that keeps its dot product with the previous one non-negative.

/// The sign state of one quaternion series `[w, x, y, z]`.
#[derive(Debug, Clone, Copy, Default)]
pub struct Hemisphere {
    prev: Option<[f64; 4]>,
}

impl Hemisphere {
    /// `q` or `-q`, whichever is nearer the previous quaternion of the series (`w >= 0`
    /// for the first). A quaternion with a non-finite component is returned unchanged and
    /// does not become the reference.
    pub fn keep(&mut self, q: [f64; 4]) -> [f64; 4] {
        if !q.iter().all(|c| c.is_finite()) {
            return q;
        }
        let flip = match self.prev {
            Some(p) => p.iter().zip(&q).map(|(a, b)| a * b).sum::<f64>() < 0.0,
            None => q[0] < 0.0,
        };
        let q = if flip { q.map(|c| -c) } else { q };
        self.prev = Some(q);
        q
    }
}

/// Number of sign jumps in a quaternion series: consecutive finite quaternions whose dot
/// product is negative (what a reader of the series sees as components jumping).
pub fn sign_jumps(series: impl IntoIterator<Item = [f64; 4]>) -> usize {
    let mut prev: Option<[f64; 4]> = None;
    let mut jumps = 0;
    for q in series {
        if !q.iter().all(|c| c.is_finite()) {
            continue;
        }
        if let Some(p) = prev
            && p.iter().zip(&q).map(|(a, b)| a * b).sum::<f64>() < 0.0
        {
            jumps += 1;
        }
        prev = Some(q);
    }
    jumps
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A rotation about z by `a` rad, with the sign a matrix conversion might pick.
    fn about_z(a: f64, sign: f64) -> [f64; 4] {
        [sign * (a / 2.0).cos(), 0.0, 0.0, sign * (a / 2.0).sin()]
    }

    #[test]
    fn a_series_crossing_w_zero_keeps_its_sign() {
        // Turning through 180 deg about z: a w >= 0 convention flips the sign at the crossing.
        let angles: Vec<f64> = (0..200).map(|i| 2.0 + 0.01 * i as f64).collect();
        let converted: Vec<[f64; 4]> = angles
            .iter()
            .map(|&a| {
                let q = about_z(a, 1.0);
                if q[0] < 0.0 { q.map(|c| -c) } else { q }
            })
            .collect();
        assert!(sign_jumps(converted.iter().copied()) >= 1);
        let mut h = Hemisphere::default();
        let kept: Vec<[f64; 4]> = converted.iter().map(|&q| h.keep(q)).collect();
        assert_eq!(sign_jumps(kept.iter().copied()), 0);
        // Same rotations: each kept quaternion is the converted one or its negative.
        for (k, c) in kept.iter().zip(&converted) {
            let dot: f64 = k.iter().zip(c).map(|(a, b)| a * b).sum();
            assert!((dot.abs() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn the_first_quaternion_gets_a_non_negative_w_and_nan_is_passed_through() {
        let mut h = Hemisphere::default();
        assert_eq!(h.keep([f64::NAN, 0.0, 0.0, 1.0])[1], 0.0);
        assert_eq!(h.keep(about_z(0.5, -1.0))[0], (0.25f64).cos());
        let alternating = (0..10).map(|i| about_z(0.5, if i % 2 == 0 { 1.0 } else { -1.0 }));
        assert_eq!(sign_jumps(alternating.clone()), 9);
        assert_eq!(sign_jumps(alternating.map(|q| h.keep(q))), 0);
    }
}
