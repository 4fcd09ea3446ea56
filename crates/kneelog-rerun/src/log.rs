//! Sends a [`SessionData`] to a Rerun recording stream, columnar (`send_columns`), with the
//! entity tree of docs/viewer.md.

pub mod gait;

use kneelog_mcap::labels;
use std::collections::BTreeMap;

use glam::{DMat3, DQuat, DVec3, Vec3};
use rerun::{
    Arrows3D, Boxes3D, Capsules3D, Color, LineStrips3D, Points3D, RecordingStream, Scalars,
    SeriesLines, SeriesPoints, TextLog, TimeColumn, Transform3D, TransformAxes3D, ViewCoordinates,
    components::MarkerShape,
};

use crate::ViewError;
use crate::model;
use crate::session::{AlignmentInfo, EventKind, Series, SessionData, innovation_col as ic};

/// Timeline of session (MCAP log) time, a duration from the first message.
pub const TIMELINE_SESSION: &str = "session";
/// Timeline of the sensors' own timestamps.
pub const TIMELINE_SENSOR: &str = "sensor";

/// Entity paths, so the blueprint, the tests and the docs agree.
pub mod paths {
    /// 3D space root (z up).
    pub const WORLD: &str = "world";
    /// Gravity arrow.
    pub const GRAVITY: &str = "world/gravity";
    /// The world's x, y, z axes, labelled.
    pub const WORLD_AXES: &str = "world/axes";
    /// Floor grid.
    pub const FLOOR: &str = "world/floor";
    /// Thigh segment frame (origin at the hip); its transform places the leg.
    pub const THIGH: &str = "world/leg/thigh";
    /// Thigh capsule.
    pub const THIGH_BODY: &str = "world/leg/thigh/body";
    /// Knee flexion axis arrow.
    pub const KNEE_AXIS: &str = "world/leg/thigh/knee_axis";
    /// The knee axis's name, at its tip.
    pub const KNEE_AXIS_LABEL: &str = "world/leg/thigh/knee_axis/label";
    /// Shank segment frame (origin at the knee), rotated by theta_hy.
    pub const SHANK: &str = "world/leg/thigh/shank";
    /// Shank capsule.
    pub const SHANK_BODY: &str = "world/leg/thigh/shank/body";
    /// The shank's name, down the shank (at the knee it sat under the knee axis's).
    pub const SHANK_LABEL: &str = "world/leg/thigh/shank/label";
    /// Faint shank at the reference angle.
    pub const SHANK_REFERENCE: &str = "world/leg/thigh/shank_reference";
    /// Its capsule.
    pub const SHANK_REFERENCE_BODY: &str = "world/leg/thigh/shank_reference/body";
    /// Its name, further down than the fused shank's, so that the two do not overlap.
    pub const SHANK_REFERENCE_LABEL: &str = "world/leg/thigh/shank_reference/label";
    /// Thigh accelerometer mount point (axes = segment frame, i.e. after alignment).
    pub const THIGH_ACCEL: &str = "world/leg/thigh/thigh_accel";
    /// Thigh accelerometer's own frame (before alignment).
    pub const THIGH_ACCEL_SENSOR: &str = "world/leg/thigh/thigh_accel/sensor_frame";
    /// Its measured specific force.
    pub const THIGH_ACCEL_VECTOR: &str = "world/leg/thigh/thigh_accel/sensor_frame/measured";
    /// Shank accelerometer mount point.
    pub const SHANK_ACCEL: &str = "world/leg/thigh/shank/shank_accel";
    /// Shank accelerometer's own frame.
    pub const SHANK_ACCEL_SENSOR: &str = "world/leg/thigh/shank/shank_accel/sensor_frame";
    /// Its measured specific force.
    pub const SHANK_ACCEL_VECTOR: &str = "world/leg/thigh/shank/shank_accel/sensor_frame/measured";
    /// Fused knee angle theta_HY.
    pub const ANGLE_FUSED: &str = "angles/fused";
    /// Goniometer knee angle theta_G.
    pub const ANGLE_GONIOMETER: &str = "angles/goniometer";
    /// Accelerometer knee angle theta_ACC.
    pub const ANGLE_ACCEL: &str = "angles/accelerometers";
    /// Reference knee angle theta_R.
    pub const ANGLE_REFERENCE: &str = "angles/reference";
    /// Event markers (shown in the angle view).
    pub const MARKERS: &str = "angles/events";
    /// Calibration c1.
    pub const C1: &str = "calibration/c1";
    /// Calibration c2.
    pub const C2: &str = "calibration/c2";
    /// Innovation x and y.
    pub const ZETA: &str = "innovation/zeta";
    /// Normalised innovation squared.
    pub const NIS: &str = "innovation/nis";
    /// Gated (skipped) updates, as markers at their NIS.
    pub const GATED: &str = "innovation/gated";
    /// | ||eta2|| - ||eta1|| |.
    pub const NORM_DIFFERENCE: &str = "innovation/norm_difference";
    /// Weight (0..1) of the accelerometer correction.
    pub const ACC_WEIGHT: &str = "innovation/acc_weight";
    /// Misalignment health figure.
    pub const MISALIGNMENT: &str = "misalignment/value";
    /// Misalignment tilt, degrees.
    pub const MISALIGNMENT_TILT: &str = "misalignment/tilt_deg";
    /// Goniometer delta R.
    pub const DELTA_R: &str = "raw/goniometer/delta_r";
    /// Thigh acceleration x, y, z.
    pub const RAW_THIGH_ACCEL: &str = "raw/thigh/accel";
    /// Shank acceleration x, y, z.
    pub const RAW_SHANK_ACCEL: &str = "raw/shank/accel";
    /// Labelled windows as 0/1 steps (`windows/<label>`).
    pub const WINDOWS: &str = "windows";
    /// Events as a text log.
    pub const EVENTS: &str = "events";
}

