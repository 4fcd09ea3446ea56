//! Evaluating fused sessions: per-trial RMSE of the fused, goniometer-only,
//! accelerometer-only and gyro angles against the reference (and the truth, for simulated
//! sessions), aggregated over subjects as the paper's Table 1 is.

use std::path::Path;

use kneelog_fusion::metrics::RmseAccumulator;
use kneelog_mcap::{EventKind, Filter, RawMessage, SessionReader};
use kneelog_schema::prost::Message;
use kneelog_schema::{Alignment, FusedRow, GoniometerSample, KneeAngle};
use serde::Serialize;

use crate::frames::{FrameRows, finite};
use crate::{Context, Error, Result, derived};

/// The angle the estimates are compared with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Against {
    /// theta_r: the reference IMUs (or the external reference channel), as in the paper.
    Reference,
    /// The simulator's true angle (simulated sessions only).
    Truth,
}

/// The paper's Table 1 (Tognetti et al. 2015), trial order as in [`TRIALS`]: hy, g, acc.
pub const PAPER_TABLE1: [[f64; 6]; 3] = [
    [0.97, 3.50, 1.07, 1.6, 2.1, 2.5],
    [5.12, 4.60, 5.40, 4.6, 5.5, 5.7],
    [1.48, 10.0, 5.80, 6.7, 7.1, 8.2],
];

/// Trials of the default protocol, in the paper's order.
pub const TRIALS: [&str; 6] = [
    "slow_flexion",
    "fast_flexion",
    "walking_1",
    "walking_2",
    "walking_3",
    "walking_4",
];

/// RMSE of the three estimates, degrees (None where no sample was comparable).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Rmse {
    /// Fused angle theta_hy.
    pub hy: Option<f64>,
    /// Goniometer with the nominal calibration, theta_g.
    pub g: Option<f64>,
    /// Accelerometers alone, theta_acc.
    pub acc: Option<f64>,
    /// Gyroscopes and accelerometers, no goniometer (Seel et al. 2014), theta_gyro; `None`
    /// without gyros.
    pub gyro: Option<f64>,
}

/// One trial of one session.
#[derive(Debug, Clone, Serialize)]
pub struct SessionTrial {
    /// Trial name (the label after `trial:`).
    pub name: String,
    /// Against the reference theta_r.
    pub reference: Rmse,
    /// Against the simulator's truth, when the session has it.
    pub truth: Option<Rmse>,
    /// Frames in the trial.
    pub frames: u64,
    /// Frames where theta_acc was not available.
    pub acc_missing: u64,
    /// RMSE against the reference of the best *constant* calibration for this trial
    /// (least-squares c1, c2 of theta_r on dR): what the paper's model could reach at best
    /// with (c1, c2) fixed over the trial; hysteresis and creep of the textile sensor set it.
    pub constant_calibration_floor: Option<f64>,
    /// Mean weight (0..1) of the accelerometer correction over the trial's frames that have
    /// one (`/fusion/frames` `acc_weight`); `None` without any (the paper's method, older
    /// files).
    pub acc_weight_mean: Option<f64>,
    /// Fraction of those frames with a weight below 0.5: how much of the trial the fusion
    /// did not trust the accelerometers.
    pub acc_weight_low_fraction: Option<f64>,
}

/// Running sums of a least-squares line y = c1 x + c2 (for the constant-calibration floor).
#[derive(Debug, Clone, Copy, Default)]
struct LineFit {
    n: f64,
    sx: f64,
    sy: f64,
    sxx: f64,
    sxy: f64,
    syy: f64,
}

impl LineFit {
    /// Adds one point.
    fn add(&mut self, x: f64, y: f64) {
        self.n += 1.0;
        self.sx += x;
        self.sy += y;
        self.sxx += x * x;
        self.sxy += x * y;
        self.syy += y * y;
    }

    /// RMS residual of the best line, None with fewer than 3 points or no spread in x.
    fn rms_residual(&self) -> Option<f64> {
        if self.n < 3.0 {
            return None;
        }
        let vxx = self.sxx - self.sx * self.sx / self.n;
        let vxy = self.sxy - self.sx * self.sy / self.n;
        let vyy = self.syy - self.sy * self.sy / self.n;
        (vxx > 0.0).then(|| ((vyy - vxy * vxy / vxx).max(0.0) / self.n).sqrt())
    }
}

