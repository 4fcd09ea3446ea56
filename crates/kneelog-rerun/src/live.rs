//! Live view while recording: samples go to the viewer as they are written, on the same
//! entity paths, series names and colours as the file view of docs/viewer.md, so a live view
//! and a later `kneelog view` of the file look the same.
//!
//! Samples are buffered per entity and sent columnar (`send_columns`) whenever the session
//! time passes the next flush boundary (every [`LiveOptions::flush_interval_ns`]), or when
//! the buffer holds [`LiveOptions::max_buffered_rows`] rows; sent rows are dropped, so
//! memory stays bounded however long the recording. A Rerun error never reaches the
//! recorder: it is reported once on stderr and the view stops (the file matters more).

use std::collections::{BTreeMap, BTreeSet};

use glam::{DMat3, DQuat, DVec3, Vec3};
use kneelog_fusion::baselines::theta_acc_deg;
use kneelog_fusion::goniometer::{Coefficients, TwoPointCalibration};
use kneelog_mcap::{EventKind as McapEventKind, Sample, Segment, meta};
use nalgebra::Vector3;
use rerun::components::{AggregationPolicy, MarkerShape, TextLogLevel};
use rerun::{
    Arrows3D, Capsules3D, Color, RecordingStream, Scalars, SeriesLines, SeriesPoints, TextLog,
    TimeColumn, Transform3D, TransformAxes3D,
};

use crate::log::{
    LogSummary, TIMELINE_SENSOR, TIMELINE_SESSION, colors, paths, series, window_entity,
};
use crate::session::{Anthropometrics, Series, SessionData};
use crate::{Layout, Sink, ViewError, model};

/// How long [`LiveViewer::finish`] waits for the viewer to take the last rows.
pub const FINISH_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// Entity of the live view's lines about the live fusion (beside the session's `events`).
pub const FUSION_NOTES: &str = "events/live_fusion";

/// Knobs of the live view.
#[derive(Debug, Clone)]
pub struct LiveOptions {
    /// Layout the viewer opens with.
    pub layout: Layout,
    /// Buffered rows are sent every this much session time, ns.
    pub flush_interval_ns: i64,
    /// Rate of the 3D model's poses and accelerometer arrows, Hz.
    pub pose_hz: f64,
    /// Rows held before a flush regardless of time (bounds memory when time stalls).
    pub max_buffered_rows: usize,
    /// Scale of the accelerometer arrows, m per m/s^2 (as the file view).
    pub arrow_scale: f64,
}

impl Default for LiveOptions {
    fn default() -> Self {
        Self {
            layout: Layout::Clinician,
            flush_interval_ns: 100_000_000,
            pose_hz: 20.0,
            max_buffered_rows: 20_000,
            arrow_scale: 0.02,
        }
    }
}

/// What the live view sent.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LiveSummary {
    /// Samples handed to [`LiveViewer::push`].
    pub samples: u64,
    /// Temporal rows sent per entity path.
    pub rows: BTreeMap<String, usize>,
    /// Total temporal rows sent.
    pub total_rows: usize,
    /// Number of flushes that sent at least one row.
    pub flushes: usize,
    /// Most rows ever held between two flushes.
    pub peak_buffered_rows: usize,
    /// The Rerun error that stopped the view, if any.
    pub error: Option<String>,
}

/// Decides when buffered rows are due: at each multiple of the interval of session time, or
/// when the buffer is full. Time going backwards (reordered devices) never triggers a flush.
#[derive(Debug, Clone)]
pub struct FlushClock {
    interval_ns: i64,
    max_rows: usize,
    next_ns: Option<i64>,
}

impl FlushClock {
    /// A clock flushing every `interval_ns` (at least 1 ns) or at `max_rows` (at least 1).
    pub fn new(interval_ns: i64, max_rows: usize) -> Self {
        Self {
            interval_ns: interval_ns.max(1),
            max_rows: max_rows.max(1),
            next_ns: None,
        }
    }

    /// True when rows buffered before a sample at `t_ns` must be sent first; the first
    /// sample only starts the clock.
    pub fn due_before(&mut self, t_ns: i64) -> bool {
        match self.next_ns {
            None => {
                self.next_ns = Some(self.boundary_after(t_ns));
                false
            }
            Some(next) if t_ns >= next => {
                self.next_ns = Some(self.boundary_after(t_ns));
                true
            }
            Some(_) => false,
        }
    }

    /// True when `rows` buffered rows fill the buffer.
    pub fn full(&self, rows: usize) -> bool {
        rows >= self.max_rows
    }

    /// The first flush boundary strictly after `t_ns`.
    fn boundary_after(&self, t_ns: i64) -> i64 {
        (t_ns.div_euclid(self.interval_ns) + 1).saturating_mul(self.interval_ns)
    }
}

