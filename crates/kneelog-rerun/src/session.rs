//! The session as the viewer needs it: plain columns per channel, independent of MCAP, so
//! the logging layer can be tested on data built in memory.

use std::collections::BTreeMap;

use crate::ViewError;

/// One channel as columns: per row a session time, a sensor time and `width` values.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    /// Session time of each row, ns since the first message of the session.
    pub session_ns: Vec<i64>,
    /// Sensor (message timestamp) time of each row, ns as the device wrote it.
    pub sensor_ns: Vec<i64>,
    /// Row-major values, `width` per row.
    pub values: Vec<f64>,
    /// Values per row (1 for a scalar, 3 for an acceleration, 4 for a quaternion).
    pub width: usize,
}

impl Series {
    /// An empty series with `width` values per row.
    pub fn new(width: usize) -> Self {
        Self {
            width,
            ..Self::default()
        }
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.session_ns.len()
    }

    /// True when the series has no rows (the channel is absent).
    pub fn is_empty(&self) -> bool {
        self.session_ns.is_empty()
    }

    /// Appends one row; `row` must have `width` values.
    pub fn push(&mut self, session_ns: i64, sensor_ns: i64, row: &[f64]) -> Result<(), ViewError> {
        if row.len() != self.width {
            return Err(ViewError::Internal(format!(
                "row of {} values pushed to a series of width {}",
                row.len(),
                self.width
            )));
        }
        self.session_ns.push(session_ns);
        self.sensor_ns.push(sensor_ns);
        self.values.extend_from_slice(row);
        Ok(())
    }

    /// The values of row `i`.
    pub fn row(&self, i: usize) -> &[f64] {
        &self.values[i * self.width..(i + 1) * self.width]
    }

    /// Column `c` of every row.
    pub fn column(&self, c: usize) -> Vec<f64> {
        (0..self.len())
            .map(|i| self.values[i * self.width + c])
            .collect()
    }

    /// Sorts the rows by session time (stable, so equal times keep file order). MCAP files
    /// are read in log-time order already; this guards merged or repaired files.
    pub fn sort_by_session_time(&mut self) {
        if self.session_ns.windows(2).all(|w| w[0] <= w[1]) {
            return;
        }
        let mut idx: Vec<usize> = (0..self.len()).collect();
        idx.sort_by_key(|&i| self.session_ns[i]);
        *self = self.select(&idx);
    }

    /// The rows at `idx`, in that order.
    pub fn select(&self, idx: &[usize]) -> Series {
        let mut out = Series::new(self.width);
        for &i in idx {
            out.session_ns.push(self.session_ns[i]);
            out.sensor_ns.push(self.sensor_ns[i]);
            out.values.extend_from_slice(self.row(i));
        }
        out
    }

    /// Rows whose session time lies in `[from, to]`.
    pub fn window(&self, from: i64, to: i64) -> Series {
        let idx: Vec<usize> = (0..self.len())
            .filter(|&i| (from..=to).contains(&self.session_ns[i]))
            .collect();
        self.select(&idx)
    }

    /// The overview of a long series: rows inside `keep` (a full-rate window) stay as they
    /// are; elsewhere each `bin_ns` bin is reduced to its minimum and maximum row (per
    /// column for multi-value rows), in time order, so peaks survive the decimation.
    pub fn decimate_minmax(&self, bin_ns: i64, keep: Option<(i64, i64)>) -> Series {
        if bin_ns <= 0 || self.is_empty() {
            return self.clone();
        }
        let inside = |t: i64| keep.is_some_and(|(a, b)| (a..=b).contains(&t));
        let mut out = Series::new(self.width);
        let mut i = 0;
        while i < self.len() {
            let t = self.session_ns[i];
            if inside(t) {
                out.session_ns.push(t);
                out.sensor_ns.push(self.sensor_ns[i]);
                out.values.extend_from_slice(self.row(i));
                i += 1;
                continue;
            }
            let bin = t.div_euclid(bin_ns);
            let mut j = i;
            while j < self.len()
                && self.session_ns[j].div_euclid(bin_ns) == bin
                && !inside(self.session_ns[j])
            {
                j += 1;
            }
            self.push_bin_extremes(i, j, &mut out);
            i = j;
        }
        out
    }