/// Alignment of one segment as recorded by fuse.
#[derive(Debug, Clone, Serialize)]
pub struct SegmentResult {
    /// `thigh` or `shank`.
    pub segment: String,
    /// alpha, beta, gamma in degrees.
    pub alpha_deg: f64,
    /// Eq. 5 angle, degrees.
    pub beta_deg: f64,
    /// Eq. 5 angle, degrees.
    pub gamma_deg: f64,
    /// mis_S(I): before alignment (Eq. 10); null without a reference S.
    pub mis_s_before: Option<f64>,
    /// mis_S(R): after alignment (Eq. 11); null without a reference S.
    pub mis_s_after: Option<f64>,
    /// The simulator's true mounting as (alpha, beta, gamma), degrees (simulated sessions).
    pub truth_deg: Option<[f64; 3]>,
    /// Angle of the rotation between the recovered and the true mounting, degrees. It
    /// includes the segment's standing tilt, which the method assumes away (Eq. 5).
    pub truth_error_deg: Option<f64>,
}

/// Evaluation of one session file.
#[derive(Debug, Clone, Serialize)]
pub struct SessionEval {
    /// The file evaluated.
    pub file: String,
    /// Subject id from `kneelog.session`.
    pub subject: String,
    /// Fusion method recorded by `kneelog fuse` in `kneelog.fusion`.
    pub method: Option<String>,
    /// Trials found in /events, in file order.
    pub trials: Vec<SessionTrial>,
    /// Alignment per segment (from /fusion/alignment).
    pub alignment: Vec<SegmentResult>,
    /// RMS residual of Eq. 6, m/s^2.
    pub alignment_residual_rms: Option<f64>,
    /// `quality` of `kneelog.fusion` when the fusion was degraded (`degraded`,
    /// `goniometer_only`); absent for a clean fusion.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub quality: Option<String>,
    /// What was weak about the fusion (`warnings` of `kneelog.fusion`, one per line).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    /// Gait cycles of the walking trials (docs/report.md, "Gait cycles").
    pub gait: Vec<crate::gait::GaitTrial>,
    /// Daily-life summary of the whole session (docs/report.md, "Day").
    pub day: Option<crate::day::Day>,
    /// Repairs the reader made to open the file (not part of the JSON: printed as warnings).
    #[serde(skip)]
    pub reader_notes: Vec<String>,
}

/// The trial name `kneelog eval` gives a session without `trial:` events (all of it).
pub const WHOLE_SESSION: &str = "whole_session";

/// The `trial:<name>` windows of `/events`, ns; the whole session as one trial when there
/// are none (a recording without an operator's marks: an import, a day of daily life).
fn trial_windows(reader: &SessionReader, path: &Path) -> Result<Vec<(String, u64, u64)>> {
    let mut windows: Vec<(String, u64, u64)> = Vec::new();
    let mut open: Vec<(String, u64)> = Vec::new();
    for e in kneelog_mcap::events(reader)? {
        let Some(name) = crate::labels::trial_name(&e.label) else {
            continue;
        };
        match e.kind {
            EventKind::Begin => open.push((name.to_string(), e.t_ns)),
            EventKind::End => {
                if let Some(i) = open.iter().position(|(n, _)| n == name) {
                    let (n, s) = open.remove(i);
                    windows.push((n, s, e.t_ns));
                }
            }
            EventKind::Mark => {}
        }
    }
    if windows.is_empty() {
        let info = reader.info()?;
        if let (Some(s), Some(e)) = (info.start_ns, info.end_ns) {
            windows.push((WHOLE_SESSION.to_string(), s, e.saturating_add(1)));
        }
    }
    if windows.is_empty() {
        return Err(Error::msg(format!(
            "{}: no trials marked in /events (begin/end `trial:<name>`) and no messages",
            path.display()
        )));
    }
    Ok(windows)
}