/// How an entity's buffered rows become columns.
#[derive(Debug, Clone, Copy)]
enum Kind {
    /// `width` scalars per row.
    Scalars,
    /// A rotation (x, y, z, w) per row, at a constant translation.
    Pose(Vec3),
    /// An arrow (x, y, z, already scaled) per row.
    Arrow,
    /// A text log line per row.
    Text,
}

#[derive(Debug, Clone)]
struct Buffer {
    kind: Kind,
    series: Series,
    texts: Vec<(String, &'static str)>,
}

/// Trailing mean of the last few inclinations, so the live leg does not jitter with noise
/// (the file view smooths over 5 samples too, centred).
#[derive(Debug, Clone, Default)]
struct Smoother {
    last: [f64; 5],
    n: usize,
    i: usize,
}

impl Smoother {
    fn push(&mut self, v: f64) -> f64 {
        self.last[self.i] = v;
        self.i = (self.i + 1) % self.last.len();
        self.n = (self.n + 1).min(self.last.len());
        self.last[..self.n].iter().sum::<f64>() / self.n as f64
    }
}

/// Streams samples to a Rerun viewer while they are recorded.
pub struct LiveViewer {
    rec: Option<RecordingStream>,
    opts: LiveOptions,
    anthro: Anthropometrics,
    /// Nominal goniometer coefficients (c1 deg/ohm, c2 deg), Eq. 3-4.
    gonio: Option<Coefficients>,
    /// Thigh reference-IMU mounting S (sensor to segment).
    s_thigh: Option<DMat3>,
    origin_ns: Option<u64>,
    clock: FlushClock,
    pose_step_ns: i64,
    buffers: BTreeMap<String, Buffer>,
    buffered_rows: usize,
    styled: BTreeSet<String>,
    thigh_accel: Option<DVec3>,
    shank_accel: Option<DVec3>,
    thigh_phi: Option<f64>,
    shank_phi: Option<f64>,
    thigh_smooth: Smoother,
    shank_smooth: Smoother,
    thigh_orientation: Option<DQuat>,
    reference_deg: Option<f64>,
    /// Last 20 Hz bin each pose entity was sent in.
    pose_bins: BTreeMap<&'static str, i64>,
    summary: LiveSummary,
}

impl std::fmt::Debug for LiveViewer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveViewer")
            .field("active", &self.rec.is_some())
            .field("buffered_rows", &self.buffered_rows)
            .field("summary", &self.summary)
            .finish_non_exhaustive()
    }
}

/// Nominal goniometer coefficients from a `kneelog.goniometer_calibration` record (paper
/// Eq. 4, computed by kneelog-fusion); `None` when absent, non-finite or degenerate.
pub fn nominal_coefficients(fields: &BTreeMap<String, String>) -> Option<Coefficients> {
    two_point(fields)?.coefficients().ok()
}

/// The two-point calibration of a `kneelog.goniometer_calibration` record.
fn two_point(fields: &BTreeMap<String, String>) -> Option<TwoPointCalibration> {
    let c = meta::GoniometerCalibration::from_fields(fields).ok()?;
    Some(TwoPointCalibration {
        theta1_deg: c.theta1_deg,
        delta_r1: c.delta_r1,
        theta2_deg: c.theta2_deg,
        delta_r2: c.delta_r2,
    })
}

/// The accelerometer-only knee angle of docs/fusion.md (kneelog-fusion's `theta_acc`),
/// degrees, with the sensor frames taken as the segment frames.
fn accel_only_angle_deg(eta1: DVec3, eta2: DVec3) -> Option<f64> {
    let v = |e: DVec3| Vector3::new(e.x, e.y, e.z);
    theta_acc_deg(&v(eta1), &v(eta2))
}

fn color(c: [u8; 3]) -> Color {
    Color::from_rgb(c[0], c[1], c[2])
}

fn faint(c: [u8; 3], alpha: u8) -> Color {
    Color::from_unmultiplied_rgba(c[0], c[1], c[2], alpha)
}

fn ns_i64(t: u64) -> i64 {
    i64::try_from(t).unwrap_or(i64::MAX)
}

impl LiveViewer {
    /// Opens `sink` with the layout's blueprint (recording name `recording_name`) and draws
    /// the static scene from the session's metadata records (`kneelog.session`,
    /// `kneelog.goniometer_calibration`, `kneelog.reference_alignment`). Errors here (no
    /// viewer on PATH, bad address, unwritable file) come before any recording starts.
    pub fn open(
        sink: &Sink,
        recording_name: &str,
        metadata: &[(String, BTreeMap<String, String>)],
        opts: LiveOptions,
    ) -> Result<Self, ViewError> {
        let rec = crate::open_stream(
            sink,
            "kneelog",
            recording_name,
            crate::blueprint::blueprint(opts.layout, None),
        )?;
        Self::new(rec, metadata, opts)
    }

