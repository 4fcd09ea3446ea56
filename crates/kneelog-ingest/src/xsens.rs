//! Xsens MT Manager text exports (`// ` header lines, one tab-separated header row, one row
//! per sample), columns found by name, and the two-sensor knee session built from them.
//!
//! Time base: `t = PacketCounter / update_rate` (the counter is 16-bit and unwrapped), so
//! files of the same recording align by counter. Repairs per file: a repeated counter is a
//! duplicate (first kept), a skipped counter a gap, a counter going back (not a wrap) is
//! dropped, a single row jumping ahead of a sequence that then goes on is a stray (dropped),
//! and so is a first row whose successor's counter lies below it; all counted in
//! [`FileReport`].
//!
//! [`import_files`] holds no rows: it reads the exports once for the counters, the static
//! window and the hinge axis, once or more for exact quantiles of the knee angle (the sign
//! of the hinge axis), and once to write the samples.
//!
//! Sensor-to-segment rotations are not known for Xsens data; they are estimated (documented
//! in docs/protocol.md, "Xsens import"): segment `x` = the mean accelerometer direction over
//! the first second (the subject stands still, N-pose), segment `z` = the knee hinge axis,
//! the principal rotation axis of the shank sensor relative to the thigh sensor over the
//! trial, orthogonalised against `x`, its sign chosen so that flexion is mostly positive.

use std::collections::{BTreeMap, VecDeque};
use std::io::{BufRead, Seek, Write};

use kneelog_mcap::{Sample, SampleExt, Segment, SessionWriter, meta};
use kneelog_sim::math::{M3, V3, cross, dot, matrix_from_quat, mm, mv, norm, quat_from_matrix, tr};

use crate::csv::TextLines;
use crate::gonio_synth::GonioSynth;
use crate::select::select_ranks;
use crate::session::write_imu;
use crate::{Error, quote};

/// One row of an export (after repairs).
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// Unwrapped packet counter.
    pub counter: u64,
    /// Acceleration, m/s^2, sensor frame, gravity included.
    pub acc: Option<V3>,
    /// Angular velocity, rad/s.
    pub gyr: Option<V3>,
    /// Orientation, sensor to global.
    pub orientation: Option<M3>,
}

/// What was read and repaired in one file.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FileReport {
    /// File name.
    pub path: String,
    /// Update rate from the header, Hz.
    pub rate_hz: f64,
    /// Rows kept.
    pub rows: u64,
    /// First and last unwrapped counter.
    pub counters: (u64, u64),
    /// Repeated counters dropped.
    pub duplicates: u64,
    /// Places where counters were skipped.
    pub gaps: u64,
    /// Counters skipped in total.
    pub skipped: u64,
    /// Rows whose counter went back (dropped).
    pub non_monotonic: u64,
    /// Rows whose counter jumped ahead while the next row continued the sequence before
    /// them (dropped).
    pub stray: u64,
    /// 16-bit counter wraps unwrapped.
    pub wraps: u64,
    /// Rows with an orientation that is not a rotation (orientation dropped).
    pub bad_orientation: u64,
    /// Where orientations came from: `Quat`, `Mat`, `Euler` or `none`.
    pub orientation_source: String,
    /// Columns present but not imported (e.g. Mag_*, UTC_*).
    pub ignored_columns: Vec<String>,
}

/// One parsed export.
#[derive(Debug, Clone)]
pub struct XsensFile {
    /// Rows in counter order.
    pub rows: Vec<Row>,
    /// Repairs.
    pub report: FileReport,
}

fn xerr(path: &str, line: usize, message: impl Into<String>) -> Error {
    Error::Xsens {
        path: path.to_string(),
        line,
        message: message.into(),
    }
}

