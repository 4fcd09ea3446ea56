//! The figures of the session report (`kneelog report`, docs/report.md): per-trial
//! statistics, plot series, the session's warnings and its alignment, read from a fused
//! session. Rendering them (HTML, SVG) is the caller's.
//!
//! The file is streamed once for the angles, innovations and health windows (every series
//! is kept as min/max per bin, so memory does not grow with the session's length) together
//! with the evaluation's gait cycles and day summary ([`evaluate_session_with`]), once more
//! by the evaluation for the RMSE figures and once by the doctor for integrity errors.

use std::collections::BTreeMap;
use std::path::Path;

use kneelog_mcap::doctor::{DoctorOptions, Severity, doctor};
use kneelog_mcap::{EventKind, Filter, SessionReader, meta, topics};
use kneelog_schema::prost::Message;
use kneelog_schema::{Alignment, FusedRow, KneeAngle, Misalignment};

use crate::eval::{SessionEval, SessionTrial, evaluate_session_with};
use crate::{Context, Error, ErrorKind, Result, derived, labels};

/// Default [`ReportOptions::max_tilt_deg`].
pub const DEFAULT_MAX_TILT_DEG: f64 = 2.0;
/// Default [`ReportOptions::max_gated_percent`].
pub const DEFAULT_MAX_GATED_PERCENT: f64 = 50.0;
/// Default [`ReportOptions::max_rmse_deg`].
pub const DEFAULT_MAX_RMSE_DEG: f64 = 5.0;
/// Share of a trial's frames whose accelerometer weight is below 0.5 above which the report
/// warns that the fusion did not trust the accelerometers there, percent.
pub const MAX_UNTRUSTED_PERCENT: f64 = 25.0;

/// Swing peaks of theta_hy above this count as strides, degrees.
pub const STRIDE_PEAK_DEG: f64 = 40.0;
/// Swing peaks closer than this are one stride, ns.
pub const STRIDE_MIN_SEPARATION_NS: u64 = 600_000_000;
/// An interval longer than this many nominal periods is a gap.
pub const GAP_PERIODS: f64 = 3.0;
/// Plot bins across a trial plot (about one per horizontal pixel).
const TRIAL_BINS: usize = 560;
/// Plot bins across the session overview.
const OVERVIEW_BINS: usize = 1160;
/// Gaps and tilted windows listed by time in the warnings (the rest are counted).
const LISTED: usize = 10;

/// Index of theta_hy (fused) in [`Trial::series`].
pub const HY: usize = 0;
/// Index of theta_r (reference) in [`Trial::series`].
pub const R: usize = 1;
/// Index of theta_g (goniometer only) in [`Trial::series`].
pub const G: usize = 2;
/// Index of theta_acc (accelerometers only) in [`Trial::series`].
pub const ACC: usize = 3;

/// The thresholds above which the report warns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReportOptions {
    /// Health-monitor tilt above which a window is flagged, degrees.
    pub max_tilt_deg: f64,
    /// Share of gated measurement updates in a trial above which it is flagged, percent.
    pub max_gated_percent: f64,
    /// RMSE of theta_hy against the reference above which a trial is flagged, degrees.
    pub max_rmse_deg: f64,
}

impl Default for ReportOptions {
    fn default() -> Self {
        Self {
            max_tilt_deg: DEFAULT_MAX_TILT_DEG,
            max_gated_percent: DEFAULT_MAX_GATED_PERCENT,
            max_rmse_deg: DEFAULT_MAX_RMSE_DEG,
        }
    }
}

/// One bin of a decimated series: the extreme values seen, when, and whether a gap precedes it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bin {
    /// Smallest value in the bin.
    pub min: f64,
    /// Largest value in the bin.
    pub max: f64,
    /// When the (first) minimum was seen, ns from the series start.
    pub t_min_ns: u64,
    /// When the (first) maximum was seen, ns from the series start.
    pub t_max_ns: u64,
    /// A data gap ends inside this bin: the drawn line breaks before it.
    pub break_before: bool,
}

/// A time series kept as min/max per bin, each at the time it was seen; bins double in
/// width (pairs merge) whenever the series would need more than `max_bins`, so memory is
/// bounded for any duration. Drawing the extremes at their own times (not both at the bin's
/// centre) keeps a slope a slope: at one bin per pixel the path is the data's envelope, with
/// no stair steps.
#[derive(Debug, Clone)]
pub struct MinMaxSeries {
    t0_ns: u64,
    bin_ns: u64,
    max_bins: usize,
    bins: Vec<Option<Bin>>,
    pending_break: bool,
}

impl MinMaxSeries {
    /// Starts a series at `t0_ns` with bins of `bin_ns` (grown as needed), at most `max_bins`.
    pub fn new(t0_ns: u64, bin_ns: u64, max_bins: usize) -> Self {
        Self {
            t0_ns,
            bin_ns: bin_ns.max(1),
            max_bins: max_bins.max(2),
            bins: Vec::new(),
            pending_break: false,
        }
    }

    /// Marks a data gap: the next sample starts a new line.
    pub fn mark_break(&mut self) {
        self.pending_break = true;
    }

