//! A session as CSV v1 or Parquet (docs/format.md): one row per goniometer sample with every
//! other stream aligned onto it (the same [`Aligner`] fusion uses), plus the fused angle
//! columns when the session has them (with [`ColumnSet::All`], every `/fusion/frames`
//! column, the truth and the trial labels too), so spreadsheet and pandas users can leave. A session without a goniometer
//! (the IMU-only path of `fuse`) gets one row per thigh accelerometer sample, the frames its
//! fused angles were computed on, with an empty `gonio_delta_r`.

mod columns;
mod parquet;

use std::collections::{BTreeMap, VecDeque};
use std::io::Write;
use std::path::Path;

use kneelog_mcap::{
    AlignOptions, AlignReport, Aligner, Clock, EventKind, Filter, Frame, RawMessage, Sample,
    SessionReader, decode_sample, meta, topics,
};
use kneelog_schema::prost::Message as _;
use kneelog_schema::{FusedFrames, FusedRow, KneeAngle, timestamp_to_ns};

pub use columns::ColumnSet;
use columns::{Cell, ExportRow, Layout};
use parquet::ParquetSink;

use crate::cat::csv_escape;
use crate::hemisphere::Hemisphere;
use crate::{Context, Error, ErrorKind, Result};

/// The channels whose angles become the fused columns (hy, g, acc, r).
const FUSED: [&str; 2] = [topics::FUSION_THETA_HY, topics::FUSION_FRAMES];

/// The file format of an export.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ExportFormat {
    /// CSV v1 text (docs/format.md).
    #[default]
    Csv,
    /// One Parquet file, the same columns typed (docs/format.md, "Parquet").
    Parquet,
}

/// What to export and how.
#[derive(Debug, Clone, Copy, Default)]
pub struct ExportOptions {
    /// The file format.
    pub format: ExportFormat,
    /// The columns.
    pub columns: ColumnSet,
}

/// What an export wrote.
#[derive(Debug, Clone)]
pub struct ExportSummary {
    /// Data rows written.
    pub rows: u64,
    /// The export has the fused angle columns.
    pub fused: bool,
    /// Free marks of `/events`, which the CSV v1 columns have no place for (0 with
    /// [`ColumnSet::All`], whose `event` column holds them).
    pub marks_skipped: u64,
    /// Names of the columns written, in order.
    pub columns: Vec<&'static str>,
    /// What the alignment dropped, per stream.
    pub align: AlignReport,
}

/// The fused values that arrive for one frame time.
#[derive(Debug, Clone, Copy, Default)]
struct FusedAt {
    /// `/fusion/theta_hy`, when valid.
    hy: Option<f64>,
    /// The `/fusion/frames` row.
    row: Option<FusedRow>,
}

/// Where the rows go.
enum Sink<W: Write + Send> {
    /// CSV: the header (written before the first row, with the `t0_ns` line) and the output.
    Csv { out: W, header: String },
    /// Parquet.
    Parquet(ParquetSink<W>),
}

/// One CSV cell.
fn csv_cell(c: &Cell, line: &mut String) {
    use std::fmt::Write as _;
    let _ = match c {
        Cell::Seconds(ns) => write!(line, "{}.{:09}", ns / 1_000_000_000, ns % 1_000_000_000),
        Cell::Int(v) => write!(line, "{v}"),
        Cell::Float(v) => v.map_or(Ok(()), |x| write!(line, "{x:?}")),
        Cell::Bool(v) => v.map_or(Ok(()), |b| write!(line, "{b}")),
        Cell::Text(v) => v.map_or(Ok(()), |s| write!(line, "{}", csv_escape(s))),
    };
}

/// The export's state between messages: frames wait until every message before them in
/// log time has been seen (their fused columns and events may still come).
struct Export<W: Write + Send> {
    sink: Sink<W>,
    layout: Layout,
    aligner: Aligner,
    fused: BTreeMap<u64, FusedAt>,
    /// `/events` labels, one per row from the first row at or after the event.
    events: VecDeque<(u64, String)>,
    /// Trial changes (a begin's label, or `None` at an end) for the `trial` column.
    trials: VecDeque<(u64, Option<String>)>,
    trial: Option<String>,
    pending: VecDeque<Frame>,
    /// The sign state of the thigh, shank and thigh-segment quaternion columns.
    hemispheres: [Hemisphere; 3],
    /// The origin of `t_s`: the session start (earliest log time), as for `cat` and `trim`.
    t0: u64,
    /// Number of columns (the capacity of a row's cells).
    columns: usize,
    rows: u64,
    marks_skipped: u64,
    line: String,
}

