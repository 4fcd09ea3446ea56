//! kneelog-sim: physically based synthetic knee-band subjects and protocols.
//!
//! A [`Simulator`] streams the records a real knee band would produce — textile goniometer
//! resistance, raw thigh/shank accelerometers and gyroscopes, reference-IMU orientations —
//! plus the true knee angle and protocol events. Everything is computed from rigid-body
//! kinematics of a hinge-knee leg (docs/simulator.md); it is pure and seeded: the same
//! configuration always yields the same records, bit for bit, and nothing is held in
//! memory beyond one sample tick, so 24-hour sessions stream.
//!
//! ```
//! use kneelog_sim::{Protocol, Sample, SimConfig, Simulator};
//! let sim = Simulator::new(SimConfig { protocol: Protocol::Tognetti2015, subject: 1,
//!     seed: None, duration_s: Some(2.0), ..SimConfig::default() })?;
//! assert_eq!(sim.metadata()[0].0, "kneelog.session");
//! let expected = sim.record_count();
//! let goniometer = sim.clone().filter(|r| matches!(r, Sample::Goniometer { .. })).count();
//! assert_eq!(goniometer, 200);
//! assert_eq!(sim.count() as u64, expected);
//! # Ok::<(), kneelog_sim::SimError>(())
//! ```

mod gait;
mod gonio;
mod imu;
mod jet;
pub mod math;
mod motion;
mod protocol;
pub mod quant;
mod rng;
mod sport;
mod subject;
mod track;

pub use gonio::TextileGoniometer;
pub use imu::ImuErrorModel;
pub use motion::{Kinematics, SegmentKinematics, accel_knee_angle_deg, to_segment};
pub use subject::{
    G, GonioParams, ImuErrors, Mount, ReferenceErrors, SUBJECT_COUNT, Side, Subject, default_seed,
};

use math::{M3, V3, exp_so3, flat, mm, quat_from_matrix};
use motion::{GaitState, Leg};
use rng::Rng;
use std::collections::{BTreeMap, VecDeque};
use std::f64::consts::{PI, TAU};
use std::str::FromStr;

/// Session epoch: 2026-01-01T00:00:00Z in ns since the Unix epoch.
pub const EPOCH_NS: u64 = 1_767_225_600 * 1_000_000_000;

/// Default duration of the `daily` protocol when none is configured, s.
pub const DAILY_DEFAULT_DURATION_S: f64 = 3600.0;

/// Errors from building a simulator.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SimError {
    /// The subject number is outside 1..=5.
    #[error("unknown subject {0}: subjects are 1..={max}", max = SUBJECT_COUNT)]
    UnknownSubject(u32),
    /// The protocol name is not known.
    #[error("unknown protocol {0:?}: expected \"tognetti2015\", \"daily\", \"tug\" or \"sport\"")]
    UnknownProtocol(String),
    /// The placement name is not known.
    #[error("unknown placement {0:?}: expected \"band\" or \"mid-segment\"")]
    UnknownPlacement(String),
    /// The sample rate is not a finite number in 10..=1000 Hz.
    #[error("invalid sample rate {0} Hz: must be finite and within 10..=1000")]
    InvalidRate(f64),
    /// The duration is not a finite positive number of at most 8 days.
    #[error("invalid duration {0} s: must be finite, > 0 and at most 691200 (8 days)")]
    InvalidDuration(f64),
    /// The IMU error preset name is not known.
    #[error("unknown IMU error model {0:?}: expected \"basic\" or \"typical\"")]
    UnknownImuErrors(String),
    /// An IMU error parameter is out of range.
    #[error("invalid IMU error model: {0}")]
    InvalidImuErrors(String),
    /// A sensor slip was requested with a bad time or rotation, or after streaming began.
    #[error("invalid sensor slip: {0}")]
    InvalidSlip(String),
}

/// Which protocol the subject performs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Protocol {
    /// The paper's session: static stand, calibration flexions, six trials.
    #[default]
    Tognetti2015,
    /// Hours of mixed standing, sitting, walking and stairs.
    Daily,
    /// Timed Up and Go: seated, then three trials of standing up, walking 3 m and back,
    /// and sitting down.
    Tug,
    /// Drop landings from a 30 cm box, 45-degree cuts, countermovement jumps and running:
    /// impacts of 5-10 g at the shank.
    Sport,
}

impl Protocol {
    /// The protocol's name as accepted by [`FromStr`].
    pub fn as_str(self) -> &'static str {
        match self {
            Protocol::Tognetti2015 => "tognetti2015",
            Protocol::Daily => "daily",
            Protocol::Tug => "tug",
            Protocol::Sport => "sport",
        }
    }
}

impl FromStr for Protocol {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        match s {
            "tognetti2015" => Ok(Protocol::Tognetti2015),
            "daily" => Ok(Protocol::Daily),
            "tug" => Ok(Protocol::Tug),
            "sport" => Ok(Protocol::Sport),
            other => Err(SimError::UnknownProtocol(other.to_owned())),
        }
    }
}

