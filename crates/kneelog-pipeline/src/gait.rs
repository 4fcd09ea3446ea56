//! Gait cycles of the walking trials of a fused session (`kneelog eval --json` `gait`, the
//! report's gait pages): the series are read from the file and handed to
//! [`kneelog_fusion::gait`], which finds the strides on the fused angle theta_hy (refined by
//! the shank accelerometer's heel strikes) and normalises theta_hy, theta_g, theta_r and
//! the simulator's truth over the same strides.

use kneelog_fusion::gait::{
    self, AccSeries, Characteristics, Corridor, CycleStats, GaitParams, Series, Stride, Variability,
};
use kneelog_mcap::{Sample, topics};
use kneelog_schema::KneeAngle;
use kneelog_schema::prost::Message;
use serde::Serialize;

use crate::{Context, Error, Result, derived};

/// Mean curve of one series over a bout's strides, with its characteristic values.
#[derive(Debug, Clone, Serialize)]
pub struct Curve {
    /// Mean over strides, 101 points (0..=100 % of the cycle), degrees.
    pub mean: Vec<f64>,
    /// SD over strides at each point, degrees.
    pub sd: Vec<f64>,
    /// Characteristic values of the mean curve.
    pub characteristics: Characteristics,
}

impl Curve {
    fn of(curves: &[Vec<f64>]) -> Option<Self> {
        let CycleStats { mean, sd, .. } = gait::cycle_stats(curves)?;
        let characteristics = gait::characteristics(&mean);
        Some(Self {
            mean,
            sd,
            characteristics,
        })
    }
}

/// The gait cycles of one walking trial.
#[derive(Debug, Clone, Serialize)]
pub struct GaitTrial {
    /// Trial name (the label after `trial:`, or `whole_session`).
    pub name: String,
    /// Strides found (with every series covering them).
    pub strides: usize,
    /// Each stride's opening and closing initial contact, log time ns.
    pub stride_contacts_ns: Vec<(u64, u64)>,
    /// Share of the contacts placed by the accelerometer's heel strike, percent.
    pub contacts_from_accelerometer_percent: f64,
    /// Mean stride time, s.
    pub stride_s: f64,
    /// Mean stance phase, percent of the stride.
    pub stance_percent: f64,
    /// theta_hy (fused).
    pub fused: Curve,
    /// theta_g (goniometer only), where every stride has it.
    pub goniometer: Option<Curve>,
    /// theta_r (reference IMUs), where every stride has it.
    pub reference: Option<Curve>,
    /// The simulator's truth, where the session has it.
    pub truth: Option<Curve>,
    /// Stride-to-stride variability of theta_hy.
    pub variability: Variability,
    /// RMS over the cycle of fused mean - reference mean, degrees.
    pub fused_vs_reference_rms_deg: Option<f64>,
    /// RMS over the cycle of fused mean - normative mean ([`gait::BOVI2011_SOURCE`]), degrees.
    pub fused_vs_normative_rms_deg: f64,
}

/// Longest stretch of a window whose series are held at once, s: a longer window (a day of
/// daily life) is analysed in segments, so memory does not grow with its length.
pub const SEGMENT_S: f64 = 600.0;
/// Data kept each side of a segment, s: a stride near a cut is found with its neighbours in
/// view, and each stride is taken from the one segment its initial contact falls in.
pub const SEGMENT_MARGIN_S: f64 = 15.0;
/// How far behind the latest log time a sample of a window may still arrive, s: fused
/// frames come in blocks logged at their first frame's time.
const ARRIVAL_SLACK_S: f64 = 5.0;

/// Series analysed: theta_hy (the events come from it), theta_g, theta_r, the truth.
const KINDS: usize = 4;

/// The buffered samples of one window, seconds from the window's start.
#[derive(Default)]
struct Buffers {
    t: Vec<f64>,
    hy: Vec<f64>,
    g: Vec<f64>,
    r: Vec<f64>,
    acc_t: Vec<f64>,
    acc: Vec<[f64; 3]>,
    truth_t: Vec<f64>,
    truth: Vec<f64>,
}

impl Buffers {
    /// Blocks and channels interleave by log time; the analysis needs time order.
    fn sort(&mut self) {
        sort_by_time(&mut self.t, &mut [&mut self.hy, &mut self.g, &mut self.r]);
        sort_by_time(&mut self.truth_t, &mut [&mut self.truth]);
        if !self.acc_t.windows(2).all(|p| p[0] <= p[1]) {
            let mut idx: Vec<usize> = (0..self.acc_t.len()).collect();
            idx.sort_by(|a, b| self.acc_t[*a].total_cmp(&self.acc_t[*b]));
            self.acc = idx.iter().map(|&i| self.acc[i]).collect();
            self.acc_t = idx.iter().map(|&i| self.acc_t[i]).collect();
        }
    }

