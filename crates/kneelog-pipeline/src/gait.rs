//! Gait cycles of the walking trials of a fused session (`kneelog eval --json` `gait`, the
//! report's gait pages): the series are read from the file and handed to
//! [`kneelog_fusion::gait`], which finds the strides on the fused angle theta_hy (refined by
//! the shank accelerometer's heel strikes) and normalises theta_hy, theta_g, theta_r and
//! the simulator's truth over the same strides.

use std::path::Path;

use kneelog_fusion::gait::{
    self, AccSeries, Characteristics, Corridor, CycleStats, GaitParams, Series, Variability,
};
use kneelog_mcap::{Filter, Sample, SessionReader, topics};
use kneelog_schema::prost::Message;
use kneelog_schema::{FusedFrames, KneeAngle};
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

/// The series of one trial window.
#[derive(Default)]
struct Window {
    name: String,
    start_ns: u64,
    end_ns: u64,
    t: Vec<f64>,
    hy: Vec<f64>,
    g: Vec<f64>,
    r: Vec<f64>,
    acc_t: Vec<f64>,
    acc: Vec<[f64; 3]>,
    truth_t: Vec<f64>,
    truth: Vec<f64>,
}

impl Window {
    fn secs(&self, t_ns: u64) -> f64 {
        (t_ns - self.start_ns) as f64 * 1e-9
    }
}

/// True for trials whose strides are counted (walking trials).
pub fn is_walking(name: &str) -> bool {
    name.to_ascii_lowercase().contains("walk")
}

/// Gait cycles of every walking trial of a fused session (every window when `whole`: a
/// session without trials is one bout); windows without strides are left out.
pub fn gait_session(
    path: &Path,
    windows: &[(String, u64, u64)],
    whole: bool,
) -> Result<Vec<GaitTrial>> {
    let reader =
        SessionReader::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut ws: Vec<Window> = windows
        .iter()
        .filter(|w| whole || is_walking(&w.0))
        .map(|(n, s, e)| Window {
            name: n.clone(),
            start_ns: *s,
            end_ns: *e,
            ..Window::default()
        })
        .collect();
    if ws.is_empty() {
        return Ok(Vec::new());
    }
    read_series(&reader, &mut ws)?;
    let corridor = Corridor::bovi2011().map_err(Error::msg)?;
    Ok(ws.iter().filter_map(|w| analyse(w, &corridor)).collect())
}

fn find(ws: &mut [Window], t: u64) -> Option<&mut Window> {
    ws.iter_mut().find(|w| t >= w.start_ns && t < w.end_ns)
}

fn read_series(reader: &SessionReader, ws: &mut [Window]) -> Result<()> {
    let want = [
        derived::FRAMES,
        topics::SHANK_ACCEL,
        topics::TRUTH_KNEE_ANGLE,
    ];
    for m in reader.messages(&Filter::topics(want))? {
        let m = m?;
        let topic = m.channel.topic.as_str();
        let t_log = m.log_time_ns;
        let ctx = || format!("decoding {topic} at {t_log} ns");
        if topic == derived::FRAMES {
            let block = FusedFrames::decode(m.data.as_slice()).with_context(ctx)?;
            let rows = block
                .rows()
                .map_err(|e| Error::msg(format!("{topic} at {t_log} ns: {e}")))?;
            for r in rows {
                let Some(w) = find(ws, r.t_ns) else { continue };
                if !r.theta_hy_deg.is_finite() {
                    continue;
                }
                w.t.push(w.secs(r.t_ns));
                w.hy.push(r.theta_hy_deg);
                w.g.push(r.theta_g_deg);
                w.r.push(r.theta_r_deg);
            }
        } else if topic == topics::TRUTH_KNEE_ANGLE {
            let a = KneeAngle::decode(m.data.as_slice()).with_context(ctx)?;
            if let Some(w) = find(ws, t_log)
                && a.valid
                && a.degrees.is_finite()
            {
                w.truth_t.push(w.secs(t_log));
                w.truth.push(a.degrees);
            }
        } else if let Some(Sample::Accel { t_ns, v, .. }) =
            kneelog_mcap::decode_sample(&m).with_context(ctx)?
            && let Some(w) = find(ws, t_ns)
            && v.iter().all(|x| x.is_finite())
        {
            w.acc_t.push(w.secs(t_ns));
            w.acc.push(v);
        }
    }
    for w in ws.iter_mut() {
        // Blocks and channels interleave by log time; the analysis needs time order.
        sort_by_time(&mut w.t, &mut [&mut w.hy, &mut w.g, &mut w.r]);
        sort_by_time(&mut w.truth_t, &mut [&mut w.truth]);
        let mut idx: Vec<usize> = (0..w.acc_t.len()).collect();
        idx.sort_by(|a, b| w.acc_t[*a].total_cmp(&w.acc_t[*b]));
        w.acc = idx.iter().map(|&i| w.acc[i]).collect();
        w.acc_t = idx.iter().map(|&i| w.acc_t[i]).collect();
    }
    Ok(())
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

fn analyse(w: &Window, corridor: &Corridor) -> Option<GaitTrial> {
    let p = GaitParams::default();
    let hy = Series {
        t_s: &w.t,
        v: &w.hy,
    };
    let acc = AccSeries {
        t_s: &w.acc_t,
        v: &w.acc,
    };
    let acc = (!w.acc.is_empty()).then_some(&acc);
    let has = |v: &[f64]| v.iter().any(|x| x.is_finite());
    // A series that is absent from the file is not compared; one with holes drops strides.
    let mut others: Vec<(usize, Series)> = Vec::new();
    for (k, v) in [(1, &w.g), (2, &w.r)] {
        if has(v) {
            others.push((k, Series { t_s: &w.t, v }));
        }
    }
    if !w.truth.is_empty() {
        others.push((
            3,
            Series {
                t_s: &w.truth_t,
                v: &w.truth,
            },
        ));
    }
    let series: Vec<Series> = others.iter().map(|o| o.1).collect();
    let bout = gait::analyse_bout(hy, acc, &series, &p);
    if bout.strides.is_empty() {
        return None;
    }
    let curve_of = |k: usize| {
        let i = others.iter().position(|o| o.0 == k)?;
        Curve::of(&bout.curves[i + 1])
    };
    let fused = Curve::of(&bout.curves[0])?;
    let reference = curve_of(2);
    let n = bout.strides.len() as f64;
    let ns = |s: f64| w.start_ns + (s * 1e9).round() as u64;
    Some(GaitTrial {
        name: w.name.clone(),
        strides: bout.strides.len(),
        stride_contacts_ns: bout
            .strides
            .iter()
            .map(|s| (ns(s.ic_s), ns(s.next_ic_s)))
            .collect(),
        contacts_from_accelerometer_percent: 100.0
            * bout.strides.iter().filter(|s| s.ic_from_acc).count() as f64
            / n,
        stride_s: bout.strides.iter().map(|s| s.duration_s()).sum::<f64>() / n,
        stance_percent: bout.strides.iter().map(|s| s.stance_percent()).sum::<f64>() / n,
        variability: gait::variability(&bout.strides, &bout.curves[0])?,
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