    /// Adds one sample; samples before `t0_ns` or non-finite are ignored.
    pub fn push(&mut self, t_ns: u64, v: f64) {
        if t_ns < self.t0_ns || !v.is_finite() {
            return;
        }
        let rel = t_ns - self.t0_ns;
        let mut idx = (rel / self.bin_ns) as usize;
        while idx >= self.max_bins {
            self.coarsen();
            idx = (rel / self.bin_ns) as usize;
        }
        if self.bins.len() <= idx {
            self.bins.resize(idx + 1, None);
        }
        let brk = std::mem::take(&mut self.pending_break);
        let b = &mut self.bins[idx];
        match b {
            None => {
                *b = Some(Bin {
                    min: v,
                    max: v,
                    t_min_ns: rel,
                    t_max_ns: rel,
                    break_before: brk,
                })
            }
            Some(b) => {
                b.break_before |= brk;
                if v < b.min {
                    b.min = v;
                    b.t_min_ns = rel;
                }
                if v > b.max {
                    b.max = v;
                    b.t_max_ns = rel;
                }
            }
        }
    }

    fn coarsen(&mut self) {
        let merged: Vec<Option<Bin>> = self
            .bins
            .chunks(2)
            .map(|pair| merge_bins(pair[0], pair.get(1).copied().flatten()))
            .collect();
        self.bins = merged;
        self.bin_ns = self.bin_ns.saturating_mul(2);
    }

    /// Current bin width, ns.
    pub fn bin_ns(&self) -> u64 {
        self.bin_ns
    }

    /// Bins filled so far (`None`: no sample in that bin).
    pub fn bins(&self) -> &[Option<Bin>] {
        &self.bins
    }

    /// Polylines in seconds from `t0`: each bin contributes its min and max at the times
    /// they were seen, in time order; a line breaks where a gap was marked.
    pub fn polylines(&self) -> Vec<Vec<(f64, f64)>> {
        let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
        let s = |t: u64| t as f64 * 1e-9;
        for b in self.bins.iter().flatten() {
            if b.break_before || out.is_empty() {
                out.push(Vec::new());
            }
            if let Some(line) = out.last_mut() {
                let (min, max) = ((s(b.t_min_ns), b.min), (s(b.t_max_ns), b.max));
                let (first, second) = if b.t_min_ns <= b.t_max_ns {
                    (min, max)
                } else {
                    (max, min)
                };
                line.push(first);
                if second != first {
                    line.push(second);
                }
            }
        }
        out
    }

    /// Smallest and largest value of the whole series.
    pub fn range(&self) -> Option<(f64, f64)> {
        self.bins.iter().flatten().fold(None, |acc, b| match acc {
            None => Some((b.min, b.max)),
            Some((lo, hi)) => Some((lo.min(b.min), hi.max(b.max))),
        })
    }
}

/// Two neighbouring bins as one (the earlier is `a`), keeping which extreme came first.
fn merge_bins(a: Option<Bin>, b: Option<Bin>) -> Option<Bin> {
    let (a, b) = match (a, b) {
        (None, x) | (x, None) => return x,
        (Some(a), Some(b)) => (a, b),
    };
    // Ties keep the earlier bin's extreme, as `push` keeps the first of equal values.
    let (min, t_min_ns) = if b.min < a.min {
        (b.min, b.t_min_ns)
    } else {
        (a.min, a.t_min_ns)
    };
    let (max, t_max_ns) = if b.max > a.max {
        (b.max, b.t_max_ns)
    } else {
        (a.max, a.t_max_ns)
    };
    Some(Bin {
        min,
        max,
        t_min_ns,
        t_max_ns,
        break_before: a.break_before || b.break_before,
    })
}

/// Streaming stride counter: swing peaks of theta_hy above [`STRIDE_PEAK_DEG`], peaks
/// closer than [`STRIDE_MIN_SEPARATION_NS`] merged into the larger one.
#[derive(Debug, Clone, Default)]
pub struct StrideCounter {
    above: bool,
    current: Option<(u64, f64)>,
    pending: Option<(u64, f64)>,
    strides: u64,
    first_ns: Option<u64>,
    last_ns: Option<u64>,
}

/// What [`StrideCounter::finish`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Strides {
    /// Swing peaks counted.
    pub count: u64,
    /// Mean time between consecutive swing peaks, s (None with fewer than two).
    pub mean_stride_s: Option<f64>,
}

impl StrideCounter {
    /// Feeds one angle sample (degrees), in time order.
    pub fn push(&mut self, t_ns: u64, deg: f64) {
        if !deg.is_finite() {
            return;
        }
        if deg > STRIDE_PEAK_DEG {
            self.above = true;
            if self.current.is_none_or(|(_, v)| deg > v) {
                self.current = Some((t_ns, deg));
            }
        } else if self.above {
            self.above = false;
            if let Some(p) = self.current.take() {
                self.peak(p);
            }
        }
    }

    fn peak(&mut self, p: (u64, f64)) {
        match self.pending {
            None => self.pending = Some(p),
            Some(q) if p.0.saturating_sub(q.0) <= STRIDE_MIN_SEPARATION_NS => {
                if p.1 > q.1 {
                    self.pending = Some(p);
                }
            }
            Some(q) => {
                self.commit(q.0);
                self.pending = Some(p);
            }
        }
    }

    fn commit(&mut self, t_ns: u64) {
        self.strides += 1;
        self.first_ns.get_or_insert(t_ns);
        self.last_ns = Some(t_ns);
    }