fn rot_x(a: f64) -> M3 {
    let (s, c) = a.sin_cos();
    [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
}
fn rot_y(a: f64) -> M3 {
    let (s, c) = a.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}
fn rot_z(a: f64) -> M3 {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

/// Parses the text of an export (`path` names it in errors and the report).
pub fn parse(text: &str, path: &str) -> Result<XsensFile, Error> {
    parse_from(text.as_bytes(), path)
}

/// Reads an export line by line from `input` (`path` names it in errors and the report):
/// only the rows are held, and reading stops at the first line that is not valid.
pub fn parse_from<R: BufRead>(input: R, path: &str) -> Result<XsensFile, Error> {
    collect(RowReader::new(input, path)?)
}

/// All rows of `reader`.
fn collect<R: BufRead>(mut reader: RowReader<R>) -> Result<XsensFile, Error> {
    let mut rows: Vec<Row> = Vec::new();
    while let Some(r) = reader.next_row()? {
        rows.push(r);
    }
    Ok(XsensFile {
        rows,
        report: reader.report,
    })
}

/// An export read row by row, the repairs applied as it goes: it holds the current line
/// and at most two rows, whatever the length of the file.
pub struct RowReader<R> {
    lines: TextLines<R>,
    path: String,
    sep: char,
    cols: Vec<String>,
    c_counter: usize,
    layout: Layout,
    repairs: Repairs,
    ready: VecDeque<Row>,
    done: bool,
    /// What was read and repaired so far (complete once [`RowReader::next_row`] returned
    /// `None`).
    pub report: FileReport,
}

impl<R: BufRead> RowReader<R> {
    /// Reads the header of `input` (`path` names it in errors and the report).
    pub fn new(input: R, path: &str) -> Result<Self, Error> {
        let mut lines = TextLines::new(input);
        let (rate_hz, hline, header) = read_header(&mut lines, path)?;
        let sep = separator(&header);
        let cols: Vec<String> = header.split(sep).map(|c| c.trim().to_string()).collect();
        let names: Vec<&str> = cols.iter().map(String::as_str).collect();
        let Some(c_counter) = names.iter().position(|c| *c == "PacketCounter") else {
            return Err(xerr(path, hline, "no PacketCounter column"));
        };
        let Some(rate_hz) = rate_hz else {
            return Err(xerr(path, 0, "no `// Update Rate: <Hz>` header line"));
        };
        let (layout, ignored_columns) = Layout::of(&names, c_counter);
        let report = FileReport {
            path: path.to_string(),
            rate_hz,
            orientation_source: layout.orientation_source.into(),
            ignored_columns,
            ..FileReport::default()
        };
        Ok(Self {
            lines,
            path: path.to_string(),
            sep,
            cols,
            c_counter,
            layout,
            repairs: Repairs::default(),
            ready: VecDeque::new(),
            done: false,
            report,
        })
    }

    /// The next kept row in counter order, `None` at the end of the file (an error if no
    /// row was kept at all).
    pub fn next_row(&mut self) -> Result<Option<Row>, Error> {
        loop {
            if let Some(r) = self.ready.pop_front() {
                let rep = &mut self.report;
                if rep.rows == 0 {
                    rep.counters.0 = r.counter;
                }
                rep.rows += 1;
                rep.counters.1 = r.counter;
                return Ok(Some(r));
            }
            if self.done {
                return Ok(None);
            }
            let path = self.path.as_str();
            let Some((lineno, l)) = self.lines.next_line().map_err(|(n, m)| xerr(path, n, m))?
            else {
                self.done = true;
                self.repairs.finish(&mut self.ready, &mut self.report);
                if self.ready.is_empty() && self.report.rows == 0 {
                    return Err(xerr(path, 0, "no data rows"));
                }
                continue;
            };
            if l.trim().is_empty() {
                continue;
            }
            let cells: Vec<&str> = l.split(self.sep).map(str::trim).collect();
            let raw = counter_cell(&cells, self.c_counter, path, lineno)?;
            let (cols, layout) = (&self.cols, &self.layout);
            self.repairs.push(
                raw,
                || row_values(&cells, cols, layout, path, lineno),
                &mut self.ready,
                &mut self.report,
            )?;
        }
    }
}

/// The update rate of an export, from its header alone.
pub fn update_rate(path: &std::path::Path) -> Result<f64, Error> {
    Ok(open(path)?.report.rate_hz)
}

/// A reader of the export at `path`.
fn open(path: &std::path::Path) -> Result<RowReader<std::io::BufReader<std::fs::File>>, Error> {
    let name = path.display().to_string();
    let f =
        std::fs::File::open(path).map_err(|e| xerr(&name, 0, format!("cannot be opened: {e}")))?;
    RowReader::new(std::io::BufReader::new(f), &name)
}

/// Reads the `//` lines and the header row: the update rate (if given), the header's line
/// number and text.
fn read_header<R: BufRead>(
    lines: &mut TextLines<R>,
    path: &str,
) -> Result<(Option<f64>, usize, String), Error> {
    let mut rate_hz = None;
    loop {
        let Some((i, l)) = lines.next_line().map_err(|(n, m)| xerr(path, n, m))? else {
            return Err(xerr(
                path,
                0,
                "the file has no header row (it is empty or holds only `//` lines)",
            ));
        };
        if let Some(c) = l.strip_prefix("//") {
            if let Some(v) = c.trim().strip_prefix("Update Rate:") {
                let v = v.trim().trim_end_matches("Hz").trim();
                rate_hz = v.parse::<f64>().ok().filter(|r| r.is_finite() && *r > 0.0);
            }
            continue;
        }
        if l.trim().is_empty() {
            continue;
        }
        return Ok((rate_hz, i, l.to_string()));
    }
}

/// The field separator of an export, from its header row: tab, else `;`, else `,`.
fn separator(header: &str) -> char {
    if header.contains('\t') {
        '\t'
    } else if header.contains(';') {
        ';'
    } else {
        ','
    }
}

/// The raw PacketCounter of a row.
fn counter_cell(cells: &[&str], c: usize, path: &str, lineno: usize) -> Result<u64, Error> {
    let cell = cells.get(c).copied().unwrap_or("");
    cell.parse().map_err(|_| {
        xerr(
            path,
            lineno,
            format!("PacketCounter `{}` is not a counter", quote(cell)),
        )
    })
}

impl Layout {
    /// Where the imported columns are in `cols` (the counter at `c_counter`), and the names
    /// of the others.
    fn of(cols: &[&str], c_counter: usize) -> (Layout, Vec<String>) {
        let find = |n: &str| cols.iter().position(|c| *c == n);
        let tri = |p: &str| -> Option<[usize; 3]> {
            Some([
                find(&format!("{p}_X"))?,
                find(&format!("{p}_Y"))?,
                find(&format!("{p}_Z"))?,
            ])
        };
        let quat = (|| {
            Some([
                find("Quat_q0")?,
                find("Quat_q1")?,
                find("Quat_q2")?,
                find("Quat_q3")?,
            ])
        })();
        let mat = (|| {
            let mut m = [[0usize; 3]; 3];
            for (i, row) in m.iter_mut().enumerate() {
                for (j, c) in row.iter_mut().enumerate() {
                    *c = find(&format!("Mat[{}][{}]", i + 1, j + 1))?;
                }
            }
            Some(m)
        })();
        let eul = (|| Some([find("Roll")?, find("Pitch")?, find("Yaw")?]))();
        let orientation_source = if quat.is_some() {
            "Quat"
        } else if mat.is_some() {
            "Mat"
        } else if eul.is_some() {
            "Euler"
        } else {
            "none"
        };
        let layout = Layout {
            acc: tri("Acc"),
            gyr: tri("Gyr"),
            quat,
            mat,
            eul,
            orientation_source,
        };
        let mut used: Vec<usize> = vec![c_counter];
        used.extend(layout.acc.iter().flatten());
        used.extend(layout.gyr.iter().flatten());
        match orientation_source {
            "Quat" => used.extend(layout.quat.iter().flatten()),
            "Mat" => used.extend(layout.mat.iter().flatten().flatten()),
            "Euler" => used.extend(layout.eul.iter().flatten()),
            _ => {}
        }
        let ignored = cols
            .iter()
            .enumerate()
            .filter(|(i, c)| !used.contains(i) && !c.is_empty())
            .map(|(_, c)| c.to_string())
            .collect();
        (layout, ignored)
    }
}

/// The counter repairs of one file, applied row by row (module docs).
#[derive(Debug, Default)]
struct Repairs {
    /// The last kept row.
    last: Option<Last>,
    /// A row that jumped ahead (or the first row), kept back until the next row says
    /// whether the jump is real.
    pending: Option<Candidate>,
}

impl Repairs {
    /// Takes the row with counter `raw` (its values parsed by `values` only if it is not
    /// dropped on its counter alone); the rows this makes certain go to `out`, the repairs
    /// are counted in `report`.
    fn push(
        &mut self,
        raw: u64,
        values: impl Fn() -> Result<(Row, bool), Error>,
        out: &mut VecDeque<Row>,
        report: &mut FileReport,
    ) -> Result<(), Error> {
        // At most three times: once more after a held-back row has been kept or dropped.
        loop {
            let Some(prev) = self.last else {
                let Some(p) = self.pending.take() else {
                    let (row, bad) = values()?;
                    self.pending = Some(Candidate {
                        row: Row {
                            counter: raw,
                            ..row
                        },
                        raw,
                        base: 0,
                        wrapped: false,
                        bad_orientation: bad,
                    });
                    return Ok(());
                };
                // The first row is kept unless this one says it is a stray: a counter
                // below it that is not its 16-bit successor.
                let (counter, _, _) = p.as_last().next(raw);
                if raw == p.raw {
                    report.duplicates += 1;
                    self.pending = Some(p);
                    return Ok(());
                }
                if raw > p.raw || counter == p.row.counter + 1 {
                    keep(p, &mut self.last, out, report);
                } else {
                    report.stray += 1;
                }
                continue;
            };
            let (counter, base, wrapped) = prev.next(raw);
            if counter == prev.counter {
                report.duplicates += 1;
                return Ok(());
            }
            if counter < prev.counter {
                report.non_monotonic += 1;
                return Ok(());
            }
            if let Some(p) = self.pending.take() {
                if counter >= p.row.counter {
                    // The jump was real: this row continues after the held-back one.
                    keep(p, &mut self.last, out, report);
                    continue;
                }
                // This row continues the old sequence: the held-back row was a stray.
                report.stray += 1;
            }
            let (row, bad) = values()?;
            let c = Candidate {
                row: Row { counter, ..row },
                raw,
                base,
                wrapped,
                bad_orientation: bad,
            };
            if counter == prev.counter + 1 {
                keep(c, &mut self.last, out, report);
            } else {
                self.pending = Some(c);
            }
            return Ok(());
        }
    }

    /// The end of the file: nothing after the last jump (or a lone first row) contradicts it.
    fn finish(&mut self, out: &mut VecDeque<Row>, report: &mut FileReport) {
        if let Some(p) = self.pending.take() {
            keep(p, &mut self.last, out, report);
        }
    }
}

/// Counter state after the last kept row.
#[derive(Debug, Clone, Copy)]
struct Last {
    /// Unwrapped counter.
    counter: u64,
    /// Counter as written in the file.
    raw: u64,
    /// What the 16-bit wraps so far add.
    base: u64,
}

impl Last {
    /// Unwrapped counter of a row with `raw` that follows this one, its wrap base, and
    /// whether it wrapped.
    fn next(&self, raw: u64) -> (u64, u64, bool) {
        if raw < self.raw && self.raw - raw > 32_768 && self.raw <= 65_535 {
            let base = self.base + 65_536;
            (base + raw, base, true)
        } else {
            (self.base + raw, self.base, false)
        }
    }
}

/// A parsed row not yet kept.
#[derive(Debug)]
struct Candidate {
    row: Row,
    raw: u64,
    base: u64,
    wrapped: bool,
    bad_orientation: bool,
}

impl Candidate {
    /// The counter state were this row kept.
    fn as_last(&self) -> Last {
        Last {
            counter: self.row.counter,
            raw: self.raw,
            base: self.base,
        }
    }
}

/// Keeps `c` after `last`, counting the gap before it, its wrap and its bad orientation.
fn keep(c: Candidate, last: &mut Option<Last>, rows: &mut VecDeque<Row>, report: &mut FileReport) {
    if let Some(prev) = last
        && c.row.counter > prev.counter + 1
    {
        report.gaps += 1;
        report.skipped += c.row.counter - prev.counter - 1;
    }
    report.wraps += u64::from(c.wrapped);
    report.bad_orientation += u64::from(c.bad_orientation);
    *last = Some(Last {
        counter: c.row.counter,
        raw: c.raw,
        base: c.base,
    });
    rows.push_back(c.row);
}

/// Where the imported columns are.
#[derive(Debug)]
struct Layout {
    acc: Option<[usize; 3]>,
    gyr: Option<[usize; 3]>,
    quat: Option<[usize; 4]>,
    mat: Option<[[usize; 3]; 3]>,
    eul: Option<[usize; 3]>,
    orientation_source: &'static str,
}

/// The values of one data row (counter 0) and whether its orientation was rejected.
fn row_values(
    cells: &[&str],
    cols: &[String],
    layout: &Layout,
    path: &str,
    lineno: usize,
) -> Result<(Row, bool), Error> {
    let cell = |c: usize| cells.get(c).copied().unwrap_or("");
    let num = |c: usize| -> Result<Option<f64>, Error> {
        let s = cell(c);
        if s.is_empty() {
            return Ok(None);
        }
        let v: f64 = s.parse().map_err(|_| {
            xerr(
                path,
                lineno,
                format!("{}: `{}` is not a number", cols[c], quote(s)),
            )
        })?;
        if !v.is_finite() {
            return Err(xerr(
                path,
                lineno,
                format!("{}: `{}` is not finite", cols[c], quote(s)),
            ));
        }
        Ok(Some(v))
    };
    let vec3 = |c: Option<[usize; 3]>| -> Result<Option<V3>, Error> {
        let Some(c) = c else { return Ok(None) };
        match (num(c[0])?, num(c[1])?, num(c[2])?) {
            (Some(x), Some(y), Some(z)) => Ok(Some([x, y, z])),
            (None, None, None) => Ok(None),
            _ => Err(xerr(path, lineno, "a vector is only partly filled")),
        }
    };
    let acc = vec3(layout.acc)?;
    let gyr = vec3(layout.gyr)?;
    let mut orientation = match layout.orientation_source {
        "Quat" => {
            let c = layout.quat.unwrap_or([0; 4]);
            match (num(c[0])?, num(c[1])?, num(c[2])?, num(c[3])?) {
                (Some(w), Some(x), Some(y), Some(z)) => {
                    let n = (w * w + x * x + y * y + z * z).sqrt();
                    (n > 0.5).then(|| matrix_from_quat(&[w / n, x / n, y / n, z / n]))
                }
                _ => None,
            }
        }
        "Mat" => {
            let c = layout.mat.unwrap_or([[0; 3]; 3]);
            let mut m = [[0.0; 3]; 3];
            let mut ok = true;
            for i in 0..3 {
                for j in 0..3 {
                    match num(c[i][j])? {
                        Some(v) => m[i][j] = v,
                        None => ok = false,
                    }
                }
            }
            ok.then_some(m)
        }
        "Euler" => {
            let c = layout.eul.unwrap_or([0; 3]);
            match (num(c[0])?, num(c[1])?, num(c[2])?) {
                // Xsens Euler angles: R = Rz(yaw) Ry(pitch) Rx(roll), degrees.
                (Some(r), Some(p), Some(y)) => Some(mm(
                    &mm(&rot_z(y.to_radians()), &rot_y(p.to_radians())),
                    &rot_x(r.to_radians()),
                )),
                _ => None,
            }
        }
        _ => None,
    };
    let mut bad = false;
    if let Some(m) = orientation {
        // Re-normalise through the quaternion; reject what is not near a rotation.
        let rtr = mm(&tr(&m), &m);
        let dev = (0..3)
            .map(|i| {
                (0..3)
                    .map(|j| (rtr[i][j] - if i == j { 1.0 } else { 0.0 }).abs())
                    .fold(0.0, f64::max)
            })
            .fold(0.0, f64::max);
        let det = dot(&m[0], &cross(&m[1], &m[2]));
        if dev > 0.02 || det < 0.0 {
            bad = true;
            orientation = None;
        } else {
            orientation = Some(matrix_from_quat(&quat_from_matrix(&m)));
        }
    }
    Ok((
        Row {
            counter: 0,
            acc,
            gyr,
            orientation,
        },
        bad,
    ))
}

/// Reads and parses an export file (see [`parse_from`]).
pub fn read(path: &std::path::Path) -> Result<XsensFile, Error> {
    collect(open(path)?)
}

fn normalize(v: V3) -> Option<V3> {
    let n = norm(&v);
    (n.is_finite() && n > 1e-9).then(|| [v[0] / n, v[1] / n, v[2] / n])
}

/// Rotation vector (axis * angle) of a rotation matrix.
fn rotvec(m: &M3) -> V3 {
    let q = quat_from_matrix(m);
    let s = (q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if s < 1e-12 {
        return [0.0; 3];
    }
    let ang = 2.0 * s.atan2(q[0]);
    [q[1] / s * ang, q[2] / s * ang, q[3] / s * ang]
}

/// Estimated sensor-to-segment rotations of the two sensors, and how.
#[derive(Debug, Clone, PartialEq)]
pub struct Alignment {
    /// Thigh sensor to thigh segment.
    pub thigh_s: M3,
    /// Shank sensor to shank segment.
    pub shank_s: M3,
    /// Frames in the static window used.
    pub static_frames: usize,
    /// Accelerometer norm standard deviation in that window, m/s^2.
    pub static_accel_std: f64,
}

impl XsensFile {
    fn in_order(&self) -> bool {
        self.rows.windows(2).all(|w| w[0].counter < w[1].counter)
    }
}

/// Knee flexion (degrees) of docs/fusion.md from the two orientations and alignments:
/// `R21 = (R2 S2^T)^T R1 S1^T`, `theta = atan2(R21[0][1], R21[0][0])`.
pub fn knee_angle_deg(r1: &M3, r2: &M3, s1: &M3, s2: &M3) -> f64 {
    let seg1 = mm(r1, &tr(s1));
    let seg2 = mm(r2, &tr(s2));
    let r21 = mm(&tr(&seg2), &seg1);
    r21[0][1].atan2(r21[0][0]).to_degrees()
}

fn s_from(x: V3, z: V3) -> Option<M3> {
    let z = normalize([
        z[0] - dot(&z, &x) * x[0],
        z[1] - dot(&z, &x) * x[1],
        z[2] - dot(&z, &x) * x[2],
    ])?;
    let y = cross(&z, &x);
    Some([x, y, z])
}

/// One export as the import reads it: parsed already, or a file read again for each pass
/// (so that memory does not grow with its length).
enum Source<'a> {
    Parsed(&'a XsensFile),
    File(&'a std::path::Path),
}

/// One reading of a [`Source`], rows in counter order.
enum Pass<'a> {
    Parsed(std::slice::Iter<'a, Row>, &'a FileReport),
    File(Box<RowReader<std::io::BufReader<std::fs::File>>>),
}

impl Source<'_> {
    fn open(&self) -> Result<Pass<'_>, Error> {
        Ok(match self {
            Source::Parsed(f) => Pass::Parsed(f.rows.iter(), &f.report),
            Source::File(p) => Pass::File(Box::new(open(p)?)),
        })
    }
}

impl Pass<'_> {
    fn next_row(&mut self) -> Result<Option<Row>, Error> {
        match self {
            Pass::Parsed(it, _) => Ok(it.next().cloned()),
            Pass::File(r) => r.next_row(),
        }
    }

    /// The file's report; complete once the pass has reached the end.
    fn report(&self) -> FileReport {
        match self {
            Pass::Parsed(_, r) => (*r).clone(),
            Pass::File(r) => r.report.clone(),
        }
    }
}