impl std::fmt::Display for Protocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What to simulate.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Protocol to perform.
    pub protocol: Protocol,
    /// Subject number, 1..=5.
    pub subject: u32,
    /// Seed; `None` uses the subject's default seed.
    pub seed: Option<u64>,
    /// Session length, s; `None` = the protocol's natural length (daily: 1 h). The
    /// tognetti2015 protocol is truncated or padded with quiet standing.
    pub duration_s: Option<f64>,
    /// IMU (and goniometer) sample rate, Hz.
    pub rate_hz: f64,
    /// Where the IMUs sit along the segments.
    pub placement: Placement,
    /// The protocol opens with the static stand and three slow calibration flexions (with
    /// their event marks); off, it opens with an unmarked quiet stand only, as an archive
    /// recorded without an operator does.
    pub calibration: bool,
    /// How the raw IMU channels err beyond white noise and turn-on bias (default
    /// [`ImuErrorModel::basic`]).
    pub imu_errors: ImuErrorModel,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            protocol: Protocol::Tognetti2015,
            subject: 1,
            seed: None,
            duration_s: None,
            rate_hz: 100.0,
            placement: Placement::Band,
            calibration: true,
            imu_errors: ImuErrorModel::basic(),
        }
    }
}

/// Where the IMUs sit along their segments (distance of the sensor from the knee's joint
/// line along the segment).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Placement {
    /// In the knee band's pockets, 5-8 cm from the joint line.
    #[default]
    Band,
    /// Strapped to the middle of the segment, 15-25 cm from the joint line (where
    /// rotational accelerations are several times larger).
    MidSegment,
}

impl Placement {
    /// The placement's name as accepted by [`FromStr`].
    pub fn as_str(self) -> &'static str {
        match self {
            Placement::Band => "band",
            Placement::MidSegment => "mid-segment",
        }
    }

    /// Range of the sensor's distance from the joint line, m.
    pub fn distance_range_m(self) -> (f64, f64) {
        match self {
            Placement::Band => (0.05, 0.08),
            Placement::MidSegment => (0.15, 0.25),
        }
    }
}

impl FromStr for Placement {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        match s {
            "band" => Ok(Placement::Band),
            "mid-segment" => Ok(Placement::MidSegment),
            other => Err(SimError::UnknownPlacement(other.to_owned())),
        }
    }
}

pub use kneelog_types::{EventKind, Sample, Segment};

/// A protocol event placed on the IMU sample grid.
#[derive(Debug, Clone)]
struct PlannedEvent {
    k: u64,
    kind: EventKind,
    label: String,
    detail: String,
}

/// An active heel-strike transient.
#[derive(Debug, Clone, Copy)]
struct Transient {
    t0: f64,
    axial: f64,
    dur: f64,
    wobble: f64,
    wobble_hz: f64,
    wobble_tau: f64,
}

/// Heel-strike shock shape (see docs/simulator.md).
const SHOCK_DIR: V3 = [0.96, -0.26, 0.08];
const WOBBLE_DIR: V3 = [0.2, 0.93, 0.3];
const THIGH_SHOCK_GAIN: f64 = 0.25;
const THIGH_SHOCK_DELAY_S: f64 = 0.004;

/// A unit-variance first-order Gauss-Markov process.
#[derive(Debug, Clone, Copy, Default)]
struct GaussMarkov3 {
    x: V3,
}

impl GaussMarkov3 {
    fn step(&mut self, a: f64, rng: &mut Rng) {
        let b = (1.0 - a * a).sqrt();
        for x in &mut self.x {
            *x = a * *x + b * rng.normal();
        }
    }
}

/// Streaming simulator: iterate it to get the session's records.
#[derive(Debug, Clone)]
pub struct Simulator {
    cfg: SimConfig,
    seed: u64,
    subject: Subject,
    leg: Leg,
    duration_s: f64,
    n_ticks: u64,
    period_ns: f64,
    gonio_offset_ns: u64,
    events: Vec<PlannedEvent>,
    next_event: usize,
    k: u64,
    queue: VecDeque<Sample>,
    finished: bool,
    // Noise streams, one per consumer so that they never shift one another.
    rng_accel: [Rng; 2],
    rng_gyro: [Rng; 2],
    rng_ref: Rng,
    gonio: TextileGoniometer,
    rng_shock: Rng,
    ref_common: GaussMarkov3,
    ref_ind: [GaussMarkov3; 2],
    transients: Vec<Transient>,
    prev_gait: Option<(usize, f64)>,
    phase_cursor: usize,
    slip_segment: Option<Segment>,
    /// The IMU error model is not `basic`: misalignment, gyro scale, g-sensitivity, drift.
    extra_errors: bool,
    rng_drift: [Rng; 2],
    gyro_drift: [GaussMarkov3; 2],
    /// Each IMU's accelerometer and gyroscope converters (16 bits over the rated range).
    adc_accel: [quant::Adc; 2],
    adc_gyro: [quant::Adc; 2],
}

fn kv_map<const N: usize>(entries: [(&str, String); N]) -> BTreeMap<String, String> {
    entries
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v))
        .collect()
}

