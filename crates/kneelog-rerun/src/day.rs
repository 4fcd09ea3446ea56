//! The day overview of a long session: hourly bar charts (steps, walking minutes), the
//! minutes per hour in each knee-flexion band as series, and the walking bouts and sit-stand
//! transitions on the session timeline; with the layout that shows them beside the angles.

use kneelog_fusion::day::{DaySummary, TransitionKind};
use rerun::blueprint::components::PanelState;
use rerun::blueprint::{
    BarChartView, Blueprint, BlueprintPanel, Horizontal, SelectionPanel, TextLogView, TimePanel,
    TimeSeriesView, Vertical,
};
use rerun::time::TimeInt;
use rerun::{
    AsComponents, BarChart, RecordingStream, Scalars, SeriesLines, SeriesPoints, TimeColumn,
    components::MarkerShape,
};

use crate::ViewError;
use crate::log::{TIMELINE_SESSION, paths};

/// Entity paths of the overview.
pub mod day_paths {
    /// Steps per hour (bar chart, static).
    pub const STEPS: &str = "day/steps_per_hour";
    /// Walking minutes per hour (bar chart, static).
    pub const WALKING: &str = "day/walking_min_per_hour";
    /// Minutes per hour in each flexion band (one series per band, at each hour's start).
    pub const BANDS: &str = "day/flexion_bands";
    /// 1 inside a walking bout, 0 outside.
    pub const BOUTS: &str = "day/timeline/walking";
    /// Sit-stand transitions as markers (1: standing up, 0: sitting down).
    pub const TRANSITIONS: &str = "day/timeline/transitions";
}

/// The summary the overview shows, with the log time its hours count from.
#[derive(Debug, Clone)]
pub struct DayOverview {
    /// Start of hour 0, log time ns.
    pub start_ns: u64,
    /// The figures.
    pub summary: DaySummary,
}

const BAND_NAMES: [&str; 4] = ["0-30", "30-60", "60-90", "gt90"];

fn session_column(ns: impl IntoIterator<Item = i64>) -> [TimeColumn; 1] {
    [TimeColumn::new_duration_nanos(TIMELINE_SESSION, ns)]
}

fn send(
    rec: &RecordingStream,
    path: &str,
    ns: Vec<i64>,
    values: Vec<f64>,
) -> Result<(), ViewError> {
    rec.send_columns(
        path,
        session_column(ns),
        Scalars::update_fields()
            .with_scalars(values)
            .columns_of_unit_batches()?,
    )?;
    Ok(())
}

fn static_of(rec: &RecordingStream, path: &str, a: &impl AsComponents) -> Result<(), ViewError> {
    rec.log_static(path, a)?;
    Ok(())
}

/// Logs the overview; `origin_ns` is the log time of session time 0. Returns the entities
/// written.
pub fn log_day(
    rec: &RecordingStream,
    day: &DayOverview,
    origin_ns: u64,
) -> Result<Vec<&'static str>, ViewError> {
    let s = &day.summary;
    let off = day.start_ns as i64 - origin_ns as i64;
    let at = |t_s: f64| off + (t_s * 1e9).round() as i64;
    let steps: Vec<f64> = s.hours.iter().map(|h| h.steps as f64).collect();
    let walking: Vec<f64> = s.hours.iter().map(|h| h.walking_s / 60.0).collect();
    static_of(rec, day_paths::STEPS, &BarChart::new(steps.as_slice()))?;
    static_of(rec, day_paths::WALKING, &BarChart::new(walking.as_slice()))?;
    let mut out = vec![day_paths::STEPS, day_paths::WALKING];
    if !s.hours.is_empty() {
        for (k, name) in BAND_NAMES.iter().enumerate() {
            let path = format!("{}/{name}", day_paths::BANDS);
            static_of(rec, &path, &SeriesLines::new().with_names([*name]))?;
            // Each hour's value at its start and just before the next: a step per hour.
            let mut ns = Vec::new();
            let mut v = Vec::new();
            for h in &s.hours {
                let t = h.hour as f64 * 3600.0;
                ns.extend([at(t), at(t + 3599.999)]);
                v.extend([h.band_s[k] / 60.0; 2]);
            }
            send(rec, &path, ns, v)?;
        }
        out.push(day_paths::BANDS);
    }
    let mut ns = vec![at(0.0)];
    let mut v = vec![0.0];
    for b in &s.bouts {
        ns.extend([at(b.start_s), at(b.start_s), at(b.end_s), at(b.end_s)]);
        v.extend([0.0, 1.0, 1.0, 0.0]);
    }
    static_of(
        rec,
        day_paths::BOUTS,
        &SeriesLines::new().with_names(["walking bout"]),
    )?;
    send(rec, day_paths::BOUTS, ns, v)?;
    out.push(day_paths::BOUTS);
    if !s.transitions.is_empty() {
        static_of(
            rec,
            day_paths::TRANSITIONS,
            &SeriesPoints::new()
                .with_names(["sit-stand transition (1 up, 0 down)"])
                .with_markers([MarkerShape::Diamond])
                .with_marker_sizes([4.0_f32]),
        )?;
        let ns = s.transitions.iter().map(|t| at(t.t_s)).collect();
        let v = s
            .transitions
            .iter()
            .map(|t| f64::from(u8::from(t.kind == TransitionKind::SitToStand)))
            .collect();
        send(rec, day_paths::TRANSITIONS, ns, v)?;
        out.push(day_paths::TRANSITIONS);
    }
    Ok(out)
}

/// The clinician layout for a day: the angles and the day timeline on top, the hourly bars
/// and bands below; `window` (session ns) becomes the time panel's selection.
pub fn day_blueprint(window: Option<(i64, i64)>) -> Blueprint {
    let top = Vertical::new([
        crate::blueprint::angles_view().into(),
        TimeSeriesView::new("Walking bouts (1 = walking) and sit-stand transitions")
            .with_origin("/day/timeline")
            .into(),
    ])
    .with_row_shares([2.0, 1.0]);
    let bottom = Horizontal::new([
        BarChartView::new("Steps per hour")
            .with_origin(format!("/{}", day_paths::STEPS))
            .into(),
        BarChartView::new("Walking minutes per hour")
            .with_origin(format!("/{}", day_paths::WALKING))
            .into(),
        TimeSeriesView::new("Minutes per hour in knee-flexion bands (deg)")
            .with_origin(format!("/{}", day_paths::BANDS))
            .into(),
        TextLogView::new("Events")
            .with_origin(format!("/{}", paths::EVENTS))
            .into(),
    ]);
    let root = Vertical::new([top.into(), bottom.into()]).with_row_shares([2.0, 1.2]);
    let mut time = TimePanel::new()
        .with_timeline(TIMELINE_SESSION)
        .with_state(PanelState::Collapsed);
    if let Some((a, b)) = window {
        time = time.with_time_selection(TimeInt::new_temporal(a)..=TimeInt::new_temporal(b));
    }
    Blueprint::new(root)
        .with_auto_views(false)
        .with_auto_layout(false)
        .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
        .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
        .with_time_panel(time)
}