    /// Strides counted (including a peak still open at the end) and the mean stride time.
    pub fn finish(mut self) -> Strides {
        if let Some(p) = self.current.take() {
            self.peak(p);
        }
        if let Some(q) = self.pending.take() {
            self.commit(q.0);
        }
        let mean_stride_s = match (self.first_ns, self.last_ns) {
            (Some(a), Some(b)) if self.strides >= 2 && b > a => {
                Some((b - a) as f64 * 1e-9 / (self.strides - 1) as f64)
            }
            _ => None,
        };
        Strides {
            count: self.strides,
            mean_stride_s,
        }
    }
}

/// Steps per minute from strides over a duration: two steps per stride.
pub fn cadence_steps_per_min(strides: u64, duration_s: f64) -> Option<f64> {
    (duration_s > 0.0).then(|| 2.0 * strides as f64 / duration_s * 60.0)
}

pub use crate::gait::is_walking;

/// Rotation angle of a misalignment mis_S (paper Eq. 7), degrees: `2 asin(mis / 2)`.
pub fn mis_deg(mis: f64) -> f64 {
    2.0 * (mis / 2.0).clamp(-1.0, 1.0).asin().to_degrees()
}

#[derive(Debug, Clone, Copy, Default)]
struct Extent {
    min: Option<f64>,
    max: Option<f64>,
}

impl Extent {
    fn add(&mut self, v: f64) {
        self.min = Some(self.min.map_or(v, |m| m.min(v)));
        self.max = Some(self.max.map_or(v, |m| m.max(v)));
    }
    fn rom(&self) -> Option<f64> {
        Some(self.max? - self.min?)
    }
}

/// One trial's figures as shown in the summary table.
#[derive(Debug, Clone)]
pub struct TrialFigures {
    /// Trial name (after `trial:`).
    pub name: String,
    /// Duration, s.
    pub duration_s: f64,
    /// Peak flexion of theta_hy, degrees.
    pub peak_deg: Option<f64>,
    /// Minimum of theta_hy (best extension), degrees.
    pub min_deg: Option<f64>,
    /// Range of motion of theta_hy (max - min), degrees.
    pub rom_deg: Option<f64>,
    /// Range of motion of the reference theta_r, degrees.
    pub rom_ref_deg: Option<f64>,
    /// Strides (walking trials only).
    pub strides: Option<u64>,
    /// Mean time between swing peaks, s (walking trials only).
    pub stride_s: Option<f64>,
    /// Cadence, steps/min (walking trials only).
    pub cadence: Option<f64>,
    /// Measurement updates gated, percent of innovations in the trial.
    pub gated_percent: Option<f64>,
    /// Mean weight (0..1) of the accelerometer correction (`--method kneelog`).
    pub acc_weight_mean: Option<f64>,
    /// Frames with an accelerometer weight below 0.5, percent of those with a weight.
    pub untrusted_percent: Option<f64>,
    /// Largest health-monitor tilt in the trial, degrees.
    pub max_tilt_deg: Option<f64>,
}

/// One trial of the report: its window, figures and plot series.
#[derive(Debug, Clone)]
pub struct Trial {
    /// Begin of the trial, log time ns.
    pub start_ns: u64,
    /// End of the trial, log time ns.
    pub end_ns: u64,
    /// The summary table's row.
    pub figures: TrialFigures,
    /// theta_hy, theta_r, theta_g, theta_acc (indices [`HY`], [`R`], [`G`], [`ACC`]) from
    /// the trial's start.
    pub series: [MinMaxSeries; 4],
    /// The accelerometer correction's weight (0..1) from the trial's start.
    pub weight: MinMaxSeries,
}