fn put(m: &mut BTreeMap<String, String>, k: &str, v: &str) {
    m.insert(k.to_owned(), v.to_owned());
}

fn fmt_list(v: &[f64]) -> String {
    v.iter()
        .map(|x| format!("{x}"))
        .collect::<Vec<_>>()
        .join(",")
}

impl Simulator {
    /// Builds a simulator; validates the configuration and lays out the protocol.
    pub fn new(cfg: SimConfig) -> Result<Self, SimError> {
        if !cfg.rate_hz.is_finite() || !(10.0..=1000.0).contains(&cfg.rate_hz) {
            return Err(SimError::InvalidRate(cfg.rate_hz));
        }
        if let Some(d) = cfg.duration_s
            && (!d.is_finite() || d <= 0.0 || d > 691_200.0)
        {
            return Err(SimError::InvalidDuration(d));
        }
        cfg.imu_errors.validate()?;
        let seed = cfg.seed.unwrap_or_else(|| default_seed(cfg.subject));
        let mut subject = Subject::generate_at(cfg.subject, seed, cfg.placement)
            .ok_or(SimError::UnknownSubject(cfg.subject))?;
        // Its own stream, so the subject's other draws stay those of a basic session.
        let mut rng_imu = Rng::new(seed, 20);
        cfg.imu_errors.draw(&mut subject.thigh_imu, &mut rng_imu);
        cfg.imu_errors.draw(&mut subject.shank_imu, &mut rng_imu);
        let mut rng_leg = Rng::new(seed, 2);
        let mut leg = Leg::new(&subject, &mut rng_leg);
        subject.reference_s = npose_reference_s(&subject, &leg);
        let mut rng_protocol = Rng::new(seed, 3);
        let duration_s = match cfg.protocol {
            Protocol::Tognetti2015 => {
                protocol::tognetti2015(&mut leg, &subject, &mut rng_protocol, cfg.calibration);
                let natural = leg.end();
                let d = cfg.duration_s.unwrap_or(natural);
                if d > natural {
                    leg.push(d - natural, motion::Motion::Stand, None, String::new());
                }
                d
            }
            Protocol::Tug => {
                protocol::tug(&mut leg, &mut rng_protocol, cfg.calibration, cfg.duration_s);
                cfg.duration_s.unwrap_or(leg.end())
            }
            Protocol::Sport => {
                let lat = subject.side.lateral_sign();
                protocol::sport(&mut leg, &mut rng_protocol, cfg.calibration, lat);
                let natural = leg.end();
                let d = cfg.duration_s.unwrap_or(natural);
                if d > natural {
                    leg.push(d - natural, motion::Motion::Stand, None, String::new());
                }
                d
            }
            Protocol::Daily => {
                let d = cfg.duration_s.unwrap_or(DAILY_DEFAULT_DURATION_S);
                protocol::daily(&mut leg, &mut rng_protocol, d, cfg.calibration);
                d
            }
        };
        let n_ticks = (duration_s * cfg.rate_hz).round().max(1.0) as u64;
        let period_ns = 1e9 / cfg.rate_hz;
        let gonio_offset_ns = subject.gonio.phase_offset_ns.min((0.35 * period_ns) as u64);
        let to_k = |t: f64| ((t * cfg.rate_hz).round() as u64).min(n_ticks);
        let mut events = Vec::new();
        for p in &leg.phases {
            let Some(label) = &p.label else { continue };
            let k0 = (p.t0 * cfg.rate_hz).round() as u64;
            if k0 >= n_ticks {
                break;
            }
            let k1 = to_k(p.t1);
            let truncated = (p.t1 * cfg.rate_hz).round() as u64 > n_ticks;
            events.push(PlannedEvent {
                k: k0,
                kind: EventKind::Begin,
                label: label.clone(),
                detail: p.detail.clone(),
            });
            let detail = if truncated {
                "truncated".to_owned()
            } else {
                String::new()
            };
            events.push(PlannedEvent {
                k: k1,
                kind: EventKind::End,
                label: label.clone(),
                detail,
            });
        }
        // Ends before begins at the same instant keeps intervals from overlapping.
        events.sort_by_key(|e| (e.k, e.kind != EventKind::End));
        let gonio = TextileGoniometer::new(subject.gonio.clone(), seed);
        let extra_errors = cfg.imu_errors != ImuErrorModel::basic();
        let imus = [&subject.thigh_imu, &subject.shank_imu];
        let adc_accel = imus.map(|i| quant::Adc::new(quant::IMU_ADC_BITS, i.accel_range_m_s2));
        let adc_gyro = imus.map(|i| quant::Adc::new(quant::IMU_ADC_BITS, i.gyro_range_rad_s));
        Ok(Self {
            cfg,
            seed,
            subject,
            leg,
            duration_s,
            n_ticks,
            period_ns,
            gonio_offset_ns,
            events,
            next_event: 0,
            k: 0,
            queue: VecDeque::with_capacity(16),
            finished: false,
            rng_accel: [Rng::new(seed, 10), Rng::new(seed, 11)],
            rng_gyro: [Rng::new(seed, 12), Rng::new(seed, 13)],
            rng_ref: Rng::new(seed, 14),
            gonio,
            rng_shock: Rng::new(seed, 16),
            ref_common: GaussMarkov3::default(),
            ref_ind: [GaussMarkov3::default(); 2],
            transients: Vec::new(),
            prev_gait: None,
            phase_cursor: 0,
            slip_segment: None,
            extra_errors,
            rng_drift: [Rng::new(seed, 21), Rng::new(seed, 22)],
            gyro_drift: [GaussMarkov3::default(); 2],
            adc_accel,
            adc_gyro,
        })
    }

