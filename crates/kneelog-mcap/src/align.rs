//! Streaming alignment of every input stream onto the goniometer clock (or, for a session
//! without a goniometer, the thigh accelerometer's: [`Clock`]).
//!
//! Repair rules (docs/format.md, "Alignment"): per stream, a sample whose time equals the
//! previous accepted one is a duplicate and is dropped; one earlier than it is out of order
//! and is dropped; one with a NaN/inf value is dropped. Each is counted in the report.
//! Values are interpolated between the bracketing samples of their stream and are `None`
//! (never bridged) when those are more than `max_gap_ns` apart or one is missing.

use std::collections::{BTreeMap, VecDeque};

use serde::Serialize;

use crate::sample::{Sample, Segment};

/// Options of [`Aligner`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AlignOptions {
    /// Largest interval between two samples of a stream that is interpolated across.
    pub max_gap_ns: u64,
}

impl Default for AlignOptions {
    /// 35 ms: 3.5 periods at the nominal 100 Hz.
    fn default() -> Self {
        Self::for_rate_hz(100.0)
    }
}

impl AlignOptions {
    /// 3.5 nominal periods at `rate_hz` (falls back to 100 Hz for a non-positive rate).
    pub fn for_rate_hz(rate_hz: f64) -> Self {
        let hz = if rate_hz.is_finite() && rate_hz > 0.0 {
            rate_hz
        } else {
            100.0
        };
        Self {
            max_gap_ns: (3.5e9 / hz).round() as u64,
        }
    }
}

/// Which stream's samples the frames are made at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Clock {
    /// One frame per goniometer sample (the fusion's clock).
    #[default]
    Goniometer,
    /// One frame per thigh accelerometer sample, for sessions without a goniometer (the
    /// IMU-only path); a goniometer, if any, is interpolated like the other streams.
    ThighImu,
}

/// One aligned frame at a sample time of the clock stream.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Frame {
    /// Time of the clock stream's sample, ns.
    pub t_ns: u64,
    /// Goniometer resistance difference, ohm (`None` only on the [`Clock::ThighImu`] clock,
    /// where no goniometer sample brackets the frame).
    pub delta_r: Option<f64>,
    /// Thigh specific force, m/s^2.
    pub thigh_acc: Option<[f64; 3]>,
    /// Shank specific force, m/s^2.
    pub shank_acc: Option<[f64; 3]>,
    /// Thigh angular velocity, rad/s.
    pub thigh_gyro: Option<[f64; 3]>,
    /// Shank angular velocity, rad/s.
    pub shank_gyro: Option<[f64; 3]>,
    /// Thigh orientation `[w, x, y, z]`, sensor to world.
    pub thigh_q: Option<[f64; 4]>,
    /// Shank orientation `[w, x, y, z]`, sensor to world.
    pub shank_q: Option<[f64; 4]>,
    /// Reference knee angle, degrees.
    pub reference_deg: Option<f64>,
    /// Simulator truth, degrees.
    pub truth_deg: Option<f64>,
}

/// What happened to one stream.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct StreamReport {
    /// Samples accepted.
    pub accepted: u64,
    /// Samples dropped because their time repeated the previous one.
    pub duplicates: u64,
    /// Samples dropped because their time went backwards.
    pub non_monotonic: u64,
    /// Samples dropped because a value was NaN or infinite.
    pub non_finite: u64,
    /// Intervals between accepted samples longer than `max_gap_ns`.
    pub gaps: u64,
    /// Longest interval between accepted samples, ns.
    pub max_interval_ns: u64,
    /// Frames in which this stream had no value (always 0 for the clock stream).
    pub missing_in_frames: u64,
}

/// Summary of an alignment run.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct AlignReport {
    /// Frames emitted.
    pub frames: u64,
    /// Event samples seen (not part of frames).
    pub events: u64,
    /// Per stream, keyed `goniometer`, `thigh_acc`, `shank_acc`, `thigh_gyro`, `shank_gyro`,
    /// `thigh_q`, `shank_q`, `reference`, `truth`.
    pub streams: BTreeMap<String, StreamReport>,
}