    /// Appends the min and max rows of `[start, end)` to `out`.
    fn push_bin_extremes(&self, start: usize, end: usize, out: &mut Series) {
        if end - start <= 2 {
            for k in start..end {
                out.session_ns.push(self.session_ns[k]);
                out.sensor_ns.push(self.sensor_ns[k]);
                out.values.extend_from_slice(self.row(k));
            }
            return;
        }
        if self.width == 1 {
            // NaN never wins a comparison, so a bin of finite values keeps a finite extreme.
            let (mut lo, mut hi) = (start, start);
            for k in start..end {
                if self.values[k] < self.values[lo] || self.values[lo].is_nan() {
                    lo = k;
                }
                if self.values[k] > self.values[hi] || self.values[hi].is_nan() {
                    hi = k;
                }
            }
            let (a, b) = if lo <= hi { (lo, hi) } else { (hi, lo) };
            for k in [a, b] {
                out.session_ns.push(self.session_ns[k]);
                out.sensor_ns.push(self.sensor_ns[k]);
                out.values.extend_from_slice(self.row(k));
            }
            return;
        }
        // Multi-value rows: per column extremes, placed at the bin's first and last times.
        let mut lo = self.row(start).to_vec();
        let mut hi = lo.clone();
        for k in start..end {
            for (c, &v) in self.row(k).iter().enumerate() {
                if v < lo[c] || lo[c].is_nan() {
                    lo[c] = v;
                }
                if v > hi[c] || hi[c].is_nan() {
                    hi[c] = v;
                }
            }
        }
        for (k, row) in [(start, lo), (end - 1, hi)] {
            out.session_ns.push(self.session_ns[k]);
            out.sensor_ns.push(self.sensor_ns[k]);
            out.values.extend_from_slice(&row);
        }
    }

    /// Keeps at most one row per `step_ns` outside `keep` (poses cannot be min/max-reduced,
    /// so the 3D model is subsampled instead).
    pub fn subsample(&self, step_ns: i64, keep: Option<(i64, i64)>) -> Series {
        if step_ns <= 0 {
            return self.clone();
        }
        let mut idx = Vec::new();
        let mut last_bin = None;
        for i in 0..self.len() {
            let t = self.session_ns[i];
            if keep.is_some_and(|(a, b)| (a..=b).contains(&t)) {
                idx.push(i);
                last_bin = None;
                continue;
            }
            let bin = t.div_euclid(step_ns);
            if last_bin != Some(bin) {
                idx.push(i);
                last_bin = Some(bin);
            }
        }
        self.select(&idx)
    }
}

/// Kind of a session event, as in `kneelog.v1.SessionEvent.Kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum EventKind {
    /// A free mark.
    Mark,
    /// Start of the labelled window.
    Begin,
    /// End of the labelled window.
    End,
}

/// One `/events` record.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    /// Session time, ns.
    pub session_ns: i64,
    /// Sensor time, ns.
    pub sensor_ns: i64,
    /// Begin, end or mark.
    pub kind: EventKind,
    /// `static_stand`, `calibration_flexions`, `trial:<name>` or free text.
    pub label: String,
    /// Free-form detail.
    pub detail: String,
}

/// A labelled window found from BEGIN/END event pairs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Window {
    /// The event label (`trial:<name>`, `static_stand`, ...).
    pub label: String,
    /// Session time of BEGIN, ns.
    pub start_ns: i64,
    /// Session time of END, ns.
    pub end_ns: i64,
}

/// The segment lengths and sensor positions the 3D model is drawn with, in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Anthropometrics {
    /// Hip to knee.
    pub thigh_length_m: f64,
    /// Knee to ankle.
    pub shank_length_m: f64,
    /// Distance of the thigh accelerometer above the knee.
    pub thigh_sensor_offset_m: f64,
    /// Distance of the shank accelerometer below the knee.
    pub shank_sensor_offset_m: f64,
}

impl Default for Anthropometrics {
    /// A 1.75 m adult (segment lengths from Winter's proportions: 0.245 H and 0.246 H).
    fn default() -> Self {
        Self {
            thigh_length_m: 0.43,
            shank_length_m: 0.43,
            thigh_sensor_offset_m: 0.10,
            shank_sensor_offset_m: 0.10,
        }
    }
}