/// Something the reader of the report should know, in the order the report found it.
/// Times are seconds from [`ReportData::t0_ns`].
#[derive(Debug, Clone, PartialEq)]
pub enum Warning {
    /// [`evaluate_session`] failed: no RMSE figures.
    EvalUnavailable(String),
    /// A doctor finding: every error, and gap warnings on the sensor channels.
    FileCheck {
        /// An error (else a warning).
        failed: bool,
        /// The doctor's code (`gap`, `crc`, ...).
        code: &'static str,
        /// The doctor's message.
        message: String,
    },
    /// The doctor found more than it lists.
    FindingsNotListed(u64),
    /// The doctor could not run.
    DoctorFailed(String),
    /// The file ends early at this byte offset.
    Truncated(u64),
    /// A trial begins but never ends.
    UnendedTrial {
        /// Trial name.
        name: String,
        /// Its begin, s.
        start_s: f64,
    },
    /// `/events` marks no trial.
    NoTrials,
    /// No `/fusion/alignment` record.
    NoAlignment,
    /// A segment's alignment is off the reference by more than mis_S 0.1.
    AlignmentOff {
        /// Segment name.
        segment: String,
        /// Its mis_S.
        mis_s: f64,
    },
    /// `kneelog fuse` recorded a fusion quality below the protocol's.
    FusionQuality {
        /// The `quality` value (`goniometer_only`, ...).
        quality: String,
        /// Fuse's warnings, one per line.
        warnings: Vec<String>,
    },
    /// The alignment checks failed and fuse was forced.
    Forced,
    /// Gaps in theta_hy longer than [`GAP_PERIODS`] nominal periods.
    Gaps {
        /// How many.
        count: u64,
        /// The longest, s.
        longest_s: f64,
        /// The first few (from, to), s.
        listed: Vec<(f64, f64)>,
    },
    /// theta_hy samples out of time order.
    OutOfOrder(u64),
    /// theta_hy frames without a valid angle.
    InvalidFrames(u64),
    /// Health windows with tilt above [`ReportOptions::max_tilt_deg`].
    Tilt {
        /// How many.
        count: u64,
        /// The threshold, degrees.
        threshold_deg: f64,
        /// The first few (window end s, tilt degrees).
        listed: Vec<(f64, f64)>,
    },
    /// A trial's gated share is above [`ReportOptions::max_gated_percent`].
    Gated {
        /// Trial name.
        trial: String,
        /// Gated share, percent.
        percent: f64,
    },
    /// More than [`MAX_UNTRUSTED_PERCENT`] of a trial's frames have an accelerometer weight
    /// below 0.5: theta_hy there is mostly the goniometer's.
    Untrusted {
        /// Trial name.
        trial: String,
        /// Share of frames weighted below 0.5, percent.
        percent: f64,
    },
    /// A trial holds no fused frames.
    EmptyTrial(String),
    /// theta_acc is missing in more than 10% of a trial's frames.
    AccMissing {
        /// Trial name.
        trial: String,
        /// Share of frames without it, percent.
        percent: f64,
    },
    /// A trial's theta_hy RMSE is above [`ReportOptions::max_rmse_deg`].
    Rmse {
        /// Trial name.
        trial: String,
        /// theta_hy RMSE against the reference, degrees.
        rmse_deg: f64,
        /// The threshold, degrees.
        threshold_deg: f64,
    },
}

/// Everything the session report shows, from one fused session.
#[derive(Debug, Clone)]
pub struct ReportData {
    /// The `kneelog.session` record.
    pub session: BTreeMap<String, String>,
    /// First log time of a derived message, ns (0 without any): the session's start.
    pub t0_ns: u64,
    /// Last time seen minus the first, s.
    pub span_s: f64,
    /// What the reader should know, in the order found.
    pub warnings: Vec<Warning>,
    /// Trials in time order.
    pub trials: Vec<Trial>,
    /// theta_hy over the session, `None` without a valid sample.
    pub overview: Option<MinMaxSeries>,
    /// The alignment `kneelog fuse` recorded.
    pub alignment: Option<Alignment>,
    /// Largest health-monitor tilt over the session, degrees.
    pub max_tilt_deg: Option<f64>,
    /// RMSE figures, `None` when the evaluation failed (see [`Warning::EvalUnavailable`]).
    pub eval: Option<SessionEval>,
    /// The thresholds applied.
    pub options: ReportOptions,
}

impl ReportData {
    /// A value of the `kneelog.session` record.
    pub fn session_value(&self, key: &str) -> Option<&str> {
        self.session.get(key).map(String::as_str)
    }

    /// Seconds from the session's start.
    pub fn rel_s(&self, t_ns: u64) -> f64 {
        rel_s(self.t0_ns, t_ns)
    }

    /// The evaluation of a trial, by name.
    pub fn eval_of(&self, name: &str) -> Option<&SessionTrial> {
        self.eval
            .as_ref()
            .and_then(|e| e.trials.iter().find(|t| t.name == name))
    }

    /// True when some trial has figures against the simulator's truth.
    pub fn has_truth(&self) -> bool {
        self.eval
            .as_ref()
            .is_some_and(|e| e.trials.iter().any(|t| t.truth.is_some()))
    }
}

fn rel_s(t0_ns: u64, t_ns: u64) -> f64 {
    t_ns.saturating_sub(t0_ns) as f64 * 1e-9
}