    /// Makes one IMU slip in its pocket at `t_s` (seconds from the start): from then on
    /// its true sensor-to-segment rotation is `exp(rotation_deg) R_a`, the rotation vector
    /// given in the segment frame, degrees. The slip is instantaneous, the producer's S and
    /// the metadata's `*_mount_rotation` keep the pre-slip values (the `slip_*` truth keys
    /// give the new one), and a `Mark` event `sensor_slip` is emitted. For testing the
    /// alignment-health monitoring; must be called before iterating.
    pub fn with_sensor_slip(
        mut self,
        segment: Segment,
        t_s: f64,
        rotation_deg: [f64; 3],
    ) -> Result<Self, SimError> {
        if self.k > 0 || !self.queue.is_empty() {
            return Err(SimError::InvalidSlip(
                "the stream has already started".to_owned(),
            ));
        }
        if !t_s.is_finite() || t_s <= 0.0 || t_s >= self.duration_s {
            return Err(SimError::InvalidSlip(format!(
                "time {t_s} s is outside the session (0, {})",
                self.duration_s
            )));
        }
        let norm_deg = math::norm(&rotation_deg);
        if !norm_deg.is_finite() || norm_deg > 90.0 {
            return Err(SimError::InvalidSlip(format!(
                "rotation of {norm_deg} deg (at most 90)"
            )));
        }
        // Snap to the sample grid so the raw channels, the kinematics and the event agree.
        let k = (t_s * self.cfg.rate_hz).ceil() as u64;
        let t_snap = (self.imu_time_ns(k) - EPOCH_NS) as f64 * 1e-9;
        let seg = match segment {
            Segment::Thigh => 0,
            Segment::Shank => 1,
        };
        let before = if seg == 0 {
            self.subject.thigh_mount.rotation
        } else {
            self.subject.shank_mount.rotation
        };
        let after = mm(&exp_so3(&rotation_deg.map(f64::to_radians)), &before);
        self.leg.slip = Some((t_snap, seg, after));
        self.slip_segment = Some(segment);
        let detail = format!(
            "segment={} rotation_deg={}",
            segment.as_str(),
            fmt_list(&rotation_deg)
        );
        self.events.push(PlannedEvent {
            k,
            kind: EventKind::Mark,
            label: "sensor_slip".to_owned(),
            detail,
        });
        self.events.sort_by_key(|e| (e.k, e.kind != EventKind::End));
        Ok(self)
    }

    /// Session length, s.
    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// The subject (anthropometrics, mountings, error parameters) of this session.
    pub fn subject(&self) -> &Subject {
        &self.subject
    }

    /// The configuration this simulator was built from.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// The seed actually used.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Number of IMU sample ticks in the session.
    pub fn tick_count(&self) -> u64 {
        self.n_ticks
    }

    /// Exact number of records the full stream yields (8 per tick plus the events), for
    /// progress bars.
    pub fn record_count(&self) -> u64 {
        8 * self.n_ticks + self.events.len() as u64
    }

    /// Timestamp (ns since the Unix epoch) of IMU tick `k`.
    pub fn imu_time_ns(&self, k: u64) -> u64 {
        EPOCH_NS + (k as f64 * self.period_ns).round() as u64
    }

    /// Exact, noise-free kinematics at `t_s` seconds after the session start (no
    /// heel-strike transients: those are a sensor-level artefact, see docs/simulator.md).
    pub fn kinematics_at(&self, t_s: f64) -> Kinematics {
        let pose = self.leg.pose(t_s);
        self.leg.kinematics(t_s, &pose)
    }

    /// True knee flexion (degrees) at `t_ns` (ns since the Unix epoch).
    pub fn knee_angle_at(&self, t_ns: u64) -> f64 {
        let t = t_ns.saturating_sub(EPOCH_NS) as f64 * 1e-9;
        self.leg.pose(t).theta.v.to_degrees()
    }

    /// True initial contacts of the instrumented leg, ns since the Unix epoch: the instants
    /// its gait phase passes a whole cycle while the walk's envelope is above 0.5,
    /// interpolated between IMU ticks. These are the instants the heel-strike transients
    /// start at (walks, stairs and running; not the keyframed landings and cuts).
    pub fn initial_contacts_ns(&self) -> Vec<u64> {
        let dt = 1.0 / self.cfg.rate_hz;
        let mut prev: Option<(usize, f64)> = None;
        let mut out = Vec::new();
        for k in 0..self.n_ticks {
            let t = (self.imu_time_ns(k) - EPOCH_NS) as f64 * 1e-9;
            let idx = self.leg.phase_index(t);
            let Some(gs) = self.leg.pose_in(idx, t).gait else {
                prev = None;
                continue;
            };
            if let Some(t0) = heel_strike_time(prev, idx, &gs, t, dt) {
                out.push(EPOCH_NS + (t0 * 1e9).round() as u64);
            }
            prev = Some((idx, gs.phase_cycles));
        }
        out
    }

