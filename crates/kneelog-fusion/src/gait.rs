//! Gait cycles of a walking bout: initial contacts, strides, knee curves normalised to 101
//! points of the cycle, their mean and SD, characteristic values and stride-to-stride
//! variability, and the normative corridor they are compared with (docs/fusion.md, "Gait
//! cycles").
//!
//! Events come from the knee angle's pattern (swing peaks, the terminal-swing extension
//! before each contact), refined by the heel-strike transient of the shank accelerometer
//! where one is found; this path needs no gyroscope.

/// Points of a normalised cycle (0, 1, ..., 100 % of the stride).
pub const CYCLE_POINTS: usize = 101;

/// Detection parameters (defaults in [`GaitParams::default`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaitParams {
    /// Half-width of the window a swing peak must be the maximum of, s.
    pub peak_window_s: f64,
    /// Window each side of a peak over which its prominence is measured, s.
    pub prominence_window_s: f64,
    /// Smallest prominence of a swing peak, degrees.
    pub min_prominence_deg: f64,
    /// Smallest prominence relative to the 90th percentile of the bout's prominences.
    pub rel_prominence: f64,
    /// The contact after a swing peak is searched up to this fraction of the stride time.
    pub contact_search: f64,
    /// Half-width of the accelerometer search window around the angle's contact, s.
    pub acc_window_s: f64,
    /// Smallest shank jerk (|a_k - a_(k-1)| / dt) taken as a heel strike, m/s^3.
    pub min_jerk_m_s3: f64,
    /// Longest sample gap inside a stride that is still normalised, s.
    pub max_gap_s: f64,
}

impl Default for GaitParams {
    fn default() -> Self {
        Self {
            peak_window_s: 0.25,
            prominence_window_s: 0.5,
            min_prominence_deg: 10.0,
            rel_prominence: 0.45,
            contact_search: 0.45,
            acc_window_s: 0.08,
            min_jerk_m_s3: 500.0,
            max_gap_s: 0.1,
        }
    }
}

/// A sampled signal: times (s, non-decreasing) and values.
#[derive(Debug, Clone, Copy)]
pub struct Series<'a> {
    /// Sample times, s.
    pub t_s: &'a [f64],
    /// Values (degrees for angles).
    pub v: &'a [f64],
}

/// Shank accelerometer samples: times (s) and specific force (m/s^2, sensor frame).
#[derive(Debug, Clone, Copy)]
pub struct AccSeries<'a> {
    /// Sample times, s.
    pub t_s: &'a [f64],
    /// Specific force vectors, m/s^2.
    pub v: &'a [[f64; 3]],
}

/// One stride: initial contact to the next initial contact of the same leg.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stride {
    /// Initial contact, s.
    pub ic_s: f64,
    /// Toe-off (largest knee flexion rate before the swing peak), s.
    pub to_s: f64,
    /// The next initial contact, s.
    pub next_ic_s: f64,
    /// The opening contact was placed by the accelerometer's heel strike.
    pub ic_from_acc: bool,
}

impl Stride {
    /// Stride time, s.
    pub fn duration_s(&self) -> f64 {
        self.next_ic_s - self.ic_s
    }

    /// Stance phase, percent of the stride.
    pub fn stance_percent(&self) -> f64 {
        100.0 * (self.to_s - self.ic_s) / self.duration_s()
    }
}

/// Characteristic values of one knee curve over the cycle (degrees, percent).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Characteristics {
    /// Loading-response flexion: maximum over 0-25 % of the cycle.
    pub loading_flexion_deg: f64,
    /// Stance extension: minimum from the loading-response peak to 60 %.
    pub stance_extension_deg: f64,
    /// Peak swing flexion: maximum over 50-100 %.
    pub peak_swing_deg: f64,
    /// Timing of the peak swing flexion, percent of the cycle.
    pub peak_swing_pct: f64,
    /// Range of motion over the cycle (maximum - minimum).
    pub rom_deg: f64,
}

/// Mean and SD over strides at each point of the cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct CycleStats {
    /// Mean curve, [`CYCLE_POINTS`] values.
    pub mean: Vec<f64>,
    /// Sample SD (n - 1) at each point; 0 for a single stride.
    pub sd: Vec<f64>,
    /// Strides averaged.
    pub n: usize,
}