const N_STREAMS: usize = 9;
const NAMES: [&str; N_STREAMS] = [
    "goniometer",
    "thigh_acc",
    "shank_acc",
    "thigh_gyro",
    "shank_gyro",
    "thigh_q",
    "shank_q",
    "reference",
    "truth",
];
const GON: usize = 0;
const THIGH_ACC: usize = 1;
const Q_STREAMS: [usize; 2] = [5, 6];

#[derive(Default)]
struct Stream {
    samples: VecDeque<(u64, [f64; 4])>,
    last_t: Option<u64>,
    report: StreamReport,
}

/// Aligns samples (in log-time order) onto the goniometer clock with a bounded buffer (about
/// `max_gap_ns` of data).
pub struct Aligner {
    opts: AlignOptions,
    clock: Clock,
    streams: [Stream; N_STREAMS],
    pending: VecDeque<(u64, f64)>,
    latest_ns: u64,
    frames: u64,
    events: u64,
}

impl Aligner {
    /// A new aligner on the goniometer clock.
    pub fn new(opts: AlignOptions) -> Self {
        Self::with_clock(opts, Clock::Goniometer)
    }

    /// A new aligner whose frames are made at the samples of `clock`.
    pub fn with_clock(opts: AlignOptions, clock: Clock) -> Self {
        Self {
            opts,
            clock,
            streams: Default::default(),
            pending: VecDeque::new(),
            latest_ns: 0,
            frames: 0,
            events: 0,
        }
    }

    /// Feeds one sample; emits every frame that can no longer change.
    pub fn push(&mut self, s: Sample, out: &mut impl FnMut(Frame)) {
        let finite = s.is_finite();
        let (idx, t, v) = match s {
            Sample::Goniometer { t_ns, delta_r, .. } => (GON, t_ns, [delta_r, 0.0, 0.0, 0.0]),
            Sample::Accel {
                segment, t_ns, v, ..
            } => (seg_idx(segment, 1), t_ns, [v[0], v[1], v[2], 0.0]),
            Sample::Gyro {
                segment, t_ns, v, ..
            } => (seg_idx(segment, 3), t_ns, [v[0], v[1], v[2], 0.0]),
            Sample::Orientation { segment, t_ns, q } => (seg_idx(segment, 5), t_ns, q),
            Sample::ReferenceAngle { t_ns, degrees } => (7, t_ns, [degrees, 0.0, 0.0, 0.0]),
            Sample::TruthAngle { t_ns, degrees } => (8, t_ns, [degrees, 0.0, 0.0, 0.0]),
            Sample::Event { .. } => {
                self.events += 1;
                return;
            }
        };
        let st = &mut self.streams[idx];
        if !finite {
            st.report.non_finite += 1;
            return;
        }
        let mut v = v;
        if Q_STREAMS.contains(&idx) {
            let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            if n.is_nan() || n <= 1e-9 {
                st.report.non_finite += 1;
                return;
            }
            v.iter_mut().for_each(|x| *x /= n);
        }
        if let Some(last) = st.last_t {
            if t == last {
                st.report.duplicates += 1;
                return;
            }
            if t < last {
                st.report.non_monotonic += 1;
                return;
            }
            let dt = t - last;
            st.report.max_interval_ns = st.report.max_interval_ns.max(dt);
            if dt > self.opts.max_gap_ns {
                st.report.gaps += 1;
            }
        }
        st.last_t = Some(t);
        st.report.accepted += 1;
        match self.clock {
            Clock::Goniometer if idx == GON => self.pending.push_back((t, v[0])),
            Clock::Goniometer => st.samples.push_back((t, v)),
            Clock::ThighImu => {
                // The thigh sample is both the frame's time and its (exact) value.
                if idx == THIGH_ACC {
                    self.pending.push_back((t, f64::NAN));
                }
                st.samples.push_back((t, v));
            }
        }
        self.latest_ns = self.latest_ns.max(t);
        self.drain(false, out);
    }

    /// Emits the frames still buffered (end of input).
    pub fn finish(&mut self, out: &mut impl FnMut(Frame)) {
        self.drain(true, out);
    }