/// Everything known at one frame time: the fused columns from `/fusion/frames`, the truth
/// and dR from their own channels (all share the goniometer's timestamps: frames are made
/// on its clock, so they join on time).
#[derive(Debug, Clone, Copy, Default)]
struct Row {
    hy: Option<f64>,
    g: Option<f64>,
    acc: Option<f64>,
    r: Option<f64>,
    gyro: Option<f64>,
    truth: Option<f64>,
    delta_r: Option<f64>,
    weight: Option<f64>,
}

impl Row {
    /// The fused columns of a `/fusion/frames` row.
    fn fused(r: &FusedRow) -> Self {
        Self {
            hy: finite(r.theta_hy_deg),
            g: finite(r.theta_g_deg),
            acc: finite(r.theta_acc_deg),
            r: finite(r.theta_r_deg),
            gyro: finite(r.theta_gyro_deg),
            truth: None,
            delta_r: None,
            weight: finite(r.acc_weight),
        }
    }
}

/// RMSE accumulators of the four estimates against one target.
#[derive(Debug, Clone, Copy, Default)]
struct Errors {
    hy: RmseAccumulator,
    g: RmseAccumulator,
    acc: RmseAccumulator,
    gyro: RmseAccumulator,
}

impl Errors {
    fn add(&mut self, row: &Row, target: f64) {
        for (acc, v) in [
            (&mut self.hy, row.hy),
            (&mut self.g, row.g),
            (&mut self.acc, row.acc),
            (&mut self.gyro, row.gyro),
        ] {
            if let Some(v) = v {
                acc.push(v, target);
            }
        }
    }

    fn rmse(&self) -> Rmse {
        Rmse {
            hy: self.hy.rmse(),
            g: self.g.rmse(),
            acc: self.acc.rmse(),
            gyro: self.gyro.rmse(),
        }
    }
}

/// The per-trial sums of one session.
struct TrialSums {
    windows: Vec<(String, u64, u64)>,
    vs_ref: Vec<Errors>,
    vs_truth: Vec<Errors>,
    frames: Vec<u64>,
    acc_missing: Vec<u64>,
    floors: Vec<LineFit>,
    /// (frames with a weight, their sum, those below 0.5) per trial.
    weights: Vec<(u64, f64, u64)>,
}

impl TrialSums {
    fn new(windows: Vec<(String, u64, u64)>) -> Self {
        let n = windows.len();
        Self {
            windows,
            vs_ref: vec![Errors::default(); n],
            vs_truth: vec![Errors::default(); n],
            frames: vec![0; n],
            acc_missing: vec![0; n],
            floors: vec![LineFit::default(); n],
            weights: vec![(0, 0.0, 0); n],
        }
    }

    /// Adds the row at time `t` to the trial that holds it, if any.
    fn add(&mut self, t: u64, row: &Row) {
        let Some(w) = self.windows.iter().position(|(_, s, e)| t >= *s && t < *e) else {
            return;
        };
        self.frames[w] += 1;
        if row.acc.is_none() {
            self.acc_missing[w] += 1;
        }
        if let (Some(dr), Some(r)) = (row.delta_r, row.r) {
            self.floors[w].add(dr, r);
        }
        if let Some(x) = row.weight {
            let s = &mut self.weights[w];
            s.0 += 1;
            s.1 += x;
            s.2 += u64::from(x < 0.5);
        }
        if let Some(r) = row.r {
            self.vs_ref[w].add(row, r);
        }
        if let Some(r) = row.truth {
            self.vs_truth[w].add(row, r);
        }
    }

    fn trials(&self, has_truth: bool) -> Vec<SessionTrial> {
        self.windows
            .iter()
            .enumerate()
            .map(|(i, (name, _, _))| SessionTrial {
                name: name.clone(),
                reference: self.vs_ref[i].rmse(),
                truth: has_truth.then(|| self.vs_truth[i].rmse()),
                frames: self.frames[i],
                acc_missing: self.acc_missing[i],
                constant_calibration_floor: self.floors[i].rms_residual(),
                acc_weight_mean: weight_mean(self.weights[i]),
                acc_weight_low_fraction: weight_low_fraction(self.weights[i]),
            })
            .collect()
    }
}

/// Mean of a trial's weights, from (count, sum, count below 0.5).
fn weight_mean((n, sum, _): (u64, f64, u64)) -> Option<f64> {
    (n > 0).then(|| sum / n as f64)
}