/// Reads a fused session for its report. A file without `/fusion/theta_hy` is refused
/// ([`ErrorKind::MissingInput`]).
pub fn analyse(path: &Path, options: &ReportOptions) -> Result<ReportData> {
    let reader =
        SessionReader::open(path).with_context(|| format!("opening {}", path.display()))?;
    if !reader
        .channels()
        .iter()
        .any(|c| c.topic == derived::THETA_HY)
    {
        return Err(Error::new(
            ErrorKind::MissingInput,
            format!(
                "{}: no {} channel: run `kneelog fuse` on it first",
                path.display(),
                derived::THETA_HY
            ),
        ));
    }
    let session = reader.metadata_record(meta::SESSION)?.unwrap_or_default();
    let fusion_meta = crate::fusion_record::FusionRecord::from_fields(
        &reader.metadata_record(meta::FUSION)?.unwrap_or_default(),
    );
    let rate_hz = session
        .get(meta::session::NOMINAL_RATE_HZ)
        .and_then(|s| s.parse::<f64>().ok())
        .filter(|r| r.is_finite() && *r > 0.0)
        .unwrap_or(100.0);
    let period_ns = (1e9 / rate_hz).round().max(1.0) as u64;
    let (trials, open) = trial_windows(&reader, period_ns)?;
    let mut pass = Pass::new(trials, rate_hz, options.max_tilt_deg);
    let mut warnings = Vec::new();
    // The evaluation's gait-and-day pass carries this one; its RMSE join is a pass of its own.
    let eval = {
        let mut visit = |m: &kneelog_mcap::RawMessage| pass.visit(m);
        evaluate_session_with(path, (&Pass::TOPICS, &mut visit))
    };
    let eval = match eval {
        Ok(e) => Some(e),
        Err(e) => {
            warnings.push(Warning::EvalUnavailable(e.to_string()));
            // The pass may have stopped part-way: run it alone, from the start.
            let (trials, _) = trial_windows(&reader, period_ns)?;
            pass = Pass::new(trials, rate_hz, options.max_tilt_deg);
            pass.run(&reader)?;
            None
        }
    };
    file_checks(path, &reader, &mut warnings);
    let t0_ns = pass.first_ns.unwrap_or(0);
    for (name, s) in open {
        warnings.push(Warning::UnendedTrial {
            name,
            start_s: rel_s(t0_ns, s),
        });
    }
    session_warnings(&pass, &fusion_meta, t0_ns, options, &mut warnings);
    let trials = finish_trials(pass.trials, eval.as_ref(), options, &mut warnings);
    Ok(ReportData {
        session,
        t0_ns,
        span_s: match (pass.first_ns, pass.last_ns) {
            (Some(a), Some(b)) => (b - a) as f64 * 1e-9,
            _ => 0.0,
        },
        warnings,
        trials,
        overview: pass.overview,
        alignment: pass.alignment,
        max_tilt_deg: pass.max_tilt,
        eval,
        options: *options,
    })
}

/// A trial while the pass runs.
struct TrialAcc {
    name: String,
    start_ns: u64,
    end_ns: u64,
    series: [MinMaxSeries; 4],
    weight: MinMaxSeries,
    /// (frames with a weight, their sum, those below 0.5).
    weights: (u64, f64, u64),
    hy: Extent,
    r: Extent,
    frames: u64,
    acc_missing: u64,
    updates: u64,
    gated: u64,
    strides: Option<StrideCounter>,
    max_tilt: Option<f64>,
}

/// A trial that begins but never ends: name, begin ns.
type Unended = (String, u64);

/// The trials of `/events` (begin/end pairs of `trial:<name>`) in time order, and the
/// trials that begin but never end.
fn trial_windows(reader: &SessionReader, period_ns: u64) -> Result<(Vec<TrialAcc>, Vec<Unended>)> {
    let mut trials: Vec<TrialAcc> = Vec::new();
    let mut open: Vec<Unended> = Vec::new();
    for e in kneelog_mcap::events(reader)? {
        let Some(name) = labels::trial_name(&e.label) else {
            continue;
        };
        match e.kind {
            EventKind::Begin => open.push((name.to_string(), e.t_ns)),
            EventKind::End => {
                let Some(i) = open.iter().position(|(n, _)| n == name) else {
                    continue;
                };
                let (n, s) = open.remove(i);
                if e.t_ns > s {
                    let mk = || MinMaxSeries::new(s, period_ns, TRIAL_BINS);
                    trials.push(TrialAcc {
                        strides: is_walking(&n).then(StrideCounter::default),
                        name: n,
                        start_ns: s,
                        end_ns: e.t_ns,
                        series: [mk(), mk(), mk(), mk()],
                        weight: mk(),
                        weights: (0, 0.0, 0),
                        hy: Extent::default(),
                        r: Extent::default(),
                        frames: 0,
                        acc_missing: 0,
                        updates: 0,
                        gated: 0,
                        max_tilt: None,
                    });
                }
            }
            EventKind::Mark => {}
        }
    }
    trials.sort_by_key(|t| (t.start_ns, t.end_ns));
    Ok((trials, open))
}

/// The streamed pass over the angles, innovations and health windows, and what it found.
struct Pass {
    trials: Vec<TrialAcc>,
    period_ns: u64,
    gap_ns: u64,
    max_tilt_threshold: f64,
    overview: Option<MinMaxSeries>,
    first_ns: Option<u64>,
    last_ns: Option<u64>,
    prev_hy: Option<u64>,
    gaps: Vec<(u64, u64)>,
    gap_count: u64,
    longest_gap: u64,
    hy_invalid: u64,
    tilt_flags: Vec<(u64, f64)>,
    tilt_flag_count: u64,
    max_tilt: Option<f64>,
    alignment: Option<Alignment>,
    out_of_order: u64,
}

impl Pass {
    fn new(trials: Vec<TrialAcc>, rate_hz: f64, max_tilt_threshold: f64) -> Self {
        Self {
            trials,
            period_ns: (1e9 / rate_hz).round().max(1.0) as u64,
            gap_ns: (GAP_PERIODS * 1e9 / rate_hz) as u64,
            max_tilt_threshold,
            overview: None,
            first_ns: None,
            last_ns: None,
            prev_hy: None,
            gaps: Vec::new(),
            gap_count: 0,
            longest_gap: 0,
            hy_invalid: 0,
            tilt_flags: Vec::new(),
            tilt_flag_count: 0,
            max_tilt: None,
            alignment: None,
            out_of_order: 0,
        }
    }

    /// The trial holding `t`, by index.
    fn find(&self, t: u64) -> Option<usize> {
        self.trials
            .iter()
            .position(|w| t >= w.start_ns && t < w.end_ns)
    }