    /// Counts so far.
    pub fn report(&self) -> AlignReport {
        AlignReport {
            frames: self.frames,
            events: self.events,
            streams: NAMES
                .iter()
                .zip(self.streams.iter())
                .map(|(n, s)| (n.to_string(), s.report.clone()))
                .collect(),
        }
    }

    fn drain(&mut self, last: bool, out: &mut impl FnMut(Frame)) {
        // On the goniometer clock its samples go to `pending`, never to a stream buffer.
        let first = match self.clock {
            Clock::Goniometer => 1,
            Clock::ThighImu => 0,
        };
        while let Some(&(t, gon_value)) = self.pending.front() {
            // Input is in time order, so once any stream is past t + max_gap, a stream that
            // has nothing at or after t can only get a bracket wider than max_gap.
            let horizon_passed = self.latest_ns > t.saturating_add(self.opts.max_gap_ns);
            let ready = last
                || horizon_passed
                || self.streams[first..]
                    .iter()
                    .all(|s| s.samples.back().is_some_and(|(ts, _)| *ts >= t));
            if !ready {
                break;
            }
            self.pending.pop_front();
            let mut vals: [Option<[f64; 4]>; N_STREAMS] = [None; N_STREAMS];
            for (i, st) in self.streams.iter_mut().enumerate().skip(first) {
                vals[i] = interpolate(&st.samples, t, self.opts.max_gap_ns, Q_STREAMS.contains(&i));
                if vals[i].is_none() {
                    st.report.missing_in_frames += 1;
                }
                // Keep the last sample at or before t: later frames are later in time.
                while st.samples.len() >= 2 && st.samples[1].0 <= t {
                    st.samples.pop_front();
                }
            }
            let v3 = |v: Option<[f64; 4]>| v.map(|a| [a[0], a[1], a[2]]);
            let delta_r = match self.clock {
                Clock::Goniometer => Some(gon_value),
                Clock::ThighImu => vals[GON].map(|a| a[0]),
            };
            self.frames += 1;
            out(Frame {
                t_ns: t,
                delta_r,
                thigh_acc: v3(vals[1]),
                shank_acc: v3(vals[2]),
                thigh_gyro: v3(vals[3]),
                shank_gyro: v3(vals[4]),
                thigh_q: vals[5],
                shank_q: vals[6],
                reference_deg: vals[7].map(|a| a[0]),
                truth_deg: vals[8].map(|a| a[0]),
            });
        }
    }
}

fn seg_idx(s: Segment, thigh: usize) -> usize {
    match s {
        Segment::Thigh => thigh,
        Segment::Shank => thigh + 1,
    }
}

fn interpolate(
    samples: &VecDeque<(u64, [f64; 4])>,
    t: u64,
    max_gap: u64,
    quaternion: bool,
) -> Option<[f64; 4]> {
    let mut prev = None;
    let mut next = None;
    for s in samples {
        if s.0 <= t {
            prev = Some(s);
        }
        if s.0 >= t {
            next = Some(s);
            break;
        }
    }
    let (p, n) = (prev?, next?);
    if p.0 == t {
        return Some(p.1);
    }
    if n.0 - p.0 > max_gap {
        return None;
    }
    let u = (t - p.0) as f64 / (n.0 - p.0) as f64;
    Some(if quaternion {
        slerp(&p.1, &n.1, u)
    } else {
        std::array::from_fn(|k| p.1[k] + u * (n.1[k] - p.1[k]))
    })
}