/// Stable colours (RGB) of the four angles, shared by the plots and the 3D model.
pub mod colors {
    /// Fused theta_HY: blue.
    pub const FUSED: [u8; 3] = [30, 144, 255];
    /// Goniometer theta_G: orange.
    pub const GONIOMETER: [u8; 3] = [255, 140, 0];
    /// Accelerometers theta_ACC: green.
    pub const ACCEL: [u8; 3] = [50, 205, 50];
    /// Reference theta_R: light grey.
    pub const REFERENCE: [u8; 3] = [220, 220, 220];
    /// Thigh segment.
    pub const THIGH: [u8; 3] = [205, 170, 125];
    /// Gravity.
    pub const GRAVITY: [u8; 3] = [200, 60, 200];
    /// Gated updates and warnings.
    pub const WARN: [u8; 3] = [230, 40, 40];
    /// The x, y and z columns of the thigh accelerometer: saturated red, green, blue.
    pub const XYZ: [[u8; 3]; 3] = [[230, 60, 60], [60, 200, 60], [70, 110, 255]];
    /// The x, y and z columns of the shank accelerometer: pale pink, mint and sky, so the two
    /// sensors differ in lightness while each axis keeps its hue.
    pub const XYZ_SHANK: [[u8; 3]; 3] = [[255, 175, 200], [170, 255, 190], [170, 225, 255]];
    /// Event markers on the angle plot.
    pub const EVENTS: [u8; 3] = [255, 255, 255];
    /// Calibration and trial windows (0/1 steps), one colour per label in turn.
    pub const WINDOWS: [[u8; 3]; 6] = [
        [120, 200, 255],
        [255, 190, 80],
        [180, 130, 255],
        [90, 220, 160],
        [255, 120, 160],
        [220, 220, 90],
    ];
    /// The first window colour (the live view's windows).
    pub const WINDOW: [u8; 3] = WINDOWS[0];
    /// The measured acceleration arrows of the 3D model.
    pub const ACCEL_VECTOR: [u8; 3] = [255, 215, 0];
}

/// Legend names and colours of the scalar series, one name and colour per column; the file
/// view and the live view both take them from here.
pub mod series {
    use super::{colors, paths};

    /// The legend of one scalar entity.
    #[derive(Debug, Clone, Copy)]
    pub struct Style {
        /// One name per column.
        pub names: &'static [&'static str],
        /// One colour (RGB) per column.
        pub colors: &'static [[u8; 3]],
    }

    /// Legend name of the event markers.
    pub const EVENTS_NAME: &str = "events";

    /// The legend of the scalar entity at `path`; `None` for other entities.
    pub fn style(path: &str) -> Option<Style> {
        let (names, colors): (&'static [&'static str], &'static [[u8; 3]]) = match path {
            paths::ANGLE_FUSED => (&["θ_HY fused"], &[colors::FUSED]),
            paths::ANGLE_GONIOMETER => (&["θ_G goniometer"], &[colors::GONIOMETER]),
            paths::ANGLE_ACCEL => (&["θ_ACC accelerometers"], &[colors::ACCEL]),
            paths::ANGLE_REFERENCE => (&["θ_R reference"], &[colors::REFERENCE]),
            paths::C1 => (&["c1 (deg/Ω)"], &[[0, 200, 200]]),
            paths::C2 => (&["c2 (deg)"], &[[200, 200, 0]]),
            paths::ZETA => (
                &["ζ x (m/s²)", "ζ y (m/s²)"],
                &[[255, 99, 71], [135, 206, 250]],
            ),
            paths::NIS => (&["NIS"], &[[186, 85, 211]]),
            paths::ACC_WEIGHT => (&["accelerometer weight (0..1)"], &[[46, 139, 87]]),
            paths::NORM_DIFFERENCE => (&["| ‖η2‖ − ‖η1‖ | (m/s²)"], &[[160, 160, 160]]),
            paths::MISALIGNMENT => (&["misalignment (RMS z / g)"], &[[255, 165, 0]]),
            paths::MISALIGNMENT_TILT => (&["tilt off knee axis (deg)"], &[[255, 105, 180]]),
            paths::DELTA_R => (&["ΔR (Ω)"], &[colors::GONIOMETER]),
            paths::RAW_THIGH_ACCEL => (&["thigh x", "thigh y", "thigh z"], &colors::XYZ),
            paths::RAW_SHANK_ACCEL => (&["shank x", "shank y", "shank z"], &colors::XYZ_SHANK),
            _ => return None,
        };
        Some(Style { names, colors })
    }

    /// Line width of the scalar entity at `path`, points: the fused angle (the clinical
    /// output) widest, the reference thin so that it never covers the fused line.
    pub fn width(path: &str) -> f32 {
        match path {
            paths::ANGLE_FUSED => 3.0,
            paths::ANGLE_REFERENCE => 1.25,
            _ => 2.0,
        }
    }
}