    /// Nominal goniometer calibration (Eq. 4) from the bench readings: (c1, c2) in
    /// deg/ohm and deg, so theta_g = c1 dR + c2.
    pub fn nominal_calibration(&self) -> (f64, f64) {
        let (r1, r2) = self.subject.gonio.bench_readings;
        let (t1, t2) = (0.0, 90.0);
        ((t1 - t2) / (r1 - r2), (r1 * t2 - r2 * t1) / (r1 - r2))
    }

    /// Session metadata records: `kneelog.session`, `kneelog.goniometer_calibration`,
    /// `kneelog.reference_alignment`, `kneelog.truth`.
    pub fn metadata(&self) -> Vec<(String, BTreeMap<String, String>)> {
        use kneelog_types::meta::{
            self, goniometer_calibration as gc, reference_alignment, session,
        };
        let s = &self.subject;
        let g = &s.gonio;
        let mut session = kv_map([
            (session::SUBJECT, format!("S{}", s.id)),
            (session::SIDE, s.side.as_str().to_owned()),
            (session::PROTOCOL, self.cfg.protocol.as_str().to_owned()),
            (session::NOMINAL_RATE_HZ, self.cfg.rate_hz.to_string()),
            (
                session::SOFTWARE_VERSION,
                env!("CARGO_PKG_VERSION").to_owned(),
            ),
            (session::SOURCE, "sim".to_owned()),
            (session::HEIGHT_M, s.height_m.to_string()),
            (session::THIGH_LENGTH_M, s.thigh_length_m.to_string()),
            (session::SHANK_LENGTH_M, s.shank_length_m.to_string()),
            (
                "thigh_sensor_offset_m",
                s.thigh_sensor_offset_m().to_string(),
            ),
            (
                "shank_sensor_offset_m",
                s.shank_sensor_offset_m().to_string(),
            ),
            ("seed", self.seed.to_string()),
            ("duration_s", self.duration_s.to_string()),
            ("epoch_ns", EPOCH_NS.to_string()),
        ]);
        // Only when not the defaults, so default sessions keep their bytes.
        if self.cfg.placement != Placement::Band {
            put(&mut session, "placement", self.cfg.placement.as_str());
        }
        if !self.cfg.calibration {
            put(&mut session, "calibration", "none");
        }
        if self.extra_errors {
            put(&mut session, "imu_errors", self.cfg.imu_errors.name());
        }
        let cal = kv_map([
            (gc::THETA1_DEG, "0".to_owned()),
            (gc::DELTA_R1, g.bench_readings.0.to_string()),
            (gc::THETA2_DEG, "90".to_owned()),
            (gc::DELTA_R2, g.bench_readings.1.to_string()),
        ]);
        let align = kv_map([
            (
                reference_alignment::THIGH_S,
                fmt_list(&flat(&s.reference_s[0])),
            ),
            (
                reference_alignment::SHANK_S,
                fmt_list(&flat(&s.reference_s[1])),
            ),
        ]);
        vec![
            (meta::SESSION.to_owned(), session),
            (meta::GONIOMETER_CALIBRATION.to_owned(), cal),
            (meta::REFERENCE_ALIGNMENT.to_owned(), align),
            (meta::TRUTH.to_owned(), self.truth_metadata()),
        ]
    }