    /// Like [`LiveViewer::open`] on a stream of the caller's (tests use a memory sink).
    pub fn new(
        rec: RecordingStream,
        metadata: &[(String, BTreeMap<String, String>)],
        opts: LiveOptions,
    ) -> Result<Self, ViewError> {
        let record = |name: &str| {
            metadata
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, f)| f.clone())
        };
        let session = record(meta::SESSION).unwrap_or_default();
        let gonio = record(meta::GONIOMETER_CALIBRATION)
            .as_ref()
            .and_then(nominal_coefficients);
        let s_thigh = record(meta::REFERENCE_ALIGNMENT)
            .and_then(|f| meta::ReferenceAlignment::from_fields(&f).ok())
            .map(|r| r.thigh_s)
            .map(|m| {
                model::mat_from_row_major(&[
                    m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
                ])
            })
            .filter(|m| model::is_rotation(m, 1e-3));
        let data = SessionData {
            metadata: session,
            ..SessionData::empty()
        };
        let anthro = data.anthropometrics();
        let mut scene = LogSummary::default();
        crate::log::log_static_scene(&rec, &data, &mut scene)?;
        // The sensor frames stay at identity: a live session has no alignment yet.
        for path in [paths::THIGH_ACCEL_SENSOR, paths::SHANK_ACCEL_SENSOR] {
            rec.log_static(path, &TransformAxes3D::new(0.06_f32))?;
        }
        let pose_step_ns = (1e9 / opts.pose_hz.max(0.01)) as i64;
        Ok(Self {
            rec: Some(rec),
            clock: FlushClock::new(opts.flush_interval_ns, opts.max_buffered_rows),
            opts,
            anthro,
            gonio,
            s_thigh,
            origin_ns: None,
            pose_step_ns: pose_step_ns.max(1),
            buffers: BTreeMap::new(),
            buffered_rows: 0,
            styled: BTreeSet::new(),
            thigh_accel: None,
            shank_accel: None,
            thigh_phi: None,
            shank_phi: None,
            thigh_smooth: Smoother::default(),
            shank_smooth: Smoother::default(),
            thigh_orientation: None,
            reference_deg: None,
            pose_bins: BTreeMap::new(),
            summary: LiveSummary::default(),
        })
    }

    /// True while the view is still sending (no Rerun error so far).
    pub fn is_active(&self) -> bool {
        self.rec.is_some()
    }

    /// What has been sent so far.
    pub fn summary(&self) -> &LiveSummary {
        &self.summary
    }

    /// Rows waiting for the next flush.
    pub fn buffered_rows(&self) -> usize {
        self.buffered_rows
    }

    /// Takes one recorded sample (in the order it was written). Never fails: after a Rerun
    /// error the samples are only counted.
    pub fn push(&mut self, s: &Sample) {
        self.summary.samples += 1;
        if self.rec.is_none() {
            return;
        }
        let t = s.t_ns();
        let origin = *self.origin_ns.get_or_insert(t);
        let session = ns_i64(t).saturating_sub(ns_i64(origin));
        if self.clock.due_before(session) {
            self.flush();
        }
        if let Err(e) = self.buffer_sample(s, session, ns_i64(t)) {
            self.fail(e);
            return;
        }
        self.summary.peak_buffered_rows = self.summary.peak_buffered_rows.max(self.buffered_rows);
        if self.clock.full(self.buffered_rows) {
            self.flush();
        }
    }

    /// Sends every buffered row now and drops it.
    pub fn flush(&mut self) {
        if let Err(e) = self.send_buffers() {
            self.fail(e);
        }
    }

    /// Sends what is left, waits (at most [`FINISH_TIMEOUT`]) for the sink to take it, and
    /// says what was sent.
    pub fn finish(mut self) -> LiveSummary {
        self.flush();
        if let Some(rec) = self.rec.take()
            && let Err(e) = rec.flush_with_timeout(FINISH_TIMEOUT)
        {
            self.report(ViewError::Rerun(format!(
                "{e} (the viewer did not take the last data within {} s)",
                FINISH_TIMEOUT.as_secs()
            )));
            // Dropping a stream whose viewer never answered would wait for it forever; the
            // process is about to end, so it is left to the OS.
            std::mem::forget(rec);
        }
        self.summary
    }

    fn report(&mut self, e: ViewError) {
        if self.summary.error.is_none() {
            eprintln!("kneelog: live view stopped ({e}); recording continues");
            self.summary.error = Some(e.to_string());
        }
    }

    /// Stops the view after a Rerun error (reported once) and frees its buffers.
    fn fail(&mut self, e: ViewError) {
        self.report(e);
        self.rec = None;
        self.buffers.clear();
        self.buffered_rows = 0;
    }

    fn row(&mut self, path: &str, kind: Kind, session: i64, sensor: i64, values: &[f64]) {
        let width = match kind {
            Kind::Scalars => values.len(),
            Kind::Pose(_) => 4,
            Kind::Arrow => 3,
            Kind::Text => 0,
        };
        let b = self
            .buffers
            .entry(path.to_owned())
            .or_insert_with(|| Buffer {
                kind,
                series: Series::new(width),
                texts: Vec::new(),
            });
        if b.series.width == values.len() {
            b.series.session_ns.push(session);
            b.series.sensor_ns.push(sensor);
            b.series.values.extend_from_slice(values);
            self.buffered_rows += 1;
        }
    }

    fn buffer_sample(&mut self, s: &Sample, session: i64, sensor: i64) -> Result<(), ViewError> {
        match s {
            Sample::Goniometer { delta_r, .. } => {
                if !delta_r.is_finite() {
                    return Ok(());
                }
                self.row(paths::DELTA_R, Kind::Scalars, session, sensor, &[*delta_r]);
                if let Some(c) = self.gonio {
                    let theta = c.theta_deg(*delta_r);
                    self.row(
                        paths::ANGLE_GONIOMETER,
                        Kind::Scalars,
                        session,
                        sensor,
                        &[theta],
                    );
                }
            }
            Sample::Accel { segment, v, .. } => {
                if !v.iter().all(|x| x.is_finite()) {
                    return Ok(());
                }
                let eta = DVec3::from_array(*v);
                let phi = model::inclination_from_specific_force(eta);
                match segment {
                    Segment::Thigh => {
                        self.row(paths::RAW_THIGH_ACCEL, Kind::Scalars, session, sensor, v);
                        self.thigh_accel = Some(eta);
                        if let Some(p) = phi {
                            self.thigh_phi = Some(self.thigh_smooth.push(p));
                        }
                    }
                    Segment::Shank => {
                        self.row(paths::RAW_SHANK_ACCEL, Kind::Scalars, session, sensor, v);
                        self.shank_accel = Some(eta);
                        if let Some(p) = phi {
                            self.shank_phi = Some(self.shank_smooth.push(p));
                        }
                        if let Some(d) = self
                            .thigh_accel
                            .and_then(|eta1| accel_only_angle_deg(eta1, eta))
                        {
                            self.row(paths::ANGLE_ACCEL, Kind::Scalars, session, sensor, &[d]);
                        }
                    }
                }
                self.maybe_pose(session, sensor);
            }
            Sample::Orientation {
                segment: Segment::Thigh,
                q,
                ..
            } => {
                if let Some(q) = model::quat_from_wxyz(q) {
                    // Segment to world: R(q) S^T (docs/fusion.md), S = identity when unknown.
                    let q = match &self.s_thigh {
                        Some(s) => q * DQuat::from_mat3(&s.transpose()),
                        None => q,
                    };
                    self.thigh_orientation = Some(q);
                }
                self.maybe_pose(session, sensor);
            }
            Sample::ReferenceAngle { degrees, .. } => {
                if degrees.is_finite() {
                    self.row(
                        paths::ANGLE_REFERENCE,
                        Kind::Scalars,
                        session,
                        sensor,
                        &[*degrees],
                    );
                    if self.reference_deg.is_none() {
                        self.log_reference_body()?;
                    }
                    self.reference_deg = Some(*degrees);
                }
            }
            Sample::Event {
                kind,
                label,
                detail,
                ..
            } => self.buffer_event(*kind, label, detail, session, sensor),
            // Not shown by the file view either.
            Sample::Orientation { .. } | Sample::Gyro { .. } | Sample::TruthAngle { .. } => {}
        }
        Ok(())
    }

    /// Buffers fused angles `(sensor time ns, degrees)` computed by the caller (the live
    /// fusion of kneelog-pipeline) for `angles/fused`.
    pub fn log_fused(&mut self, rows: &[(u64, f64)]) {
        let Some(origin) = self.origin_ns.filter(|_| self.rec.is_some()) else {
            return;
        };
        for &(t, theta) in rows {
            let session = ns_i64(t).saturating_sub(ns_i64(origin));
            self.row(
                paths::ANGLE_FUSED,
                Kind::Scalars,
                session,
                ns_i64(t),
                &[theta],
            );
        }
    }

    /// Buffers one line about the live fusion at sensor time `t_ns` in [`FUSION_NOTES`]
    /// (a warning when `warning`).
    pub fn log_fusion_note(&mut self, t_ns: u64, text: &str, warning: bool) {
        let Some(origin) = self.origin_ns.filter(|_| self.rec.is_some()) else {
            return;
        };
        let session = ns_i64(t_ns).saturating_sub(ns_i64(origin));
        self.row(FUSION_NOTES, Kind::Text, session, ns_i64(t_ns), &[]);
        let level = if warning {
            TextLogLevel::WARN
        } else {
            TextLogLevel::INFO
        };
        if let Some(b) = self.buffers.get_mut(FUSION_NOTES) {
            b.texts.push((text.to_owned(), level));
        }
    }

    fn buffer_event(
        &mut self,
        kind: McapEventKind,
        label: &str,
        detail: &str,
        session: i64,
        sensor: i64,
    ) {
        let name = match kind {
            McapEventKind::Begin => "BEGIN",
            McapEventKind::End => "END",
            McapEventKind::Mark => "MARK",
        };
        let text = if detail.is_empty() {
            format!("{name} {label}")
        } else {
            format!("{name} {label} ({detail})")
        };
        let level = match kind {
            McapEventKind::Mark => TextLogLevel::WARN,
            _ => TextLogLevel::INFO,
        };
        self.row(paths::EVENTS, Kind::Text, session, sensor, &[]);
        if let Some(b) = self.buffers.get_mut(paths::EVENTS) {
            b.texts.push((text, level));
        }
        self.row(paths::MARKERS, Kind::Scalars, session, sensor, &[-10.0]);
        // Windows as 0/1 steps with 1 ms edges; session time stands in for sensor time.
        let path = window_entity(label);
        let ms = 1_000_000;
        let steps = match kind {
            McapEventKind::Begin => [(session - ms, 0.0), (session, 1.0)],
            McapEventKind::End => [(session, 1.0), (session + ms, 0.0)],
            McapEventKind::Mark => return,
        };
        for (t, v) in steps {
            self.row(&path, Kind::Scalars, t, t, &[v]);
        }
    }

    /// True (and remembered) when `bin` is later than `path`'s last pose: each entity gets
    /// the first sample of each bin that can place it; a late sample of an earlier bin (the
    /// devices' packets leave the reorder buffer in turns) adds no pose.
    fn pose_due(&mut self, path: &'static str, bin: i64) -> bool {
        if self.pose_bins.get(path).is_some_and(|&last| bin <= last) {
            return false;
        }
        self.pose_bins.insert(path, bin);
        true
    }

    /// The 3D model at `pose_hz`: thigh, shank, reference shank and the measured forces.
    fn maybe_pose(&mut self, session: i64, sensor: i64) {
        let bin = session.div_euclid(self.pose_step_ns);
        let a = self.anthro;
        let hip = Vec3::new(0.0, 0.0, (a.thigh_length_m + a.shank_length_m) as f32);
        let knee = Vec3::new(-a.thigh_length_m as f32, 0.0, 0.0);
        // Thigh: the reference IMU when there is one, else the accelerometer's inclination.
        let thigh = self
            .thigh_orientation
            .or_else(|| self.thigh_phi.map(model::inclined_segment_to_world));
        if let Some(q) = thigh
            && self.pose_due(paths::THIGH, bin)
        {
            let v = q.as_quat().to_array().map(f64::from);
            self.row(paths::THIGH, Kind::Pose(hip), session, sensor, &v);
        }
        // Shank: the accelerometers' relative inclination, as the file view of a raw session.
        if let (Some(p1), Some(p2)) = (self.thigh_phi, self.shank_phi)
            && self.pose_due(paths::SHANK, bin)
        {
            let theta = ((p2 - p1).to_degrees() + 180.0).rem_euclid(360.0) - 180.0;
            let q = model::shank_in_thigh(theta)
                .as_quat()
                .to_array()
                .map(f64::from);
            self.row(paths::SHANK, Kind::Pose(knee), session, sensor, &q);
        }
        if let Some(r) = self.reference_deg
            && self.pose_due(paths::SHANK_REFERENCE, bin)
        {
            let q = model::shank_in_thigh(r).as_quat().to_array().map(f64::from);
            self.row(
                paths::SHANK_REFERENCE,
                Kind::Pose(knee),
                session,
                sensor,
                &q,
            );
        }
        let k = self.opts.arrow_scale;
        for (path, eta) in [
            (paths::THIGH_ACCEL_VECTOR, self.thigh_accel),
            (paths::SHANK_ACCEL_VECTOR, self.shank_accel),
        ] {
            if let Some(e) = eta
                && self.pose_due(path, bin)
            {
                let v = (e * k).to_array();
                self.row(path, Kind::Arrow, session, sensor, &v);
            }
        }
    }

    fn log_reference_body(&mut self) -> Result<(), ViewError> {
        let Some(rec) = &self.rec else {
            return Ok(());
        };
        let l2 = self.anthro.shank_length_m as f32;
        rec.log_static(
            paths::SHANK_REFERENCE_BODY,
            &Capsules3D::from_endpoints_and_radii(
                [Vec3::ZERO],
                [Vec3::new(-l2, 0.0, 0.0)],
                [0.055_f32 * 1.02],
            )
            .with_colors([faint(colors::REFERENCE, 70)])
            .with_labels(["reference"]),
        )?;
        Ok(())
    }

    /// Logs an entity's legend/colour once, static, before its first rows.
    fn style(&mut self, path: &str) -> Result<(), ViewError> {
        if self.styled.contains(path) {
            return Ok(());
        }
        let Some(rec) = &self.rec else {
            return Ok(());
        };
        if let Some(st) = series::style(path) {
            rec.log_static(
                path,
                &SeriesLines::new()
                    .with_names(st.names.iter().map(|n| n.to_string()))
                    .with_colors(st.colors.iter().map(|c| color(*c)))
                    .with_widths(std::iter::repeat_n(series::width(path), st.names.len())),
            )?;
        } else if path == paths::MARKERS {
            rec.log_static(
                path,
                &SeriesPoints::new()
                    .with_names([series::EVENTS_NAME])
                    .with_colors([color(colors::EVENTS)])
                    .with_markers([MarkerShape::Down])
                    .with_marker_sizes([5.0_f32]),
            )?;
        } else if let Some(label) = path.strip_prefix("windows/") {
            rec.log_static(
                path,
                &SeriesLines::new()
                    .with_names([label.to_owned()])
                    .with_colors([color(colors::WINDOW)])
                    .with_widths([2.0_f32]),
            )?;
            // Averaging the two rows of an edge that share a pixel would draw a ramp.
            rec.log_static(
                path,
                &SeriesLines::update_fields().with_aggregation_policy(AggregationPolicy::Off),
            )?;
        } else if path == paths::THIGH_ACCEL_VECTOR || path == paths::SHANK_ACCEL_VECTOR {
            rec.log_static(
                path,
                &Arrows3D::update_fields().with_colors([color(colors::ACCEL_VECTOR)]),
            )?;
        }
        self.styled.insert(path.to_owned());
        Ok(())
    }

    fn send_buffers(&mut self) -> Result<(), ViewError> {
        if self.buffered_rows == 0 {
            return Ok(());
        }
        let buffers = std::mem::take(&mut self.buffers);
        self.buffered_rows = 0;
        for (path, b) in &buffers {
            if b.series.is_empty() {
                continue;
            }
            self.style(path)?;
            let Some(rec) = &self.rec else {
                return Ok(());
            };
            let s = &b.series;
            let n = s.len();
            let times = [
                TimeColumn::new_duration_nanos(TIMELINE_SESSION, s.session_ns.iter().copied()),
                TimeColumn::new_duration_nanos(TIMELINE_SENSOR, s.sensor_ns.iter().copied()),
            ];
            match b.kind {
                Kind::Scalars => rec.send_columns(
                    path.as_str(),
                    times,
                    Scalars::update_fields()
                        .with_scalars(s.values.iter().copied())
                        .columns(std::iter::repeat_n(s.width, n))?,
                )?,
                Kind::Pose(translation) => {
                    let q: Vec<rerun::Quaternion> = (0..n)
                        .map(|i| {
                            let r = s.row(i);
                            rerun::Quaternion::from_xyzw([
                                r[0] as f32,
                                r[1] as f32,
                                r[2] as f32,
                                r[3] as f32,
                            ])
                        })
                        .collect();
                    rec.send_columns(
                        path.as_str(),
                        times,
                        Transform3D::update_fields()
                            .with_many_translation(std::iter::repeat_n(translation, n))
                            .with_many_quaternion(q)
                            .columns_of_unit_batches()?,
                    )?;
                }
                Kind::Arrow => {
                    let v: Vec<Vec3> = (0..n)
                        .map(|i| {
                            let r = s.row(i);
                            Vec3::new(r[0] as f32, r[1] as f32, r[2] as f32)
                        })
                        .collect();
                    rec.send_columns(
                        path.as_str(),
                        times,
                        Arrows3D::update_fields()
                            .with_vectors(v)
                            .columns_of_unit_batches()?,
                    )?;
                }
                Kind::Text => {
                    if b.texts.len() != n {
                        return Err(ViewError::Internal(format!(
                            "{path}: {} texts for {n} rows",
                            b.texts.len()
                        )));
                    }
                    rec.send_columns(
                        path.as_str(),
                        times,
                        TextLog::update_fields()
                            .with_many_text(b.texts.iter().map(|(t, _)| t.clone()))
                            .with_many_level(b.texts.iter().map(|(_, l)| *l))
                            .columns_of_unit_batches()?,
                    )?;
                }
            }
            *self.summary.rows.entry(path.clone()).or_insert(0) += n;
            self.summary.total_rows += n;
        }
        self.summary.flushes += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::log::{LogOptions, log_session};

    const G: f64 = 9.81;

    fn memory() -> RecordingStream {
        rerun::RecordingStreamBuilder::new("kneelog-test")
            .memory()
            .unwrap()
            .0
    }

    fn meta_records() -> Vec<(String, BTreeMap<String, String>)> {
        let cal = BTreeMap::from([
            ("theta1_deg".to_owned(), "0.0".to_owned()),
            ("delta_r1".to_owned(), "10.0".to_owned()),
            ("theta2_deg".to_owned(), "90.0".to_owned()),
            ("delta_r2".to_owned(), "-30.0".to_owned()),
        ]);
        let session = BTreeMap::from([("height_m".to_owned(), "1.8".to_owned())]);
        vec![
            (meta::SESSION.to_owned(), session),
            (meta::GONIOMETER_CALIBRATION.to_owned(), cal),
        ]
    }

    /// `secs` of 100 Hz samples (goniometer + two accelerometers) flexing 0-60 degrees,
    /// with a trial window from 1 s to 2 s.
    fn samples(secs: u64) -> Vec<Sample> {
        let t0 = 1_700_000_000_000_000_000_u64;
        let mut out = Vec::new();
        for i in 0..secs * 100 {
            let t = t0 + i * 10_000_000;
            let theta = 30.0 - 30.0 * (i as f64 * 0.01 * std::f64::consts::PI).cos();
            let th = theta.to_radians();
            out.push(Sample::Goniometer {
                t_ns: t,
                delta_r: 10.0 - theta * 40.0 / 90.0,
                sequence: i,
            });
            out.push(Sample::Accel {
                segment: Segment::Thigh,
                t_ns: t,
                v: [G, 0.0, 0.0],
                sequence: i,
            });
            out.push(Sample::Accel {
                segment: Segment::Shank,
                t_ns: t,
                v: [G * th.cos(), -G * th.sin(), 0.0],
                sequence: i,
            });
            for (at, kind) in [(100, McapEventKind::Begin), (200, McapEventKind::End)] {
                if i == at {
                    out.push(Sample::Event {
                        t_ns: t,
                        kind,
                        label: "trial:bend".into(),
                        detail: String::new(),
                    });
                }
            }
        }
        out
    }

    #[test]
    fn flush_clock_boundaries() {
        let mut c = FlushClock::new(100, 3);
        assert!(!c.due_before(5), "the first sample starts the clock");
        assert!(!c.due_before(99));
        assert!(c.due_before(100), "boundary reached");
        assert!(!c.due_before(150));
        assert!(!c.due_before(120), "time going backwards never flushes");
        assert!(c.due_before(450), "a jump flushes once");
        assert!(!c.due_before(499));
        assert!(c.due_before(500));
        assert!(!c.full(2));
        assert!(c.full(3));
        // Negative session times (reordered first samples) use the same grid.
        let mut c = FlushClock::new(100, 10);
        assert!(!c.due_before(-150));
        assert!(c.due_before(-100));
        assert!(!c.due_before(-1));
        assert!(c.due_before(0));
    }

    #[test]
    fn eq4_coefficients_and_degenerate_calibrations() {
        let (_, cal) = &meta_records()[1];
        let Coefficients { c1, c2 } = nominal_coefficients(cal).unwrap();
        // theta = c1 dR + c2 through both calibration points.
        assert!((c1 * 10.0 + c2).abs() < 1e-12);
        assert!((c1 * -30.0 + c2 - 90.0).abs() < 1e-12);
        let mut bad = cal.clone();
        bad.insert("delta_r2".into(), "10.0".into());
        assert_eq!(nominal_coefficients(&bad), None);
        bad.insert("delta_r2".into(), "NaN".into());
        assert_eq!(nominal_coefficients(&bad), None);
        assert_eq!(nominal_coefficients(&BTreeMap::new()), None);
    }

    #[test]
    fn accel_angle_follows_the_convention() {
        // Thigh upright, knee flexed by theta: the shank reads (g cos, -g sin, 0).
        for deg in [-20.0_f64, 0.0, 35.0, 90.0, 120.0] {
            let t = deg.to_radians();
            let eta2 = DVec3::new(G * t.cos(), -G * t.sin(), 0.0);
            let d = accel_only_angle_deg(DVec3::new(G, 0.0, 0.0), eta2).unwrap();
            assert!((d - deg).abs() < 1e-9, "{deg}: {d}");
        }
        assert_eq!(
            accel_only_angle_deg(DVec3::new(0.0, 0.0, G), DVec3::X),
            None
        );
    }

    #[test]
    fn batches_every_100_ms_of_session_time_and_sends_every_sample() {
        let mut v = LiveViewer::new(memory(), &meta_records(), LiveOptions::default()).unwrap();
        let all = samples(10);
        let mut peak_between = 0;
        for s in &all {
            v.push(s);
            peak_between = peak_between.max(v.buffered_rows());
        }
        let sum = v.finish();
        assert_eq!(sum.error, None);
        assert_eq!(sum.samples, all.len() as u64);
        // 10 s at 100 ms: boundaries at 0.1 .. 9.9 s flush during the pushes, finish once.
        assert_eq!(sum.flushes, 100);
        // A 100 ms batch: 10 rows of each of the 5 scalar entities, ~2 poses x 4 entities,
        // plus an event's 4 rows.
        assert!(
            sum.peak_buffered_rows <= 10 * 5 + 3 * 4 + 4,
            "{}",
            sum.peak_buffered_rows
        );
        assert_eq!(sum.peak_buffered_rows, peak_between);
        assert_eq!(sum.rows[paths::DELTA_R], 1000);
        assert_eq!(sum.rows[paths::ANGLE_GONIOMETER], 1000);
        assert_eq!(sum.rows[paths::RAW_THIGH_ACCEL], 1000);
        assert_eq!(sum.rows[paths::RAW_SHANK_ACCEL], 1000);
        assert_eq!(sum.rows[paths::ANGLE_ACCEL], 1000);
        assert_eq!(sum.rows[paths::EVENTS], 2);
        assert_eq!(sum.rows[paths::MARKERS], 2);
        assert_eq!(sum.rows["windows/trial_bend"], 4);
        // 20 Hz poses over 10 s.
        for p in [
            paths::THIGH,
            paths::SHANK,
            paths::THIGH_ACCEL_VECTOR,
            paths::SHANK_ACCEL_VECTOR,
        ] {
            assert_eq!(sum.rows[p], 200, "{p}");
        }
        assert!(!sum.rows.contains_key(paths::SHANK_REFERENCE));
    }

    #[test]
    fn stalled_time_is_bounded_by_the_row_limit() {
        let opts = LiveOptions {
            max_buffered_rows: 64,
            ..LiveOptions::default()
        };
        let mut v = LiveViewer::new(memory(), &[], opts).unwrap();
        // A device whose clock never advances: no time boundary is ever crossed.
        for i in 0..1000 {
            v.push(&Sample::Goniometer {
                t_ns: 5,
                delta_r: i as f64,
                sequence: i,
            });
            assert!(v.buffered_rows() < 64);
        }
        let sum = v.finish();
        assert_eq!(sum.peak_buffered_rows, 64);
        assert_eq!(sum.rows[paths::DELTA_R], 1000);
        assert_eq!(sum.flushes, 1000 / 64 + 1);
        assert!(
            !sum.rows.contains_key(paths::ANGLE_GONIOMETER),
            "no calibration, no theta_G"
        );
    }

    #[test]
    fn rerun_error_stops_the_view_once_and_frees_memory() {
        let mut v = LiveViewer::new(memory(), &meta_records(), LiveOptions::default()).unwrap();
        let all = samples(1);
        for s in &all[..50] {
            v.push(s);
        }
        v.fail(ViewError::Rerun("connection lost".into()));
        assert!(!v.is_active());
        assert_eq!(v.buffered_rows(), 0);
        for s in &all[50..] {
            v.push(s);
            assert_eq!(v.buffered_rows(), 0);
        }
        v.fail(ViewError::Rerun("second".into()));
        let sum = v.finish();
        assert_eq!(sum.samples, all.len() as u64);
        assert_eq!(sum.error.as_deref(), Some("rerun: connection lost"));
    }

    #[test]
    fn same_scalar_entities_and_rows_as_the_file_view() {
        let all = samples(3);
        let mut v = LiveViewer::new(memory(), &meta_records(), LiveOptions::default()).unwrap();
        // The same samples as a SessionData, as load_session would build it.
        let mut d = SessionData::empty();
        let t0 = all[0].t_ns();
        for s in &all {
            v.push(s);
            let t = ns_i64(s.t_ns() - t0);
            let st = ns_i64(s.t_ns());
            match s {
                Sample::Goniometer { delta_r, .. } => d.delta_r.push(t, st, &[*delta_r]).unwrap(),
                Sample::Accel {
                    segment: Segment::Thigh,
                    v,
                    ..
                } => d.thigh_accel.push(t, st, v).unwrap(),
                Sample::Accel { v, .. } => d.shank_accel.push(t, st, v).unwrap(),
                Sample::Event { kind, label, .. } => d.events.push(crate::Event {
                    session_ns: t,
                    sensor_ns: st,
                    kind: match kind {
                        McapEventKind::Begin => crate::EventKind::Begin,
                        McapEventKind::End => crate::EventKind::End,
                        McapEventKind::Mark => crate::EventKind::Mark,
                    },
                    label: label.clone(),
                    detail: String::new(),
                }),
                _ => {}
            }
        }
        d.duration_ns = ns_i64(all[all.len() - 1].t_ns() - t0);
        let live = v.finish();
        let file = log_session(&memory(), &d, &LogOptions::default()).unwrap();
        for p in [
            paths::DELTA_R,
            paths::RAW_THIGH_ACCEL,
            paths::RAW_SHANK_ACCEL,
            paths::EVENTS,
            paths::MARKERS,
            "windows/trial_bend",
        ] {
            assert_eq!(live.rows.get(p), file.rows.get(p), "{p}");
        }
        // Every temporal entity of the file view is also live (poses at a lower rate).
        for p in file.rows.keys() {
            if p.ends_with("sensor_frame") {
                continue; // identity until an alignment, static in the live view
            }
            assert!(live.rows.contains_key(p), "{p} missing live");
        }
    }
}