/// The rows of two passes joined by counter: every counter of either, in increasing order.
struct Joined<'a> {
    a: Pass<'a>,
    b: Pass<'a>,
    next_a: Option<Row>,
    next_b: Option<Row>,
}

/// One counter of a [`Joined`]: the row of each file that has one.
type JoinedFrame = (u64, Option<Row>, Option<Row>);

impl<'a> Joined<'a> {
    fn new(mut a: Pass<'a>, mut b: Pass<'a>) -> Result<Self, Error> {
        let next_a = a.next_row()?;
        let next_b = b.next_row()?;
        Ok(Self {
            a,
            b,
            next_a,
            next_b,
        })
    }

    /// The counter the next frame has, if any.
    fn peek(&self) -> Option<u64> {
        match (&self.next_a, &self.next_b) {
            (Some(x), Some(y)) => Some(x.counter.min(y.counter)),
            (Some(x), None) => Some(x.counter),
            (None, Some(y)) => Some(y.counter),
            (None, None) => None,
        }
    }

    fn next_frame(&mut self) -> Result<Option<JoinedFrame>, Error> {
        let Some(c) = self.peek() else {
            return Ok(None);
        };
        let ra = if self.next_a.as_ref().is_some_and(|r| r.counter == c) {
            std::mem::replace(&mut self.next_a, self.a.next_row()?)
        } else {
            None
        };
        let rb = if self.next_b.as_ref().is_some_and(|r| r.counter == c) {
            std::mem::replace(&mut self.next_b, self.b.next_row()?)
        } else {
            None
        };
        Ok(Some((c, ra, rb)))
    }
}

