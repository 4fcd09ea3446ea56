//! Normalised gait cycles for the clinician layout: the strides of each walking trial are
//! found with [`kneelog_fusion::gait`] (as the report's gait pages do) and drawn as a 2D
//! plot per trial, 0-100 % of the gait cycle across, knee flexion up: every stride of the
//! fused angle faint, the fused mean +- SD, the goniometer-only and reference means, and
//! the normative corridor of Bovi et al. 2011 (mean +- 1 SD) behind them.
//!
//! A 2D view rather than a time series: a Rerun time series plots against the time panel's
//! one active timeline, so a cycle timeline would hide the session's plots.

use kneelog_fusion::gait::{
    self, AccSeries, BOVI2011_SOURCE, CYCLE_POINTS, Corridor, CycleStats, GaitParams,
    Series as GaitSeries,
};
use rerun::{Color, LineStrips2D, Points2D, RecordingStream};

use super::{LogSummary, colors};
use crate::ViewError;
use crate::session::{Series, SessionData};

/// Root entity of the gait plots (one child per walking trial).
pub const GAIT: &str = "gait";

/// Horizontal spacing of the per-trial panels, plot units (percent of the cycle).
const PANEL_DX: f64 = 135.0;
/// Vertical space around a panel's degree range: ticks below, title above, degrees.
const PANEL_MARGIN: f64 = 30.0;
/// Sessions without trials longer than this are not searched for strides as one bout.
const WHOLE_SESSION_LIMIT_NS: i64 = 10 * 60 * 1_000_000_000;

/// The gait cycles of one walking trial, ready to draw.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialCycles {
    /// Trial name (`walking_1`), or `session` for a session without trials.
    pub name: String,
    /// Each stride's fused curve, [`CYCLE_POINTS`] values.
    pub strides: Vec<Vec<f64>>,
    /// Mean +- SD of the fused angle theta_HY.
    pub fused: CycleStats,
    /// Mean of the goniometer-only angle theta_G, where every stride has it.
    pub goniometer: Option<CycleStats>,
    /// Mean of the reference theta_R, where every stride has it.
    pub reference: Option<CycleStats>,
}

/// True for trials whose strides are drawn (the report's rule: the name contains "walk").
pub fn is_walking(name: &str) -> bool {
    name.to_ascii_lowercase().contains("walk")
}

fn secs(s: &Series, from: i64, to: i64) -> (Vec<f64>, Vec<f64>) {
    let w = s.window(from, to);
    let keep: Vec<usize> = (0..w.len()).filter(|&i| w.values[i].is_finite()).collect();
    let w = w.select(&keep);
    (
        w.session_ns
            .iter()
            .map(|t| (t - from) as f64 * 1e-9)
            .collect(),
        w.values,
    )
}

/// The strides and mean curves of one window of a fused session; `None` without strides.
fn trial_cycles(data: &SessionData, name: &str, from: i64, to: i64) -> Option<TrialCycles> {
    let (t, hy) = secs(&data.theta_hy, from, to);
    let acc = data.shank_accel.window(from, to);
    let acc_t: Vec<f64> = acc
        .session_ns
        .iter()
        .map(|t| (t - from) as f64 * 1e-9)
        .collect();
    let acc_v: Vec<[f64; 3]> = (0..acc.len())
        .map(|i| {
            let r = acc.row(i);
            [r[0], r[1], r[2]]
        })
        .collect();
    let acc = AccSeries {
        t_s: &acc_t,
        v: &acc_v,
    };
    let others: Vec<(Vec<f64>, Vec<f64>)> = [&data.theta_g, &data.theta_r]
        .into_iter()
        .map(|s| secs(s, from, to))
        .collect();
    let present: Vec<usize> = (0..others.len())
        .filter(|&k| !others[k].0.is_empty())
        .collect();
    let series: Vec<GaitSeries> = present
        .iter()
        .map(|&k| GaitSeries {
            t_s: &others[k].0,
            v: &others[k].1,
        })
        .collect();
    let bout = gait::analyse_bout(
        GaitSeries { t_s: &t, v: &hy },
        (!acc_v.is_empty()).then_some(&acc),
        &series,
        &GaitParams::default(),
    );
    let fused = gait::cycle_stats(&bout.curves[0])?;
    let stats_of = |k: usize| {
        let i = present.iter().position(|&p| p == k)?;
        gait::cycle_stats(&bout.curves[i + 1])
    };
    Some(TrialCycles {
        name: name.to_owned(),
        strides: bout.curves[0].clone(),
        fused,
        goniometer: stats_of(0),
        reference: stats_of(1),
    })
}

