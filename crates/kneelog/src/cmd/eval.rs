//! `kneelog eval`: per-trial RMSE of the fused, goniometer-only and accelerometer-only angles
//! against the reference (and the truth, for simulated sessions), laid out like the paper's
//! Table 1.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use kneelog_mcap::{EventKind, Filter, SessionReader};
use kneelog_schema::prost::Message;
use kneelog_schema::{Alignment, GoniometerSample, KneeAngle};
use serde::Serialize;

use crate::topics_derived as derived;

/// Arguments of `kneelog eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Fused sessions (outputs of `kneelog fuse`), one per subject.
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Print one JSON object instead of the table (documented in docs/cli.md).
    #[arg(long)]
    pub json: bool,
    /// What the primary table compares against.
    #[arg(long, value_enum, default_value_t = Against::Reference)]
    pub against: Against,
}

/// The angle the estimates are compared with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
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
}

/// The trial name `kneelog eval` gives a session without `trial:` events (all of it).
pub const WHOLE_SESSION: &str = "whole_session";

/// Evaluates one fused session.
pub fn evaluate_session(path: &Path) -> anyhow::Result<SessionEval> {
    let reader =
        SessionReader::open(path).with_context(|| format!("opening {}", path.display()))?;
    super::warn_reader_notes(path, &reader);
    let subject = reader
        .metadata_record(kneelog_mcap::meta::SESSION)?
        .and_then(|m| m.get("subject").cloned())
        .unwrap_or_else(|| path.display().to_string());

    // Trial windows from /events.
    let mut windows: Vec<(String, u64, u64)> = Vec::new();
    let mut open: Vec<(String, u64)> = Vec::new();
    for e in kneelog_mcap::events(&reader)? {
        let Some(name) = e.label.strip_prefix("trial:") else {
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
        // A recording without an operator's trial marks (an import, a day of daily life):
        // the whole of it is the one trial, named so.
        let info = reader.info()?;
        if let (Some(s), Some(e)) = (info.start_ns, info.end_ns) {
            windows.push((WHOLE_SESSION.to_string(), s, e.saturating_add(1)));
        }
    }
    anyhow::ensure!(
        !windows.is_empty(),
        "{}: no trials marked in /events (begin/end `trial:<name>`) and no messages",
        path.display()
    );

    let has = |t: &str| reader.channels().iter().any(|c| c.topic == t);
    anyhow::ensure!(
        has(derived::THETA_HY),
        "{}: no {} channel: run `kneelog fuse` on it first",
        path.display(),
        derived::THETA_HY
    );

    #[derive(Default, Clone, Copy)]
    struct Acc {
        sum: [f64; 4],
        n: [u64; 4],
    }
    impl Acc {
        fn add(&mut self, i: usize, e: f64) {
            self.sum[i] += e * e;
            self.n[i] += 1;
        }
        fn rmse(&self) -> Rmse {
            let f = |i: usize| (self.n[i] > 0).then(|| (self.sum[i] / self.n[i] as f64).sqrt());
            Rmse {
                hy: f(0),
                g: f(1),
                acc: f(2),
                gyro: f(3),
            }
        }
    }
    let mut vs_ref = vec![Acc::default(); windows.len()];
    let mut vs_truth = vec![Acc::default(); windows.len()];
    let mut frames = vec![0u64; windows.len()];
    let mut acc_missing = vec![0u64; windows.len()];
    let mut floors = vec![LineFit::default(); windows.len()];
    let has_truth = has(kneelog_mcap::topics::TRUTH_KNEE_ANGLE);

    // One row per frame time: [hy, g, acc, r, truth, dR]. The fused columns come from
    // /fusion/frames, truth and dR from their own channels; all share the goniometer's
    // timestamps (frames are made on its clock), so they join on time.
    let mut flush = |t: u64, row: &[Option<f64>; 7]| {
        let Some(w) = windows.iter().position(|(_, s, e)| t >= *s && t < *e) else {
            return;
        };
        frames[w] += 1;
        if row[2].is_none() {
            acc_missing[w] += 1;
        }
        if let (Some(dr), Some(r)) = (row[5], row[3]) {
            floors[w].add(dr, r);
        }
        for (target, accs) in [(row[3], &mut vs_ref), (row[4], &mut vs_truth)] {
            if let Some(r) = target {
                for (i, v) in [row[0], row[1], row[2], row[6]].iter().enumerate() {
                    if let Some(v) = v {
                        accs[w].add(i, v - r);
                    }
                }
            }
        }
    };
    let mut fused = crate::frames::FrameRows::new(&reader, None, None)?;
    let mut next_fused = fused.next().transpose()?;
    let fused_cols = |r: &kneelog_schema::FusedRow| {
        use crate::frames::finite;
        [
            finite(r.theta_hy_deg),
            finite(r.theta_g_deg),
            finite(r.theta_acc_deg),
            finite(r.theta_r_deg),
            finite(r.theta_gyro_deg),
        ]
    };
    // Emits every fused frame before `t` alone, then returns the one at `t`, if any.
    let mut fused_until = |t: u64,
                           next_fused: &mut Option<kneelog_schema::FusedRow>,
                           flush: &mut dyn FnMut(u64, &[Option<f64>; 7])|
     -> anyhow::Result<Option<[Option<f64>; 5]>> {
        while let Some(r) = next_fused.filter(|r| r.t_ns <= t) {
            *next_fused = fused.next().transpose()?;
            let cols = fused_cols(&r);
            if r.t_ns == t {
                return Ok(Some(cols));
            }
            flush(
                r.t_ns,
                &[cols[0], cols[1], cols[2], cols[3], None, None, cols[4]],
            );
        }
        Ok(None)
    };
    let topics = vec![
        kneelog_mcap::topics::TRUTH_KNEE_ANGLE.to_string(),
        kneelog_mcap::topics::GONIOMETER.to_string(),
    ];
    let mut group_t: Option<u64> = None;
    let mut group: [Option<f64>; 2] = [None; 2];
    let mut close = |t: u64,
                     group: &[Option<f64>; 2],
                     next_fused: &mut Option<kneelog_schema::FusedRow>,
                     flush: &mut dyn FnMut(u64, &[Option<f64>; 7])|
     -> anyhow::Result<()> {
        let cols = fused_until(t, next_fused, flush)?.unwrap_or([None; 5]);
        flush(
            t,
            &[
                cols[0], cols[1], cols[2], cols[3], group[0], group[1], cols[4],
            ],
        );
        Ok(())
    };
    for m in reader.messages(&Filter {
        topics: Some(topics.clone()),
        ..Filter::default()
    })? {
        let m = m?;
        let value = if m.channel.topic == kneelog_mcap::topics::GONIOMETER {
            let g = GoniometerSample::decode(m.data.as_slice())
                .with_context(|| format!("decoding /goniometer at {} ns", m.log_time_ns))?;
            (1, Some(g.delta_r))
        } else {
            let a = KneeAngle::decode(m.data.as_slice())
                .with_context(|| format!("decoding {} at {} ns", m.channel.topic, m.log_time_ns))?;
            (0, a.valid.then_some(a.degrees))
        };
        if group_t != Some(m.log_time_ns) {
            if let Some(t) = group_t {
                close(t, &group, &mut next_fused, &mut flush)?;
            }
            group = [None; 2];
            group_t = Some(m.log_time_ns);
        }
        if let Some(v) = value.1.filter(|v| v.is_finite()) {
            group[value.0] = Some(v);
        }
    }
    if let Some(t) = group_t {
        close(t, &group, &mut next_fused, &mut flush)?;
    }
    fused_until(u64::MAX, &mut next_fused, &mut flush)?;

    let trials = windows
        .iter()
        .enumerate()
        .map(|(i, (name, _, _))| SessionTrial {
            name: name.clone(),
            reference: vs_ref[i].rmse(),
            truth: has_truth.then(|| vs_truth[i].rmse()),
            frames: frames[i],
            acc_missing: acc_missing[i],
            constant_calibration_floor: floors[i].rms_residual(),
        })
        .collect();

    let truth = reader.metadata_record(kneelog_mcap::meta::TRUTH)?;
    let true_rotation = |segment: &str| -> Option<nalgebra::Matrix3<f64>> {
        let m = truth.as_ref()?.get(&format!("{segment}_mount_rotation"))?;
        super::fuse::parse_matrix(m)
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

    let fusion = reader
        .metadata_record(kneelog_mcap::meta::FUSION)?
        .unwrap_or_default();
    let method = fusion.get(kneelog_mcap::meta::fusion::METHOD).cloned();
    let quality = fusion.get(kneelog_mcap::meta::fusion::QUALITY).cloned();
    let warnings = fusion
        .get(kneelog_mcap::meta::fusion::WARNINGS)
        .map(|w| w.lines().map(str::to_owned).collect())
        .unwrap_or_default();
    Ok(SessionEval {
        file: path.display().to_string(),
        subject,
        method,
        trials,
        alignment,
        alignment_residual_rms: residual,
        quality,
        warnings,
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
        trials.push(TrialSummary {
            constant_calibration_floor: mean_of(&floor),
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

fn cell(v: Option<f64>) -> String {
    v.map_or_else(|| "     -".to_string(), |x| format!("{x:6.2}"))
}

/// Renders the report as a Table 1 look-alike, ours beside the paper's.
pub fn render_table(r: &Report) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let target = match r.against {
        Against::Reference => "reference theta_r",
        Against::Truth => "simulator truth",
    };
    let mut methods: Vec<&str> = r
        .sessions
        .iter()
        .filter_map(|x| x.method.as_deref())
        .collect();
    methods.sort_unstable();
    methods.dedup();
    let _ = writeln!(
        s,
        "RMSE (deg) against the {target}, mean over {} session(s) (paper Eq. 29); fusion method: {}",
        r.sessions.len(),
        if methods.is_empty() {
            "unknown".to_string()
        } else {
            methods.join(", ")
        }
    );
    let _ = write!(s, "{:<18}", "");
    for t in &r.trials {
        let _ = write!(s, " {:>12}", t.name);
    }
    let _ = writeln!(s, " {:>8} {:>8}", "mean", "sd");
    type Pick = fn(&Rmse) -> Option<f64>;
    let rows: [(&str, Pick); 3] = [
        ("hy  (fused)", |x| x.hy),
        ("g   (goniometer)", |x| x.g),
        ("acc (accel.)", |x| x.acc),
    ];
    let has_gyro = r.trials.iter().any(|t| t.rmse.gyro.is_some());
    for (label, f) in rows {
        let _ = write!(s, "{label:<18}");
        for t in &r.trials {
            let _ = write!(s, " {:>12}", cell(f(&t.rmse)));
        }
        let _ = writeln!(s, " {:>8} {:>8}", cell(f(&r.mean)), cell(f(&r.sd)));
        let _ = write!(s, "{:<18}", "    paper");
        for t in &r.trials {
            let _ = write!(s, " {:>12}", cell(t.paper.as_ref().and_then(f)));
        }
        let _ = writeln!(
            s,
            " {:>8} {:>8}",
            cell(f(&r.paper_mean)),
            cell(f(&r.paper_sd))
        );
    }
    if has_gyro {
        // The IMU-only peer (no paper figures: the paper has no gyroscopes).
        let _ = write!(s, "{:<18}", "gyro (Seel 2014)");
        for t in &r.trials {
            let _ = write!(s, " {:>12}", cell(t.rmse.gyro));
        }
        let _ = writeln!(s, " {:>8} {:>8}", cell(r.mean.gyro), cell(r.sd.gyro));
    }
    let _ = write!(s, "{:<18}", "floor (const c)");
    for t in &r.trials {
        let _ = write!(s, " {:>12}", cell(t.constant_calibration_floor));
    }
    let _ = writeln!(
        s,
        "\n  (floor: best constant c1, c2 per trial against the reference, the limit of Eq. 3)"
    );
    // What fuse flagged comes first: the figures above rest on it.
    for sess in r.sessions.iter().filter(|x| x.quality.is_some()) {
        let _ = writeln!(
            s,
            "\nWarning: {} was fused with quality {}:",
            sess.subject,
            sess.quality.as_deref().unwrap_or_default()
        );
        for w in &sess.warnings {
            let _ = writeln!(s, "  - {w}");
        }
    }
    let _ = writeln!(
        s,
        "\nAlignment per session (deg; mis_S before -> after, Eq. 10-11):"
    );
    for sess in &r.sessions {
        let _ = write!(s, "  {:<6}", sess.subject);
        for a in &sess.alignment {
            let mis = match (a.mis_s_before, a.mis_s_after) {
                (Some(b), Some(af)) => format!("mis_S {b:.3} -> {af:.3}"),
                _ => "mis_S n/a".to_string(),
            };
            let _ = write!(
                s,
                "  {}: a {:7.2} b {:7.2} g {:7.2} {mis}",
                a.segment, a.alpha_deg, a.beta_deg, a.gamma_deg
            );
            if let (Some(t), Some(e)) = (a.truth_deg, a.truth_error_deg) {
                let _ = write!(
                    s,
                    " (truth a {:.2} b {:.2} g {:.2}; off by {e:.2})",
                    t[0], t[1], t[2]
                );
            }
        }
        if let Some(res) = sess.alignment_residual_rms {
            let _ = write!(s, "  residual {res:.3} m/s^2");
        }
        let _ = writeln!(s);
    }
    s
}

/// Runs `kneelog eval`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let sessions = args
        .files
        .iter()
        .map(|f| evaluate_session(f))
        .collect::<anyhow::Result<Vec<_>>>()?;
    if args.against == Against::Truth
        && sessions
            .iter()
            .any(|s| s.trials.iter().any(|t| t.truth.is_none()))
    {
        return Err(crate::exit::coded(
            crate::exit::MISSING_INPUT,
            "--against truth: a session has no /truth/knee_angle channel (only simulated sessions do)",
        ));
    }
    let report = summarise(sessions, args.against);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", render_table(&report));
    }
    Ok(ExitCode::SUCCESS)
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