/// Stride-to-stride variability of a bout.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Variability {
    /// Coefficient of variation of the stride time, percent.
    pub stride_time_cv_pct: f64,
    /// SD over strides of the peak swing flexion, degrees.
    pub peak_swing_sd_deg: f64,
    /// SD over strides of the range of motion, degrees.
    pub rom_sd_deg: f64,
    /// Mean over the cycle of the pointwise SD of the curves, degrees.
    pub mean_curve_sd_deg: f64,
}

/// A normative corridor: mean and SD at each percent of the cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct Corridor {
    /// Mean knee flexion, degrees, [`CYCLE_POINTS`] values (0..=100 %).
    pub mean: Vec<f64>,
    /// One SD, degrees.
    pub sd: Vec<f64>,
}

/// Citation of [`Corridor::bovi2011`], to be printed wherever it is drawn.
pub const BOVI2011_SOURCE: &str = "Bovi G, Rabuffetti M, Mazzoleni P, Ferrarin M. Gait & Posture 2011;33:6-13 (adults, natural speed; mean \u{b1} 1 SD)";

const BOVI2011_CSV: &str = include_str!("../data/normative/bovi2011_adults_natural_speed_knee.csv");

impl Corridor {
    /// Healthy adults at self-selected speed (Bovi et al. 2011; data/normative/README.md).
    pub fn bovi2011() -> Result<Self, String> {
        Self::parse_csv(BOVI2011_CSV)
    }

    /// Parses `gait_cycle_pct,mean_deg,sd_deg` rows (a header line first), one per percent.
    pub fn parse_csv(text: &str) -> Result<Self, String> {
        let (mut mean, mut sd) = (Vec::new(), Vec::new());
        for (i, line) in text.lines().skip(1).enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let f: Vec<f64> = line
                .split(',')
                .map(|x| x.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .map_err(|e| format!("corridor line {}: {e}", i + 2))?;
            if f.len() != 3 || f[0] != mean.len() as f64 || f.iter().any(|x| !x.is_finite()) {
                return Err(format!(
                    "corridor line {}: expected {},mean,sd",
                    i + 2,
                    mean.len()
                ));
            }
            mean.push(f[1]);
            sd.push(f[2]);
        }
        if mean.len() != CYCLE_POINTS {
            return Err(format!(
                "corridor has {} points, not {CYCLE_POINTS}",
                mean.len()
            ));
        }
        Ok(Self { mean, sd })
    }
}

fn window(t: &[f64], a: f64, b: f64) -> std::ops::Range<usize> {
    t.partition_point(|x| *x < a)..t.partition_point(|x| *x <= b)
}

fn min_in(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
}