/// The gait cycles of every walking trial of a fused session, in time order; a fused
/// session without trials (an import) is one bout when it is at most 10 minutes long.
pub fn cycles(data: &SessionData) -> Vec<TrialCycles> {
    if !data.is_fused() {
        return Vec::new();
    }
    let windows = data.windows();
    let trials: Vec<(String, i64, i64)> = windows
        .iter()
        .filter_map(|w| {
            let name = w.label.strip_prefix("trial:")?;
            is_walking(name).then(|| (name.to_owned(), w.start_ns, w.end_ns))
        })
        .collect();
    let any_trial = windows.iter().any(|w| w.label.starts_with("trial:"));
    let bouts = if !any_trial && data.duration_ns <= WHOLE_SESSION_LIMIT_NS {
        vec![("session".to_owned(), 0, data.duration_ns)]
    } else {
        trials
    };
    bouts
        .iter()
        .filter_map(|(n, a, b)| trial_cycles(data, n, *a, *b))
        .collect()
}

fn rgba(c: [u8; 3], a: u8) -> Color {
    Color::from_unmultiplied_rgba(c[0], c[1], c[2], a)
}

/// Where a panel sits in the view: x = `ox` + percent of the cycle, y = `oy` - degrees (2D
/// views point y down, so flexion is drawn up).
#[derive(Debug, Clone, Copy)]
struct Panel {
    ox: f64,
    oy: f64,
}

impl Panel {
    fn at(self, pct: f64, deg: f64) -> [f32; 2] {
        [(self.ox + pct) as f32, (self.oy - deg) as f32]
    }

    fn strip(self, curve: &[f64]) -> Vec<[f32; 2]> {
        curve
            .iter()
            .enumerate()
            .map(|(j, v)| self.at(j as f64, *v))
            .collect()
    }
}

fn plus(s: &CycleStats, k: f64) -> Vec<f64> {
    s.mean.iter().zip(&s.sd).map(|(m, d)| m + k * d).collect()
}

/// The vertical range of a panel, degrees: the data and the corridor, widened to tens.
fn y_range(t: &TrialCycles, corridor: &Corridor) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    let mut see = |v: f64| {
        if v.is_finite() {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    };
    for c in &t.strides {
        c.iter().copied().for_each(&mut see);
    }
    for (m, d) in corridor.mean.iter().zip(&corridor.sd) {
        see(m - d);
        see(m + d);
    }
    for s in [&t.goniometer, &t.reference].into_iter().flatten() {
        s.mean.iter().copied().for_each(&mut see);
    }
    ((lo / 10.0).floor() * 10.0, (hi / 10.0).ceil() * 10.0)
}

fn log_static<A: rerun::AsComponents>(
    rec: &RecordingStream,
    sum: &mut LogSummary,
    path: &str,
    a: &A,
) -> Result<(), ViewError> {
    rec.log_static(path, a)?;
    sum.add_static(path);
    Ok(())
}

/// The panel's frame, grid (every 10 % and 10 degrees) and tick labels.
fn log_axes(
    rec: &RecordingStream,
    sum: &mut LogSummary,
    root: &str,
    title: &str,
    p: Panel,
    (lo, hi): (f64, f64),
) -> Result<(), ViewError> {
    let mut grid = Vec::new();
    for k in 0..=10 {
        let x = 10.0 * k as f64;
        grid.push(vec![p.at(x, hi), p.at(x, lo)]);
    }
    let mut deg = lo;
    while deg <= hi + 1e-9 {
        grid.push(vec![p.at(0.0, deg), p.at(100.0, deg)]);
        deg += 10.0;
    }
    log_static(
        rec,
        sum,
        &format!("{root}/grid"),
        &LineStrips2D::new(grid)
            .with_colors([rgba([128, 128, 128], 70)])
            .with_radii([0.15_f32])
            .with_draw_order(0.0),
    )?;
    let mut pos = Vec::new();
    let mut labels = Vec::new();
    for k in (0..=10).step_by(2) {
        pos.push(p.at(10.0 * k as f64, lo - 4.0));
        labels.push(format!("{}%", 10 * k));
    }
    let mut deg = lo;
    while deg <= hi + 1e-9 {
        pos.push(p.at(-6.0, deg));
        labels.push(format!("{deg:.0}°"));
        deg += 10.0;
    }
    pos.push(p.at(50.0, hi + 6.0));
    labels.push(title.to_owned());
    log_static(
        rec,
        sum,
        &format!("{root}/ticks"),
        &Points2D::new(pos)
            .with_labels(labels)
            .with_show_labels(true)
            .with_radii([0.01_f32])
            .with_colors([rgba([200, 200, 200], 255)])
            .with_draw_order(1.0),
    )
}