/// Fraction of a trial's weights below 0.5, from (count, sum, count below 0.5).
fn weight_low_fraction((n, _, low): (u64, f64, u64)) -> Option<f64> {
    (n > 0).then(|| low as f64 / n as f64)
}

/// Joins `/fusion/frames` with the truth and goniometer channels by frame time and adds
/// every row to `sums`.
fn join_rows(reader: &SessionReader, sums: &mut TrialSums) -> Result<()> {
    let mut fused = FrameRows::new(reader, None, None)?;
    let mut next_fused = fused.next().transpose()?;
    // Adds every fused frame before `t` alone, then returns the one at `t`, if any.
    let mut fused_until = |t: u64, sums: &mut TrialSums| -> Result<Option<Row>> {
        while let Some(r) = next_fused.filter(|r| r.t_ns <= t) {
            next_fused = fused.next().transpose()?;
            let row = Row::fused(&r);
            if r.t_ns == t {
                return Ok(Some(row));
            }
            sums.add(r.t_ns, &row);
        }
        Ok(None)
    };
    let topics = vec![
        kneelog_mcap::topics::TRUTH_KNEE_ANGLE.to_string(),
        kneelog_mcap::topics::GONIOMETER.to_string(),
    ];
    // (time, truth, dR) of the messages at one log time.
    let mut group: Option<(u64, Option<f64>, Option<f64>)> = None;
    let mut close = |g: (u64, Option<f64>, Option<f64>), sums: &mut TrialSums| -> Result<()> {
        let row = fused_until(g.0, sums)?.unwrap_or_default();
        sums.add(
            g.0,
            &Row {
                truth: g.1,
                delta_r: g.2,
                ..row
            },
        );
        Ok(())
    };
    for m in reader.messages(&Filter {
        topics: Some(topics),
        ..Filter::default()
    })? {
        let m = m?;
        let is_gonio = m.channel.topic == kneelog_mcap::topics::GONIOMETER;
        let value = if is_gonio {
            let g = GoniometerSample::decode(m.data.as_slice())
                .with_context(|| format!("decoding /goniometer at {} ns", m.log_time_ns))?;
            Some(g.delta_r)
        } else {
            let a = KneeAngle::decode(m.data.as_slice())
                .with_context(|| format!("decoding {} at {} ns", m.channel.topic, m.log_time_ns))?;
            a.valid.then_some(a.degrees)
        };
        let g = match group {
            Some(g) if g.0 == m.log_time_ns => g,
            other => {
                if let Some(g) = other {
                    close(g, sums)?;
                }
                (m.log_time_ns, None, None)
            }
        };
        let v = value.filter(|v| v.is_finite());
        group = Some(match (is_gonio, v) {
            (true, Some(v)) => (g.0, g.1, Some(v)),
            (false, Some(v)) => (g.0, Some(v), g.2),
            (_, None) => g,
        });
    }
    if let Some(g) = group {
        close(g, sums)?;
    }
    fused_until(u64::MAX, sums)?;
    Ok(())
}

/// The alignment fuse recorded in `/fusion/alignment` (the last message), compared with the
/// simulator's true mounting where the session has it; and Eq. 6's residual.
fn alignment_results(reader: &SessionReader) -> Result<(Vec<SegmentResult>, Option<f64>)> {
    let truth = reader.metadata_record(kneelog_mcap::meta::TRUTH)?;
    let true_rotation = |segment: &str| -> Option<nalgebra::Matrix3<f64>> {
        let m = truth.as_ref()?.get(&format!("{segment}_mount_rotation"))?;
        crate::fuse::parse_matrix(m)
    };
    let mut alignment = Vec::new();
    let mut residual = None;
    for m in reader.messages(&Filter {
        topics: Some(vec![derived::ALIGNMENT.to_string()]),
        ..Filter::default()
    })? {
        let m = m?;
        let a = Alignment::decode(m.data.as_slice()).context("decoding /fusion/alignment")?;
        residual = Some(a.residual_rms);
        alignment = a
            .segments
            .iter()
            .map(|s| {
                let truth = true_rotation(&s.segment);
                let est =
                    (s.rotation.len() == 9).then(|| nalgebra::Matrix3::from_row_slice(&s.rotation));
                SegmentResult {
                    truth_deg: truth.map(|t| {
                        let (a, b, g) = kneelog_fusion::hinge::decompose(&t);
                        [a.to_degrees(), b.to_degrees(), g.to_degrees()]
                    }),
                    truth_error_deg: truth.zip(est).map(|(t, e)| {
                        let c = ((e * t.transpose()).trace() - 1.0) / 2.0;
                        c.clamp(-1.0, 1.0).acos().to_degrees()
                    }),
                    segment: s.segment.clone(),
                    alpha_deg: s.alpha_deg,
                    beta_deg: s.beta_deg,
                    gamma_deg: s.gamma_deg,
                    mis_s_before: s.mis_s_identity.is_finite().then_some(s.mis_s_identity),
                    mis_s_after: s.mis_s.is_finite().then_some(s.mis_s),
                }
            })
            .collect();
    }
    Ok((alignment, residual))
}