    /// The channels [`Pass::visit`] reads.
    const TOPICS: [&'static str; 4] = [
        derived::THETA_HY,
        derived::FRAMES,
        derived::MISALIGNMENT,
        derived::ALIGNMENT,
    ];

    fn run(&mut self, reader: &SessionReader) -> Result<()> {
        for m in reader.messages(&Filter::topics(Self::TOPICS))? {
            self.visit(&m?)?;
        }
        Ok(())
    }

    /// One message, in log-time order; other topics are ignored.
    fn visit(&mut self, m: &kneelog_mcap::RawMessage) -> Result<()> {
        let t = m.log_time_ns;
        let topic = m.channel.topic.as_str();
        let ctx = || format!("decoding {topic} at {t} ns");
        self.first_ns.get_or_insert(t);
        self.last_ns = Some(self.last_ns.map_or(t, |l| l.max(t)));
        let data = m.data.as_slice();
        match topic {
            x if x == derived::FRAMES => {
                let rows = crate::frames::block_rows(data, t)?;
                self.frames(rows.into_iter());
            }
            x if x == derived::MISALIGNMENT => {
                self.misalignment(t, &Misalignment::decode(data).with_context(ctx)?);
            }
            x if x == derived::ALIGNMENT => {
                self.alignment = Some(Alignment::decode(data).with_context(ctx)?);
            }
            x if x == derived::THETA_HY => {
                self.angle(t, &KneeAngle::decode(data).with_context(ctx)?);
            }
            _ => {}
        }
        Ok(())
    }

    /// Innovations and the comparison angles of one block's fused frames.
    fn frames(&mut self, rows: impl Iterator<Item = FusedRow>) {
        for r in rows {
            self.last_ns = Some(self.last_ns.map_or(r.t_ns, |l| l.max(r.t_ns)));
            let Some(w) = self.find(r.t_ns) else {
                continue;
            };
            let tr = &mut self.trials[w];
            if r.zeta[0].is_finite() {
                tr.updates += 1;
                tr.gated += u64::from(r.gated);
            }
            if r.acc_weight.is_finite() {
                tr.weight.push(r.t_ns, r.acc_weight);
                tr.weights.0 += 1;
                tr.weights.1 += r.acc_weight;
                tr.weights.2 += u64::from(r.acc_weight < 0.5);
            }
            if r.theta_r_deg.is_finite() {
                tr.r.add(r.theta_r_deg);
                tr.series[R].push(r.t_ns, r.theta_r_deg);
            }
            if r.theta_g_deg.is_finite() {
                tr.series[G].push(r.t_ns, r.theta_g_deg);
            }
            if r.theta_acc_deg.is_finite() {
                tr.series[ACC].push(r.t_ns, r.theta_acc_deg);
            } else {
                tr.acc_missing += 1;
            }
        }
    }

    /// One health-monitor window, closing at `t`.
    fn misalignment(&mut self, t: u64, mis: &Misalignment) {
        let tilt = mis.tilt_deg;
        if !tilt.is_finite() {
            return;
        }
        self.max_tilt = Some(self.max_tilt.map_or(tilt, |x: f64| x.max(tilt)));
        // The window closes at t and covers the preceding window_s.
        if let Some(w) = self.find(t).or_else(|| self.find(t.saturating_sub(1))) {
            let mt = &mut self.trials[w].max_tilt;
            *mt = Some(mt.map_or(tilt, |x| x.max(tilt)));
        }
        if tilt > self.max_tilt_threshold {
            self.tilt_flag_count += 1;
            if self.tilt_flags.len() < LISTED {
                self.tilt_flags.push((t, tilt));
            }
        }
    }

    /// One fused angle sample: gaps, order, the overview and the trial's figures.
    fn angle(&mut self, t: u64, a: &KneeAngle) {
        let w = self.find(t);
        let ok = a.valid && a.degrees.is_finite();
        if let Some(p) = self.prev_hy {
            if t < p {
                self.out_of_order += 1;
            } else if t - p > self.gap_ns {
                self.gap_count += 1;
                self.longest_gap = self.longest_gap.max(t - p);
                if self.gaps.len() < LISTED {
                    self.gaps.push((p, t));
                }
                if let Some(o) = self.overview.as_mut() {
                    o.mark_break();
                }
                if let Some(w) = w {
                    for s in &mut self.trials[w].series {
                        s.mark_break();
                    }
                }
            }
        }
        self.prev_hy = Some(self.prev_hy.map_or(t, |p| p.max(t)));
        if ok {
            let (t0, period_ns) = (self.first_ns.unwrap_or(t), self.period_ns);
            self.overview
                .get_or_insert_with(|| MinMaxSeries::new(t0, period_ns, OVERVIEW_BINS))
                .push(t, a.degrees);
        } else {
            self.hy_invalid += 1;
        }
        let Some(w) = w else { return };
        let tr = &mut self.trials[w];
        tr.frames += 1;
        if ok {
            tr.hy.add(a.degrees);
            if let Some(sc) = tr.strides.as_mut() {
                sc.push(t, a.degrees);
            }
            tr.series[HY].push(t, a.degrees);
        }
    }
}