/// How much to send.
#[derive(Debug, Clone)]
pub struct LogOptions {
    /// Session-time window shown at full rate (`--trial`, `--from/--to`); `None` for all.
    pub window: Option<(i64, i64)>,
    /// Sessions longer than this are decimated outside `window`.
    pub full_rate_limit_ns: i64,
    /// Number of overview bins across the session when decimating.
    pub overview_bins: i64,
    /// Pose rate of the 3D model outside `window` when decimating, Hz.
    pub overview_pose_hz: f64,
    /// Most poses per entity outside `window` when decimating (a lower rate on long sessions).
    pub max_overview_poses: i64,
    /// Scale of the accelerometer arrows, m per m/s^2 (1 g is 0.08 m at the default, a little
    /// shorter than the 0.1 m segment axes); arrows are at most [`ARROW_MAX_M`] long.
    pub arrow_scale: f64,
}

/// Where the fused and the reference shank are named, as fractions of the shank length
/// from the knee: well below the knee axis's name (0.13 m left of the knee) and apart from
/// each other when the two angles agree.
pub const SHANK_LABEL_AT: [f64; 2] = [0.45, 0.75];

/// Longest accelerometer arrow drawn, m (1.5 g at the default scale): impacts reach 6 g, and
/// an arrow that long would leave the close-up views. Longer arrows keep their direction.
pub const ARROW_MAX_M: f64 = 0.12;

/// `v` scaled by `k`, shortened to [`ARROW_MAX_M`] if longer.
pub fn arrow(v: DVec3, k: f64) -> DVec3 {
    let a = v * k;
    let len = a.length();
    if len > ARROW_MAX_M {
        a * (ARROW_MAX_M / len)
    } else {
        a
    }
}

impl Default for LogOptions {
    fn default() -> Self {
        Self {
            window: None,
            full_rate_limit_ns: 10 * 60 * 1_000_000_000,
            overview_bins: 4000,
            overview_pose_hz: 10.0,
            max_overview_poses: 100_000,
            arrow_scale: 0.008,
        }
    }
}

/// What was sent: temporal rows per entity path, and the entities logged static.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LogSummary {
    /// Temporal rows sent per entity path.
    pub rows: BTreeMap<String, usize>,
    /// Entities with static data (scene geometry, legends, fixed transforms).
    pub static_entities: std::collections::BTreeSet<String>,
    /// True when series were min/max-decimated outside the full-rate window.
    pub decimated: bool,
    /// The full-rate window, session ns.
    pub window: Option<(i64, i64)>,
    /// Total temporal rows sent.
    pub total_rows: usize,
}

impl LogSummary {
    fn add(&mut self, path: &str, rows: usize) {
        *self.rows.entry(path.to_owned()).or_insert(0) += rows;
        self.total_rows += rows;
    }

    pub(crate) fn add_static(&mut self, path: &str) {
        self.static_entities.insert(path.to_owned());
    }
}

fn color(c: [u8; 3]) -> Color {
    Color::from_rgb(c[0], c[1], c[2])
}

fn faint(c: [u8; 3], alpha: u8) -> Color {
    Color::from_unmultiplied_rgba(c[0], c[1], c[2], alpha)
}

fn v3(v: DVec3) -> Vec3 {
    v.as_vec3()
}

fn times(s: &Series) -> [TimeColumn; 2] {
    [
        TimeColumn::new_duration_nanos(TIMELINE_SESSION, s.session_ns.iter().copied()),
        TimeColumn::new_duration_nanos(TIMELINE_SENSOR, s.sensor_ns.iter().copied()),
    ]
}

/// Sends columns `cols` of `s` as one Scalars entity (one row per sample, `cols.len()`
/// scalars per row), with its legend names and colours logged once, static.
fn send_scalars(
    rec: &RecordingStream,
    sum: &mut LogSummary,
    path: &str,
    s: &Series,
    cols: &[usize],
    names: &[&str],
    colors: &[[u8; 3]],
) -> Result<(), ViewError> {
    if s.is_empty() {
        return Ok(());
    }
    sum.add_static(path);
    rec.log_static(
        path,
        &SeriesLines::new()
            .with_names(names.iter().map(|n| n.to_string()))
            .with_colors(colors.iter().map(|c| color(*c)))
            .with_widths(std::iter::repeat_n(series::width(path), names.len())),
    )?;
    let mut flat = Vec::with_capacity(s.len() * cols.len());
    for i in 0..s.len() {
        let row = s.row(i);
        flat.extend(cols.iter().map(|&c| row[c]));
    }
    rec.send_columns(
        path,
        times(s),
        Scalars::update_fields()
            .with_scalars(flat)
            .columns(std::iter::repeat_n(cols.len(), s.len()))?,
    )?;
    sum.add(path, s.len());
    Ok(())
}