    /// Drops the samples before `t_s` (the buffers are sorted).
    fn drop_before(&mut self, t_s: f64) {
        let n = self.t.partition_point(|x| *x < t_s);
        for v in [&mut self.t, &mut self.hy, &mut self.g, &mut self.r] {
            v.drain(..n);
        }
        let n = self.acc_t.partition_point(|x| *x < t_s);
        self.acc_t.drain(..n);
        self.acc.drain(..n);
        let n = self.truth_t.partition_point(|x| *x < t_s);
        self.truth_t.drain(..n);
        self.truth.drain(..n);
    }

    /// Samples held, over every series.
    #[cfg(test)]
    fn len(&self) -> usize {
        self.t.len() + self.acc_t.len() + self.truth_t.len()
    }
}

/// One trial window while the file streams: the samples of its current segment and the
/// strides and curves of the segments already analysed.
struct Window {
    name: String,
    start_ns: u64,
    end_ns: u64,
    buf: Buffers,
    /// Strides of the segment being filled open at or after this time, s.
    from_s: f64,
    /// ... and before this one.
    cut_s: f64,
    done: bool,
    strides: Vec<Stride>,
    /// Per kind ([`KINDS`]), each kept stride's curve (for the segments that had the kind).
    curves: [Vec<Vec<f64>>; KINDS],
    /// A segment with strides had the kind.
    seen: [bool; KINDS],
    /// A segment with strides lacked the kind: its curves would not cover every stride.
    lacking: [bool; KINDS],
}

impl Window {
    fn new(name: &str, start_ns: u64, end_ns: u64) -> Self {
        Self {
            name: name.to_string(),
            start_ns,
            end_ns,
            buf: Buffers::default(),
            from_s: f64::NEG_INFINITY,
            cut_s: SEGMENT_S,
            done: false,
            strides: Vec::new(),
            curves: Default::default(),
            seen: [false; KINDS],
            lacking: [false; KINDS],
        }
    }

    fn secs(&self, t_ns: u64) -> f64 {
        (t_ns - self.start_ns) as f64 * 1e-9
    }

    /// Called with each message's log time: analyses the segment once every sample up to its
    /// cut and margin has arrived, and the last one once the window is over.
    fn advance(&mut self, log_ns: u64, p: &GaitParams) {
        if self.done || log_ns < self.start_ns {
            return;
        }
        let now = self.secs(log_ns);
        if log_ns > self.end_ns && now > self.secs(self.end_ns) + ARRIVAL_SLACK_S {
            self.finish(p);
        } else if now > self.cut_s + SEGMENT_MARGIN_S + ARRIVAL_SLACK_S {
            self.buf.sort();
            self.segment(self.cut_s, p);
            self.from_s = self.cut_s;
            self.cut_s += SEGMENT_S;
            self.buf.drop_before(self.from_s - SEGMENT_MARGIN_S);
        }
    }

    /// Analyses what is left (once).
    fn finish(&mut self, p: &GaitParams) {
        if !self.done {
            self.buf.sort();
            self.segment(f64::INFINITY, p);
            self.buf = Buffers::default();
            self.done = true;
        }
    }

    /// The strides of the buffered samples whose initial contact lies in `[from_s, to_s)`.
    fn segment(&mut self, to_s: f64, p: &GaitParams) {
        let b = &self.buf;
        let hy = Series {
            t_s: &b.t,
            v: &b.hy,
        };
        let acc = AccSeries {
            t_s: &b.acc_t,
            v: &b.acc,
        };
        let acc = (!b.acc.is_empty()).then_some(&acc);
        let has = |v: &[f64]| v.iter().any(|x| x.is_finite());
        // A series that is absent from the file is not compared; one with holes drops strides.
        let mut kinds: Vec<usize> = Vec::new();
        let mut series: Vec<Series> = Vec::new();
        for (k, v) in [(1, &b.g), (2, &b.r)] {
            if has(v) {
                kinds.push(k);
                series.push(Series { t_s: &b.t, v });
            }
        }
        if !b.truth.is_empty() {
            kinds.push(3);
            series.push(Series {
                t_s: &b.truth_t,
                v: &b.truth,
            });
        }
        let bout = gait::analyse_bout(hy, acc, &series, p);
        let keep: Vec<usize> = (0..bout.strides.len())
            .filter(|&i| (self.from_s..to_s).contains(&bout.strides[i].ic_s))
            .collect();
        if keep.is_empty() {
            return;
        }
        let mut present = [true, false, false, false];
        for &k in &kinds {
            present[k] = true;
        }
        for (k, &here) in present.iter().enumerate() {
            self.seen[k] |= here;
            self.lacking[k] |= !here;
        }
        let columns = std::iter::once(0).chain(kinds.iter().copied());
        for (k, curves) in columns.zip(&bout.curves) {
            self.curves[k].extend(keep.iter().map(|&i| curves[i].clone()));
        }
        self.strides.extend(keep.iter().map(|&i| bout.strides[i]));
    }
}