/// Visits each message of the topics it names during [`evaluate_session_with`]'s pass.
pub type Visit<'a> = (&'a [&'a str], &'a mut dyn FnMut(&RawMessage) -> Result<()>);

/// The gait cycles and the day summary, in one pass over the channels both read (and those
/// `also` visits).
fn gait_and_day(
    reader: &SessionReader,
    windows: &[(String, u64, u64)],
    whole: bool,
    also: Visit<'_>,
) -> Result<(Vec<crate::gait::GaitTrial>, Option<crate::day::Day>)> {
    let mut gait = crate::gait::GaitCollector::new(windows, whole);
    let mut day = reader
        .channel(derived::FRAMES)
        .is_some()
        .then(crate::day::DayCollector::default);
    let mut want: Vec<&str> = Vec::new();
    if !gait.is_empty() {
        want.extend(crate::gait::GaitCollector::TOPICS);
    }
    if day.is_some() {
        want.extend(crate::day::DayCollector::TOPICS);
    }
    want.extend(also.0);
    want.sort_unstable();
    want.dedup();
    if !want.is_empty() {
        for m in reader.messages(&Filter::topics(want))? {
            let m = m?;
            gait.push(&m)?;
            if let Some(d) = day.as_mut() {
                d.push(&m)?;
            }
            if also.0.contains(&m.channel.topic.as_str()) {
                (also.1)(&m)?;
            }
        }
    }
    Ok((
        gait.finish()?,
        day.and_then(crate::day::DayCollector::finish),
    ))
}

/// Evaluates one fused session.
pub fn evaluate_session(path: &Path) -> Result<SessionEval> {
    evaluate_session_with(path, (&[], &mut |_| Ok(())))
}

/// [`evaluate_session`], visiting the messages of more topics on its gait-and-day pass (the
/// report's statistics), so a caller reading them needs no pass of its own.
pub fn evaluate_session_with(path: &Path, also: Visit<'_>) -> Result<SessionEval> {
    let reader =
        SessionReader::open(path).with_context(|| format!("opening {}", path.display()))?;
    let subject = reader
        .metadata_record(kneelog_mcap::meta::SESSION)?
        .and_then(|m| m.get("subject").cloned())
        .unwrap_or_else(|| path.display().to_string());
    let windows = trial_windows(&reader, path)?;
    let has = |t: &str| reader.channels().iter().any(|c| c.topic == t);
    if !has(derived::THETA_HY) {
        return Err(Error::msg(format!(
            "{}: no {} channel: run `kneelog fuse` on it first",
            path.display(),
            derived::THETA_HY
        )));
    }
    let whole = windows.len() == 1 && windows[0].0 == WHOLE_SESSION;
    let (gait, day) = gait_and_day(&reader, &windows, whole, also)?;
    let mut sums = TrialSums::new(windows);
    join_rows(&reader, &mut sums)?;
    let trials = sums.trials(has(kneelog_mcap::topics::TRUTH_KNEE_ANGLE));
    let (alignment, residual) = alignment_results(&reader)?;
    let fusion = crate::fusion_record::FusionRecord::from_fields(
        &reader
            .metadata_record(kneelog_mcap::meta::FUSION)?
            .unwrap_or_default(),
    );
    let warnings = fusion.warning_lines();
    let (method, quality) = (fusion.method, fusion.quality);
    Ok(SessionEval {
        file: path.display().to_string(),
        subject,
        method,
        trials,
        alignment,
        alignment_residual_rms: residual,
        quality,
        warnings,
        gait,
        day,
        reader_notes: reader.notes().iter().map(|n| n.to_string()).collect(),
    })
}