/// Sends a per-row rotation (and constant translation) of a child frame.
fn send_poses(
    rec: &RecordingStream,
    sum: &mut LogSummary,
    path: &str,
    s: &Series,
    translation: DVec3,
    quats: &[DQuat],
) -> Result<(), ViewError> {
    if s.is_empty() {
        return Ok(());
    }
    let q: Vec<rerun::Quaternion> = quats
        .iter()
        .map(|q| rerun::Quaternion::from_xyzw(q.as_quat().to_array()))
        .collect();
    rec.send_columns(
        path,
        times(s),
        Transform3D::update_fields()
            .with_many_translation(std::iter::repeat_n(v3(translation), s.len()))
            .with_many_quaternion(q)
            .columns_of_unit_batches()?,
    )?;
    sum.add(path, s.len());
    Ok(())
}

/// The series as the viewer gets them: full rate, or decimated outside the window.
struct Reducer {
    decimate: bool,
    bin_ns: i64,
    pose_step_ns: i64,
    keep: Option<(i64, i64)>,
}

/// The min/max bin width and the pose step of a session of `duration_ns` when it is
/// decimated (`None`: sent at full rate). Poses are at most `max_overview_poses` per entity,
/// so a day costs what a few hours do.
pub(crate) fn overview_steps(duration_ns: i64, opts: &LogOptions) -> Option<(i64, i64)> {
    if duration_ns <= opts.full_rate_limit_ns {
        return None;
    }
    let bin_ns = (duration_ns / opts.overview_bins.max(1)).max(1);
    let pose_ns = (1e9 / opts.overview_pose_hz.max(0.01)) as i64;
    Some((
        bin_ns,
        pose_ns.max(duration_ns / opts.max_overview_poses.max(1)),
    ))
}

impl Reducer {
    fn new(data: &SessionData, opts: &LogOptions) -> Self {
        let steps = overview_steps(data.duration_ns, opts);
        Self {
            decimate: steps.is_some(),
            bin_ns: steps.map_or(1, |s| s.0),
            pose_step_ns: steps.map_or(1, |s| s.1),
            keep: opts.window,
        }
    }

    fn series(&self, s: &Series) -> Series {
        if self.decimate {
            s.decimate_minmax(self.bin_ns, self.keep)
        } else {
            s.clone()
        }
    }

    fn poses(&self, s: &Series) -> Series {
        if self.decimate {
            s.subsample(self.pose_step_ns, self.keep)
        } else {
            s.clone()
        }
    }
}

/// Logs the whole session. The blueprint is sent separately (see [`crate::blueprint`]).
pub fn log_session(
    rec: &RecordingStream,
    data: &SessionData,
    opts: &LogOptions,
) -> Result<LogSummary, ViewError> {
    data.validate()?;
    if let Some((a, b)) = opts.window
        && a > b
    {
        return Err(ViewError::BadWindow(format!(
            "the window starts ({:.3} s) after it ends ({:.3} s)",
            a as f64 * 1e-9,
            b as f64 * 1e-9
        )));
    }
    let red = Reducer::new(data, opts);
    let mut sum = LogSummary {
        decimated: red.decimate,
        window: opts.window,
        ..LogSummary::default()
    };
    log_static_scene(rec, data, &mut sum)?;
    log_model(rec, data, opts, &red, &mut sum)?;
    log_time_series(rec, data, &red, &mut sum)?;
    log_events(rec, data, &mut sum)?;
    gait::log_gait(rec, &gait::cycles(data), &mut sum)?;
    Ok(sum)
}