impl Anthropometrics {
    /// Reads the `kneelog.session` metadata; missing or unusable keys fall back to
    /// proportions of `height_m` (Winter), then to the defaults, so any session can be drawn.
    pub fn from_metadata(meta: &BTreeMap<String, String>) -> Self {
        let num = |k: &str| {
            meta.get(k)
                .and_then(|v| v.trim().parse::<f64>().ok())
                .filter(|v| v.is_finite() && *v > 0.0 && *v < 3.0)
        };
        let mut a = Self::default();
        if let Some(h) = num("height_m") {
            a.thigh_length_m = 0.245 * h;
            a.shank_length_m = 0.246 * h;
        }
        if let Some(v) = num("thigh_length_m") {
            a.thigh_length_m = v;
        }
        if let Some(v) = num("shank_length_m") {
            a.shank_length_m = v;
        }
        if let Some(v) = num("thigh_sensor_offset_m") {
            a.thigh_sensor_offset_m = v.min(a.thigh_length_m);
        }
        if let Some(v) = num("shank_sensor_offset_m") {
            a.shank_sensor_offset_m = v.min(a.shank_length_m);
        }
        a
    }
}

/// The result of `kneelog fuse`'s alignment step that the viewer draws.
#[derive(Debug, Clone, PartialEq)]
pub struct AlignmentInfo {
    /// Session time the alignment applies from, ns.
    pub session_ns: i64,
    /// Sensor time, ns.
    pub sensor_ns: i64,
    /// Thigh accelerometer-to-segment rotation, row-major.
    pub thigh: [f64; 9],
    /// Shank accelerometer-to-segment rotation, row-major.
    pub shank: [f64; 9],
    /// Static window used, session ns (converted from the message's own times).
    pub static_window: Option<(i64, i64)>,
    /// Flexion window used, session ns.
    pub flexion_window: Option<(i64, i64)>,
}

/// Everything the viewer shows of one session. Empty series mean absent channels: a raw
/// (not fused) session has every `/fusion/*` series empty.
#[derive(Debug, Clone, Default)]
pub struct SessionData {
    /// `kneelog.session` metadata record.
    pub metadata: BTreeMap<String, String>,
    /// Log time of the first message, ns (session time 0).
    pub origin_ns: u64,
    /// Session time of the last message, ns.
    pub duration_ns: i64,
    /// `/goniometer` delta R, ohm.
    pub delta_r: Series,
    /// `/thigh/accel`, m/s^2, sensor frame.
    pub thigh_accel: Series,
    /// `/shank/accel`, m/s^2, sensor frame.
    pub shank_accel: Series,
    /// `/thigh/orientation` quaternion (w, x, y, z), sensor to world.
    pub thigh_orientation: Series,
    /// `/shank/orientation` quaternion (w, x, y, z), sensor to world.
    pub shank_orientation: Series,
    /// `/reference/knee_angle` (external reference), degrees.
    pub reference_knee_angle: Series,
    /// `/fusion/theta_hy`, degrees.
    pub theta_hy: Series,
    /// `/fusion/frames` theta_g_deg, degrees.
    pub theta_g: Series,
    /// `/fusion/frames` theta_acc_deg, degrees.
    pub theta_acc: Series,
    /// `/fusion/frames` theta_r_deg (reference IMUs), degrees.
    pub theta_r: Series,
    /// `/fusion/frames` c1 (deg/ohm), c2 (deg).
    pub calibration: Series,
    /// `/fusion/frames` innovation columns: zeta_x, zeta_y, zeta_z, nis, gated (0/1), norm_difference, r_used.
    pub innovation: Series,
    /// `/fusion/frames` acc_weight: the accelerometer correction's weight (0..1), where
    /// the fusion recorded one.
    pub acc_weight: Series,
    /// `/fusion/misalignment`: value, tilt_deg.
    pub misalignment: Series,
    /// `/fusion/frames` thigh_q*: thigh orientation (w, x, y, z), segment to world.
    pub thigh_segment: Series,
    /// Shank orientation in the thigh (w, x, y, z): Rz(theta_hy) from `/fusion/frames`.
    pub shank_segment: Series,
    /// `/fusion/alignment`, when fused.
    pub alignment: Option<AlignmentInfo>,
    /// `/events`, in time order.
    pub events: Vec<Event>,
}