/// One trial over all sessions: the mean of per-subject RMSEs (paper Eq. 29).
#[derive(Debug, Clone, Serialize)]
pub struct TrialSummary {
    /// Trial name.
    pub name: String,
    /// Mean over subjects against the primary target (`--against`).
    pub rmse: Rmse,
    /// Mean over subjects against the reference.
    pub rmse_reference: Rmse,
    /// Mean over subjects against the truth (simulated sessions only).
    pub rmse_truth: Option<Rmse>,
    /// The paper's Table 1 figures for this trial, when it is one of the six.
    pub paper: Option<Rmse>,
    /// Mean over subjects of the constant-calibration floor (see [`SessionTrial`]).
    pub constant_calibration_floor: Option<f64>,
    /// Mean over subjects of the accelerometer correction's mean weight (see
    /// [`SessionTrial`]).
    pub acc_weight_mean: Option<f64>,
    /// Mean over subjects of the fraction of frames weighted below 0.5.
    pub acc_weight_low_fraction: Option<f64>,
    /// Per-subject figures against the primary target.
    pub per_subject: Vec<PerSubject>,
}

/// One subject's RMSE in one trial.
#[derive(Debug, Clone, Serialize)]
pub struct PerSubject {
    /// Subject id.
    pub subject: String,
    /// RMSE against the primary target.
    #[serde(flatten)]
    pub rmse: Rmse,
}

/// The whole evaluation, as `--json` prints it.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// What `rmse`, `mean` and `sd` compare against.
    pub against: Against,
    /// Trials in protocol order.
    pub trials: Vec<TrialSummary>,
    /// Mean over trials of the per-trial figures (Table 1's mu).
    pub mean: Rmse,
    /// Sample standard deviation over trials (Table 1's sigma).
    pub sd: Rmse,
    /// The paper's mean and sd (hy, g, acc).
    pub paper_mean: Rmse,
    /// The paper's sd over trials.
    pub paper_sd: Rmse,
    /// Per-session details.
    pub sessions: Vec<SessionEval>,
}