/// Draws one trial's panel at `p`, `range` degrees tall.
fn log_trial(
    rec: &RecordingStream,
    sum: &mut LogSummary,
    t: &TrialCycles,
    corridor: &Corridor,
    p: Panel,
    range: (f64, f64),
) -> Result<(), ViewError> {
    let root = format!("{GAIT}/{}", super::entity_name(&t.name));
    let title = format!("{} · {} strides", t.name, t.fused.n);
    log_axes(rec, sum, &root, &title, p, range)?;
    // The corridor as a band: one vertical bar per percent, wide enough to touch.
    let band: Vec<Vec<[f32; 2]>> = (0..CYCLE_POINTS)
        .map(|j| {
            let (m, d) = (corridor.mean[j], corridor.sd[j]);
            vec![p.at(j as f64, m + d), p.at(j as f64, m - d)]
        })
        .collect();
    log_static(
        rec,
        sum,
        &format!("{root}/normative"),
        &LineStrips2D::new(band)
            .with_colors([rgba([150, 150, 150], 60)])
            .with_radii([0.5_f32])
            .with_draw_order(2.0),
    )?;
    log_static(
        rec,
        sum,
        &format!("{root}/normative_mean"),
        &LineStrips2D::new([p.strip(&corridor.mean)])
            .with_colors([rgba([170, 170, 170], 200)])
            .with_radii([0.35_f32])
            .with_draw_order(3.0),
    )?;
    log_static(
        rec,
        sum,
        &format!("{root}/fused/strides"),
        &LineStrips2D::new(t.strides.iter().map(|c| p.strip(c)))
            .with_colors([rgba(colors::FUSED, 60)])
            .with_radii([0.2_f32])
            .with_draw_order(4.0),
    )?;
    log_static(
        rec,
        sum,
        &format!("{root}/fused/sd"),
        &LineStrips2D::new([
            p.strip(&plus(&t.fused, 1.0)),
            p.strip(&plus(&t.fused, -1.0)),
        ])
        .with_colors([rgba(colors::FUSED, 150)])
        .with_radii([0.25_f32])
        .with_draw_order(5.0),
    )?;
    let means = [
        (
            "reference",
            &t.reference,
            colors::REFERENCE,
            "θ_R reference",
        ),
        (
            "goniometer",
            &t.goniometer,
            colors::GONIOMETER,
            "θ_G goniometer",
        ),
        ("fused", &Some(t.fused.clone()), colors::FUSED, "θ_HY fused"),
    ];
    for (k, (name, s, c, label)) in means.into_iter().enumerate() {
        let Some(s) = s else { continue };
        log_static(
            rec,
            sum,
            &format!("{root}/{name}/mean"),
            &LineStrips2D::new([p.strip(&s.mean)])
                .with_colors([rgba(c, 255)])
                .with_radii([0.6_f32])
                .with_labels([label])
                .with_show_labels(false)
                .with_draw_order(6.0 + k as f32),
        )?;
        // Legend entries stacked in the panel's top-left, where stance leaves room.
        let (_, hi) = range;
        log_static(
            rec,
            sum,
            &format!("{root}/{name}/legend"),
            &Points2D::new([p.at(20.0, hi - 4.0 - 6.0 * (2 - k) as f64)])
                .with_labels([label])
                .with_show_labels(true)
                .with_colors([rgba(c, 255)])
                .with_radii([1.0_f32])
                .with_draw_order(9.0),
        )?;
    }
    Ok(())
}

/// Logs the gait plots of `cycles` (static: the cycle has no session time).
pub fn log_gait(
    rec: &RecordingStream,
    cycles: &[TrialCycles],
    sum: &mut LogSummary,
) -> Result<(), ViewError> {
    if cycles.is_empty() {
        return Ok(());
    }
    let corridor = Corridor::bovi2011().map_err(ViewError::Internal)?;
    // Panels in a near-square grid, rows as tall as the widest degree range.
    let ranges: Vec<(f64, f64)> = cycles.iter().map(|t| y_range(t, &corridor)).collect();
    let height = ranges.iter().map(|r| r.1 - r.0).fold(0.0, f64::max) + 2.0 * PANEL_MARGIN;
    let columns = (cycles.len() as f64).sqrt().ceil().max(1.0) as usize;
    for (k, (t, r)) in cycles.iter().zip(ranges).enumerate() {
        let p = Panel {
            ox: (k % columns) as f64 * PANEL_DX,
            oy: (k / columns) as f64 * height + r.1 + PANEL_MARGIN,
        };
        log_trial(rec, sum, t, &corridor, p, r)?;
    }
    // The corridor's source, once, under the first column.
    let rows = cycles.len().div_ceil(columns) as f64;
    log_static(
        rec,
        sum,
        &format!("{GAIT}/normative_source"),
        &Points2D::new([[50.0_f32, (rows * height) as f32]])
            .with_labels([format!("grey band: normative, {BOVI2011_SOURCE}")])
            .with_show_labels(true)
            .with_radii([0.01_f32])
            .with_colors([rgba([170, 170, 170], 255)]),
    )?;
    Ok(())
}