/// Column indices of [`SessionData::innovation`].
pub mod innovation_col {
    /// zeta x, m/s^2.
    pub const ZETA_X: usize = 0;
    /// zeta y, m/s^2.
    pub const ZETA_Y: usize = 1;
    /// zeta z, m/s^2.
    pub const ZETA_Z: usize = 2;
    /// Normalised innovation squared.
    pub const NIS: usize = 3;
    /// 1 when the update was gated (skipped), else 0.
    pub const GATED: usize = 4;
    /// | ||eta2|| - ||eta1|| |, m/s^2.
    pub const NORM_DIFFERENCE: usize = 5;
    /// Measurement noise variance used, (m/s^2)^2.
    pub const R_USED: usize = 6;
    /// Number of columns.
    pub const WIDTH: usize = 7;
}

impl SessionData {
    /// An empty session with every series at its right width.
    pub fn empty() -> Self {
        Self {
            delta_r: Series::new(1),
            thigh_accel: Series::new(3),
            shank_accel: Series::new(3),
            thigh_orientation: Series::new(4),
            shank_orientation: Series::new(4),
            reference_knee_angle: Series::new(1),
            theta_hy: Series::new(1),
            theta_g: Series::new(1),
            theta_acc: Series::new(1),
            theta_r: Series::new(1),
            calibration: Series::new(2),
            innovation: Series::new(innovation_col::WIDTH),
            acc_weight: Series::new(1),
            misalignment: Series::new(2),
            thigh_segment: Series::new(4),
            shank_segment: Series::new(4),
            ..Self::default()
        }
    }

    /// True when the session carries `kneelog fuse` output.
    pub fn is_fused(&self) -> bool {
        !self.theta_hy.is_empty()
    }

    /// The segment lengths and sensor offsets from the metadata.
    pub fn anthropometrics(&self) -> Anthropometrics {
        Anthropometrics::from_metadata(&self.metadata)
    }

    /// Labelled windows from BEGIN/END pairs, in start order. An END without a BEGIN is
    /// ignored; a BEGIN without an END runs to the end of the session.
    pub fn windows(&self) -> Vec<Window> {
        let mut open: BTreeMap<&str, i64> = BTreeMap::new();
        let mut out = Vec::new();
        for e in &self.events {
            match e.kind {
                EventKind::Begin => {
                    open.insert(&e.label, e.session_ns);
                }
                EventKind::End => {
                    if let Some(start) = open.remove(e.label.as_str()) {
                        out.push(Window {
                            label: e.label.clone(),
                            start_ns: start,
                            end_ns: e.session_ns,
                        });
                    }
                }
                EventKind::Mark => {}
            }
        }
        for (label, start) in open {
            out.push(Window {
                label: label.to_owned(),
                start_ns: start,
                end_ns: self.duration_ns.max(start),
            });
        }
        out.sort_by(|a, b| (a.start_ns, &a.label).cmp(&(b.start_ns, &b.label)));
        out
    }

    /// The names of the trials (`trial:<name>` windows), in time order.
    pub fn trial_names(&self) -> Vec<String> {
        self.windows()
            .into_iter()
            .filter_map(|w| w.label.strip_prefix("trial:").map(str::to_owned))
            .collect()
    }

    /// The session-time window of trial `name`.
    pub fn trial_window(&self, name: &str) -> Result<(i64, i64), ViewError> {
        let label = format!("trial:{name}");
        self.windows()
            .into_iter()
            .find(|w| w.label == label)
            .map(|w| (w.start_ns, w.end_ns))
            .ok_or_else(|| ViewError::NoSuchTrial {
                name: name.to_owned(),
                available: self.trial_names(),
            })
    }

