//! A session as CSV v1 (docs/format.md): one row per goniometer sample with every other
//! stream aligned onto it (the same [`Aligner`] fusion uses), plus the fused angle columns
//! when the session has them, so spreadsheet users can leave. A session without a goniometer
//! (the IMU-only path of `fuse`) gets one row per thigh accelerometer sample, the frames its
//! fused angles were computed on, with an empty `gonio_delta_r`.

use std::collections::{BTreeMap, VecDeque};
use std::io::Write;
use std::path::Path;

use kneelog_mcap::{
    AlignOptions, AlignReport, Aligner, Clock, EventKind, Filter, Frame, RawMessage, Sample,
    SessionReader, decode_sample, meta, topics,
};
use kneelog_schema::prost::Message as _;
use kneelog_schema::{FusedFrames, KneeAngle, timestamp_to_ns};

use crate::{Context, Error, ErrorKind, Result};

/// The channels whose angles become the fused columns (hy, g, acc, r).
const FUSED: [&str; 2] = [topics::FUSION_THETA_HY, topics::FUSION_FRAMES];

/// Which optional column groups the CSV has (from the session's channels).
struct Layout {
    /// Rows on the goniometer's clock; without one, on the thigh accelerometer's.
    goniometer: bool,
    gyro: bool,
    quat: bool,
    reference: bool,
    events: bool,
    fused: bool,
}

/// The CSV header line.
fn header(l: &Layout) -> String {
    let mut cols: Vec<&str> = vec![
        "t_s",
        "gonio_delta_r",
        "thigh_ax",
        "thigh_ay",
        "thigh_az",
        "shank_ax",
        "shank_ay",
        "shank_az",
    ];
    if l.gyro {
        cols.extend([
            "thigh_gx", "thigh_gy", "thigh_gz", "shank_gx", "shank_gy", "shank_gz",
        ]);
    }
    if l.quat {
        cols.extend([
            "thigh_qw", "thigh_qx", "thigh_qy", "thigh_qz", "shank_qw", "shank_qx", "shank_qy",
            "shank_qz",
        ]);
    }
    if l.reference {
        cols.push("ref_knee_deg");
    }
    if l.events {
        cols.push("event");
    }
    if l.fused {
        cols.extend([
            "theta_hy_deg",
            "theta_g_deg",
            "theta_acc_deg",
            "theta_r_deg",
        ]);
    }
    cols.join(",")
}

/// Shortest round-trip form; empty for a missing value.
fn num(v: Option<f64>) -> String {
    v.map_or_else(String::new, |x| format!("{x:?}"))
}

/// Appends `n` values (empty cells when missing).
fn push_vec(row: &mut String, v: Option<&[f64]>, n: usize) {
    for i in 0..n {
        row.push(',');
        row.push_str(&num(v.map(|a| a[i])));
    }
}

/// One CSV row of a frame.
fn row(
    l: &Layout,
    t0: u64,
    f: &Frame,
    event: Option<&str>,
    fused: Option<&[Option<f64>; 4]>,
) -> String {
    let rel = f.t_ns.saturating_sub(t0);
    let mut r = format!("{}.{:09},", rel / 1_000_000_000, rel % 1_000_000_000);
    if l.goniometer {
        r.push_str(&format!("{:?}", f.delta_r.unwrap_or(f64::NAN)));
    }
    push_vec(&mut r, f.thigh_acc.as_ref().map(|a| &a[..]), 3);
    push_vec(&mut r, f.shank_acc.as_ref().map(|a| &a[..]), 3);
    if l.gyro {
        push_vec(&mut r, f.thigh_gyro.as_ref().map(|a| &a[..]), 3);
        push_vec(&mut r, f.shank_gyro.as_ref().map(|a| &a[..]), 3);
    }
    if l.quat {
        push_vec(&mut r, f.thigh_q.as_ref().map(|a| &a[..]), 4);
        push_vec(&mut r, f.shank_q.as_ref().map(|a| &a[..]), 4);
    }
    if l.reference {
        r.push(',');
        r.push_str(&num(f.reference_deg));
    }
    if l.events {
        r.push(',');
        r.push_str(event.unwrap_or(""));
    }
    if l.fused {
        for i in 0..4 {
            r.push(',');
            r.push_str(&num(fused.and_then(|v| v[i])));
        }
    }
    r
}

/// What an export wrote.
#[derive(Debug, Clone)]
pub struct ExportSummary {
    /// Data rows written.
    pub rows: u64,
    /// The CSV has the fused angle columns.
    pub fused: bool,
    /// Free marks of `/events`, which CSV v1 has no column for.
    pub marks_skipped: u64,
    /// What the alignment dropped, per stream.
    pub align: AlignReport,
}

/// The values of one frame's fused columns (hy, g, acc, r).
type FusedCols = [Option<f64>; 4];

/// The export's state between messages: frames wait until every message before them in
/// log time has been seen (their fused columns and events may still come).
struct CsvExport<W: Write> {
    out: W,
    layout: Layout,
    aligner: Aligner,
    fused: BTreeMap<u64, FusedCols>,
    events: VecDeque<(u64, String)>,
    pending: VecDeque<Frame>,
    /// The origin of `t_s`: the session start (earliest log time), as for `cat` and `trim`.
    t0: u64,
    rows: u64,
    marks_skipped: u64,
}