pub(crate) fn log_static_scene(
    rec: &RecordingStream,
    data: &SessionData,
    sum: &mut LogSummary,
) -> Result<(), ViewError> {
    let a = data.anthropometrics();
    let (l1, l2) = (a.thigh_length_m, a.shank_length_m);
    let (r1, r2) = (0.075_f64, 0.055_f64);
    // x forward, y left, z up (docs/fusion.md): the viewer's camera and axes follow.
    rec.log_static(paths::WORLD, &ViewCoordinates::FLU())?;
    sum.add_static(paths::WORLD);
    // World axes at the floor's corner, named, so front and back can be read.
    rec.log_static(
        paths::WORLD_AXES,
        &Arrows3D::from_vectors([
            Vec3::new(0.25, 0.0, 0.0),
            Vec3::new(0.0, 0.25, 0.0),
            Vec3::new(0.0, 0.0, 0.25),
        ])
        .with_origins([Vec3::new(-0.5, -0.5, 0.0); 3])
        .with_colors(colors::XYZ.map(color))
        .with_labels(["x forward", "y left", "z up"]),
    )?;
    sum.add_static(paths::WORLD_AXES);

    let hip_z = l1 + l2;
    rec.log_static(
        paths::GRAVITY,
        &Arrows3D::from_vectors([Vec3::new(0.0, 0.0, -0.25)])
            .with_origins([Vec3::new(-0.35, 0.0, hip_z as f32)])
            .with_colors([color(colors::GRAVITY)])
            .with_labels(["gravity"]),
    )?;
    sum.add_static(paths::GRAVITY);

    // A 1 m floor grid at foot level gives the eye a horizon.
    let mut strips = Vec::new();
    for k in -5..=5 {
        let c = k as f32 * 0.1;
        strips.push(vec![[c, -0.5, 0.0], [c, 0.5, 0.0]]);
        strips.push(vec![[-0.5, c, 0.0], [0.5, c, 0.0]]);
    }
    rec.log_static(
        paths::FLOOR,
        &LineStrips3D::new(strips)
            .with_colors([faint([128, 128, 128], 90)])
            .with_radii([0.001_f32]),
    )?;
    sum.add_static(paths::FLOOR);

    rec.log_static(
        paths::THIGH_BODY,
        &Capsules3D::from_endpoints_and_radii(
            [Vec3::ZERO],
            [Vec3::new(-l1 as f32, 0.0, 0.0)],
            [r1 as f32],
        )
        .with_colors([faint(colors::THIGH, 200)])
        .with_labels(["thigh"]),
    )?;
    sum.add_static(paths::THIGH_BODY);
    rec.log_static(
        paths::KNEE_AXIS,
        &Arrows3D::from_vectors([Vec3::new(0.0, 0.0, 0.22)])
            .with_origins([Vec3::new(-l1 as f32, 0.0, -0.11)])
            .with_colors([faint([255, 255, 255], 160)]),
    )?;
    sum.add_static(paths::KNEE_AXIS);
    // The axis is named at its tip, beside the knee: at the joint the name would cover the
    // shank's.
    rec.log_static(
        paths::KNEE_AXIS_LABEL,
        &Points3D::new([Vec3::new(-l1 as f32, 0.0, 0.13)])
            .with_radii([0.004_f32])
            .with_colors([faint([255, 255, 255], 160)])
            .with_labels(["knee axis (z, left)"]),
    )?;
    sum.add_static(paths::KNEE_AXIS_LABEL);

    rec.log_static(
        paths::SHANK_BODY,
        &Capsules3D::from_endpoints_and_radii(
            [Vec3::ZERO],
            [Vec3::new(-l2 as f32, 0.0, 0.0)],
            [r2 as f32],
        )
        .with_colors([faint(colors::FUSED, 220)]),
    )?;
    sum.add_static(paths::SHANK_BODY);
    // Named down the shank, not at the knee (where the capsule's label sits, under the
    // knee axis's name): see `SHANK_LABEL_AT`.
    rec.log_static(
        paths::SHANK_LABEL,
        &Points3D::new([Vec3::new((-l2 * SHANK_LABEL_AT[0]) as f32, 0.0, 0.0)])
            .with_radii([0.004_f32])
            .with_colors([faint(colors::FUSED, 220)])
            .with_labels([if data.is_fused() {
                "shank (fused angle)"
            } else {
                "shank (accelerometers)"
            }]),
    )?;
    sum.add_static(paths::SHANK_LABEL);

    if !reference_angle(data).is_empty() {
        rec.log_static(
            paths::SHANK_REFERENCE_BODY,
            &Capsules3D::from_endpoints_and_radii(
                [Vec3::ZERO],
                [Vec3::new(-l2 as f32, 0.0, 0.0)],
                [(r2 * 1.02) as f32],
            )
            .with_colors([faint(colors::REFERENCE, 70)]),
        )?;
        sum.add_static(paths::SHANK_REFERENCE_BODY);
        rec.log_static(
            paths::SHANK_REFERENCE_LABEL,
            &Points3D::new([Vec3::new((-l2 * SHANK_LABEL_AT[1]) as f32, 0.0, 0.0)])
                .with_radii([0.004_f32])
                .with_colors([faint(colors::REFERENCE, 160)])
                .with_labels(["reference"]),
        )?;
        sum.add_static(paths::SHANK_REFERENCE_LABEL);
    }

    // Accelerometers on the front (y, anterior) surface, just above and below the knee.
    let mounts = [
        (
            paths::THIGH_ACCEL,
            DVec3::new(-l1 + a.thigh_sensor_offset_m, r1, 0.0),
        ),
        (
            paths::SHANK_ACCEL,
            DVec3::new(-a.shank_sensor_offset_m, r2, 0.0),
        ),
    ];
    for (path, at) in mounts {
        rec.log_static(path, &Transform3D::from_translation(v3(at)))?;
        // The mount's own axes are the segment axes: the frame data are in after alignment.
        rec.log_static(path, &TransformAxes3D::new(0.10_f32))?;
        // Segment axes: x up the segment, y forward, z left; the close-ups' camera uses them.
        rec.log_static(path, &ViewCoordinates::UFL())?;
        sum.add_static(path);
    }
    for (path, name) in [
        (paths::THIGH_ACCEL_SENSOR, "thigh accelerometer"),
        (paths::SHANK_ACCEL_SENSOR, "shank accelerometer"),
    ] {
        rec.log_static(
            format!("{path}/box"),
            &Boxes3D::from_half_sizes([(0.02_f32, 0.012, 0.006)])
                .with_colors([faint([240, 240, 240], 200)])
                .with_labels([name]),
        )?;
        sum.add_static(&format!("{path}/box"));
    }
    Ok(())
}

/// The reference angle to draw and plot: the fused `/reference/theta_r`, else the raw
/// external reference channel.
fn reference_angle(data: &SessionData) -> &Series {
    if data.theta_r.is_empty() {
        &data.reference_knee_angle
    } else {
        &data.theta_r
    }
}