/// What the first pass over both exports gathers for the alignment and the report.
struct Survey {
    thigh: FileReport,
    shank: FileReport,
    /// Counters present in both files.
    common: u64,
    /// Among the first second of common frames, those with both accelerations.
    static_acc: Vec<(V3, V3)>,
    /// Common frames with both orientations.
    with_q: u64,
    /// Counter of the first of them.
    first_q: Option<u64>,
    /// `(R2^T R1)` at that frame.
    a0: Option<M3>,
    /// The sign-aligned sum of the rotation vectors over 10 degrees.
    hinge_sum: V3,
}

/// Frames in the static window: one second, at least 10.
fn static_window(rate_hz: f64) -> usize {
    (rate_hz.round() as usize).max(10)
}

/// Pass 1: the counters, the static window and the hinge-axis sum.
fn survey(thigh: &Source<'_>, shank: &Source<'_>, rate_hz: f64) -> Result<Survey, Error> {
    let win = static_window(rate_hz);
    let (pa, pb) = (thigh.open()?, shank.open()?);
    let mut j = Joined::new(pa, pb)?;
    let mut s = Survey {
        thigh: FileReport::default(),
        shank: FileReport::default(),
        common: 0,
        static_acc: Vec::new(),
        with_q: 0,
        first_q: None,
        a0: None,
        hinge_sum: [0.0; 3],
    };
    let mut reference: Option<V3> = None;
    while let Some((c, Some(r1), Some(r2))) = next_common(&mut j)? {
        s.common += 1;
        if s.common <= win as u64
            && let (Some(a1), Some(a2)) = (r1.acc, r2.acc)
        {
            s.static_acc.push((a1, a2));
        }
        let (Some(q1), Some(q2)) = (&r1.orientation, &r2.orientation) else {
            continue;
        };
        s.with_q += 1;
        let a0 = *s.a0.get_or_insert_with(|| mm(&tr(q2), q1));
        s.first_q.get_or_insert(c);
        let v = rotvec(&mm(&mm(&tr(q2), q1), &tr(&a0)));
        if norm(&v) < 10f64.to_radians() {
            continue;
        }
        let sign = match reference {
            None => {
                reference = Some(v);
                1.0
            }
            Some(r) => dot(&r, &v).signum(),
        };
        for (h, x) in s.hinge_sum.iter_mut().zip(v) {
            *h += sign * x;
        }
    }
    s.thigh = j.a.report();
    s.shank = j.b.report();
    Ok(s)
}

/// The next frame of `j` that both files have (`(_, Some, Some)`), or `None` at the end.
fn next_common(j: &mut Joined<'_>) -> Result<Option<JoinedFrame>, Error> {
    while let Some(f) = j.next_frame()? {
        if f.1.is_some() && f.2.is_some() {
            return Ok(Some(f));
        }
    }
    Ok(None)
}

/// The alignment from a survey, the quantiles of the angles read by `angles` (a pass over
/// the common frames with both orientations, giving each knee angle under `(s1, s2)`).
fn finish_alignment(
    s: &Survey,
    rate_hz: f64,
    angles: impl FnMut(&M3, &M3, &mut dyn FnMut(f64)) -> Result<(), Error>,
) -> Result<Alignment, Error> {
    let win = static_window(rate_hz);
    if s.static_acc.len() < win / 2 {
        return Err(Error::Invalid(
            "fewer than half a second of common accelerometer frames at the start".into(),
        ));
    }
    let mut up = [[0.0; 3]; 2];
    let mut norms = Vec::new();
    for (a1, a2) in &s.static_acc {
        for (k, a) in [a1, a2].iter().enumerate() {
            for i in 0..3 {
                up[k][i] += a[i];
            }
            norms.push(norm(a));
        }
    }
    let mean = norms.iter().sum::<f64>() / norms.len() as f64;
    let std = (norms.iter().map(|n| (n - mean).powi(2)).sum::<f64>() / norms.len() as f64).sqrt();
    if std > 0.5 {
        return Err(Error::Invalid(format!(
            "the first second is not static (accelerometer norm std {std:.2} m/s^2): no N-pose to align on"
        )));
    }
    let x1 =
        normalize(up[0]).ok_or_else(|| Error::Invalid("zero acceleration at the start".into()))?;
    let x2 =
        normalize(up[1]).ok_or_else(|| Error::Invalid("zero acceleration at the start".into()))?;
    let Some(a0) = s.a0 else {
        return Err(Error::Invalid("no frame with both orientations".into()));
    };
    let j2 = normalize(s.hinge_sum).ok_or_else(|| {
        Error::Invalid("the knee never rotated more than 10 degrees: no hinge axis".into())
    })?;
    let j1 = mv(&tr(&a0), &j2);
    let (mut s1, mut s2) = (
        s_from(x1, j1).ok_or_else(|| Error::Invalid("hinge axis parallel to the thigh".into()))?,
        s_from(x2, j2).ok_or_else(|| Error::Invalid("hinge axis parallel to the shank".into()))?,
    );
    // Flexion is positive: flip the axis (z and y) if the angles come out mostly negative.
    let n = s.with_q;
    let mut angles = angles;
    let q = select_ranks(n, &[n / 2, n * 9 / 10, n / 10], |f| angles(&s1, &s2, f))?;
    let (median, p90, p10) = (q[0], q[1], q[2]);
    if p90.abs() < p10.abs() || (p90.abs() == p10.abs() && median < 0.0) {
        for s in [&mut s1, &mut s2] {
            for row in &mut s[1..] {
                for v in row.iter_mut() {
                    *v = -*v;
                }
            }
        }
    }
    Ok(Alignment {
        thigh_s: s1,
        shank_s: s2,
        static_frames: s.static_acc.len(),
        static_accel_std: std,
    })
}