impl<W: Write> CsvExport<W> {
    /// Writes the frames before `upto` (all of them with `None`).
    fn emit(&mut self, upto: Option<u64>) -> Result<()> {
        while let Some(f) = self.pending.front() {
            if upto.is_some_and(|u| f.t_ns >= u) {
                break;
            }
            let Some(f) = self.pending.pop_front() else {
                break;
            };
            let base = self.t0;
            if self.rows == 0 {
                writeln!(self.out, "# t0_ns: {base}")?;
                writeln!(self.out, "{}", header(&self.layout))?;
            }
            let ev = match self.events.front() {
                Some((t, _)) if *t <= f.t_ns => self.events.pop_front().map(|e| e.1),
                _ => None,
            };
            let fv = self.fused.get(&f.t_ns).copied();
            // Fused values at or before this frame are no longer needed.
            while let Some((&k, _)) = self.fused.first_key_value() {
                if k > f.t_ns {
                    break;
                }
                self.fused.pop_first();
            }
            let line = row(&self.layout, base, &f, ev.as_deref(), fv.as_ref());
            writeln!(self.out, "{line}")?;
            self.rows += 1;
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
                let e = self.fused.entry(r.t_ns).or_insert([None; 4]);
                let f = |v: f64| v.is_finite().then_some(v);
                e[1] = f(r.theta_g_deg);
                e[2] = f(r.theta_acc_deg);
                e[3] = f(r.theta_r_deg);
            }
        } else if m.channel.topic == topics::FUSION_THETA_HY {
            let k = KneeAngle::decode(&m.data[..]).with_context(undecodable)?;
            let t = k
                .timestamp
                .as_ref()
                .map_or(lt, |ts| timestamp_to_ns(ts).unwrap_or(lt));
            let e = self.fused.entry(t).or_insert([None; 4]);
            e[0] = (k.valid && k.degrees.is_finite()).then_some(k.degrees);
        } else {
            match decode_sample(m).context("cannot decode the session")? {
                Some(Sample::Event {
                    t_ns, kind, label, ..
                }) => match kind {
                    EventKind::Begin => self.events.push_back((t_ns, format!("begin:{label}"))),
                    EventKind::End => self.events.push_back((t_ns, format!("end:{label}"))),
                    EventKind::Mark => self.marks_skipped += 1,
                },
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
}

/// The `# key: value` lines before the header; returns the session's nominal rate (Hz).
fn write_metadata_lines(reader: &SessionReader, out: &mut impl Write) -> Result<f64> {
    let mut rate = 100.0;
    if let Some(cal) = reader.metadata_record(meta::GONIOMETER_CALIBRATION)? {
        use meta::goniometer_calibration as g;
        if let (Some(t1), Some(r1), Some(t2), Some(r2)) = (
            cal.get(g::THETA1_DEG),
            cal.get(g::DELTA_R1),
            cal.get(g::THETA2_DEG),
            cal.get(g::DELTA_R2),
        ) {
            writeln!(out, "# gonio_cal: {t1}:{r1},{t2}:{r2}")?;
        }
    }
    if let Some(s) = reader.metadata_record(meta::SESSION)? {
        for (k, v) in &s {
            if k == meta::session::NOMINAL_RATE_HZ
                && let Ok(r) = v.parse::<f64>()
            {
                rate = r;
            }
            let v = v.replace(['\n', '\r'], " ");
            writeln!(out, "# {k}: {v}")?;
        }
    }
    Ok(rate)
}

/// Writes the session of `reader` (read from `path`, for messages) as CSV v1 to `out`.
/// An error of kind missing input when the session lacks an accelerometer channel.
pub fn export_csv(reader: &SessionReader, path: &Path, out: impl Write) -> Result<ExportSummary> {
    for t in [topics::THIGH_ACCEL, topics::SHANK_ACCEL] {
        if reader.channel(t).is_none() {
            return Err(Error::new(
                ErrorKind::MissingInput,
                format!("{} has no {t} channel: CSV v1 needs it", path.display()),
            ));
        }
    }
    let has = |t: &str| reader.channel(t).is_some();
    let layout = Layout {
        goniometer: has(topics::GONIOMETER),
        gyro: has(topics::THIGH_GYRO) || has(topics::SHANK_GYRO),
        quat: has(topics::THIGH_ORIENTATION) || has(topics::SHANK_ORIENTATION),
        reference: has(topics::REFERENCE_KNEE_ANGLE),
        events: has(topics::EVENTS),
        fused: FUSED.iter().any(|t| has(t)),
    };
    // The earliest log time: the session start that `cat` and `trim` count seconds from.
    let t0 = match reader.messages(&Filter::default())?.next() {
        Some(m) => {
            m.with_context(|| format!("cannot read {}", path.display()))?
                .log_time_ns
        }
        None => 0,
    };
    let mut out = out;
    let rate = write_metadata_lines(reader, &mut out)?;
    // Without a goniometer: the clock and options of `fuse`'s IMU-only path, so that each
    // fused angle lands on its own row.
    let aligner = if layout.goniometer {
        Aligner::new(AlignOptions::for_rate_hz(rate))
    } else {
        Aligner::with_clock(AlignOptions::default(), Clock::ThighImu)
    };
    let mut x = CsvExport {
        out,
        layout,
        aligner,
        fused: BTreeMap::new(),
        events: VecDeque::new(),
        pending: VecDeque::new(),
        t0,
        rows: 0,
        marks_skipped: 0,
    };
    for m in reader.messages(&Filter::default())? {
        let m = m.with_context(|| format!("cannot read {}", path.display()))?;
        x.message(&m)?;
    }
    let pending = &mut x.pending;
    x.aligner.finish(&mut |f| pending.push_back(f));
    x.emit(None)?;
    if x.rows == 0 {
        writeln!(x.out, "{}", header(&x.layout))?;
    }
    x.out.flush()?;
    Ok(ExportSummary {
        rows: x.rows,
        fused: x.layout.fused,
        marks_skipped: x.marks_skipped,
        align: x.aligner.report(),
    })
}