impl<W: Write + Send> Export<W> {
    /// Writes the frames before `upto` (all of them with `None`).
    fn emit(&mut self, upto: Option<u64>) -> Result<()> {
        while let Some(f) = self.pending.front() {
            if upto.is_some_and(|u| f.t_ns >= u) {
                break;
            }
            let Some(mut f) = self.pending.pop_front() else {
                break;
            };
            let event = match self.events.front() {
                Some((t, _)) if *t <= f.t_ns => self.events.pop_front().map(|e| e.1),
                _ => None,
            };
            while let Some((t, _)) = self.trials.front()
                && *t <= f.t_ns
            {
                self.trial = self.trials.pop_front().and_then(|e| e.1);
            }
            let at = self.fused.get(&f.t_ns).copied().unwrap_or_default();
            // Fused values at or before this frame are no longer needed.
            while let Some((&k, _)) = self.fused.first_key_value() {
                if k > f.t_ns {
                    break;
                }
                self.fused.pop_first();
            }
            let [hq_thigh, hq_shank, hq_segment] = &mut self.hemispheres;
            f.thigh_q = f.thigh_q.map(|q| hq_thigh.keep(q));
            f.shank_q = f.shank_q.map(|q| hq_shank.keep(q));
            let fused = at.row.map(|mut r| {
                r.thigh_q = hq_segment.keep(r.thigh_q);
                r
            });
            let row = ExportRow {
                frame: f,
                event,
                trial: self.trial.clone(),
                theta_hy: at.hy,
                fused,
            };
            let mut cells = Vec::with_capacity(self.columns);
            columns::cells(&self.layout, self.t0, &row, &mut cells);
            self.write_row(&cells)?;
            self.rows += 1;
        }
        Ok(())
    }

    /// Writes one row to the sink.
    fn write_row(&mut self, cells: &[Cell]) -> Result<()> {
        match &mut self.sink {
            Sink::Csv { out, header } => {
                if self.rows == 0 {
                    writeln!(out, "# t0_ns: {}", self.t0)?;
                    writeln!(out, "{header}")?;
                }
                self.line.clear();
                for (i, c) in cells.iter().enumerate() {
                    if i > 0 {
                        self.line.push(',');
                    }
                    csv_cell(c, &mut self.line);
                }
                writeln!(out, "{}", self.line)?;
            }
            Sink::Parquet(p) => p.row(cells)?,
        }
        Ok(())
    }

    /// Takes one message: fused columns, an event, or a sample for the aligner.
    fn message(&mut self, m: &RawMessage) -> Result<()> {
        let lt = m.log_time_ns;
        let undecodable = || format!("{}: message at {lt} ns does not decode", m.channel.topic);
        if m.channel.topic == topics::FUSION_FRAMES {
            let b = FusedFrames::decode(&m.data[..]).with_context(undecodable)?;
            let rows = b
                .rows()
                .map_err(|e| Error::msg(format!("{} at {lt} ns: {e}", m.channel.topic)))?;
            for r in rows {
                self.fused.entry(r.t_ns).or_default().row = Some(r);
            }
        } else if m.channel.topic == topics::FUSION_THETA_HY {
            let k = KneeAngle::decode(&m.data[..]).with_context(undecodable)?;
            let t = k
                .timestamp
                .as_ref()
                .map_or(lt, |ts| timestamp_to_ns(ts).unwrap_or(lt));
            self.fused.entry(t).or_default().hy =
                (k.valid && k.degrees.is_finite()).then_some(k.degrees);
        } else {
            match decode_sample(m).context("cannot decode the session")? {
                Some(Sample::Event {
                    t_ns, kind, label, ..
                }) => self.event(t_ns, kind, label),
                Some(s) => {
                    let pending = &mut self.pending;
                    self.aligner.push(s, &mut |f| pending.push_back(f));
                }
                None => {}
            }
        }
        // Every message at a time before `lt` has been seen: frames before it are final.
        self.emit(Some(lt))
    }

    /// Queues an `/events` sample for the `event` (and `trial`) columns.
    fn event(&mut self, t_ns: u64, kind: EventKind, label: String) {
        let all = self.layout.all;
        let text = match kind {
            EventKind::Begin => format!("begin:{label}"),
            EventKind::End => format!("end:{label}"),
            EventKind::Mark if all => format!("mark:{label}"),
            EventKind::Mark => {
                self.marks_skipped += 1;
                return;
            }
        };
        self.events.push_back((t_ns, text));
        if all {
            match kind {
                EventKind::Begin => self.trials.push_back((t_ns, Some(label))),
                EventKind::End => self.trials.push_back((t_ns, None)),
                EventKind::Mark => {}
            }
        }
    }
}