/// The alignment of two sources: a survey, then passes over the angles.
fn alignment_of(
    thigh: &Source<'_>,
    shank: &Source<'_>,
    rate_hz: f64,
    s: &Survey,
) -> Result<Alignment, Error> {
    finish_alignment(s, rate_hz, |s1, s2, f| {
        let mut j = Joined::new(thigh.open()?, shank.open()?)?;
        while let Some((_, Some(r1), Some(r2))) = next_common(&mut j)? {
            if let (Some(q1), Some(q2)) = (&r1.orientation, &r2.orientation) {
                f(knee_angle_deg(q1, q2, s1, s2));
            }
        }
        Ok(())
    })
}

/// Estimates both sensor-to-segment rotations (module docs); `Err` with the reason when
/// the first second is not static or the trial shows no knee rotation.
pub fn estimate_alignment(thigh: &XsensFile, shank: &XsensFile) -> Result<Alignment, Error> {
    let (a, b) = (Source::Parsed(thigh), Source::Parsed(shank));
    let rate = thigh.report.rate_hz;
    let s = survey(&a, &b, rate)?;
    alignment_of(&a, &b, rate, &s)
}

/// Goniometer samples aligned by counter: `(counter, delta_r)`.
pub type GonioSeries = Vec<(u64, f64)>;

/// Import settings.
#[derive(Debug, Default)]
pub struct XsensOptions {
    /// `kneelog.session` fields (subject, side, protocol ...).
    pub session: BTreeMap<String, String>,
    /// A measured goniometer: (counter-aligned samples `(counter, dR)`, calibration).
    pub goniometer: Option<(GonioSeries, crate::TwoPointCal)>,
    /// Synthesise the goniometer from the reference angle instead.
    pub synth: Option<GonioSynth>,
}

/// What an import wrote and repaired.
#[derive(Debug, Clone)]
pub struct XsensReport {
    /// Thigh file repairs.
    pub thigh: FileReport,
    /// Shank file repairs.
    pub shank: FileReport,
    /// Counters present in both files.
    pub common_frames: u64,
    /// Counters of one file that the other lacks.
    pub thigh_only: u64,
    /// Counters of the shank file that the thigh file lacks.
    pub shank_only: u64,
    /// The estimated alignment, or why there is none.
    pub alignment: Result<Alignment, String>,
    /// Reference-angle samples written.
    pub reference_angles: u64,
    /// Goniometer samples written.
    pub goniometer_samples: u64,
    /// Samples written in total.
    pub samples: u64,
}

impl XsensReport {
    /// Human-readable repair report, one line per item.
    pub fn lines(&self) -> Vec<String> {
        let mut v = Vec::new();
        for (name, r) in [("thigh", &self.thigh), ("shank", &self.shank)] {
            v.push(format!(
                "{name}: {} rows, counters {}..{}, {} duplicate(s) dropped, {} gap(s) ({} counter(s) missing), {} out-of-order dropped, {} stray row(s) dropped, {} wrap(s), {} bad orientation(s), orientation from {}",
                r.rows, r.counters.0, r.counters.1, r.duplicates, r.gaps, r.skipped, r.non_monotonic, r.stray, r.wraps, r.bad_orientation, r.orientation_source
            ));
        }
        v.push(format!(
            "aligned by counter: {} common frames, {} thigh-only, {} shank-only",
            self.common_frames, self.thigh_only, self.shank_only
        ));
        match &self.alignment {
            Ok(a) => v.push(format!(
                "sensor-to-segment alignment estimated (N-pose over {} frames, accel norm std {:.3} m/s^2, hinge axis from the trial)",
                a.static_frames, a.static_accel_std
            )),
            Err(e) => v.push(format!("no sensor-to-segment alignment: {e}")),
        }
        v
    }

    /// The report as `kneelog.import` metadata fields.
    pub fn fields(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        for (name, r) in [("thigh", &self.thigh), ("shank", &self.shank)] {
            m.insert(format!("{name}.file"), r.path.clone());
            m.insert(format!("{name}.rows"), r.rows.to_string());
            m.insert(format!("{name}.first_counter"), r.counters.0.to_string());
            m.insert(format!("{name}.last_counter"), r.counters.1.to_string());
            m.insert(format!("{name}.duplicates"), r.duplicates.to_string());
            m.insert(format!("{name}.gaps"), r.gaps.to_string());
            m.insert(format!("{name}.skipped_counters"), r.skipped.to_string());
            m.insert(format!("{name}.non_monotonic"), r.non_monotonic.to_string());
            m.insert(format!("{name}.stray"), r.stray.to_string());
            m.insert(format!("{name}.wraps"), r.wraps.to_string());
            m.insert(
                format!("{name}.bad_orientation"),
                r.bad_orientation.to_string(),
            );
            m.insert(
                format!("{name}.orientation_source"),
                r.orientation_source.clone(),
            );
            m.insert(
                format!("{name}.ignored_columns"),
                r.ignored_columns.join(","),
            );
        }
        m.insert("common_frames".into(), self.common_frames.to_string());
        m.insert("thigh_only".into(), self.thigh_only.to_string());
        m.insert("shank_only".into(), self.shank_only.to_string());
        m
    }
}

/// Name of the metadata record with the import repairs.
pub const IMPORT_RECORD: &str = "kneelog.import";

/// The two exports' rates agree and the options can make one session.
fn check_rates_and_options(
    thigh: &FileReport,
    shank: &FileReport,
    opts: &XsensOptions,
) -> Result<(), Error> {
    let rate = thigh.rate_hz;
    if (rate - shank.rate_hz).abs() > 1e-9 {
        return Err(Error::Invalid(format!(
            "update rates differ: thigh {} Hz, shank {} Hz",
            rate, shank.rate_hz
        )));
    }
    if opts.synth.is_some() && opts.goniometer.is_some() {
        return Err(Error::Invalid(
            "--goniometer and --synth-goniometer exclude each other".into(),
        ));
    }
    Ok(())
}

/// Writes the estimated alignment as `kneelog.reference_alignment`.
fn write_alignment_record<W: Write + Seek>(
    w: &mut SessionWriter<W>,
    a: &Alignment,
) -> Result<(), Error> {
    let mut f = meta::ReferenceAlignment {
        thigh_s: a.thigh_s,
        shank_s: a.shank_s,
    }
    .to_fields();
    f.insert(
        "method".to_string(),
        "estimated: N-pose (first second) + hinge axis (kneelog-ingest xsens)".to_string(),
    );
    w.write_metadata(meta::REFERENCE_ALIGNMENT, &f)?;
    Ok(())
}