    /// The `kneelog.truth` record: every drawn parameter a tool may compare against.
    fn truth_metadata(&self) -> BTreeMap<String, String> {
        let s = &self.subject;
        let g = &s.gonio;
        let mut truth = kv_map([
            (
                "thigh_mount_rotation",
                fmt_list(&flat(&s.thigh_mount.rotation)),
            ),
            (
                "shank_mount_rotation",
                fmt_list(&flat(&s.shank_mount.rotation)),
            ),
            (
                "thigh_mount_position_m",
                fmt_list(&s.thigh_mount.position_m),
            ),
            (
                "shank_mount_position_m",
                fmt_list(&s.shank_mount.position_m),
            ),
            ("thigh_mount_angle_deg", s.thigh_mount.angle_deg.to_string()),
            ("shank_mount_angle_deg", s.shank_mount.angle_deg.to_string()),
            ("gonio_sensitivity_ohm_per_deg", g.sensitivity.to_string()),
            ("gonio_offset_ohm", g.offset.to_string()),
            (
                "gonio_bench_sensitivity_ohm_per_deg",
                g.bench_sensitivity.to_string(),
            ),
            ("gonio_bench_offset_ohm", g.bench_offset.to_string()),
            (
                "gonio_sensitivity_drift_fraction",
                g.sensitivity_drift.to_string(),
            ),
            ("gonio_offset_drift_deg", g.offset_drift_deg.to_string()),
            ("gonio_drift_tau_s", g.drift_tau_s.to_string()),
            (
                "gonio_wander_sensitivity_fraction",
                g.wander_sensitivity.to_string(),
            ),
            ("gonio_wander_offset_deg", g.wander_offset_deg.to_string()),
            ("gonio_hysteresis_width_deg", g.hysteresis_deg.to_string()),
            ("gonio_creep_fraction", g.creep_fraction.to_string()),
            ("gonio_creep_tau_s", g.creep_tau_s.to_string()),
            ("gonio_noise_deg", g.noise_deg.to_string()),
            ("gonio_nonlinearity", g.nonlinearity.to_string()),
            ("gonio_phase_offset_ns", self.gonio_offset_ns.to_string()),
            ("standing_knee_deg", s.standing_knee_deg.to_string()),
            ("leg_roll_deg", s.leg_roll_deg.to_string()),
            ("leg_yaw_deg", s.leg_yaw_deg.to_string()),
            ("walk_speeds_m_s", fmt_list(&s.walk_speeds_m_s)),
        ]);
        for (name, imu) in [("thigh", &s.thigh_imu), ("shank", &s.shank_imu)] {
            let mut keys = vec![
                ("accel_bias_m_s2", fmt_list(&imu.accel_bias)),
                ("accel_scale", fmt_list(&imu.accel_scale)),
                ("gyro_bias_rad_s", fmt_list(&imu.gyro_bias)),
                ("accel_noise_density", imu.accel_noise_density.to_string()),
                ("gyro_noise_density", imu.gyro_noise_density.to_string()),
            ];
            if self.extra_errors {
                keys.extend([
                    ("accel_range_m_s2", imu.accel_range_m_s2.to_string()),
                    (
                        "accel_misalignment",
                        fmt_list(&flat(&imu.accel_misalignment)),
                    ),
                    ("gyro_range_rad_s", imu.gyro_range_rad_s.to_string()),
                    ("gyro_scale", fmt_list(&imu.gyro_scale)),
                    ("gyro_misalignment", fmt_list(&flat(&imu.gyro_misalignment))),
                    (
                        "gyro_g_sensitivity_rad_s_per_m_s2",
                        fmt_list(&flat(&imu.gyro_g_sensitivity)),
                    ),
                    ("gyro_drift_rad_s", imu.gyro_drift_rad_s.to_string()),
                    ("gyro_drift_tau_s", imu.gyro_drift_tau_s.to_string()),
                ]);
            }
            for (k, v) in keys {
                truth.insert(format!("{name}_{k}"), v);
            }
        }
        if let (Some((ts, _, after)), Some(seg)) = (&self.leg.slip, self.slip_segment) {
            put(&mut truth, "slip_t_s", &ts.to_string());
            put(&mut truth, "slip_segment", seg.as_str());
            put(
                &mut truth,
                "slip_mount_rotation_after",
                &fmt_list(&flat(after)),
            );
        }
        truth
    }

    fn gonio_sample(&mut self, t: f64, theta_deg: f64, dt: f64) -> f64 {
        quant::gonio_adc().quantise(self.gonio.sample(t, theta_deg, dt))
    }

    fn detect_heel_strike(&mut self, idx: usize, t: f64, gs: Option<GaitState>, dt: f64) {
        let Some(gs) = gs else {
            self.prev_gait = None;
            return;
        };
        if let Some(t0) = heel_strike_time(self.prev_gait, idx, &gs, t, dt) {
            let r = &mut self.rng_shock;
            let axial = gs.shock_g * G * gs.envelope * r.range(0.85, 1.15);
            self.transients.push(Transient {
                t0,
                axial,
                dur: r.range(0.02, 0.03),
                wobble: axial * r.range(0.12, 0.2),
                wobble_hz: r.range(12.0, 18.0),
                wobble_tau: r.range(0.03, 0.05),
            });
        }
        self.prev_gait = Some((idx, gs.phase_cycles));
    }

    /// Touch-downs of a keyframed movement (landings, cuts) inside the last sample period
    /// start a shock like a heel strike's.
    fn detect_touch_down(&mut self, idx: usize, t: f64, dt: f64) {
        let Some(p) = self.leg.phases.get(idx) else {
            return;
        };
        let motion::Motion::Track(tr) = &p.motion else {
            return;
        };
        let (lo, hi) = (t - dt - p.t0, t - p.t0);
        let first = tr.impacts.partition_point(|im| im.t <= lo);
        for im in tr.impacts[first..].iter().take_while(|im| im.t <= hi) {
            let r = &mut self.rng_shock;
            let axial = im.g * G;
            self.transients.push(Transient {
                t0: p.t0 + im.t,
                axial,
                dur: im.dur,
                wobble: axial * r.range(0.12, 0.2),
                wobble_hz: r.range(12.0, 18.0),
                wobble_tau: r.range(0.03, 0.05),
            });
        }
    }