/// Applies a sensor-to-segment rotation to every accelerometer row.
fn to_segment(s: &Series, r: &DMat3) -> Vec<DVec3> {
    (0..s.len())
        .map(|i| {
            let v = s.row(i);
            *r * DVec3::new(v[0], v[1], v[2])
        })
        .collect()
}

/// Segment inclinations (rad) from an accelerometer, smoothed over ~50 ms; rows where the
/// inclination is undefined take the last good value (0 before the first).
fn inclinations(s: &Series, r: &DMat3) -> Vec<f64> {
    let mut last = 0.0;
    let raw: Vec<f64> = to_segment(s, r)
        .into_iter()
        .map(|v| {
            if let Some(p) = model::inclination_from_specific_force(v) {
                last = p;
            }
            last
        })
        .collect();
    model::smooth(&raw, 2)
}

fn alignment_rotations(al: Option<&AlignmentInfo>) -> (DMat3, DMat3) {
    match al {
        Some(al) => {
            let (t, s) = (
                model::mat_from_row_major(&al.thigh),
                model::mat_from_row_major(&al.shank),
            );
            // A non-rotation (corrupt file) is not drawn as one: fall back to identity.
            let ok = |m: DMat3| {
                if model::is_rotation(&m, 1e-3) {
                    m
                } else {
                    DMat3::IDENTITY
                }
            };
            (ok(t), ok(s))
        }
        None => (DMat3::IDENTITY, DMat3::IDENTITY),
    }
}

fn log_model(
    rec: &RecordingStream,
    data: &SessionData,
    opts: &LogOptions,
    red: &Reducer,
    sum: &mut LogSummary,
) -> Result<(), ViewError> {
    let a = data.anthropometrics();
    let hip = DVec3::new(0.0, 0.0, a.thigh_length_m + a.shank_length_m);
    let (ra1, ra2) = alignment_rotations(data.alignment.as_ref());

    // Thigh: fused segment orientation, else the reference IMU (S taken as identity), else
    // the accelerometer's inclination in the sagittal plane.
    let (thigh_src, thigh_q): (Series, Vec<DQuat>) = if !data.thigh_segment.is_empty() {
        quats_of(&red.poses(&data.thigh_segment))
    } else if !data.thigh_orientation.is_empty() {
        quats_of(&red.poses(&data.thigh_orientation))
    } else if !data.thigh_accel.is_empty() {
        let phi = inclinations(&data.thigh_accel, &ra1);
        let mut s = Series::new(1);
        s.session_ns.clone_from(&data.thigh_accel.session_ns);
        s.sensor_ns.clone_from(&data.thigh_accel.sensor_ns);
        s.values = phi;
        let s = red.poses(&s);
        let q = s
            .values
            .iter()
            .map(|&p| model::inclined_segment_to_world(p))
            .collect();
        (s, q)
    } else {
        (Series::new(1), Vec::new())
    };
    if thigh_src.is_empty() {
        rec.log_static(
            paths::THIGH,
            &Transform3D::from_translation_rotation(
                v3(hip),
                rerun::Quaternion::from_xyzw(
                    model::inclined_segment_to_world(0.0).as_quat().to_array(),
                ),
            ),
        )?;
        sum.add_static(paths::THIGH);
    } else {
        send_poses(rec, sum, paths::THIGH, &thigh_src, hip, &thigh_q)?;
    }

    // Shank: theta_hy when fused, else the accelerometers' relative inclination.
    let knee = DVec3::new(-a.thigh_length_m, 0.0, 0.0);
    let shank_angle = if data.is_fused() {
        red.poses(&data.theta_hy)
    } else if !data.thigh_accel.is_empty() && !data.shank_accel.is_empty() {
        red.poses(&accel_knee_angle(data, &ra1, &ra2))
    } else {
        red.poses(reference_angle(data))
    };
    let q: Vec<DQuat> = shank_angle
        .values
        .iter()
        .map(|&t| model::shank_in_thigh(t))
        .collect();
    if shank_angle.is_empty() {
        rec.log_static(paths::SHANK, &Transform3D::from_translation(v3(knee)))?;
        sum.add_static(paths::SHANK);
    } else {
        send_poses(rec, sum, paths::SHANK, &shank_angle, knee, &q)?;
    }
    let reference = red.poses(reference_angle(data));
    let q: Vec<DQuat> = reference
        .values
        .iter()
        .map(|&t| model::shank_in_thigh(t))
        .collect();
    send_poses(rec, sum, paths::SHANK_REFERENCE, &reference, knee, &q)?;

    // Sensor frames: identity until the alignment is known, then R_a (sensor to segment).
    for (path, r) in [
        (paths::THIGH_ACCEL_SENSOR, ra1),
        (paths::SHANK_ACCEL_SENSOR, ra2),
    ] {
        rec.log_static(path, &TransformAxes3D::new(0.06_f32))?;
        sum.add_static(path);
        let mut s = Series::new(1);
        s.push(0, 0, &[0.0])?;
        let mut q = vec![DQuat::IDENTITY];
        if let Some(al) = &data.alignment {
            s.push(al.session_ns.max(0), al.sensor_ns, &[0.0])?;
            q.push(DQuat::from_mat3(&r));
        }
        send_poses(rec, sum, path, &s, DVec3::ZERO, &q)?;
    }

    // Measured specific force, drawn in the sensor's own frame.
    for (path, s) in [
        (paths::THIGH_ACCEL_VECTOR, &data.thigh_accel),
        (paths::SHANK_ACCEL_VECTOR, &data.shank_accel),
    ] {
        let s = red.poses(s);
        if s.is_empty() {
            continue;
        }
        rec.log_static(
            path,
            &Arrows3D::update_fields().with_colors([color(colors::ACCEL_VECTOR)]),
        )?;
        sum.add_static(path);
        let k = opts.arrow_scale;
        let vectors: Vec<Vec3> = (0..s.len())
            .map(|i| {
                let v = s.row(i);
                v3(arrow(DVec3::new(v[0], v[1], v[2]), k))
            })
            .collect();
        rec.send_columns(
            path,
            times(&s),
            Arrows3D::update_fields()
                .with_vectors(vectors)
                .columns_of_unit_batches()?,
        )?;
        sum.add(path, s.len());
    }
    Ok(())
}