/// The doctor's errors and sensor-channel gaps, and truncation.
fn file_checks(path: &Path, reader: &SessionReader, warnings: &mut Vec<Warning>) {
    let sensor_topics = [
        topics::GONIOMETER,
        topics::THIGH_ACCEL,
        topics::SHANK_ACCEL,
        derived::THETA_HY,
    ];
    match doctor(path, &DoctorOptions::default()) {
        Ok(d) => {
            for i in d.issues {
                let failed = i.severity == Severity::Error;
                let relevant = failed
                    || (i.code == "gap"
                        && i.topic
                            .as_deref()
                            .is_some_and(|t| sensor_topics.contains(&t)));
                if relevant {
                    warnings.push(Warning::FileCheck {
                        failed,
                        code: i.code,
                        message: i.message,
                    });
                }
            }
            if d.issues_not_listed > 0 {
                warnings.push(Warning::FindingsNotListed(d.issues_not_listed));
            }
        }
        Err(e) => warnings.push(Warning::DoctorFailed(e.to_string())),
    }
    if let Some(off) = reader.truncated_at() {
        warnings.push(Warning::Truncated(off));
    }
}

/// Warnings about the whole session: trials, alignment, fusion quality, gaps, tilt.
fn session_warnings(
    pass: &Pass,
    fusion_meta: &crate::fusion_record::FusionRecord,
    t0_ns: u64,
    options: &ReportOptions,
    warnings: &mut Vec<Warning>,
) {
    if pass.trials.is_empty() {
        warnings.push(Warning::NoTrials);
    }
    match &pass.alignment {
        None => warnings.push(Warning::NoAlignment),
        Some(a) => {
            for s in &a.segments {
                if s.mis_s.is_finite() && s.mis_s > 0.1 {
                    warnings.push(Warning::AlignmentOff {
                        segment: s.segment.clone(),
                        mis_s: s.mis_s,
                    });
                }
            }
        }
    }
    if let Some(q) = &fusion_meta.quality {
        warnings.push(Warning::FusionQuality {
            quality: q.clone(),
            warnings: fusion_meta.warning_lines(),
        });
    }
    if fusion_meta.was_forced() {
        warnings.push(Warning::Forced);
    }
    let rel = |t: u64| rel_s(t0_ns, t);
    if pass.gap_count > 0 {
        warnings.push(Warning::Gaps {
            count: pass.gap_count,
            longest_s: pass.longest_gap as f64 * 1e-9,
            listed: pass.gaps.iter().map(|(a, b)| (rel(*a), rel(*b))).collect(),
        });
    }
    if pass.out_of_order > 0 {
        warnings.push(Warning::OutOfOrder(pass.out_of_order));
    }
    if pass.hy_invalid > 0 {
        warnings.push(Warning::InvalidFrames(pass.hy_invalid));
    }
    if pass.tilt_flag_count > 0 {
        warnings.push(Warning::Tilt {
            count: pass.tilt_flag_count,
            threshold_deg: options.max_tilt_deg,
            listed: pass.tilt_flags.iter().map(|(t, v)| (rel(*t), *v)).collect(),
        });
    }
}