    /// Transient specific force (segment frame) on the shank and thigh at time t.
    fn transient_force(&mut self, t: f64) -> [V3; 2] {
        let mut out = [[0.0; 3]; 2];
        self.transients
            .retain(|tr| t - tr.t0 < tr.dur.max(6.0 * tr.wobble_tau) + THIGH_SHOCK_DELAY_S);
        for tr in &self.transients {
            for (seg, (gain, delay)) in [
                (1usize, (1.0, 0.0)),
                (0usize, (THIGH_SHOCK_GAIN, THIGH_SHOCK_DELAY_S)),
            ] {
                let s = t - tr.t0 - delay;
                if s < 0.0 {
                    continue;
                }
                let ax = if s < tr.dur {
                    tr.axial * (PI * s / tr.dur).sin()
                } else {
                    0.0
                };
                let wb = tr.wobble * (-s / tr.wobble_tau).exp() * (TAU * tr.wobble_hz * s).sin();
                for i in 0..3 {
                    out[seg][i] += gain * (ax * SHOCK_DIR[i] + wb * WOBBLE_DIR[i]);
                }
            }
        }
        out
    }

    fn generate_tick(&mut self) {
        let k = self.k;
        let t_ns = self.imu_time_ns(k);
        let t = (t_ns - EPOCH_NS) as f64 * 1e-9;
        let dt = 1.0 / self.cfg.rate_hz;
        while self.phase_cursor + 1 < self.leg.phases.len()
            && self.leg.phases[self.phase_cursor + 1].t0 <= t
        {
            self.phase_cursor += 1;
        }
        let idx = self.phase_cursor;
        let pose = self.leg.pose_in(idx, t);
        let kin = self.leg.kinematics(t, &pose);
        self.detect_heel_strike(idx, t, pose.gait, dt);
        self.detect_touch_down(idx, t, dt);
        let shock = self.transient_force(t);
        let lat = self.subject.side.lateral_sign();

        // Reference orientation errors: a common (world-frame) part that cancels in the
        // knee angle and an independent part per sensor; both grow with motion intensity.
        let re = self.subject.reference_errors.clone();
        let a_c = (-dt / re.common_tau_s).exp();
        let a_i = (-dt / re.independent_tau_s).exp();
        self.ref_common.step(a_c, &mut self.rng_ref);
        for s in 0..2 {
            self.ref_ind[s].step(a_i, &mut self.rng_ref);
        }
        if self.extra_errors {
            for s in 0..2 {
                let tau = [&self.subject.thigh_imu, &self.subject.shank_imu][s].gyro_drift_tau_s;
                self.gyro_drift[s].step((-dt / tau).exp(), &mut self.rng_drift[s]);
            }
        }
        let segs = [(Segment::Thigh, &kin.thigh), (Segment::Shank, &kin.shank)];
        let mut accel = [[0.0; 3]; 2];
        let mut gyro = [[0.0; 3]; 2];
        let mut quat = [[0.0; 4]; 2];
        for (i, (_, sk)) in segs.iter().enumerate() {
            let mut mount: &M3 = if i == 0 {
                &self.subject.thigh_mount.rotation
            } else {
                &self.subject.shank_mount.rotation
            };
            if let Some((ts, seg, after)) = &self.leg.slip
                && *seg == i
                && t >= *ts
            {
                mount = after;
            }
            let imu: &ImuErrors = if i == 0 {
                &self.subject.thigh_imu
            } else {
                &self.subject.shank_imu
            };
            let sh = [shock[i][0], shock[i][1], shock[i][2] * lat];
            let sh_sensor = math::mtv(mount, &sh);
            let sa = imu.accel_noise_density * (self.cfg.rate_hz / 2.0).sqrt();
            let sg = imu.gyro_noise_density * (self.cfg.rate_hz / 2.0).sqrt();
            let f_true: V3 = std::array::from_fn(|ax| sk.specific_force[ax] + sh_sensor[ax]);
            let (f, w) = if self.extra_errors {
                let mw = math::mv(&imu.gyro_misalignment, &sk.gyro);
                let gs = math::mv(&imu.gyro_g_sensitivity, &f_true);
                let drift = &self.gyro_drift[i].x;
                let w: V3 = std::array::from_fn(|ax| {
                    imu.gyro_scale[ax] * mw[ax] + gs[ax] + imu.gyro_drift_rad_s * drift[ax]
                });
                (math::mv(&imu.accel_misalignment, &f_true), w)
            } else {
                (f_true, sk.gyro)
            };
            let (ar, gr) = (imu.accel_range_m_s2, imu.gyro_range_rad_s);
            for ax in 0..3 {
                let a = imu.accel_scale[ax] * f[ax]
                    + imu.accel_bias[ax]
                    + sa * self.rng_accel[i].normal();
                accel[i][ax] = self.adc_accel[i].quantise(a.clamp(-ar, ar));
                let g = w[ax] + imu.gyro_bias[ax] + sg * self.rng_gyro[i].normal();
                gyro[i][ax] = self.adc_gyro[i].quantise(g.clamp(-gr, gr));
            }
            let m = motion::intensity(sk);
            let ind_sigma = re.independent_static_deg + m * re.independent_dynamic_deg;
            let e: V3 = std::array::from_fn(|ax| {
                let common =
                    (re.common_static_deg[ax] + m * re.common_dynamic_deg) * self.ref_common.x[ax];
                (common + ind_sigma * self.ref_ind[i].x[ax]).to_radians()
            });
            quat[i] =
                quat_from_matrix(&mm(&exp_so3(&e), &sk.sensor_orientation)).map(quant::to_f32);
        }
        for (i, (seg, _)) in segs.iter().enumerate() {
            self.queue.push_back(Sample::Accel {
                segment: *seg,
                t_ns,
                v: accel[i],
                sequence: k,
            });
        }
        for (i, (seg, _)) in segs.iter().enumerate() {
            self.queue.push_back(Sample::Gyro {
                segment: *seg,
                t_ns,
                v: gyro[i],
                sequence: k,
            });
        }
        for (i, (seg, _)) in segs.iter().enumerate() {
            self.queue.push_back(Sample::Orientation {
                segment: *seg,
                t_ns,
                q: quat[i],
            });
        }

        let tg_ns = t_ns + self.gonio_offset_ns;
        let tg = (tg_ns - EPOCH_NS) as f64 * 1e-9;
        let theta_g = self
            .leg
            .pose_in(self.leg.phase_index(tg), tg)
            .theta
            .v
            .to_degrees();
        let delta_r = self.gonio_sample(tg, theta_g, dt);
        self.queue.push_back(Sample::Goniometer {
            t_ns: tg_ns,
            delta_r,
            sequence: k,
        });
        self.queue.push_back(Sample::TruthAngle {
            t_ns: tg_ns,
            degrees: theta_g,
        });
    }