fn quats_of(s: &Series) -> (Series, Vec<DQuat>) {
    let mut idx = Vec::new();
    let mut q = Vec::new();
    for i in 0..s.len() {
        if let Some(x) = model::quat_from_wxyz(s.row(i)) {
            idx.push(i);
            q.push(x);
        }
    }
    (s.select(&idx), q)
}

/// theta = phi2 - phi1 from the two accelerometers (the raw-session stand-in for theta_hy),
/// evaluated at the shank accelerometer's rows with the thigh's latest inclination.
fn accel_knee_angle(data: &SessionData, ra1: &DMat3, ra2: &DMat3) -> Series {
    let phi1 = inclinations(&data.thigh_accel, ra1);
    let phi2 = inclinations(&data.shank_accel, ra2);
    let mut out = Series::new(1);
    let mut j = 0;
    for (i, p2) in phi2.iter().enumerate() {
        let t = data.shank_accel.session_ns[i];
        while j + 1 < phi1.len() && data.thigh_accel.session_ns[j + 1] <= t {
            j += 1;
        }
        if phi1.is_empty() {
            break;
        }
        let theta = (p2 - phi1[j]).to_degrees();
        let theta = (theta + 180.0).rem_euclid(360.0) - 180.0;
        out.session_ns.push(t);
        out.sensor_ns.push(data.shank_accel.sensor_ns[i]);
        out.values.push(theta);
    }
    out
}

/// Sends columns `cols` of `s` as the scalar entity `path` with its legend from
/// [`series::style`].
fn send_series(
    rec: &RecordingStream,
    sum: &mut LogSummary,
    path: &str,
    s: &Series,
    cols: &[usize],
) -> Result<(), ViewError> {
    let st = series::style(path).unwrap_or(series::Style {
        names: &[],
        colors: &[],
    });
    send_scalars(rec, sum, path, s, cols, st.names, st.colors)
}

fn log_time_series(
    rec: &RecordingStream,
    data: &SessionData,
    red: &Reducer,
    sum: &mut LogSummary,
) -> Result<(), ViewError> {
    let angles: [(&str, &Series); 4] = [
        (paths::ANGLE_FUSED, &data.theta_hy),
        (paths::ANGLE_GONIOMETER, &data.theta_g),
        (paths::ANGLE_ACCEL, &data.theta_acc),
        (paths::ANGLE_REFERENCE, reference_angle(data)),
    ];
    for (path, s) in angles {
        send_series(rec, sum, path, &red.series(s), &[0])?;
    }
    let cal = red.series(&data.calibration);
    send_series(rec, sum, paths::C1, &cal, &[0])?;
    send_series(rec, sum, paths::C2, &cal, &[1])?;
    let inn = red.series(&data.innovation);
    send_series(rec, sum, paths::ZETA, &inn, &[ic::ZETA_X, ic::ZETA_Y])?;
    send_series(rec, sum, paths::NIS, &inn, &[ic::NIS])?;
    send_series(
        rec,
        sum,
        paths::NORM_DIFFERENCE,
        &inn,
        &[ic::NORM_DIFFERENCE],
    )?;
    log_gated(rec, data, sum)?;
    send_series(
        rec,
        sum,
        paths::ACC_WEIGHT,
        &red.series(&data.acc_weight),
        &[0],
    )?;
    let mis = red.series(&data.misalignment);
    send_series(rec, sum, paths::MISALIGNMENT, &mis, &[0])?;
    send_series(rec, sum, paths::MISALIGNMENT_TILT, &mis, &[1])?;
    send_series(rec, sum, paths::DELTA_R, &red.series(&data.delta_r), &[0])?;
    let thigh = red.series(&data.thigh_accel);
    send_series(rec, sum, paths::RAW_THIGH_ACCEL, &thigh, &[0, 1, 2])?;
    let shank = red.series(&data.shank_accel);
    send_series(rec, sum, paths::RAW_SHANK_ACCEL, &shank, &[0, 1, 2])
}

