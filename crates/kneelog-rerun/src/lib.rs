//! Shows a kneelog session (raw or fused) in the Rerun viewer (rerun 0.36.3): a 3D
//! thigh/shank hinge model, the angles and diagnostics as time series on two timelines
//! (`session`, `sensor`), events as a text log and markers, and two blueprint layouts.
//!
//! The flow is `load` (MCAP -> [`SessionData`]) then [`log_session`] (columnar
//! `send_columns` into a [`rerun::RecordingStream`]) then [`blueprint::blueprint`]. The
//! viewer itself is not a dependency: `pip install rerun-sdk==0.36.3` provides it.
//! docs/viewer.md describes the entity tree, colours and layouts.

#![cfg_attr(test, allow(clippy::unwrap_used))] // tests may unwrap

pub mod blueprint;
pub mod day;
pub mod live;
mod load;
pub mod log;
pub use log::gait;
pub mod model;
pub mod prereduce;
pub mod session;
pub mod synth;
pub mod view_props;

use std::path::{Path, PathBuf};

pub use blueprint::Layout;
pub use day::DayOverview;
pub use live::{LiveOptions, LiveSummary, LiveViewer};
pub use load::{LoadOptions, load_session};
pub use log::{LogOptions, LogSummary, log_session};
pub use session::{Anthropometrics, Event, EventKind, Series, SessionData, Window};

/// The Rerun version whose viewer and .rrd format this crate targets.
pub const RERUN_VERSION: &str = "0.36.3";

/// What to tell a user without a viewer.
pub const INSTALL_HINT: &str = "install the Rerun viewer with `pip install rerun-sdk==0.36.3` (it provides the `rerun` command), or write a file with `--save OUT.rrd` and open it elsewhere";

/// Errors of the viewer bridge.
#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    /// The session file could not be read.
    #[error("cannot read session {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: kneelog_mcap::Error,
    },
    /// A message did not decode as its channel's type.
    #[error("{topic}: message at log time {log_time_ns} ns does not decode: {source}")]
    Decode {
        /// Channel.
        topic: String,
        /// Log time of the bad message.
        log_time_ns: u64,
        /// Protobuf error.
        #[source]
        source: prost::DecodeError,
    },
    /// A `/fusion/frames` block whose columns do not line up.
    #[error("/fusion/frames: block at log time {log_time_ns} ns: {reason}")]
    Frames {
        /// Log time of the bad block.
        log_time_ns: u64,
        /// What is wrong with it.
        reason: String,
    },
    /// `--trial NAME` names no trial of the session.
    #[error("no trial `{name}` in this session (trials: {})", if available.is_empty() { "none".to_owned() } else { available.join(", ") })]
    NoSuchTrial {
        /// Requested name.
        name: String,
        /// Trials the session has.
        available: Vec<String>,
    },
    /// A `--from/--to` window that cannot be used.
    #[error("bad time window: {0}")]
    BadWindow(String),
    /// The session has no message at all.
    #[error("the session has no messages")]
    Empty,
    /// The Rerun SDK failed (sink, connection, serialization).
    #[error("rerun: {0}")]
    Rerun(String),
    /// A broken invariant of this crate (a bug, reported instead of panicking).
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<rerun::RecordingStreamError> for ViewError {
    fn from(e: rerun::RecordingStreamError) -> Self {
        Self::Rerun(e.to_string())
    }
}

impl From<rerun::SerializationError> for ViewError {
    fn from(e: rerun::SerializationError) -> Self {
        Self::Rerun(e.to_string())
    }
}

/// Where the recording goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Sink {
    /// Start a `rerun` viewer from PATH (or reuse one listening on the default port).
    Spawn,
    /// Write an .rrd file.
    Save(PathBuf),
    /// Stream to a running viewer, e.g. `rerun+http://127.0.0.1:9876/proxy`.
    Connect(String),
}

/// Everything `kneelog view` decides.
#[derive(Debug, Clone, Default)]
pub struct ViewOptions {
    /// Layout to open with.
    pub layout: Layout,
    /// Trial to show at full rate (its `trial:<name>` window).
    pub trial: Option<String>,
    /// Start of the full-rate window, seconds of session time.
    pub from_s: Option<f64>,
    /// End of the full-rate window, seconds of session time.
    pub to_s: Option<f64>,
    /// Logging knobs (decimation limits, arrow scale).
    pub log: LogOptions,
    /// The daily-life summary to show as the day overview (clinician layout only).
    pub day: Option<DayOverview>,
}