/// True for trials whose strides are counted (walking trials).
pub fn is_walking(name: &str) -> bool {
    name.to_ascii_lowercase().contains("walk")
}

/// The gait analysis fed one message at a time (so it can share a pass over the file):
/// the samples of each window's current segment, at most [`SEGMENT_S`] plus its margins.
pub struct GaitCollector {
    windows: Vec<Window>,
    params: GaitParams,
}

impl GaitCollector {
    /// The channels [`GaitCollector::push`] reads.
    pub const TOPICS: [&'static str; 3] = [
        derived::FRAMES,
        topics::SHANK_ACCEL,
        topics::TRUTH_KNEE_ANGLE,
    ];

    /// The walking windows of `windows` (all of them when `whole`).
    pub fn new(windows: &[(String, u64, u64)], whole: bool) -> Self {
        Self {
            windows: windows
                .iter()
                .filter(|w| whole || is_walking(&w.0))
                .map(|(n, s, e)| Window::new(n, *s, *e))
                .collect(),
            params: GaitParams::default(),
        }
    }

    /// True when no window is analysed.
    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    /// One message of the file, in log-time order; other topics are ignored.
    pub fn push(&mut self, m: &kneelog_mcap::RawMessage) -> Result<()> {
        let topic = m.channel.topic.as_str();
        let t_log = m.log_time_ns;
        let ctx = || format!("decoding {topic} at {t_log} ns");
        if topic == derived::FRAMES {
            let rows = crate::frames::block_rows(m.data.as_slice(), t_log)?;
            for r in rows {
                let Some(w) = find(&mut self.windows, r.t_ns) else {
                    continue;
                };
                if !r.theta_hy_deg.is_finite() {
                    continue;
                }
                let t = w.secs(r.t_ns);
                w.buf.t.push(t);
                w.buf.hy.push(r.theta_hy_deg);
                w.buf.g.push(r.theta_g_deg);
                w.buf.r.push(r.theta_r_deg);
            }
        } else if topic == topics::TRUTH_KNEE_ANGLE {
            let a = KneeAngle::decode(m.data.as_slice()).with_context(ctx)?;
            if let Some(w) = find(&mut self.windows, t_log)
                && a.valid
                && a.degrees.is_finite()
            {
                let t = w.secs(t_log);
                w.buf.truth_t.push(t);
                w.buf.truth.push(a.degrees);
            }
        } else if topic == topics::SHANK_ACCEL
            && let Some(Sample::Accel { t_ns, v, .. }) =
                kneelog_mcap::decode_sample(m).with_context(ctx)?
            && let Some(w) = find(&mut self.windows, t_ns)
            && v.iter().all(|x| x.is_finite())
        {
            let t = w.secs(t_ns);
            w.buf.acc_t.push(t);
            w.buf.acc.push(v);
        }
        for w in &mut self.windows {
            w.advance(t_log, &self.params);
        }
        Ok(())
    }

    /// The gait cycles of the windows with strides.
    pub fn finish(mut self) -> Result<Vec<GaitTrial>> {
        let corridor = Corridor::bovi2011().map_err(Error::msg)?;
        for w in &mut self.windows {
            w.finish(&self.params);
        }
        Ok(self
            .windows
            .iter()
            .filter_map(|w| trial_of(w, &corridor))
            .collect())
    }
}

fn find(ws: &mut [Window], t: u64) -> Option<&mut Window> {
    ws.iter_mut()
        .find(|w| !w.done && t >= w.start_ns && t < w.end_ns)
}

fn sort_by_time(t: &mut Vec<f64>, cols: &mut [&mut Vec<f64>]) {
    if t.windows(2).all(|p| p[0] <= p[1]) {
        return;
    }
    let mut idx: Vec<usize> = (0..t.len()).collect();
    idx.sort_by(|a, b| t[*a].total_cmp(&t[*b]));
    *t = idx.iter().map(|&i| t[i]).collect();
    for c in cols.iter_mut() {
        **c = idx.iter().map(|&i| c[i]).collect();
    }
}