/// Each trial's figures, and the warnings about it.
fn finish_trials(
    trials: Vec<TrialAcc>,
    eval: Option<&SessionEval>,
    options: &ReportOptions,
    warnings: &mut Vec<Warning>,
) -> Vec<Trial> {
    let mut out = Vec::with_capacity(trials.len());
    for tr in trials {
        let duration_s = (tr.end_ns - tr.start_ns) as f64 * 1e-9;
        let found = tr.strides.map(StrideCounter::finish);
        let strides = found.map(|s| s.count);
        let gated_percent = (tr.updates > 0).then(|| 100.0 * tr.gated as f64 / tr.updates as f64);
        if let Some(g) = gated_percent
            && g > options.max_gated_percent
        {
            warnings.push(Warning::Gated {
                trial: tr.name.clone(),
                percent: g,
            });
        }
        let (nw, sum_w, low_w) = tr.weights;
        let acc_weight_mean = (nw > 0).then(|| sum_w / nw as f64);
        let untrusted_percent = (nw > 0).then(|| 100.0 * low_w as f64 / nw as f64);
        if let Some(u) = untrusted_percent
            && u > MAX_UNTRUSTED_PERCENT
        {
            warnings.push(Warning::Untrusted {
                trial: tr.name.clone(),
                percent: u,
            });
        }
        if tr.frames == 0 {
            warnings.push(Warning::EmptyTrial(tr.name.clone()));
        } else if tr.acc_missing * 10 > tr.frames {
            warnings.push(Warning::AccMissing {
                trial: tr.name.clone(),
                percent: 100.0 * tr.acc_missing as f64 / tr.frames as f64,
            });
        }
        let rmse = eval
            .and_then(|e| e.trials.iter().find(|t| t.name == tr.name))
            .and_then(|e| e.reference.hy);
        if let Some(hy) = rmse
            && hy > options.max_rmse_deg
        {
            warnings.push(Warning::Rmse {
                trial: tr.name.clone(),
                rmse_deg: hy,
                threshold_deg: options.max_rmse_deg,
            });
        }
        out.push(Trial {
            start_ns: tr.start_ns,
            end_ns: tr.end_ns,
            figures: TrialFigures {
                name: tr.name,
                duration_s,
                peak_deg: tr.hy.max,
                min_deg: tr.hy.min,
                rom_deg: tr.hy.rom(),
                rom_ref_deg: tr.r.rom(),
                cadence: strides.and_then(|s| cadence_steps_per_min(s, duration_s)),
                strides,
                stride_s: found.and_then(|s| s.mean_stride_s),
                gated_percent,
                acc_weight_mean,
                untrusted_percent,
                max_tilt_deg: tr.max_tilt,
            },
            series: tr.series,
            weight: tr.weight,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn minmax_keeps_extremes_and_bounds_memory() {
        let mut s = MinMaxSeries::new(1_000, 10, 100);
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for i in 0..100_000u64 {
            let v = ((i as f64) * 0.013).sin() * 50.0 + if i == 77_777 { 500.0 } else { 0.0 };
            lo = lo.min(v);
            hi = hi.max(v);
            s.push(1_000 + i * 10, v);
        }
        assert!(s.bins().len() <= 100, "{} bins", s.bins().len());
        let (a, b) = s.range().expect("range");
        assert_eq!((a, b), (lo, hi));
        // The spike survives decimation in the drawn path.
        let pts: Vec<(f64, f64)> = s.polylines().concat();
        assert!(pts.iter().any(|p| p.1 == hi));
        assert_eq!(s.polylines().len(), 1);
    }

    #[test]
    fn minmax_path_runs_through_samples_without_stair_steps() {
        // 60 s of a 0.9 Hz swing at 100 Hz into 560 bins: bins coarsen to 16 samples.
        let f = |i: u64| (i as f64 * 0.009 * std::f64::consts::TAU).sin() * 45.0 + 45.0;
        let mut s = MinMaxSeries::new(0, 10_000_000, 560);
        for i in 0..6000u64 {
            s.push(i * 10_000_000, f(i));
        }
        assert!(s.bin_ns() > 10_000_000, "bins did not coarsen");
        let line = s.polylines().concat();
        // Every point is a sample, drawn at its own time...
        for &(x, v) in &line {
            let i = (x * 100.0).round() as u64;
            assert!(
                (x - i as f64 * 0.01).abs() < 1e-9 && v == f(i),
                "({x}, {v})"
            );
        }
        // ...so time only moves forward: no vertical min-max pairs (the stair steps).
        assert!(line.windows(2).all(|w| w[1].0 > w[0].0));
    }

    #[test]
    fn minmax_breaks_lines_at_gaps() {
        let mut s = MinMaxSeries::new(0, 10, 1000);
        for i in 0..100u64 {
            s.push(i * 10, 1.0);
        }
        s.mark_break();
        for i in 200..300u64 {
            s.push(i * 10, 2.0);
        }
        let lines = s.polylines();
        assert_eq!(lines.len(), 2);
        assert!(lines[1].iter().all(|p| p.1 == 2.0));
        s.push(0, f64::NAN);
        assert_eq!(s.polylines().len(), 2);
    }

    fn walk(strides_per_s: f64, secs: f64, noise: bool) -> Strides {
        let mut c = StrideCounter::default();
        let n = (secs * 100.0) as u64;
        for i in 0..n {
            let t = i as f64 / 100.0;
            let ph = 2.0 * std::f64::consts::PI * strides_per_s * t;
            // Swing peak near 60 deg, a small stance-flexion bump near 18 deg.
            let mut v = 30.0 - 30.0 * ph.cos() + 8.0 * (2.0 * ph).sin().max(0.0);
            if noise {
                // Deterministic jitter that crosses 40 deg several times per swing edge.
                v += 1.5 * ((i * 7919 % 13) as f64 - 6.0) / 6.0;
            }
            c.push(i * 10_000_000, v);
        }
        c.finish()
    }

    #[test]
    fn strides_count_swing_peaks() {
        // 0.9 strides/s for 40 s: peaks at 1/1.8 + k/0.9 s -> 36.
        assert_eq!(walk(0.9, 40.0, false).count, 36);
        let noisy = walk(0.9, 40.0, true);
        assert_eq!(noisy.count, 36);
        let st = noisy.mean_stride_s.expect("stride time");
        assert!((st - 1.0 / 0.9).abs() < 0.01, "stride time {st}");
        assert_eq!(walk(1.2, 20.0, true).count, 24);
        // Below threshold: nothing.
        let mut c = StrideCounter::default();
        for i in 0..1000u64 {
            c.push(i * 10_000_000, 35.0 * ((i as f64) * 0.05).sin());
        }
        assert_eq!(
            c.finish(),
            Strides {
                count: 0,
                mean_stride_s: None
            }
        );
        assert_eq!(cadence_steps_per_min(36, 40.0), Some(108.0));
        assert_eq!(cadence_steps_per_min(3, 0.0), None);
    }

    #[test]
    fn walking_trials_and_misalignment_angle() {
        assert!(is_walking("walking_3") && is_walking("tug1_Walk"));
        assert!(!is_walking("fast_flexion"));
        assert_eq!(mis_deg(0.0), 0.0);
        // mis_S = 2 sin(angle / 2): 0.1 is about 5.7 degrees.
        assert!((mis_deg(0.1) - 5.732).abs() < 1e-3, "{}", mis_deg(0.1));
        assert!((mis_deg(9.0) - 180.0).abs() < 1e-9, "clamped");
    }
}