    /// All series with their names, for summaries and checks.
    pub fn all_series(&self) -> [(&'static str, &Series); 15] {
        [
            ("delta_r", &self.delta_r),
            ("thigh_accel", &self.thigh_accel),
            ("shank_accel", &self.shank_accel),
            ("thigh_orientation", &self.thigh_orientation),
            ("shank_orientation", &self.shank_orientation),
            ("reference_knee_angle", &self.reference_knee_angle),
            ("theta_hy", &self.theta_hy),
            ("theta_g", &self.theta_g),
            ("theta_acc", &self.theta_acc),
            ("theta_r", &self.theta_r),
            ("calibration", &self.calibration),
            ("innovation", &self.innovation),
            ("misalignment", &self.misalignment),
            ("thigh_segment", &self.thigh_segment),
            ("shank_segment", &self.shank_segment),
        ]
    }

    /// Checks the invariants the logging relies on: equal column lengths, finite times.
    pub fn validate(&self) -> Result<(), ViewError> {
        for (name, s) in self.all_series() {
            if s.width == 0 && !s.is_empty() {
                return Err(ViewError::Internal(format!("series {name} has width 0")));
            }
            if s.sensor_ns.len() != s.len() || s.values.len() != s.len() * s.width {
                return Err(ViewError::Internal(format!(
                    "series {name}: {} session times, {} sensor times, {} values of width {}",
                    s.len(),
                    s.sensor_ns.len(),
                    s.values.len(),
                    s.width
                )));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(n: i64, dt: i64) -> Series {
        let mut s = Series::new(1);
        for i in 0..n {
            let v = ((i * 37) % 101) as f64;
            s.push(i * dt, 1_000 + i * dt, &[v]).unwrap();
        }
        s
    }

    #[test]
    fn decimation_keeps_extremes_and_window() {
        let s = ramp(10_000, 10_000_000); // 100 s at 100 Hz
        let d = s.decimate_minmax(1_000_000_000, Some((20_000_000_000, 21_000_000_000)));
        // 1 s bins: 2 rows per bin outside; the kept second has 101 rows at full rate.
        let inside = s.window(20_000_000_000, 21_000_000_000).len();
        assert_eq!(inside, 101);
        assert!(d.len() < 2 * 100 + inside, "{}", d.len());
        assert!(d.len() > 150);
        // The global min and max of the whole series are still there.
        let max = s.values.iter().cloned().fold(f64::MIN, f64::max);
        let min = s.values.iter().cloned().fold(f64::MAX, f64::min);
        assert!(d.values.contains(&max) && d.values.contains(&min));
        // Time order is preserved.
        assert!(d.session_ns.windows(2).all(|w| w[0] <= w[1]));
        // Sensor times travel with their rows.
        for i in 0..d.len() {
            assert_eq!(d.sensor_ns[i] - d.session_ns[i], 1_000);
        }
    }

    #[test]
    fn decimation_of_vectors_is_per_column() {
        let mut s = Series::new(2);
        for i in 0..100 {
            s.push(i, i, &[i as f64, -(i as f64)]).unwrap();
        }
        let d = s.decimate_minmax(50, None);
        assert_eq!(d.len(), 4);
        assert_eq!(d.row(0), &[0.0, -49.0]);
        assert_eq!(d.row(1), &[49.0, 0.0]);
        assert_eq!(d.row(3), &[99.0, -50.0]);
    }

    #[test]
    fn subsample_limits_rate_outside_window() {
        let s = ramp(1000, 10); // 10 ns apart
        let d = s.subsample(100, Some((500, 600)));
        assert_eq!(d.window(500, 600).len(), 11);
        // Bins 0-4 and 7-99 give one row each, bin 6 one for 610-690 (bin 5 is inside).
        assert_eq!(d.len(), 11 + 98 + 1);
    }

    #[test]
    fn windows_pair_begin_and_end() {
        let mut d = SessionData::empty();
        d.duration_ns = 100;
        let ev = |t, kind, label: &str| Event {
            session_ns: t,
            sensor_ns: t,
            kind,
            label: label.into(),
            detail: String::new(),
        };
        d.events = vec![
            ev(1, EventKind::Begin, "static_stand"),
            ev(5, EventKind::End, "static_stand"),
            ev(10, EventKind::Begin, "trial:walk"),
            ev(20, EventKind::End, "trial:walk"),
            ev(30, EventKind::End, "trial:orphan"),
            ev(40, EventKind::Begin, "trial:open"),
        ];
        assert_eq!(d.trial_names(), vec!["walk", "open"]);
        assert_eq!(d.trial_window("walk").unwrap(), (10, 20));
        assert_eq!(d.trial_window("open").unwrap(), (40, 100));
        match d.trial_window("nope") {
            Err(ViewError::NoSuchTrial { available, .. }) => assert_eq!(available.len(), 2),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn anthropometrics_fall_back_to_height() {
        let mut m = BTreeMap::new();
        m.insert("height_m".to_owned(), "2.0".to_owned());
        m.insert("shank_length_m".to_owned(), "NaN".to_owned());
        m.insert("thigh_sensor_offset_m".to_owned(), "0.12".to_owned());
        let a = Anthropometrics::from_metadata(&m);
        assert!((a.thigh_length_m - 0.49).abs() < 1e-12);
        assert!((a.shank_length_m - 0.492).abs() < 1e-12);
        assert_eq!(a.thigh_sensor_offset_m, 0.12);
    }
}
