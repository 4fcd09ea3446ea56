//! The fallback static pose as the average of the near-tied quiet stretches.
//!
//! Without calibration windows the static pose is the session's quietest stretch. A Timed
//! Up and Go stands still only briefly, several times, and the quietest stretches of its
//! stands differ in spread by less than the samples' rounding (0.1648 against 0.1648 m/s^2):
//! taking one of them alone lets rounding pick the pose, about 1 deg of knee zero. Every
//! stretch of the best pose rank within [`TIE_REL`] of the quietest, disjoint from the
//! ones already taken (quietest first, at most [`MAX_POSES`]), goes into the pose instead.

use super::{Quiet, window_end, window_quiet};

/// Stretches whose spread is within this fraction above the quietest one's are near ties.
pub(super) const TIE_REL: f64 = 0.2;

/// At most this many stretches are averaged.
pub(super) const MAX_POSES: usize = 4;

/// Frame ranges `i..j` (in time order) of the stretches of `best.len_s` with `best.rank`
/// whose spread is within [`TIE_REL`] of `best.score`: `best` itself and the near ties
/// disjoint from it and from each other.
pub(super) fn merged_pose(
    times: &[u64],
    pre: &[[f64; 13]],
    best: &Quiet,
    a: &kneelog_fusion::alignment::AlignmentParams,
    g: f64,
) -> Vec<(usize, usize)> {
    let win_ns = (best.len_s * 1e9).round() as u64;
    let limit = best.score * (1.0 + TIE_REL);
    let mut cands = Vec::new();
    let mut j = 0usize;
    for i in 0..times.len() {
        j = window_end(times, i, j, win_ns, a.min_static_frames);
        if j - i < a.min_static_frames {
            continue;
        }
        let (rank, s1, s2) = window_quiet(pre, i, j, a, g);
        if rank == best.rank && s1 + s2 <= limit {
            cands.push((s1 + s2, i, j));
        }
    }
    pick_disjoint((best.i, best.j), &mut cands, MAX_POSES)
}

/// `first`, then the lowest-scored candidates `(score, i, j)` that overlap none taken so
/// far, up to `max` ranges in all; in time order. Ties in score go to the earlier start.
pub(super) fn pick_disjoint(
    first: (usize, usize),
    cands: &mut [(f64, usize, usize)],
    max: usize,
) -> Vec<(usize, usize)> {
    cands.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
    let mut taken = vec![first];
    for &(_, i, j) in cands.iter() {
        if taken.len() >= max {
            break;
        }
        if taken.iter().all(|&(ti, tj)| j <= ti || i >= tj) {
            taken.push((i, j));
        }
    }
    taken.sort_unstable();
    taken
}

#[cfg(test)]
mod tests {
    use super::super::{prefix_sums, quietest};
    use super::*;
    use kneelog_fusion::goniometer::Coefficients;
    use kneelog_fusion::pipeline::SensorFrame;

    /// 100 Hz frames: moving (spread about 1 m/s^2) except two upright stands of 0.6 s at
    /// 2 s and 6 s, gravity tilted by `tilt` (rad) about thigh y in the first, `-tilt` in the
    /// second, with spreads `sd1`, `sd2`.
    fn session(tilt: f64, sd1: f64, sd2: f64) -> Vec<SensorFrame> {
        (0..1000)
            .map(|k| {
                let t = k as f64 * 0.01;
                let (quiet, sd, sign) = if (2.0..2.6).contains(&t) {
                    (true, sd1, 1.0)
                } else if (6.0..6.6).contains(&t) {
                    (true, sd2, -1.0)
                } else {
                    (false, 1.0, 0.0)
                };
                // A deterministic zero-mean wobble of the given spread per axis.
                let w = |p: f64| {
                    sd * (2.0 * std::f64::consts::PI * (7.0 * t + p)).sin() * 2f64.sqrt()
                        / 3f64.sqrt()
                };
                let (s, c) = (sign * tilt).sin_cos();
                let a = if quiet {
                    [9.81 * c + w(0.0), w(0.3), 9.81 * s + w(0.6)]
                } else {
                    [9.0 + w(0.0), 3.0 + w(0.3), w(0.6)]
                };
                SensorFrame {
                    t_ns: (k as u64) * 10_000_000,
                    delta_r: 0.0,
                    acc_thigh: Some(a),
                    acc_shank: Some(a),
                    ..SensorFrame::default()
                }
            })
            .collect()
    }

    fn picks(frames: &[SensorFrame]) -> (Quiet, Vec<(usize, usize)>) {
        let nominal = Coefficients { c1: 1.0, c2: 0.0 };
        let pre = prefix_sums(frames, &nominal);
        let times: Vec<u64> = frames.iter().map(|f| f.t_ns).collect();
        let a = kneelog_fusion::alignment::AlignmentParams::default();
        let best = quietest(&times, &pre, 0.5, &a, 9.81).expect("a quiet stretch");
        let p = merged_pose(&times, &pre, &best, &a, 9.81);
        (best, p)
    }

    fn mean_tilt(frames: &[SensorFrame], p: &[(usize, usize)]) -> f64 {
        let (mut x, mut z) = (0.0, 0.0);
        for &(i, j) in p {
            for f in &frames[i..j] {
                let a = f.acc_thigh.unwrap_or_default();
                x += a[0];
                z += a[2];
            }
        }
        z.atan2(x)
    }

    #[test]
    fn near_tied_stands_are_averaged_and_rounding_cannot_flip_the_pose() {
        let tilt = 2f64.to_radians();
        // The two stands differ in spread by 0.6 %: which one is quietest is noise.
        let a = session(tilt, 0.050, 0.0503);
        let b = session(tilt, 0.0503, 0.050);
        let (qa, pa) = picks(&a);
        let (qb, pb) = picks(&b);
        // The quietest alone flips from the first stand to the second ...
        assert!(qa.i < 400 && qb.i > 400, "{} {}", qa.i, qb.i);
        // ... the averaged pose takes both, and its tilt does not flip.
        assert_eq!(pa.len(), 2, "{pa:?}");
        assert_eq!(pb.len(), 2, "{pb:?}");
        let (ta, tb) = (mean_tilt(&a, &pa), mean_tilt(&b, &pb));
        assert!(ta.abs() < 0.1f64.to_radians(), "{}", ta.to_degrees());
        assert!((ta - tb).abs() < 0.05f64.to_radians());
        // A clearly quieter stand stays alone.
        let (_, pc) = picks(&session(tilt, 0.030, 0.060));
        assert_eq!(pc.len(), 1, "{pc:?}");
        assert!((mean_tilt(&session(tilt, 0.030, 0.060), &pc) - tilt).abs() < 0.1f64.to_radians());
    }

    #[test]
    fn disjoint_picks_skip_overlaps_and_stop_at_the_maximum() {
        let mut c = vec![
            (0.10, 0, 50),
            (0.11, 10, 60),
            (0.12, 100, 150),
            (0.12, 60, 110),
            (0.13, 200, 250),
            (0.14, 300, 350),
        ];
        assert_eq!(
            pick_disjoint((0, 50), &mut c, 3),
            vec![(0, 50), (60, 110), (200, 250)]
        );
        assert_eq!(pick_disjoint((0, 50), &mut c, 1), vec![(0, 50)]);
    }
}