/// Writes the session of two exports into `w`.
pub fn import<W: Write + Seek>(
    thigh: &XsensFile,
    shank: &XsensFile,
    w: &mut SessionWriter<W>,
    opts: XsensOptions,
) -> Result<XsensReport, Error> {
    for f in [thigh, shank] {
        if !f.in_order() {
            return Err(Error::Invalid(format!(
                "{}: rows are not in increasing counter order",
                f.report.path
            )));
        }
    }
    check_rates_and_options(&thigh.report, &shank.report, &opts)?;
    let rate = thigh.report.rate_hz;
    import_sources(
        &Source::Parsed(thigh),
        &Source::Parsed(shank),
        rate,
        w,
        opts,
    )
}

/// Writes the session of the exports at `thigh` and `shank` into `w`, reading them
/// several times (three to six passes, usually three or four) instead of holding them:
/// memory does not grow with their length (the `--goniometer` series of `opts` is
/// held).
pub fn import_files<W: Write + Seek>(
    thigh: &std::path::Path,
    shank: &std::path::Path,
    w: &mut SessionWriter<W>,
    opts: XsensOptions,
) -> Result<XsensReport, Error> {
    let (a, b) = (open(thigh)?, open(shank)?);
    check_rates_and_options(&a.report, &b.report, &opts)?;
    let rate = a.report.rate_hz;
    drop((a, b));
    import_sources(&Source::File(thigh), &Source::File(shank), rate, w, opts)
}

/// [`import`] over sources whose rows are in counter order and whose rates agree (`rate`).
fn import_sources<W: Write + Seek>(
    thigh: &Source<'_>,
    shank: &Source<'_>,
    rate: f64,
    w: &mut SessionWriter<W>,
    mut opts: XsensOptions,
) -> Result<XsensReport, Error> {
    let survey = survey(thigh, shank, rate)?;
    let alignment = alignment_of(thigh, shank, rate, &survey).map_err(|e| e.to_string());
    let mut report = XsensReport {
        thigh: survey.thigh.clone(),
        shank: survey.shank.clone(),
        common_frames: survey.common,
        thigh_only: survey.thigh.rows - survey.common,
        shank_only: survey.shank.rows - survey.common,
        alignment: alignment.clone(),
        reference_angles: 0,
        goniometer_samples: 0,
        samples: 0,
    };
    if opts.synth.is_some() && alignment.is_err() {
        return Err(Error::Invalid(format!(
            "--synth-goniometer needs the reference angle, which needs the sensor alignment: {}",
            alignment.as_ref().err().map_or("", String::as_str)
        )));
    }
    let mut calibration = opts.synth.as_ref().map(GonioSynth::calibration);
    let mut measured: BTreeMap<u64, f64> = BTreeMap::new();
    if let Some((g, cal)) = opts.goniometer.take() {
        measured.extend(g);
        calibration = Some(cal);
    }
    write_samples(
        Joined::new(thigh.open()?, shank.open()?)?,
        &measured,
        alignment.as_ref().ok(),
        (rate, survey.first_q.unwrap_or(0)),
        opts.synth.as_mut(),
        w,
        &mut report,
    )?;
    for (r, f) in [
        (&survey.thigh, &report.thigh),
        (&survey.shank, &report.shank),
    ] {
        if r.rows != f.rows {
            return Err(Error::Invalid(format!(
                "{}: changed while being read",
                r.path
            )));
        }
    }
    crate::session::write_session_records(
        w,
        std::mem::take(&mut opts.session),
        "xsens",
        Some(rate),
        opts.synth.as_ref(),
        calibration,
    )?;
    if let Ok(a) = &alignment {
        write_alignment_record(w, a)?;
    }
    w.write_metadata(IMPORT_RECORD, &report.fields())?;
    Ok(report)
}

/// The last pass: every counter of either file or the goniometer in increasing order, at
/// each the goniometer (measured, or synthesised from the reference angle), per segment
/// accel, gyro and orientation, and the reference angle. `(rate, c0)`: the update rate and
/// the counter the synthesis starts at. Counts the rows of each file in `report` too.
fn write_samples<W: Write + Seek>(
    mut frames: Joined<'_>,
    measured: &BTreeMap<u64, f64>,
    alignment: Option<&Alignment>,
    (rate, c0): (f64, u64),
    mut synth: Option<&mut GonioSynth>,
    w: &mut SessionWriter<W>,
    report: &mut XsensReport,
) -> Result<(), Error> {
    let t_of = |c: u64| (c as f64 * 1e9 / rate).round() as u64;
    let mut gonio = measured.iter().peekable();
    let (mut thigh_rows, mut shank_rows) = (0u64, 0u64);
    let mut prev_t: Option<f64> = None;
    loop {
        let next_g = gonio.peek().map(|(c, _)| **c);
        let c = match (frames.peek(), next_g) {
            (None, None) => break,
            (Some(a), Some(b)) => a.min(b),
            (Some(a), None) | (None, Some(a)) => a,
        };
        let (r1, r2) = if frames.peek() == Some(c) {
            let (_, r1, r2) = frames.next_frame()?.unwrap_or((c, None, None));
            (r1, r2)
        } else {
            (None, None)
        };
        thigh_rows += u64::from(r1.is_some());
        shank_rows += u64::from(r2.is_some());
        let t_ns = t_of(c);
        let reference = match (alignment, &r1, &r2) {
            (Some(a), Some(x), Some(y)) => match (&x.orientation, &y.orientation) {
                (Some(q1), Some(q2)) => Some(knee_angle_deg(q1, q2, &a.thigh_s, &a.shank_s)),
                _ => None,
            },
            _ => None,
        };
        let mut delta_r = None;
        if next_g == Some(c) {
            delta_r = gonio.next().map(|(_, d)| *d);
        }
        if let (Some(s), Some(th)) = (synth.as_deref_mut(), reference) {
            let t = (c - c0) as f64 / rate;
            let dt = prev_t.map_or(0.0, |p| t - p);
            prev_t = Some(t);
            delta_r = Some(s.sample(t, th, dt));
        }
        if let Some(d) = delta_r {
            Sample::Goniometer {
                t_ns,
                delta_r: d,
                sequence: c,
            }
            .write_to(w)?;
            report.goniometer_samples += 1;
            report.samples += 1;
        }
        for (seg, r) in [(Segment::Thigh, &r1), (Segment::Shank, &r2)] {
            let Some(r) = r else { continue };
            report.samples += write_imu(w, seg, t_ns, r.acc, r.gyr, c)?;
            if let Some(o) = &r.orientation {
                Sample::Orientation {
                    segment: seg,
                    t_ns,
                    q: quat_from_matrix(o),
                }
                .write_to(w)?;
                report.samples += 1;
            }
        }
        if let Some(th) = reference {
            Sample::ReferenceAngle { t_ns, degrees: th }.write_to(w)?;
            report.reference_angles += 1;
            report.samples += 1;
        }
    }
    report.thigh.rows = thigh_rows;
    report.shank.rows = shank_rows;
    Ok(())
}

/// Reads a goniometer CSV for an Xsens import: `# gonio_cal: 0:<dR>,90:<dR>` (unless given),
/// a header with `gonio_delta_r` and either `PacketCounter` or `t_s` (seconds on the
/// counter timeline, `t_s = counter / rate`).
pub fn read_goniometer_csv(
    text: &str,
    path: &str,
    rate_hz: f64,
    cal: Option<(f64, f64, f64, f64)>,
) -> Result<(GonioSeries, crate::TwoPointCal), Error> {
    read_goniometer_from(text.as_bytes(), path, rate_hz, cal)
}