/// The session's `# key: value` lines (CSV) or key-value metadata (Parquet), and its nominal
/// rate (Hz).
fn metadata(reader: &SessionReader) -> Result<(Vec<(String, String)>, f64)> {
    let mut rate = 100.0;
    let mut lines = Vec::new();
    if let Some(cal) = reader.metadata_record(meta::GONIOMETER_CALIBRATION)? {
        use meta::goniometer_calibration as g;
        if let (Some(t1), Some(r1), Some(t2), Some(r2)) = (
            cal.get(g::THETA1_DEG),
            cal.get(g::DELTA_R1),
            cal.get(g::THETA2_DEG),
            cal.get(g::DELTA_R2),
        ) {
            lines.push(("gonio_cal".to_string(), format!("{t1}:{r1},{t2}:{r2}")));
        }
    }
    if let Some(s) = reader.metadata_record(meta::SESSION)? {
        for (k, v) in &s {
            if k == meta::session::NOMINAL_RATE_HZ
                && let Ok(r) = v.parse::<f64>()
            {
                rate = r;
            }
            lines.push((k.clone(), v.replace(['\n', '\r'], " ")));
        }
    }
    Ok((lines, rate))
}

/// Writes the session of `reader` (read from `path`, for messages) as CSV v1 to `out`.
/// An error of kind missing input when the session lacks an accelerometer channel.
pub fn export_csv(
    reader: &SessionReader,
    path: &Path,
    out: impl Write + Send,
) -> Result<ExportSummary> {
    export(reader, path, out, &ExportOptions::default())
}

/// Writes the session of `reader` (read from `path`, for messages) to `out` in the format
/// and with the columns of `opts`. An error of kind missing input when the session lacks an
/// accelerometer channel.
pub fn export<W: Write + Send>(
    reader: &SessionReader,
    path: &Path,
    out: W,
    opts: &ExportOptions,
) -> Result<ExportSummary> {
    for t in [topics::THIGH_ACCEL, topics::SHANK_ACCEL] {
        if reader.channel(t).is_none() {
            return Err(Error::new(
                ErrorKind::MissingInput,
                format!("{} has no {t} channel: an export needs it", path.display()),
            ));
        }
    }
    let has = |t: &str| reader.channel(t).is_some();
    let all = opts.columns == ColumnSet::All;
    let layout = Layout {
        goniometer: has(topics::GONIOMETER),
        gyro: has(topics::THIGH_GYRO) || has(topics::SHANK_GYRO),
        quat: has(topics::THIGH_ORIENTATION) || has(topics::SHANK_ORIENTATION),
        reference: has(topics::REFERENCE_KNEE_ANGLE),
        events: has(topics::EVENTS),
        fused: FUSED.iter().any(|t| has(t)),
        all,
        truth: all && has(topics::TRUTH_KNEE_ANGLE),
        frames: has(topics::FUSION_FRAMES),
    };
    // The earliest log time: the session start that `cat` and `trim` count seconds from.
    let t0 = match reader.messages(&Filter::default())?.next() {
        Some(m) => {
            m.with_context(|| format!("cannot read {}", path.display()))?
                .log_time_ns
        }
        None => 0,
    };
    let (mut meta_lines, rate) = metadata(reader)?;
    let cols = columns::columns(&layout);
    let sink = match opts.format {
        ExportFormat::Csv => {
            let mut out = out;
            for (k, v) in &meta_lines {
                writeln!(out, "# {k}: {v}")?;
            }
            let names: Vec<&str> = cols.iter().map(|c| c.name).collect();
            Sink::Csv {
                out,
                header: names.join(","),
            }
        }
        ExportFormat::Parquet => {
            meta_lines.push(("t0_ns".to_string(), t0.to_string()));
            Sink::Parquet(ParquetSink::new(out, &cols, &meta_lines)?)
        }
    };
    // Without a goniometer: the clock and options of `fuse`'s IMU-only path, so that each
    // fused angle lands on its own row.
    let aligner = if layout.goniometer {
        Aligner::new(AlignOptions::for_rate_hz(rate))
    } else {
        Aligner::with_clock(AlignOptions::default(), Clock::ThighImu)
    };
    let mut x = Export {
        sink,
        layout,
        aligner,
        fused: BTreeMap::new(),
        events: VecDeque::new(),
        trials: VecDeque::new(),
        trial: None,
        pending: VecDeque::new(),
        hemispheres: [Hemisphere::default(); 3],
        t0,
        columns: cols.len(),
        rows: 0,
        marks_skipped: 0,
        line: String::new(),
    };
    for m in reader.messages(&Filter::default())? {
        let m = m.with_context(|| format!("cannot read {}", path.display()))?;
        x.message(&m)?;
    }
    let pending = &mut x.pending;
    x.aligner.finish(&mut |f| pending.push_back(f));
    x.emit(None)?;
    match x.sink {
        Sink::Csv {
            mut out, header, ..
        } => {
            if x.rows == 0 {
                writeln!(out, "{header}")?;
            }
            out.flush()?;
        }
        Sink::Parquet(p) => p.finish()?.flush()?,
    }
    Ok(ExportSummary {
        rows: x.rows,
        fused: x.layout.fused,
        marks_skipped: x.marks_skipped,
        columns: cols.iter().map(|c| c.name).collect(),
        align: x.aligner.report(),
    })
}