fn mean_of(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn sd_of(v: &[f64]) -> Option<f64> {
    if v.len() < 2 {
        return None;
    }
    let m = mean_of(v)?;
    Some((v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt())
}

fn combine(parts: &[Rmse], f: fn(&[f64]) -> Option<f64>) -> Rmse {
    let pick = |g: fn(&Rmse) -> Option<f64>| {
        let v: Vec<f64> = parts.iter().filter_map(g).collect();
        f(&v)
    };
    Rmse {
        hy: pick(|r| r.hy),
        g: pick(|r| r.g),
        acc: pick(|r| r.acc),
        gyro: pick(|r| r.gyro),
    }
}

/// Aggregates sessions as the paper does: per trial mean over subjects, then mean and sd
/// over trials.
pub fn summarise(sessions: Vec<SessionEval>, against: Against) -> Report {
    let mut names: Vec<String> = TRIALS.iter().map(|s| s.to_string()).collect();
    for s in &sessions {
        for t in &s.trials {
            if !names.contains(&t.name) {
                names.push(t.name.clone());
            }
        }
    }
    let mut trials = Vec::new();
    for name in names {
        let rows: Vec<(&SessionEval, &SessionTrial)> = sessions
            .iter()
            .flat_map(|s| {
                s.trials
                    .iter()
                    .filter(|t| t.name == name)
                    .map(move |t| (s, t))
            })
            .collect();
        if rows.is_empty() {
            continue;
        }
        let refs: Vec<Rmse> = rows.iter().map(|(_, t)| t.reference).collect();
        let truths: Vec<Rmse> = rows.iter().filter_map(|(_, t)| t.truth).collect();
        let rmse_reference = combine(&refs, mean_of);
        let rmse_truth = (!truths.is_empty()).then(|| combine(&truths, mean_of));
        let primary = |t: &SessionTrial| match against {
            Against::Reference => t.reference,
            Against::Truth => t.truth.unwrap_or_default(),
        };
        let rmse = match against {
            Against::Reference => rmse_reference,
            Against::Truth => rmse_truth.unwrap_or_default(),
        };
        let paper = TRIALS.iter().position(|t| *t == name).map(|i| Rmse {
            hy: Some(PAPER_TABLE1[0][i]),
            g: Some(PAPER_TABLE1[1][i]),
            acc: Some(PAPER_TABLE1[2][i]),
            gyro: None,
        });
        let floor: Vec<f64> = rows
            .iter()
            .filter_map(|(_, t)| t.constant_calibration_floor)
            .collect();
        let of = |f: fn(&SessionTrial) -> Option<f64>| {
            let v: Vec<f64> = rows.iter().filter_map(|(_, t)| f(t)).collect();
            mean_of(&v)
        };
        trials.push(TrialSummary {
            constant_calibration_floor: mean_of(&floor),
            acc_weight_mean: of(|t| t.acc_weight_mean),
            acc_weight_low_fraction: of(|t| t.acc_weight_low_fraction),
            per_subject: rows
                .iter()
                .map(|(s, t)| PerSubject {
                    subject: s.subject.clone(),
                    rmse: primary(t),
                })
                .collect(),
            name,
            rmse,
            rmse_reference,
            rmse_truth,
            paper,
        });
    }
    let per_trial: Vec<Rmse> = trials.iter().map(|t| t.rmse).collect();
    let paper_rows: Vec<Rmse> = (0..6)
        .map(|i| Rmse {
            hy: Some(PAPER_TABLE1[0][i]),
            g: Some(PAPER_TABLE1[1][i]),
            acc: Some(PAPER_TABLE1[2][i]),
            gyro: None,
        })
        .collect();
    Report {
        against,
        mean: combine(&per_trial, mean_of),
        sd: combine(&per_trial, sd_of),
        paper_mean: combine(&paper_rows, mean_of),
        paper_sd: combine(&paper_rows, sd_of),
        trials,
        sessions,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_fit_floor_is_zero_on_a_line_and_the_rms_of_the_rest_otherwise() {
        let mut f = LineFit::default();
        for i in 0..100 {
            let x = f64::from(i);
            f.add(x, 0.5 * x - 3.0);
        }
        assert!(f.rms_residual().expect("fit") < 1e-9);
        // A +-1 square wave on top of a line: the line absorbs nothing of it.
        let mut f = LineFit::default();
        for i in 0..1000 {
            let x = f64::from(i % 50);
            let sq = if (i / 7) % 2 == 0 { 1.0 } else { -1.0 };
            f.add(x, 2.0 * x + 1.0 + sq);
        }
        let r = f.rms_residual().expect("fit");
        assert!((r - 1.0).abs() < 0.05, "{r}");
        assert!(LineFit::default().rms_residual().is_none());
    }

    #[test]
    fn paper_table_mean_and_sd_reproduce_its_last_columns() {
        let rows: Vec<Rmse> = (0..6)
            .map(|i| Rmse {
                hy: Some(PAPER_TABLE1[0][i]),
                g: Some(PAPER_TABLE1[1][i]),
                acc: Some(PAPER_TABLE1[2][i]),
                gyro: None,
            })
            .collect();
        let m = combine(&rows, mean_of);
        let sd = combine(&rows, sd_of);
        // Table 1: mu 1.96 / 5.15 / 6.55, sigma 0.96 / 0.47 / 2.87 (sample sd).
        assert!((m.hy.expect("figure") - 1.96).abs() < 0.005);
        assert!((m.g.expect("figure") - 5.15).abs() < 0.005);
        assert!((m.acc.expect("figure") - 6.55).abs() < 0.005);
        assert!((sd.hy.expect("figure") - 0.96).abs() < 0.005);
        assert!((sd.g.expect("figure") - 0.47).abs() < 0.005);
        assert!((sd.acc.expect("figure") - 2.87).abs() < 0.01);
    }
}