/// Gated updates: every one of them (from the full-rate data, so none is lost to the
/// decimation), as red crosses at their NIS.
fn log_gated(
    rec: &RecordingStream,
    data: &SessionData,
    sum: &mut LogSummary,
) -> Result<(), ViewError> {
    let gated_idx: Vec<usize> = (0..data.innovation.len())
        .filter(|&i| data.innovation.row(i)[ic::GATED] != 0.0)
        .collect();
    let gated = data.innovation.select(&gated_idx);
    if !gated.is_empty() {
        sum.add_static(paths::GATED);
        rec.log_static(
            paths::GATED,
            &SeriesPoints::new()
                .with_names(["gated (update skipped)"])
                .with_colors([color(colors::WARN)])
                .with_markers([MarkerShape::Cross])
                .with_marker_sizes([4.0_f32]),
        )?;
        let nis = gated.column(ic::NIS);
        rec.send_columns(
            paths::GATED,
            times(&gated),
            Scalars::update_fields()
                .with_scalars(nis)
                .columns_of_unit_batches()?,
        )?;
        sum.add(paths::GATED, gated.len());
    }
    Ok(())
}

/// An entity-path-safe name for a window label (`trial:walk 1` -> `trial_walk_1`).
pub fn window_entity(label: &str) -> String {
    format!("{}/{}", paths::WINDOWS, entity_name(label))
}

/// `label` with every character but ASCII letters and digits replaced by `_`.
pub(crate) fn entity_name(label: &str) -> String {
    label
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect()
}

fn log_events(
    rec: &RecordingStream,
    data: &SessionData,
    sum: &mut LogSummary,
) -> Result<(), ViewError> {
    if !data.events.is_empty() {
        let mut s = Series::new(1);
        let mut texts = Vec::with_capacity(data.events.len());
        let mut levels = Vec::with_capacity(data.events.len());
        for e in &data.events {
            s.push(e.session_ns, e.sensor_ns, &[-10.0])?;
            let kind = match e.kind {
                EventKind::Begin => "BEGIN",
                EventKind::End => "END",
                EventKind::Mark => "MARK",
            };
            let text = if e.detail.is_empty() {
                format!("{kind} {}", e.label)
            } else {
                format!("{kind} {} ({})", e.label, e.detail)
            };
            texts.push(text);
            levels.push(match e.kind {
                EventKind::Mark => rerun::components::TextLogLevel::WARN,
                _ => rerun::components::TextLogLevel::INFO,
            });
        }
        rec.send_columns(
            paths::EVENTS,
            times(&s),
            TextLog::update_fields()
                .with_many_text(texts)
                .with_many_level(levels)
                .columns_of_unit_batches()?,
        )?;
        sum.add(paths::EVENTS, s.len());
        sum.add_static(paths::MARKERS);
        rec.log_static(
            paths::MARKERS,
            &SeriesPoints::new()
                .with_names([series::EVENTS_NAME])
                .with_colors([color(colors::EVENTS)])
                .with_markers([MarkerShape::Down])
                .with_marker_sizes([5.0_f32]),
        )?;
        rec.send_columns(
            paths::MARKERS,
            times(&s),
            Scalars::update_fields()
                .with_scalars(s.values.clone())
                .columns_of_unit_batches()?,
        )?;
        sum.add(paths::MARKERS, s.len());
    }

    // Windows as 0/1 steps: the calibration windows (from the events, else from the
    // alignment record) and the trials.
    let mut windows: Vec<(String, i64, i64)> = data
        .windows()
        .into_iter()
        .map(|w| (w.label, w.start_ns, w.end_ns))
        .collect();
    if let Some(al) = &data.alignment {
        for (label, w) in [
            (labels::STATIC_STAND, al.static_window),
            (labels::CALIBRATION_FLEXIONS, al.flexion_window),
        ] {
            if let Some((a, b)) = w
                && !windows.iter().any(|x| x.0 == label)
            {
                windows.push((label.to_owned(), a, b));
            }
        }
    }
    windows.sort();
    let mut by_entity: BTreeMap<String, Series> = BTreeMap::new();
    for (label, a, b) in &windows {
        let s = by_entity
            .entry(window_entity(label))
            .or_insert_with(|| Series::new(1));
        // Sensor time is not known for a window edge: session time stands in.
        // Edges 1 ms wide, so the plot's per-pixel aggregation keeps them square.
        for (t, v) in [
            (*a - 1_000_000, 0.0),
            (*a, 1.0),
            (*b, 1.0),
            (*b + 1_000_000, 0.0),
        ] {
            s.push(t, t, &[v])?;
        }
    }
    for (k, (path, mut s)) in by_entity.into_iter().enumerate() {
        s.sort_by_session_time();
        let label = path.trim_start_matches("windows/").to_owned();
        let c = colors::WINDOWS[k % colors::WINDOWS.len()];
        send_scalars(rec, sum, &path, &s, &[0], &[&label], &[c])?;
        // Averaging the two rows of an edge that share a pixel would draw a ramp.
        rec.log_static(
            path.as_str(),
            &SeriesLines::update_fields()
                .with_aggregation_policy(rerun::components::AggregationPolicy::Off),
        )?;
    }
    Ok(())
}