/// The `rerun` executable in `path_var` (a `PATH` value: the caller reads the environment),
/// if any. [`Sink::Spawn`] needs one; callers check before they ask for it.
pub fn rerun_on_path(path_var: Option<&std::ffi::OsStr>) -> Option<PathBuf> {
    std::env::split_paths(path_var?)
        .map(|d| d.join(format!("rerun{}", std::env::consts::EXE_SUFFIX)))
        .find(|p| p.is_file())
}

/// Resolves `--trial` / `--from` / `--to` to a session-time window in ns.
pub fn resolve_window(
    data: &SessionData,
    opts: &ViewOptions,
) -> Result<Option<(i64, i64)>, ViewError> {
    let secs = |s: f64, what: &str| -> Result<i64, ViewError> {
        if !s.is_finite() {
            return Err(ViewError::BadWindow(format!(
                "{what} is not a finite number"
            )));
        }
        if s < 0.0 {
            return Err(ViewError::BadWindow(format!("{what} is negative ({s} s)")));
        }
        Ok((s * 1e9).round() as i64)
    };
    let mut window = match &opts.trial {
        Some(name) => Some(data.trial_window(name)?),
        None => None,
    };
    if opts.from_s.is_some() || opts.to_s.is_some() {
        let (base_a, base_b) = window.unwrap_or((0, data.duration_ns));
        let a = opts.from_s.map(|s| secs(s, "--from")).transpose()?;
        let b = opts.to_s.map(|s| secs(s, "--to")).transpose()?;
        // With --trial, --from/--to are relative to the trial start.
        let off = if opts.trial.is_some() { base_a } else { 0 };
        let a = a.map_or(base_a, |a| a + off);
        let b = b.map_or(base_b, |b| b + off);
        if a > b {
            return Err(ViewError::BadWindow(format!(
                "--from ({:.3} s) is after --to ({:.3} s)",
                a as f64 * 1e-9,
                b as f64 * 1e-9
            )));
        }
        window = Some((a, b));
    }
    Ok(window)
}

/// Opens a recording stream for `sink` showing a whole session: the layout's blueprint with
/// every plot opened on the whole timeline ([`view_props`]). A live stream keeps
/// [`open_stream`], whose plots follow the newest data.
pub fn open_session_stream(
    sink: &Sink,
    application: &'static str,
    recording_name: &str,
    bp: &rerun::blueprint::Blueprint,
) -> Result<rerun::RecordingStream, ViewError> {
    let b = rerun::RecordingStreamBuilder::new(application).recording_name(recording_name);
    let rec = match sink {
        Sink::Spawn => b.spawn()?,
        Sink::Save(p) => b.save(p)?,
        Sink::Connect(url) => b.connect_grpc_opts(url.clone())?,
    };
    view_props::send_blueprint(&rec, application, bp)?;
    Ok(rec)
}

/// Opens a recording stream for `sink` with the layout's blueprint.
pub fn open_stream(
    sink: &Sink,
    application: &'static str,
    recording_name: &str,
    bp: rerun::blueprint::Blueprint,
) -> Result<rerun::RecordingStream, ViewError> {
    let b = rerun::RecordingStreamBuilder::new(application)
        .recording_name(recording_name)
        .with_blueprint(bp);
    let rec = match sink {
        Sink::Spawn => b.spawn()?,
        Sink::Save(p) => b.save(p)?,
        Sink::Connect(url) => b.connect_grpc_opts(url.clone())?,
    };
    Ok(rec)
}

/// Loads `path`, sends it to `sink` with `opts`, flushes, and returns what was sent.
pub fn view_file(path: &Path, sink: &Sink, opts: &ViewOptions) -> Result<LogSummary, ViewError> {
    let data = prereduce::load_for_view(path, opts)?;
    let window = resolve_window(&data, opts)?;
    let name = path.file_name().map_or_else(
        || "session".to_owned(),
        |n| n.to_string_lossy().into_owned(),
    );
    let rec = open_session_stream(
        sink,
        "kneelog",
        &name,
        &match (&opts.day, opts.layout) {
            (Some(_), Layout::Clinician) => day::day_blueprint(window),
            _ => {
                blueprint::blueprint_with_gait(opts.layout, window, !gait::cycles(&data).is_empty())
            }
        },
    )?;
    let mut log_opts = opts.log.clone();
    log_opts.window = window;
    let mut summary = log_session(&rec, &data, &log_opts)?;
    if let Some(d) = &opts.day {
        for p in day::log_day(&rec, d, data.origin_ns)? {
            summary.add_static(p);
        }
    }
    rec.flush_blocking()
        .map_err(|e| ViewError::Rerun(e.to_string()))?;
    Ok(summary)
}