/// The figures of a window's strides.
fn trial_of(w: &Window, corridor: &Corridor) -> Option<GaitTrial> {
    if w.strides.is_empty() {
        return None;
    }
    let curve_of = |k: usize| {
        if w.seen[k] && !w.lacking[k] {
            Curve::of(&w.curves[k])
        } else {
            None
        }
    };
    let fused = Curve::of(&w.curves[0])?;
    let reference = curve_of(2);
    let n = w.strides.len() as f64;
    let ns = |s: f64| w.start_ns + (s * 1e9).round() as u64;
    Some(GaitTrial {
        name: w.name.clone(),
        strides: w.strides.len(),
        stride_contacts_ns: w
            .strides
            .iter()
            .map(|s| (ns(s.ic_s), ns(s.next_ic_s)))
            .collect(),
        contacts_from_accelerometer_percent: 100.0
            * w.strides.iter().filter(|s| s.ic_from_acc).count() as f64
            / n,
        stride_s: w.strides.iter().map(|s| s.duration_s()).sum::<f64>() / n,
        stance_percent: w.strides.iter().map(|s| s.stance_percent()).sum::<f64>() / n,
        variability: gait::variability(&w.strides, &w.curves[0])?,
        fused_vs_reference_rms_deg: reference
            .as_ref()
            .map(|r| gait::rms_difference(&fused.mean, &r.mean)),
        fused_vs_normative_rms_deg: gait::rms_difference(&fused.mean, &corridor.mean),
        goniometer: curve_of(1),
        truth: curve_of(3),
        reference,
        fused,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    use kneelog_fusion::gait::synthetic_stride_deg as knee_at;

    /// Feeds `secs` of walking at 100 Hz (stride 1.1 s, wobbling) to a window, as the file
    /// streams (log time = sample time); returns the window and the most samples it held.
    fn walk_window(secs: f64) -> (Window, usize) {
        let p = GaitParams::default();
        let mut w = Window::new("walk", 0, (secs * 1e9) as u64);
        let mut most = 0;
        let n = (secs * 100.0) as u64;
        for k in 0..n {
            let t = k as f64 * 0.01;
            let ph = t / 1.1 + 0.02 * (t * 0.37).sin();
            let v = knee_at(ph);
            w.buf.t.push(t);
            w.buf.hy.push(v);
            w.buf.g.push(v + 1.0);
            w.buf.r.push(f64::NAN);
            w.advance(k * 10_000_000, &p);
            most = most.max(w.buf.len());
        }
        w.finish(&p);
        (w, most)
    }

    #[test]
    fn a_long_window_is_analysed_in_segments_of_bounded_size() {
        let secs = 3.0 * SEGMENT_S + 100.0;
        let (w, most) = walk_window(secs);
        // At most one segment and its margins (and the slack before a cut) is held.
        let bound = ((SEGMENT_S + 2.0 * SEGMENT_MARGIN_S + ARRIVAL_SLACK_S) * 100.0) as usize + 10;
        assert!(most <= bound, "held {most} samples, bound {bound}");
        assert_eq!(w.buf.len(), 0);
        assert!(w.done);
        // Every stride once, in order, across the three cuts: one per 1.1 s.
        let expected = secs / 1.1;
        let n = w.strides.len() as f64;
        assert!(
            (n - expected).abs() < 4.0,
            "{n} strides, expected about {expected}"
        );
        // Contiguous across the three cuts: none lost, none taken twice.
        for p in w.strides.windows(2) {
            let gap = p[1].ic_s - p[0].next_ic_s;
            assert!(
                gap.abs() < 0.05,
                "gap {gap} s after the stride at {} s",
                p[0].ic_s
            );
        }
        // theta_g in every segment: its curves cover every stride; theta_r never finite.
        assert_eq!(w.curves[1].len(), w.strides.len());
        assert!(w.seen[1] && !w.lacking[1] && !w.seen[2]);
    }

    #[test]
    fn a_short_window_is_one_segment_as_before() {
        let (w, _) = walk_window(120.0);
        // The same strides as one analysis of all the samples.
        let mut t = Vec::new();
        let mut v = Vec::new();
        for k in 0..12_000u64 {
            let x = k as f64 * 0.01;
            t.push(x);
            v.push(knee_at(x / 1.1 + 0.02 * (x * 0.37).sin()));
        }
        let hy = Series { t_s: &t, v: &v };
        let bout = gait::analyse_bout(hy, None, &[], &GaitParams::default());
        assert_eq!(w.strides, bout.strides);
        assert_eq!(w.curves[0], bout.curves[0]);
    }
}