    fn push_events_upto(&mut self, k: u64) {
        while let Some(e) = self.events.get(self.next_event) {
            if e.k > k {
                break;
            }
            let t_ns = self.imu_time_ns(e.k);
            self.queue.push_back(Sample::Event {
                t_ns,
                kind: e.kind,
                label: e.label.clone(),
                detail: e.detail.clone(),
            });
            self.next_event += 1;
        }
    }
}

impl Iterator for Simulator {
    type Item = Sample;

    fn next(&mut self) -> Option<Sample> {
        loop {
            if let Some(r) = self.queue.pop_front() {
                return Some(r);
            }
            if self.finished {
                return None;
            }
            if self.k < self.n_ticks {
                self.push_events_upto(self.k);
                self.generate_tick();
                self.k += 1;
            } else {
                self.push_events_upto(u64::MAX);
                self.finished = true;
            }
        }
    }
}

/// The reference IMUs' sensor-to-segment matrices as the producer's N-pose calibration
/// makes them: the standing segments are *assumed* upright, so each S carries the segment's
/// real standing tilt (a few degrees) on top of the true mounting and the calibration
/// noise already drawn in `Subject::generate`. This is why the reference angle and the
/// accelerometer alignment (paper Eq. 5 makes the same assumption) agree on zero in
/// standing, while the truth reads the real standing knee angle.
fn npose_reference_s(subject: &Subject, leg: &Leg) -> [math::M3; 2] {
    let t = 5.0; // inside the opening static stand
    let pose = leg.pose(t);
    let k = leg.kinematics(t, &pose);
    let mounts = [&subject.thigh_mount.rotation, &subject.shank_mount.rotation];
    let segs = [&k.thigh.orientation, &k.shank.orientation];
    let mut out = subject.reference_s;
    for i in 0..2 {
        // World up in true segment coordinates, and the least rotation taking it onto +x.
        let u = math::mtv(segs[i], &[0.0, 0.0, 1.0]);
        let axis = math::cross(&u, &[1.0, 0.0, 0.0]);
        let s = math::norm(&axis);
        let angle = s.atan2(u[0]);
        let tilt = if s > 1e-12 {
            math::exp_so3(&[
                axis[0] / s * angle,
                axis[1] / s * angle,
                axis[2] / s * angle,
            ])
        } else {
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        };
        // S = noise * R_a as drawn; insert the tilt: noise * tilt * R_a.
        let noise = math::mm(&subject.reference_s[i], &math::tr(mounts[i]));
        out[i] = math::mm(&noise, &math::mm(&tilt, mounts[i]));
    }
    out
}

/// Start of a heel strike between the tick before `t` and `t`: the instant the gait phase
/// passes a whole cycle (interpolated) within one motion phase while the walk's envelope is
/// above 0.5. One rule for the shock transients and the truth contacts.
fn heel_strike_time(
    prev: Option<(usize, f64)>,
    idx: usize,
    gs: &GaitState,
    t: f64,
    dt: f64,
) -> Option<f64> {
    let (pidx, pphase) = prev?;
    if !(pidx == idx && gs.phase_cycles.floor() > pphase.floor() && gs.envelope > 0.5) {
        return None;
    }
    let n = gs.phase_cycles.floor();
    let frac = ((n - pphase) / (gs.phase_cycles - pphase)).clamp(0.0, 1.0);
    Some(t - dt + frac * dt)
}