/// [`read_goniometer_csv`] line by line from `input`.
pub fn read_goniometer_from<R: BufRead>(
    input: R,
    path: &str,
    rate_hz: f64,
    cal: Option<(f64, f64, f64, f64)>,
) -> Result<(GonioSeries, crate::TwoPointCal), Error> {
    let e = |line: usize, m: String| Error::Csv {
        path: path.to_string(),
        line,
        message: m,
    };
    let mut file_cal = None;
    let mut header: Option<(Vec<String>, usize)> = None;
    let mut out = Vec::new();
    let mut lines = TextLines::new(input);
    while let Some((lineno, l)) = lines.next_line().map_err(|(n, m)| e(n, m))? {
        let i = lineno - 1;
        if l.trim().is_empty() {
            continue;
        }
        if header.is_none() {
            if let Some(c) = l.strip_prefix('#') {
                if let Some(("gonio_cal", v)) = c.split_once(':').map(|(k, v)| (k.trim(), v.trim()))
                {
                    file_cal = Some(crate::parse_gonio_cal(v).map_err(|m| e(i + 1, m))?);
                }
                continue;
            }
            header = Some((l.split(',').map(|c| c.trim().to_string()).collect(), i + 1));
            continue;
        }
        let Some((cols, hl)) = &header else { continue };
        let pos = |n: &str| cols.iter().position(|c| c == n);
        let Some(cd) = pos("gonio_delta_r") else {
            return Err(e(*hl, "no gonio_delta_r column".into()));
        };
        let cells: Vec<&str> = l.split(',').map(str::trim).collect();
        let get = |c: usize| cells.get(c).copied().unwrap_or("");
        let dr: f64 = get(cd).parse().map_err(|_| {
            e(
                i + 1,
                format!("gonio_delta_r `{}` is not a number", quote(get(cd))),
            )
        })?;
        let counter = if let Some(cc) = pos("PacketCounter") {
            get(cc).parse::<u64>().map_err(|_| {
                e(
                    i + 1,
                    format!("PacketCounter `{}` is not a counter", quote(get(cc))),
                )
            })?
        } else if let Some(ct) = pos("t_s") {
            let t: f64 = get(ct)
                .parse()
                .map_err(|_| e(i + 1, format!("t_s `{}` is not a number", quote(get(ct)))))?;
            if !(t.is_finite() && t >= 0.0) {
                return Err(e(i + 1, format!("t_s `{t}`")));
            }
            (t * rate_hz).round() as u64
        } else {
            return Err(e(*hl, "needs a PacketCounter or t_s column".into()));
        };
        if out.last().is_some_and(|(c, _): &(u64, f64)| *c >= counter) {
            return Err(e(i + 1, "times do not increase".into()));
        }
        out.push((counter, dr));
    }
    let cal = cal
        .or(file_cal)
        .ok_or_else(|| e(0, "no `# gonio_cal:` line and no --gonio-cal".into()))?;
    Ok((out, cal))
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEAD: &str = "// Start Time: Unknown\r\n// Update Rate: 100.0Hz\r\nPacketCounter\tSampleTimeFine\tAcc_X\tAcc_Y\tAcc_Z\tQuat_q0\tQuat_q1\tQuat_q2\tQuat_q3\tMag_X\r\n";

    #[test]
    fn repairs_duplicates_gaps_wraps_and_reads_by_name() {
        let mut t = HEAD.to_string();
        for c in [65_533u64, 65_534, 65_534, 65_535, 1, 2, 0] {
            t.push_str(&format!("{c:05}\t\t9.81\t0\t0\t1\t0\t0\t0\t0.5\r\n"));
        }
        let f = parse(&t, "x.txt").unwrap();
        let c: Vec<u64> = f.rows.iter().map(|r| r.counter).collect();
        assert_eq!(c, vec![65_533, 65_534, 65_535, 65_537, 65_538]);
        assert_eq!(f.report.duplicates, 1);
        assert_eq!(f.report.wraps, 1);
        assert_eq!((f.report.gaps, f.report.skipped), (1, 1));
        assert_eq!(f.report.non_monotonic, 1);
        assert_eq!(f.report.orientation_source, "Quat");
        assert!(f.report.ignored_columns.contains(&"Mag_X".to_string()));
        assert_eq!(f.rows[0].acc, Some([9.81, 0.0, 0.0]));
    }

    const THIGH: &str = include_str!("../../../tests/data/xsens/MT_012005D6_009-001_00B4227C.txt");

    /// The thigh export with the counter of data row `k` (0-based) replaced by `counter`.
    fn with_counter(k: usize, counter: &str) -> String {
        let mut lines: Vec<String> = THIGH.lines().map(str::to_string).collect();
        let row = &mut lines[6 + k];
        let tab = row.find('\t').unwrap();
        row.replace_range(..tab, counter);
        lines.join("\n")
    }

    #[test]
    fn one_stray_counter_drops_that_row_only() {
        let clean = parse(THIGH, "t.txt").unwrap();
        assert_eq!(clean.report.rows, 2474);
        assert_eq!(clean.rows[94].counter, 566);
        // 526 counters ahead, then the file goes on with 567: one stray row.
        let f = parse(&with_counter(94, "01092"), "t.txt").unwrap();
        assert_eq!(f.report.stray, 1);
        // Counter 566 itself is now missing: a gap of one.
        assert_eq!(f.report.non_monotonic, 0);
        assert_eq!((f.report.gaps, f.report.skipped), (1, 1));
        assert_eq!(f.report.rows, 2473);
        assert_eq!(f.rows[94].counter, 567);
        assert_eq!(f.rows[94], clean.rows[95]);
        assert!(f.rows.iter().all(|r| r.counter != 566));
        // A stray that would read as a 16-bit wrap does not shift the rest by 65536.
        let f = parse(&with_counter(94, "65000"), "t.txt").unwrap();
        assert_eq!(
            (f.report.stray, f.report.wraps, f.report.rows),
            (1, 0, 2473)
        );
        assert_eq!(f.report.counters, (472, 2945));
        // A stray as the last row is a gap: nothing after it says otherwise.
        let f = parse(&with_counter(2473, "09000"), "t.txt").unwrap();
        assert_eq!((f.report.stray, f.report.gaps, f.report.rows), (0, 1, 2474));
        assert_eq!(f.report.counters.1, 9000);
    }

    #[test]
    fn a_stray_first_row_drops_that_row_only() {
        let clean = parse(THIGH, "t.txt").unwrap();
        // Row 1 (counter 472) far ahead, then the file goes on with 473.
        for stray in ["05000", "65000"] {
            let f = parse(&with_counter(0, stray), "t.txt").unwrap();
            assert_eq!(
                (f.report.stray, f.report.non_monotonic, f.report.wraps),
                (1, 0, 0),
                "{stray}"
            );
            assert_eq!((f.report.gaps, f.report.rows), (0, 2473), "{stray}");
            assert_eq!(f.report.counters, (473, 2945), "{stray}");
            assert_eq!(f.rows[..], clean.rows[1..], "{stray}");
        }
        // A first row followed by its 16-bit successor, a duplicate or a single row is kept.
        let mut t = HEAD.to_string();
        for c in [65_535u64, 65_535, 0, 1] {
            t.push_str(&format!("{c:05}\t\t9.81\t0\t0\t1\t0\t0\t0\t0.5\r\n"));
        }
        let f = parse(&t, "x.txt").unwrap();
        let c: Vec<u64> = f.rows.iter().map(|r| r.counter).collect();
        assert_eq!(c, vec![65_535, 65_536, 65_537]);
        assert_eq!(
            (f.report.stray, f.report.duplicates, f.report.wraps),
            (0, 1, 1)
        );
        let one = format!("{HEAD}00007\t\t9.81\t0\t0\t1\t0\t0\t0\t0.5\r\n");
        assert_eq!(parse(&one, "x.txt").unwrap().report.counters, (7, 7));
    }

    #[test]
    fn import_of_files_streams_to_the_same_bytes_as_import_of_parsed_exports() {
        let shank_text = include_str!("../../../tests/data/xsens/MT_012005D6_009-001_00B4227D.txt");
        let d = tempfile::tempdir().unwrap();
        let (tp, sp) = (d.path().join("t.txt"), d.path().join("s.txt"));
        std::fs::write(&tp, THIGH).unwrap();
        std::fs::write(&sp, shank_text).unwrap();
        let bytes = |files: bool, synth: bool| {
            let mut w =
                SessionWriter::new(std::io::Cursor::new(Vec::new()), Default::default()).unwrap();
            let opts = XsensOptions {
                synth: synth.then(|| GonioSynth::new(2, Some(5)).unwrap()),
                ..XsensOptions::default()
            };
            let rep = if files {
                import_files(&tp, &sp, &mut w, opts).unwrap()
            } else {
                let names = (tp.display().to_string(), sp.display().to_string());
                let t = parse(THIGH, &names.0).unwrap();
                let s = parse(shank_text, &names.1).unwrap();
                import(&t, &s, &mut w, opts).unwrap()
            };
            assert_eq!(rep.reference_angles, 2474);
            w.finish_into_inner().unwrap().0.into_inner()
        };
        for synth in [false, true] {
            assert!(bytes(true, synth) == bytes(false, synth), "synth {synth}");
        }
    }

    #[test]
    fn a_real_jump_is_a_gap_not_a_stray() {
        let mut t = HEAD.to_string();
        for c in [1u64, 2, 500, 501, 502, 503] {
            t.push_str(&format!("{c:05}\t\t9.81\t0\t0\t1\t0\t0\t0\t0.5\r\n"));
        }
        let f = parse(&t, "x.txt").unwrap();
        assert_eq!(
            (f.report.stray, f.report.gaps, f.report.skipped),
            (0, 1, 497)
        );
        assert_eq!(f.report.rows, 6);
        // A stray, a duplicate of the row before it and the old sequence again.
        let mut t = HEAD.to_string();
        for c in [1u64, 2, 900, 2, 3, 4] {
            t.push_str(&format!("{c:05}\t\t9.81\t0\t0\t1\t0\t0\t0\t0.5\r\n"));
        }
        let f = parse(&t, "x.txt").unwrap();
        let c: Vec<u64> = f.rows.iter().map(|r| r.counter).collect();
        assert_eq!(c, vec![1, 2, 3, 4]);
        assert_eq!((f.report.stray, f.report.duplicates), (1, 1));
    }

    #[test]
    fn a_byte_order_mark_is_stripped() {
        let clean = parse(THIGH, "t.txt").unwrap();
        let f = parse(&format!("\u{feff}{THIGH}"), "t.txt").unwrap();
        assert_eq!(f.rows, clean.rows);
        assert_eq!(f.report, clean.report);
    }

    #[test]
    fn bad_text_is_named_by_file_and_line_and_stops_the_reading() {
        let mut b = THIGH.as_bytes()[..THIGH.find("00475").unwrap()].to_vec();
        b.extend_from_slice(b"00475\t\xFF\n");
        let msg = parse_from(&b[..], "t.txt").unwrap_err().to_string();
        assert_eq!(
            msg,
            "t.txt: line 10: column 7: byte 0xFF is not UTF-8 text (the file must be UTF-8; Latin-1 or binary input is not read)"
        );
        // Garbage at line 7, then endless input: the error comes without reading on.
        let mut head = THIGH.as_bytes()[..THIGH.find("00472").unwrap()].to_vec();
        head.extend_from_slice(b"garbage\tgarbage\n");
        let endless =
            std::io::BufReader::new(std::io::Read::chain(&head[..], std::io::repeat(b'7')));
        let msg = parse_from(endless, "t.txt").unwrap_err().to_string();
        assert!(
            msg.starts_with("t.txt: line 7: PacketCounter `garbage`"),
            "{msg}"
        );
        for text in ["", "// Update Rate: 100Hz\n"] {
            let msg = parse(text, "t.txt").unwrap_err().to_string();
            assert!(
                msg.starts_with("t.txt: the file has no header row"),
                "{msg}"
            );
        }
        let long = format!("{HEAD}{}\t\t1\n", "9".repeat(5000));
        let msg = parse(&long, "t.txt").unwrap_err().to_string();
        assert!(
            msg.contains("line 4: PacketCounter `999") && msg.len() < 300,
            "{msg}"
        );
    }

    #[test]
    fn import_refuses_rows_out_of_counter_order() {
        let f = parse(THIGH, "t.txt").unwrap();
        let mut shuffled = f.clone();
        shuffled.rows.swap(10, 11);
        let mut w =
            SessionWriter::new(std::io::Cursor::new(Vec::new()), Default::default()).unwrap();
        let e = import(&f, &shuffled, &mut w, XsensOptions::default()).unwrap_err();
        assert!(
            e.to_string().contains("t.txt: rows are not in increasing"),
            "{e}"
        );
        let rep = import(&f, &f, &mut w, XsensOptions::default()).unwrap();
        assert_eq!(rep.common_frames, 2474);
    }

    #[test]
    fn bad_input_is_a_typed_error() {
        assert!(parse("", "e").is_err());
        assert!(parse("// Update Rate: 100Hz\nFoo\tBar\n1\t2\n", "e").is_err());
        let bad = format!("{HEAD}00001\t\tabc\t0\t0\t1\t0\t0\t0\t0\n");
        match parse(&bad, "e") {
            Err(Error::Xsens { line, .. }) => assert_eq!(line, 4),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn knee_angle_follows_the_convention() {
        // Thigh upright (x up = world z), shank flexed by 30 deg about the left axis.
        let s = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        // Segment frame in world: columns x (up), y (forward), z (left).
        let r1: M3 = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]];
        // v_2 = R21 v_1 with R21 = Rz(-theta) in this row form: seg2 = seg1 R21^T.
        let th = 30f64.to_radians();
        let r21 = [
            [th.cos(), th.sin(), 0.0],
            [-th.sin(), th.cos(), 0.0],
            [0.0, 0.0, 1.0],
        ];
        let r2 = mm(&r1, &tr(&r21));
        assert!((knee_angle_deg(&r1, &r2, &s, &s) - 30.0).abs() < 1e-9);
        // The shank's x tilts forward (+y world... the forward axis is world x here).
        let x2_world = mv(&r2, &[1.0, 0.0, 0.0]);
        assert!(x2_world[0] > 0.0, "{x2_world:?}");
    }

    #[test]
    fn goniometer_csv_by_counter_or_time() {
        let (g, cal) = read_goniometer_csv(
            "# gonio_cal: 0:5,90:-40\nPacketCounter,gonio_delta_r\n472,1.5\n473,2.5\n",
            "g.csv",
            100.0,
            None,
        )
        .unwrap();
        assert_eq!(g, vec![(472, 1.5), (473, 2.5)]);
        assert_eq!(cal, (0.0, 5.0, 90.0, -40.0));
        let (g, cal) = read_goniometer_csv(
            "t_s,gonio_delta_r\n4.72,1\n",
            "g.csv",
            100.0,
            Some((0.0, 1.0, 90.0, 2.0)),
        )
        .unwrap();
        assert_eq!((g, cal.3), (vec![(472, 1.0)], 2.0));
        assert!(read_goniometer_csv("t_s,gonio_delta_r\n1,1\n", "g.csv", 100.0, None).is_err());
        assert!(
            read_goniometer_csv(
                "# gonio_cal: 0:5,90:-40\nt_s,gonio_delta_r\n1,1\n0.5,1\n",
                "g",
                100.0,
                None
            )
            .is_err()
        );
    }
}
