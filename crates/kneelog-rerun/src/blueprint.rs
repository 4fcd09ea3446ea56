//! The two viewer layouts, built with the Rust blueprint API of rerun 0.36.3.

use rerun::blueprint::components::{PanelState, PlayState};
use rerun::blueprint::{
    Blueprint, BlueprintPanel, Horizontal, SelectionPanel, Spatial2DView, Spatial3DView,
    TextLogView, TimePanel, TimeSeriesView, Vertical,
};
use rerun::time::TimeInt;

use crate::log::{TIMELINE_SESSION, paths};

/// Which layout the viewer opens with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Layout {
    /// 3D leg and the knee angles large; raw sensors, calibration and events below.
    #[default]
    Clinician,
    /// Sensor frames, innovation, misalignment and the calibration windows.
    Alignment,
}

impl std::str::FromStr for Layout {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "clinician" => Ok(Self::Clinician),
            "alignment" => Ok(Self::Alignment),
            other => Err(format!(
                "unknown layout `{other}` (expected `clinician` or `alignment`)"
            )),
        }
    }
}

impl Layout {
    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Clinician => "clinician",
            Self::Alignment => "alignment",
        }
    }
}

fn below(path: &str) -> String {
    format!("/{path}/**")
}

fn exact(path: &str) -> String {
    format!("/{path}")
}

fn leg_view(name: &str) -> Spatial3DView {
    Spatial3DView::new(name).with_origin(exact(paths::WORLD))
}

/// The blueprint of `layout`; `window` (session ns) becomes the time panel's selection.
pub fn blueprint(layout: Layout, window: Option<(i64, i64)>) -> Blueprint {
    blueprint_with_gait(layout, window, false)
}

/// [`blueprint`], with the gait-cycle plot in the clinician layout when `gait` (the session
/// has strides: see [`crate::gait::cycles`]).
pub fn blueprint_with_gait(layout: Layout, window: Option<(i64, i64)>, gait: bool) -> Blueprint {
    let root = match layout {
        Layout::Clinician => rerun::blueprint::ContainerLike::from(clinician(gait)),
        Layout::Alignment => alignment().into(),
    };
    let mut time = TimePanel::new()
        .with_timeline(TIMELINE_SESSION)
        // Collapsed: the plots get the room, the play bar stays. Following opens a saved
        // file at its end, where the leg is in motion rather than standing.
        .with_state(PanelState::Collapsed)
        .with_play_state(PlayState::Following);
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

/// The knee-angle plot both the clinician and the day layouts open with.
pub(crate) fn angles_view() -> TimeSeriesView {
    TimeSeriesView::new("Knee flexion (deg): fused, goniometer, accelerometers, reference")
        .with_origin("/angles")
        .with_contents([below("angles")])
}

fn gait_view() -> Spatial2DView {
    Spatial2DView::new(
        "Gait cycles (0-100 %): fused strides, mean ± SD, goniometer, reference; grey: Bovi 2011",
    )
    .with_origin(exact(crate::gait::GAIT))
    .with_contents([below(crate::gait::GAIT)])
}

fn clinician(gait: bool) -> Vertical {
    let mut columns: Vec<rerun::blueprint::ContainerLike> = vec![
        leg_view("Leg (blue shank: fused angle; grey: reference)")
            .with_contents([below(paths::WORLD)])
            .into(),
        Vertical::new([
            angles_view().into(),
            TimeSeriesView::new("Goniometer ΔR (Ω)")
                .with_origin("/raw/goniometer")
                .into(),
        ])
        .with_row_shares([3.0, 1.0])
        .into(),
    ];
    let mut shares: Vec<f32> = vec![2.0, 3.0];
    if gait {
        columns.push(gait_view().into());
        shares = vec![1.6, 2.6, 2.2];
    }
    let top = Horizontal::new(columns).with_column_shares(shares);
    let bottom = Horizontal::new([
        TimeSeriesView::new("Accelerations (m/s², sensor frames)")
            .with_origin("/raw")
            .with_contents([below("raw/thigh"), below("raw/shank")])
            .into(),
        TimeSeriesView::new("Calibration c1 (deg/Ω), c2 (deg)")
            .with_origin("/calibration")
            .into(),
        TextLogView::new("Events and trials")
            .with_origin(exact(paths::EVENTS))
            .into(),
    ])
    .with_column_shares([2.0, 1.5, 1.5]);
    Vertical::new([top.into(), bottom.into()]).with_row_shares([3.0, 1.2])
}

fn alignment() -> Horizontal {
    let frames = Vertical::new([
        leg_view("Sensor frames: thick axes = segment (after alignment), thin = sensor (before)")
            .with_contents([below(paths::WORLD)])
            .into(),
        Horizontal::new([
            Spatial3DView::new("Thigh accelerometer: gold = measured a, long axes = segment")
                .with_origin(exact(paths::THIGH_ACCEL))
                .into(),
            Spatial3DView::new("Shank accelerometer: gold = measured a, long axes = segment")
                .with_origin(exact(paths::SHANK_ACCEL))
                .into(),
        ])
        .into(),
    ])
    .with_row_shares([1.6, 1.0]);
    let plots = Vertical::new([
        TimeSeriesView::new("Innovation ζ (m/s²) and |‖η2‖−‖η1‖|")
            .with_origin("/innovation")
            .with_contents([exact(paths::ZETA), exact(paths::NORM_DIFFERENCE)])
            .into(),
        TimeSeriesView::new("NIS (χ², 2 dof) with gated updates ✕")
            .with_origin("/innovation")
            .with_contents([exact(paths::NIS), exact(paths::GATED)])
            .into(),
        TimeSeriesView::new("Accelerometer weight (0..1: trust in the correction)")
            .with_origin("/innovation")
            .with_contents([exact(paths::ACC_WEIGHT)])
            .into(),
        // Two views: the RMS (~0.005) would lie flat on an axis scaled for the tilt in degrees.
        TimeSeriesView::new("Misalignment (RMS z / g)")
            .with_origin("/misalignment")
            .with_contents([exact(paths::MISALIGNMENT)])
            .into(),
        TimeSeriesView::new("Misalignment tilt off the knee axis (deg)")
            .with_origin("/misalignment")
            .with_contents([exact(paths::MISALIGNMENT_TILT)])
            .into(),
        TimeSeriesView::new("Calibration windows (1 = inside)")
            .with_origin(exact(paths::WINDOWS))
            .into(),
        TimeSeriesView::new("Calibration c1 (deg/Ω), c2 (deg)")
            .with_origin("/calibration")
            .into(),
        TextLogView::new("Events")
            .with_origin(exact(paths::EVENTS))
            .into(),
    ]);
    Horizontal::new([frames.into(), plots.into()]).with_column_shares([1.0, 1.3])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_parse() {
        assert_eq!("clinician".parse::<Layout>(), Ok(Layout::Clinician));
        assert_eq!("alignment".parse::<Layout>(), Ok(Layout::Alignment));
        assert!("Clinician".parse::<Layout>().is_err());
        assert_eq!(Layout::default(), Layout::Clinician);
        for l in [Layout::Clinician, Layout::Alignment] {
            assert_eq!(l.name().parse::<Layout>(), Ok(l));
        }
    }
}