fn percentile(mut v: Vec<f64>, q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Median of a non-empty slice.
pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// Indices of the swing peaks of a knee angle: maxima of their +-`peak_window_s`
/// neighbourhood whose prominence (peak minus the higher of the minima over
/// `prominence_window_s` each side) reaches both `min_prominence_deg` and `rel_prominence`
/// of the bout's 90th-percentile prominence, which keeps the loading-response peak out.
pub fn swing_peaks(knee: Series, p: &GaitParams) -> Vec<usize> {
    let (t, v) = (knee.t_s, knee.v);
    let mut cand = Vec::new();
    for i in 0..v.len() {
        let r = window(t, t[i] - p.peak_window_s, t[i] + p.peak_window_s);
        // The first sample of a flat top wins, so a plateau gives one peak.
        let is_max =
            v[r.start..i].iter().all(|x| *x < v[i]) && v[i..r.end].iter().all(|x| *x <= v[i]);
        if !is_max || i == 0 || i + 1 == v.len() {
            continue;
        }
        let left = window(t, t[i] - p.prominence_window_s, t[i]);
        let right = window(t, t[i], t[i] + p.prominence_window_s);
        let prom = v[i] - min_in(&v[left]).max(min_in(&v[right]));
        if prom >= p.min_prominence_deg {
            cand.push((i, prom));
        }
    }
    if cand.is_empty() {
        return Vec::new();
    }
    let p90 = percentile(cand.iter().map(|c| c.1).collect(), 0.9);
    cand.into_iter()
        .filter(|c| c.1 >= p.rel_prominence * p90)
        .map(|c| c.0)
        .collect()
}

/// Longest rise of a heel-strike transient from its onset to its largest jerk, s: an impact
/// rings for ~25 ms, so jerk further back belongs to the swing, not to the strike.
const STRIKE_RISE_S: f64 = 0.03;

/// Onset of the heel-strike transient in `[a, b]`: the first sample whose jerk reaches 30 %
/// of the window's largest, among the samples at most [`STRIKE_RISE_S`] before that largest
/// (if it reaches `min_jerk_m_s3`); the onset lies between that sample and the one before,
/// so its midpoint is returned. Only those samples: a shank's terminal swing can shake the
/// accelerometer above 30 % of the impact before it (real MTw walking), and the first such
/// sample of the window would place the contact up to the window's start early.
fn heel_strike(acc: &AccSeries, a: f64, b: f64, p: &GaitParams) -> Option<f64> {
    let r = window(acc.t_s, a, b);
    let jerk: Vec<(usize, f64)> = (r.start.max(1)..r.end)
        .filter_map(|k| {
            let dt = acc.t_s[k] - acc.t_s[k - 1];
            let d = (0..3)
                .map(|j| (acc.v[k][j] - acc.v[k - 1][j]).powi(2))
                .sum::<f64>();
            (dt > 0.0 && dt <= p.max_gap_s && d.is_finite()).then(|| (k, d.sqrt() / dt))
        })
        .collect();
    // The first of equal maxima.
    let (k_top, top) = jerk
        .iter()
        .fold((0, 0.0), |m, j| if j.1 > m.1 { *j } else { m });
    if top < p.min_jerk_m_s3 {
        return None;
    }
    let rise_from = acc.t_s[k_top] - STRIKE_RISE_S - 1e-9;
    let k = jerk
        .iter()
        .find(|j| acc.t_s[j.0] >= rise_from && j.1 >= 0.3 * top)?
        .0;
    Some(0.5 * (acc.t_s[k - 1] + acc.t_s[k]))
}

/// Initial contacts after each swing peak: the knee's terminal-swing minimum within
/// `contact_search` of the median stride time, moved to the accelerometer's heel-strike onset
/// when one lies within `acc_window_s` of it; and, with an accelerometer, the heel strike
/// 0.55-0.9 strides before the first swing peak. Returns (time s, placed by the accelerometer).
pub fn initial_contacts(
    knee: Series,
    acc: Option<&AccSeries>,
    peaks: &[usize],
    p: &GaitParams,
) -> Vec<(f64, bool)> {
    if peaks.len() < 2 {
        return Vec::new();
    }
    let gaps: Vec<f64> = peaks
        .windows(2)
        .map(|w| knee.t_s[w[1]] - knee.t_s[w[0]])
        .collect();
    let stride = median(&gaps);
    let mut out = Vec::new();
    // The contact before the first swing peak has no swing before it; at gait initiation
    // the knee is straight, so only a heel strike places it (about 72 % of a stride early).
    let t_first = knee.t_s[peaks[0]];
    if let Some(t) =
        acc.and_then(|a| heel_strike(a, t_first - 0.9 * stride, t_first - 0.55 * stride, p))
    {
        out.push((t, true));
    }
    for &i in peaks {
        let t0 = knee.t_s[i];
        let r = window(knee.t_s, t0, t0 + p.contact_search * stride);
        let Some(k) = (r.start..r.end).min_by(|a, b| knee.v[*a].total_cmp(&knee.v[*b])) else {
            continue;
        };
        let t_min = knee.t_s[k];
        let hs =
            acc.and_then(|a| heel_strike(a, t_min - p.acc_window_s, t_min + p.acc_window_s, p));
        out.push(hs.map_or((t_min, false), |t| (t, true)));
    }
    out
}

/// Strides between consecutive contacts with exactly one swing peak between them and a
/// duration within 0.6-1.5 x the median; toe-off at the largest knee flexion rate between the
/// contact and the swing peak (the knee flexes fastest about when the foot leaves the floor).
pub fn strides(knee: Series, contacts: &[(f64, bool)], peaks: &[usize]) -> Vec<Stride> {
    if contacts.len() < 2 {
        return Vec::new();
    }
    let d: Vec<f64> = contacts.windows(2).map(|w| w[1].0 - w[0].0).collect();
    let med = median(&d);
    let t = knee.t_s;
    let mut out = Vec::new();
    for w in contacts.windows(2) {
        let ((a, from_acc), (b, _)) = (w[0], w[1]);
        let inside: Vec<usize> = peaks
            .iter()
            .copied()
            .filter(|&i| t[i] > a && t[i] < b)
            .collect();
        if inside.len() != 1 || b - a < 0.6 * med || b - a > 1.5 * med {
            continue;
        }
        let r = window(t, a, t[inside[0]]);
        let to = (r.start.max(1)..r.end.min(t.len() - 1))
            .filter(|&k| t[k + 1] > t[k - 1])
            .map(|k| (k, (knee.v[k + 1] - knee.v[k - 1]) / (t[k + 1] - t[k - 1])))
            .max_by(|x, y| x.1.total_cmp(&y.1));
        if let Some((k, _)) = to {
            out.push(Stride {
                ic_s: a,
                to_s: t[k],
                next_ic_s: b,
                ic_from_acc: from_acc,
            });
        }
    }
    out
}

/// The curve of `s` over `[a, b]` at [`CYCLE_POINTS`] equally spaced phases (linear
/// interpolation); `None` if the samples do not cover the stride or leave a gap above
/// `max_gap_s` in it, or a value is not finite.
pub fn normalise(s: Series, a: f64, b: f64, max_gap_s: f64) -> Option<Vec<f64>> {
    let t = s.t_s;
    let r = window(t, a, b);
    let (lo, hi) = (r.start.checked_sub(1)?, r.end);
    if hi >= t.len() || t[lo] > a || t[hi] < b {
        return None;
    }
    if (lo..hi).any(|k| t[k + 1] - t[k] > max_gap_s || !s.v[k].is_finite()) || !s.v[hi].is_finite()
    {
        return None;
    }
    let mut k = lo;
    let out = (0..CYCLE_POINTS)
        .map(|j| {
            let x = a + (b - a) * j as f64 / (CYCLE_POINTS - 1) as f64;
            while k + 1 < hi && t[k + 1] < x {
                k += 1;
            }
            let (t0, t1) = (t[k], t[k + 1]);
            let u = if t1 > t0 {
                ((x - t0) / (t1 - t0)).clamp(0.0, 1.0)
            } else {
                0.0
            };
            s.v[k] + u * (s.v[k + 1] - s.v[k])
        })
        .collect();
    Some(out)
}

/// Pointwise mean and SD of normalised curves; `None` without curves.
pub fn cycle_stats(curves: &[Vec<f64>]) -> Option<CycleStats> {
    let n = curves.len();
    if n == 0 {
        return None;
    }
    let mean: Vec<f64> = (0..CYCLE_POINTS)
        .map(|j| curves.iter().map(|c| c[j]).sum::<f64>() / n as f64)
        .collect();
    let sd = (0..CYCLE_POINTS)
        .map(|j| {
            if n < 2 {
                return 0.0;
            }
            let ss: f64 = curves.iter().map(|c| (c[j] - mean[j]).powi(2)).sum();
            (ss / (n - 1) as f64).sqrt()
        })
        .collect();
    Some(CycleStats { mean, sd, n })
}

/// Characteristic values of a normalised knee curve ([`CYCLE_POINTS`] values).
pub fn characteristics(c: &[f64]) -> Characteristics {
    let argmax = |r: std::ops::RangeInclusive<usize>| {
        r.max_by(|a, b| c[*a].total_cmp(&c[*b]).then(b.cmp(a)))
            .unwrap_or(0)
    };
    let lr = argmax(0..=25);
    let sw = argmax(50..=100);
    let ext = (lr..=60).map(|j| c[j]).fold(f64::INFINITY, f64::min);
    let max = c.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Characteristics {
        loading_flexion_deg: c[lr],
        stance_extension_deg: ext,
        peak_swing_deg: c[sw],
        peak_swing_pct: sw as f64,
        rom_deg: max - min_in(c),
    }
}

fn sd(v: &[f64]) -> f64 {
    if v.len() < 2 {
        return 0.0;
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
}

/// Stride-to-stride variability of a bout's strides and their normalised knee curves.
pub fn variability(strides: &[Stride], curves: &[Vec<f64>]) -> Option<Variability> {
    let stats = cycle_stats(curves)?;
    let d: Vec<f64> = strides.iter().map(Stride::duration_s).collect();
    let mean_d = d.iter().sum::<f64>() / d.len().max(1) as f64;
    let ch: Vec<Characteristics> = curves.iter().map(|c| characteristics(c)).collect();
    let peak: Vec<f64> = ch.iter().map(|c| c.peak_swing_deg).collect();
    let rom: Vec<f64> = ch.iter().map(|c| c.rom_deg).collect();
    Some(Variability {
        stride_time_cv_pct: 100.0 * sd(&d) / mean_d,
        peak_swing_sd_deg: sd(&peak),
        rom_sd_deg: sd(&rom),
        mean_curve_sd_deg: stats.sd.iter().sum::<f64>() / CYCLE_POINTS as f64,
    })
}

/// RMS of the pointwise difference of two curves of equal length.
pub fn rms_difference(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len()).max(1);
    (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / n as f64).sqrt()
}

/// Strides and normalised curves of one walking bout.
#[derive(Debug, Clone, PartialEq)]
pub struct Bout {
    /// The strides, in time order.
    pub strides: Vec<Stride>,
    /// Per extra series (same order as given to [`analyse_bout`]): each kept stride's curve,
    /// index 0 is the knee angle the events came from.
    pub curves: Vec<Vec<Vec<f64>>>,
}

/// Events from `knee` (and `acc`), strides, and the curves of `knee` followed by `others`
/// over the strides every series covers (a stride missing in one is dropped from all, so the
/// means compare the same strides).
pub fn analyse_bout(
    knee: Series,
    acc: Option<&AccSeries>,
    others: &[Series],
    p: &GaitParams,
) -> Bout {
    let peaks = swing_peaks(knee, p);
    let contacts = initial_contacts(knee, acc, &peaks, p);
    let all = strides(knee, &contacts, &peaks);
    let series: Vec<Series> = std::iter::once(knee)
        .chain(others.iter().copied())
        .collect();
    let mut kept = Vec::new();
    let mut curves = vec![Vec::new(); series.len()];
    for s in all {
        let c: Option<Vec<Vec<f64>>> = series
            .iter()
            .map(|x| normalise(*x, s.ic_s, s.next_ic_s, p.max_gap_s))
            .collect();
        if let Some(c) = c {
            kept.push(s);
            for (dst, src) in curves.iter_mut().zip(c) {
                dst.push(src);
            }
        }
    }
    Bout {
        strides: kept,
        curves,
    }
}

/// A knee-like flexion curve over one stride, degrees at `phase` (0..1 from a contact,
/// wrapped): 5 deg at contact, an 18 deg loading peak at 12 %, 7 deg at 40 %, the 60 deg
/// swing peak at 72 %, the 3 deg minimum at 97 %. The known shape the gait tests (here and
/// in the viewer) build their walks from.
pub fn synthetic_stride_deg(phase: f64) -> f64 {
    let pts = [
        (0.0, 5.0),
        (12.0, 18.0),
        (40.0, 7.0),
        (60.0, 38.0),
        (72.0, 60.0),
        (90.0, 15.0),
        (97.0, 3.0),
        (100.0, 5.0),
    ];
    let x = phase.rem_euclid(1.0) * 100.0;
    let k = pts
        .windows(2)
        .position(|w| x <= w[1].0)
        .unwrap_or(pts.len() - 2);
    let (a, b) = (pts[k], pts[k + 1]);
    let u = (x - a.0) / (b.0 - a.0);
    // Cosine easing keeps the extremes at the knots.
    a.1 + (b.1 - a.1) * 0.5 * (1.0 - (std::f64::consts::PI * u).cos())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::TAU;

    struct Walk {
        t: Vec<f64>,
        knee: Vec<f64>,
        acc: Vec<[f64; 3]>,
        contacts: Vec<f64>,
    }

    /// `strides` strides of `period` s at `fs` Hz, first contact at 0.3 s; the stride time
    /// wobbles by 3 % so the cycles are not identical. Heel strikes: a 25 ms half-sine of
    /// 3 g on the shank axis at each contact.
    fn walk(strides: usize, period: f64, fs: f64, noise: f64) -> Walk {
        let mut contacts = vec![0.3];
        for i in 0..strides {
            let last = *contacts.last().expect("test");
            contacts.push(last + period * (1.0 + 0.03 * (i as f64 * 1.7).sin()));
        }
        let end = contacts.last().expect("test") + 0.3;
        let n = (end * fs) as usize;
        let mut rng = 12345u64;
        let mut w = Walk {
            t: vec![],
            knee: vec![],
            acc: vec![],
            contacts: contacts.clone(),
        };
        for k in 0..n {
            let t = k as f64 / fs;
            let i = contacts.partition_point(|c| *c <= t);
            let ph = if i == 0 {
                (t - contacts[0]) / period
            } else if i < contacts.len() {
                (i - 1) as f64 + (t - contacts[i - 1]) / (contacts[i] - contacts[i - 1])
            } else {
                (i - 1) as f64 + (t - contacts[i - 1]) / period
            };
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let e = ((rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0 * noise;
            w.t.push(t);
            w.knee.push(synthetic_stride_deg(ph) + e);
            let mut a = [9.81 + 2.0 * (TAU * ph).sin(), 1.0 * (TAU * ph).cos(), 0.3];
            for c in &contacts {
                let s = t - c;
                if (0.0..0.025).contains(&s) {
                    a[0] += 3.0 * 9.81 * (std::f64::consts::PI * s / 0.025).sin();
                }
            }
            w.acc.push(a);
        }
        w
    }

    fn run(w: &Walk, with_acc: bool) -> Bout {
        let knee = Series {
            t_s: &w.t,
            v: &w.knee,
        };
        let acc = AccSeries {
            t_s: &w.t,
            v: &w.acc,
        };
        analyse_bout(
            knee,
            with_acc.then_some(&acc),
            &[knee],
            &GaitParams::default(),
        )
    }

    #[test]
    fn contacts_from_the_accelerometer_are_within_a_sample() {
        let w = walk(20, 1.05, 100.0, 0.2);
        let b = run(&w, true);
        // 21 contacts, 20 strides; the first contact is found by its heel strike alone.
        assert_eq!(b.strides.len(), 20, "{:?}", b.strides.len());
        for s in &b.strides {
            assert!(s.ic_from_acc);
            let e = w
                .contacts
                .iter()
                .map(|c| (c - s.ic_s).abs())
                .fold(f64::INFINITY, f64::min);
            assert!(e <= 0.0101, "ic {} off by {e}", s.ic_s);
        }
    }

    #[test]
    fn heel_strike_skips_terminal_swing_shaking_before_the_impact() {
        // 100 Hz; the shank shakes (jerk 400 m/s^3, above 30 % of the impact's) from 0.40 to
        // 0.45 s, is quiet, then strikes at 0.50 s (jerk 800): the onset is the strike's.
        let t: Vec<f64> = (0..100).map(|k| k as f64 * 0.01).collect();
        let v: Vec<[f64; 3]> = t
            .iter()
            .enumerate()
            .map(|(k, &x)| {
                let shake = if (40..=44).contains(&k) && k % 2 == 0 {
                    4.0
                } else {
                    0.0
                };
                let strike = if x >= 0.495 { 8.0 } else { 0.0 };
                [9.81 + shake + strike, 0.0, 0.0]
            })
            .collect();
        let acc = AccSeries { t_s: &t, v: &v };
        let hs = heel_strike(&acc, 0.38, 0.58, &GaitParams::default()).expect("strike");
        assert!((hs - 0.495).abs() < 1e-9, "onset {hs}");
    }

    #[test]
    fn contacts_from_the_angle_alone_are_at_the_terminal_extension() {
        let w = walk(20, 1.05, 100.0, 0.2);
        let b = run(&w, false);
        assert_eq!(b.strides.len(), 19);
        for s in &b.strides {
            assert!(!s.ic_from_acc);
            // The curve's minimum is at 97 %: 3 % of the stride before the contact.
            let e = w
                .contacts
                .iter()
                .map(|c| c - s.ic_s)
                .fold(f64::INFINITY, |m, x| if x.abs() < m.abs() { x } else { m });
            assert!((0.015..=0.05).contains(&e), "ic {} off by {e}", s.ic_s);
        }
    }

    #[test]
    fn normalised_mean_and_characteristics_follow_the_curve() {
        let w = walk(20, 1.0, 100.0, 0.0);
        let b = run(&w, true);
        let st = cycle_stats(&b.curves[0]).expect("test");
        assert_eq!(st.mean.len(), CYCLE_POINTS);
        let truth: Vec<f64> = (0..CYCLE_POINTS)
            .map(|j| synthetic_stride_deg(j as f64 / 100.0))
            .collect();
        let rms = rms_difference(&st.mean, &truth);
        assert!(rms < 1.0, "rms {rms}");
        let c = characteristics(&st.mean);
        assert!((c.loading_flexion_deg - 18.0).abs() < 1.5, "{c:?}");
        assert!((c.stance_extension_deg - 7.0).abs() < 1.0, "{c:?}");
        assert!((c.peak_swing_deg - 60.0).abs() < 1.0, "{c:?}");
        assert!((c.peak_swing_pct - 72.0).abs() <= 1.5, "{c:?}");
        assert!((c.rom_deg - 57.0).abs() < 1.5, "{c:?}");
        let stance =
            b.strides.iter().map(Stride::stance_percent).sum::<f64>() / b.strides.len() as f64;
        // Fastest flexion of the test curve: mid-way between 40 % and 72 %.
        assert!((50.0..=70.0).contains(&stance), "stance {stance}");
        let v = variability(&b.strides, &b.curves[0]).expect("test");
        assert!(
            v.stride_time_cv_pct > 0.5 && v.stride_time_cv_pct < 5.0,
            "{v:?}"
        );
    }

    #[test]
    fn standing_and_flexions_without_a_swing_pattern_give_few_or_no_strides() {
        let t: Vec<f64> = (0..3000).map(|k| k as f64 / 100.0).collect();
        let flat: Vec<f64> = t.iter().map(|x| 3.0 + 0.3 * (x * 0.7).sin()).collect();
        let b = analyse_bout(
            Series { t_s: &t, v: &flat },
            None,
            &[],
            &GaitParams::default(),
        );
        assert!(b.strides.is_empty());
    }

    #[test]
    fn a_gap_drops_the_stride_in_every_series() {
        let mut w = walk(10, 1.0, 100.0, 0.0);
        let g: Vec<usize> = (0..w.t.len())
            .filter(|&k| (w.t[k] - 4.5).abs() < 0.1)
            .collect();
        let mut other = w.knee.clone();
        for k in g.iter().rev() {
            other.remove(*k);
        }
        let mut t2 = w.t.clone();
        for k in g.iter().rev() {
            t2.remove(*k);
        }
        let knee = Series {
            t_s: &w.t,
            v: &w.knee,
        };
        let b = analyse_bout(
            knee,
            None,
            &[Series {
                t_s: &t2,
                v: &other,
            }],
            &GaitParams::default(),
        );
        assert_eq!(b.strides.len(), 8);
        assert!(
            b.strides
                .iter()
                .all(|s| !(s.ic_s < 4.5 && s.next_ic_s > 4.5))
        );
        assert_eq!(b.curves[1].len(), 8);
        w.knee[500] = f64::NAN;
        assert!(
            normalise(
                Series {
                    t_s: &w.t,
                    v: &w.knee
                },
                4.8,
                5.8,
                0.1
            )
            .is_none()
        );
    }

    #[test]
    fn the_bovi_corridor_parses_with_its_landmarks() {
        let c = Corridor::bovi2011().expect("test");
        assert_eq!(c.mean.len(), CYCLE_POINTS);
        let ch = characteristics(&c.mean);
        // README landmarks: loading peak 19.4 at 12 %, stance minimum 7.2, swing 63.4 at 72 %.
        assert!((ch.loading_flexion_deg - 19.4).abs() < 0.1, "{ch:?}");
        assert!((ch.stance_extension_deg - 7.2).abs() < 0.1, "{ch:?}");
        assert!(
            (ch.peak_swing_deg - 63.4).abs() < 0.1 && ch.peak_swing_pct == 72.0,
            "{ch:?}"
        );
        assert!(c.sd.iter().all(|s| *s > 0.0));
        assert!(Corridor::parse_csv("h\n0,1,1\n").is_err());
        assert!(Corridor::parse_csv("h\n0,1\n").is_err());
    }
}