/// Shortest-path spherical interpolation of unit quaternions `[w, x, y, z]`.
pub(crate) fn slerp(a: &[f64; 4], b: &[f64; 4], u: f64) -> [f64; 4] {
    let mut dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let mut b = *b;
    if dot < 0.0 {
        dot = -dot;
        b.iter_mut().for_each(|x| *x = -*x);
    }
    let (wa, wb) = if dot > 0.9995 {
        (1.0 - u, u)
    } else {
        let th = dot.clamp(-1.0, 1.0).acos();
        let s = th.sin();
        (((1.0 - u) * th).sin() / s, (u * th).sin() / s)
    };
    let mut r: [f64; 4] = std::array::from_fn(|k| wa * a[k] + wb * b[k]);
    let n = r.iter().map(|x| x * x).sum::<f64>().sqrt();
    r.iter_mut().for_each(|x| *x /= n);
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gon(t: u64, d: f64) -> Sample {
        Sample::Goniometer {
            t_ns: t,
            delta_r: d,
            sequence: 0,
        }
    }

    fn acc(seg: Segment, t: u64, x: f64) -> Sample {
        Sample::Accel {
            segment: seg,
            t_ns: t,
            v: [x, 2.0 * x, -x],
            sequence: 0,
        }
    }

    fn run(samples: Vec<Sample>, opts: AlignOptions) -> (Vec<Frame>, AlignReport) {
        let mut a = Aligner::new(opts);
        let mut frames = Vec::new();
        for s in samples {
            a.push(s, &mut |f| frames.push(f));
        }
        a.finish(&mut |f| frames.push(f));
        (frames, a.report())
    }

    #[test]
    fn linear_interpolation_between_brackets() {
        let ms = 1_000_000;
        let s = vec![
            acc(Segment::Thigh, 0, 0.0),
            gon(5 * ms, 1.0),
            acc(Segment::Thigh, 10 * ms, 10.0),
            gon(12 * ms, 2.0),
            acc(Segment::Thigh, 20 * ms, 20.0),
        ];
        let (f, r) = run(s, AlignOptions::default());
        assert_eq!(f.len(), 2);
        let a = f[0].thigh_acc.expect("bracketed");
        assert!((a[0] - 5.0).abs() < 1e-12 && (a[1] - 10.0).abs() < 1e-12);
        assert!((f[1].thigh_acc.expect("bracketed")[0] - 12.0).abs() < 1e-12);
        assert_eq!(f[0].shank_acc, None);
        assert_eq!(r.frames, 2);
        assert_eq!(r.streams["shank_acc"].missing_in_frames, 2);
    }

    #[test]
    fn gap_is_never_bridged_and_exact_hits_are_kept() {
        let ms = 1_000_000;
        let s = vec![
            acc(Segment::Shank, 0, 1.0),
            gon(10 * ms, 0.0),
            gon(50 * ms, 0.0),
            acc(Segment::Shank, 50 * ms, 3.0),
            gon(60 * ms, 0.0),
        ];
        let (f, r) = run(
            s,
            AlignOptions {
                max_gap_ns: 35 * ms,
            },
        );
        assert_eq!(f.len(), 3);
        assert_eq!(f[0].shank_acc, None, "0..50 ms gap of 50 > 35 ms");
        assert_eq!(f[1].shank_acc, Some([3.0, 6.0, -3.0]));
        assert_eq!(f[2].shank_acc, None, "no sample after 50 ms");
        assert_eq!(r.streams["shank_acc"].gaps, 1);
        assert_eq!(r.streams["shank_acc"].max_interval_ns, 50 * ms);
        assert_eq!(r.streams["goniometer"].gaps, 1);
    }

    #[test]
    fn duplicates_out_of_order_and_nan_are_dropped_and_counted() {
        let ms = 1_000_000;
        let s = vec![
            gon(10 * ms, 1.0),
            gon(10 * ms, 9.0),
            gon(5 * ms, 9.0),
            gon(20 * ms, f64::NAN),
            gon(30 * ms, 3.0),
            acc(Segment::Thigh, 30 * ms, f64::INFINITY),
        ];
        let (f, r) = run(s, AlignOptions::default());
        let g = &r.streams["goniometer"];
        assert_eq!(
            (g.accepted, g.duplicates, g.non_monotonic, g.non_finite),
            (2, 1, 1, 1)
        );
        assert_eq!(r.streams["thigh_acc"].non_finite, 1);
        assert_eq!(
            f.iter().map(|f| f.delta_r).collect::<Vec<_>>(),
            vec![Some(1.0), Some(3.0)]
        );
    }

    #[test]
    fn imu_clock_makes_a_frame_per_thigh_sample_without_a_goniometer() {
        let ms = 1_000_000;
        let mut s = Vec::new();
        for i in 0..20u64 {
            s.push(acc(Segment::Thigh, i * 5 * ms, i as f64));
            // The shank runs 2 ms behind: interpolated onto the thigh's times.
            s.push(acc(Segment::Shank, i * 5 * ms + 2 * ms, 10.0 * i as f64));
        }
        let mut a = Aligner::with_clock(AlignOptions::for_rate_hz(200.0), Clock::ThighImu);
        let mut f = Vec::new();
        for x in s.clone() {
            a.push(x, &mut |fr| f.push(fr));
        }
        a.finish(&mut |fr| f.push(fr));
        assert_eq!(f.len(), 20, "one frame per thigh sample");
        assert!(f.iter().all(|fr| fr.delta_r.is_none()));
        assert_eq!(f[3].t_ns, 15 * ms);
        assert_eq!(f[3].thigh_acc, Some([3.0, 6.0, -3.0]));
        // Shank at 12 and 17 ms holds 20 and 30: 15 ms is 3/5 of the way.
        let sh = f[3].shank_acc.expect("bracketed");
        assert!((sh[0] - 26.0).abs() < 1e-9, "{}", sh[0]);
        assert_eq!(f[0].shank_acc, None, "nothing before 2 ms");
        let r = a.report();
        assert_eq!(r.streams["thigh_acc"].missing_in_frames, 0);
        assert_eq!(r.streams["goniometer"].missing_in_frames, 20);
        // The goniometer clock makes no frame at all from the same samples.
        let (g, _) = run(s, AlignOptions::default());
        assert!(g.is_empty());
    }

    #[test]
    fn imu_clock_interpolates_a_goniometer_that_is_there() {
        let ms = 1_000_000;
        let s = vec![
            gon(0, 0.0),
            acc(Segment::Thigh, 5 * ms, 1.0),
            gon(10 * ms, 4.0),
        ];
        let mut a = Aligner::with_clock(AlignOptions::default(), Clock::ThighImu);
        let mut f = Vec::new();
        for x in s {
            a.push(x, &mut |fr| f.push(fr));
        }
        a.finish(&mut |fr| f.push(fr));
        assert_eq!(f.len(), 1);
        assert_eq!(f[0].delta_r, Some(2.0));
    }

    #[test]
    fn slerp_midpoint_of_a_rotation_about_z() {
        let h = (0.5f64).sqrt();
        let a = [1.0, 0.0, 0.0, 0.0];
        let b = [h, 0.0, 0.0, h]; // 90 deg about z
        let m = slerp(&a, &b, 0.5);
        let ang = 2.0 * m[3].atan2(m[0]);
        assert!((ang - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
        // Opposite sign of b is the same rotation: shortest path gives the same midpoint.
        let nb = b.map(|x| -x);
        let m2 = slerp(&a, &nb, 0.5);
        for k in 0..4 {
            assert!((m[k] - m2[k]).abs() < 1e-12);
        }
    }

    #[test]
    fn output_does_not_depend_on_how_long_it_waits() {
        // Frames are only emitted once final: pushing more unrelated data later cannot
        // change an emitted frame, so the streaming result equals the batch one.
        let ms = 1_000_000;
        let mut s = Vec::new();
        for i in 0..200u64 {
            s.push(gon(i * 10 * ms, i as f64));
            if i % 3 != 0 {
                s.push(acc(Segment::Thigh, i * 10 * ms + 3 * ms, i as f64));
            }
        }
        let (f, _) = run(s.clone(), AlignOptions::default());
        assert_eq!(f.len(), 200);
        for fr in &f[2..199] {
            let a = fr.thigh_acc.expect("max bracket 20 ms");
            // acc value i at time i*10+3 ms: linear in time, value = (t - 3 ms)/10 ms.
            let expect = (fr.t_ns as f64 - 3e6) / 1e7;
            assert!((a[0] - expect).abs() < 1e-9, "{} {}", a[0], expect);
        }
    }
}
