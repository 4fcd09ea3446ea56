//! CSV v1 import (docs/format.md, "CSV v1"), streamed row by row into a session writer.

use kneelog_mcap::labels;
use std::collections::BTreeMap;
use std::io::{BufRead, Read, Seek, Write};

use kneelog_mcap::{EventKind, Sample, SampleExt, Segment, SessionWriter};

use crate::gonio_synth::GonioSynth;
use crate::{Error, TwoPointCal, quote};

/// The fused-angle columns `kneelog export` appends; accepted and ignored.
pub const IGNORED_COLUMNS: &[&str] = &[
    "theta_hy_deg",
    "theta_g_deg",
    "theta_acc_deg",
    "theta_r_deg",
];

/// Column groups: a group is present as a whole or not at all.
const GROUPS: &[(&str, &[&str])] = &[
    ("t", &["t_s"]),
    ("gonio", &["gonio_delta_r"]),
    ("thigh_a", &["thigh_ax", "thigh_ay", "thigh_az"]),
    ("shank_a", &["shank_ax", "shank_ay", "shank_az"]),
    ("thigh_g", &["thigh_gx", "thigh_gy", "thigh_gz"]),
    ("shank_g", &["shank_gx", "shank_gy", "shank_gz"]),
    ("thigh_q", &["thigh_qw", "thigh_qx", "thigh_qy", "thigh_qz"]),
    ("shank_q", &["shank_qw", "shank_qx", "shank_qy", "shank_qz"]),
    ("ref", &["ref_knee_deg"]),
    ("event", &["event"]),
];
const REQUIRED: &[&str] = &["t", "gonio", "thigh_a", "shank_a"];

/// Import settings.
#[derive(Debug, Default)]
pub struct CsvOptions {
    /// Calibration to use instead of (or when the file has no) `# gonio_cal`.
    pub gonio_cal: Option<(f64, f64, f64, f64)>,
    /// Synthesise the goniometer from `ref_knee_deg` (the `gonio_delta_r` column, if any,
    /// is then ignored).
    pub synth: Option<GonioSynth>,
}

/// What an import read.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CsvReport {
    /// Data rows.
    pub rows: u64,
    /// Samples written (events included).
    pub samples: u64,
    /// `kneelog.session` as written.
    pub session: BTreeMap<String, String>,
    /// Calibration as written.
    pub calibration: (f64, f64, f64, f64),
    /// First and last time, ns.
    pub time_range_ns: Option<(u64, u64)>,
}

/// Longest line the importers read, bytes: no row of CSV v1 or an Xsens export comes near
/// it, and a file that is one huge line is rejected without holding it all.
pub(crate) const MAX_LINE: usize = 1 << 20;

/// Lines of a text file read one at a time (bounded memory), with the checks both importers
/// need: UTF-8 (naming line and column of the first bad byte), a UTF-8 byte order mark at
/// the start (stripped: spreadsheet programs write one), [`MAX_LINE`].
pub(crate) struct TextLines<R> {
    input: R,
    buf: Vec<u8>,
    line: usize,
}

impl<R: BufRead> TextLines<R> {
    /// Lines of `input`.
    pub(crate) fn new(input: R) -> Self {
        Self {
            input,
            buf: Vec::new(),
            line: 0,
        }
    }

    /// The next line (1-based number, text without its `\n` or `\r\n`), or `Err` with the
    /// number of the line that could not be read and why.
    pub(crate) fn next_line(&mut self) -> Result<Option<(usize, &str)>, (usize, String)> {
        self.buf.clear();
        self.line += 1;
        let line = self.line;
        let n = (&mut self.input)
            .take(MAX_LINE as u64 + 1)
            .read_until(b'\n', &mut self.buf)
            .map_err(|e| (line, format!("cannot be read: {e}")))?;
        if n == 0 {
            return Ok(None);
        }
        if self.buf.last() == Some(&b'\n') {
            self.buf.pop();
            if self.buf.last() == Some(&b'\r') {
                self.buf.pop();
            }
        } else if self.buf.len() > MAX_LINE {
            return Err((
                line,
                format!("longer than {MAX_LINE} bytes: not a line of text of this format"),
            ));
        }
        let skip = if line == 1 && self.buf.starts_with(b"\xEF\xBB\xBF") {
            3
        } else {
            0
        };
        match std::str::from_utf8(&self.buf[skip..]) {
            Ok(text) => Ok(Some((line, text))),
            Err(e) => {
                let at = skip + e.valid_up_to();
                Err((
                    line,
                    format!(
                        "column {}: byte 0x{:02X} is not UTF-8 text (the file must be UTF-8; \
                         Latin-1 or binary input is not read)",
                        at + 1,
                        self.buf[at]
                    ),
                ))
            }
        }
    }
}

fn err(path: &str, line: usize, message: impl Into<String>) -> Error {
    Error::Csv {
        path: path.to_string(),
        line,
        message: message.into(),
    }
}

/// The `#` metadata lines and the header row that precede the data.
struct Preamble {
    /// `# key: value` lines other than `gonio_cal`.
    session: BTreeMap<String, String>,
    /// `# gonio_cal:`, when given.
    file_cal: Option<TwoPointCal>,
    /// `# t0_ns:` (what `kneelog export` writes): the absolute time of `t_s = 0`, ns.
    t0_ns: u64,
    /// Line number of the header row.
    header_line: usize,
    /// The header row.
    header: String,
}

/// Reads up to and including the header row.
fn read_preamble<R: BufRead>(lines: &mut TextLines<R>, path: &str) -> Result<Preamble, Error> {
    let mut session = BTreeMap::new();
    let mut file_cal = None;
    let mut t0_ns = 0;
    loop {
        let Some((i, line)) = lines.next_line().map_err(|(l, m)| err(path, l, m))? else {
            return Err(err(
                path,
                0,
                "the file has no header row (it is empty or holds only `#` lines)",
            ));
        };
        if line.trim().is_empty() {
            continue;
        }
        if let Some(c) = line.strip_prefix('#') {
            if let Some((k, v)) = c.split_once(':') {
                let (k, v) = (k.trim(), v.trim());
                if k == "gonio_cal" {
                    file_cal = Some(
                        crate::parse_gonio_cal(v)
                            .map_err(|m| err(path, i, format!("gonio_cal: {m}")))?,
                    );
                } else if k == "t0_ns" {
                    t0_ns = v.parse().map_err(|_| {
                        err(
                            path,
                            i,
                            format!("t0_ns: `{}` is not a whole number of ns", quote(v)),
                        )
                    })?;
                } else if !k.is_empty() {
                    session.insert(k.to_string(), v.to_string());
                }
            }
            continue;
        }
        return Ok(Preamble {
            session,
            file_cal,
            t0_ns,
            header_line: i,
            header: line.to_string(),
        });
    }
}

/// The header's columns and where each present group is.
struct Columns {
    /// Column names, in file order.
    names: Vec<String>,
    /// Present groups (all of their columns), by group name.
    present: BTreeMap<&'static str, Vec<usize>>,
}

/// Checks the header row (known columns, each once, whole groups) and locates the groups.
fn columns(header: &str, hline: usize, path: &str) -> Result<Columns, Error> {
    let cols: Vec<String> = header.split(',').map(|c| c.trim().to_string()).collect();
    let mut index: BTreeMap<&str, usize> = BTreeMap::new();
    let mut unknown = Vec::new();
    for (i, c) in cols.iter().enumerate() {
        let known = GROUPS.iter().any(|(_, g)| g.contains(&c.as_str()))
            || IGNORED_COLUMNS.contains(&c.as_str());
        if !known {
            unknown.push(c.clone());
        } else if index.insert(c.as_str(), i).is_some() {
            return Err(err(
                path,
                hline,
                format!("column `{}` appears twice", quote(c)),
            ));
        }
    }
    if !unknown.is_empty() {
        return Err(err(
            path,
            hline,
            format!("unknown columns: {}", quote(&unknown.join(", "))),
        ));
    }
    // Which groups are present; partial groups are an error.
    let mut present: BTreeMap<&'static str, Vec<usize>> = BTreeMap::new();
    for (name, g) in GROUPS {
        let idx: Vec<Option<usize>> = g.iter().map(|c| index.get(c).copied()).collect();
        if idx.iter().all(Option::is_some) {
            present.insert(name, idx.into_iter().flatten().collect());
        } else if idx.iter().any(Option::is_some) {
            let missing: Vec<&str> = g
                .iter()
                .zip(&idx)
                .filter(|(_, i)| i.is_none())
                .map(|(c, _)| *c)
                .collect();
            return Err(err(
                path,
                hline,
                format!("incomplete column group, missing: {}", missing.join(", ")),
            ));
        }
    }
    Ok(Columns {
        names: cols,
        present,
    })
}

/// The required groups are there (the goniometer may be synthesised from `ref`).
fn check_required(c: &Columns, synth: bool, hline: usize, path: &str) -> Result<(), Error> {
    for r in REQUIRED {
        if *r == "gonio" && synth {
            continue;
        }
        if !c.present.contains_key(r) {
            let g = GROUPS.iter().find(|(n, _)| n == r).map_or(&[][..], |g| g.1);
            return Err(err(
                path,
                hline,
                format!("missing required columns: {}", g.join(", ")),
            ));
        }
    }
    if synth && !c.present.contains_key("ref") {
        return Err(err(
            path,
            hline,
            "--synth-goniometer needs a ref_knee_deg column",
        ));
    }
    Ok(())
}

/// One data row split into cells, read by column with errors naming line and column.
struct RowCells<'a> {
    cells: Vec<&'a str>,
    cols: &'a Columns,
    path: &'a str,
    lineno: usize,
}

impl RowCells<'_> {
    /// Cell `c` as a finite number. Non-finite values (NaN, inf, or a literal past f64's
    /// range such as 1e400) are rejected like text: a sample of the session never holds one.
    fn num(&self, c: usize, name: &str) -> Result<f64, Error> {
        match self.cells[c].parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(err(
                self.path,
                self.lineno,
                format!(
                    "column {} ({name}): `{}` is not a finite number",
                    c + 1,
                    quote(self.cells[c])
                ),
            )),
        }
    }

    /// Group `g`: `None` when absent from the file or all empty in this row (no sample),
    /// else all of its numbers.
    fn group(&self, g: &str) -> Result<Option<Vec<f64>>, Error> {
        let Some(idx) = self.cols.present.get(g) else {
            return Ok(None);
        };
        let empty = idx.iter().filter(|&&c| self.cells[c].is_empty()).count();
        if empty == idx.len() {
            return Ok(None);
        }
        if empty != 0 {
            return Err(err(
                self.path,
                self.lineno,
                format!("some but not all `{g}` columns are empty"),
            ));
        }
        idx.iter()
            .map(|&c| self.num(c, &self.cols.names[c]))
            .collect::<Result<Vec<_>, _>>()
            .map(Some)
    }

    /// The row's time: `t_s` and the absolute ns (`t0_ns` + `t_s`), which must follow
    /// `prev` (s, ns).
    fn time(&self, t0_ns: u64, prev: Option<(f64, u64)>) -> Result<(f64, u64), Error> {
        let t_s = self.num(self.cols.present["t"][0], "t_s")?;
        // Session time is u64 nanoseconds: about 584 years at most.
        if !(t_s.is_finite() && t_s >= 0.0 && t_s * 1e9 < u64::MAX as f64) {
            return Err(err(
                self.path,
                self.lineno,
                format!("t_s = {t_s} must be a number of seconds from 0 to 1.8e10"),
            ));
        }
        let t_ns = t0_ns
            .checked_add((t_s * 1e9).round() as u64)
            .ok_or_else(|| {
                err(
                    self.path,
                    self.lineno,
                    format!("t0_ns {t0_ns} + t_s = {t_s} is past the u64 ns clock (584 years)"),
                )
            })?;
        if let Some((pt, pns)) = prev
            && (t_s <= pt || t_ns <= pns)
        {
            return Err(err(
                self.path,
                self.lineno,
                format!("t_s = {t_s} does not increase (previous {pt})"),
            ));
        }
        Ok((t_s, t_ns))
    }

    /// The row's event, if its `event` cell holds one.
    fn event(&self, t_ns: u64) -> Result<Option<Sample>, Error> {
        let Some(idx) = self.cols.present.get("event") else {
            return Ok(None);
        };
        let e = self.cells[idx[0]];
        if e.is_empty() {
            return Ok(None);
        }
        let (kind, label) = if let Some(l) = e.strip_prefix("begin:") {
            (EventKind::Begin, l)
        } else if let Some(l) = e.strip_prefix("end:") {
            (EventKind::End, l)
        } else {
            return Err(err(
                self.path,
                self.lineno,
                format!("event `{}` is not begin:<label> or end:<label>", quote(e)),
            ));
        };
        let ok = label == labels::STATIC_STAND
            || label == labels::CALIBRATION_FLEXIONS
            || label.strip_prefix("trial:").is_some_and(|n| !n.is_empty());
        if !ok {
            return Err(err(
                self.path,
                self.lineno,
                format!(
                    "event label `{}` is not static_stand, calibration_flexions or trial:<name>",
                    quote(label)
                ),
            ));
        }
        Ok(Some(Sample::Event {
            t_ns,
            kind,
            label: label.to_string(),
            detail: String::new(),
        }))
    }

    /// The samples of the row at `t_s`/`t_ns` (`dt_s` after the previous row), in the
    /// order they are written: goniometer, per segment accel, gyro and orientation,
    /// reference angle, event.
    fn samples(
        &self,
        (t_s, t_ns, dt_s): (f64, u64, f64),
        seq: u64,
        synth: Option<&mut GonioSynth>,
    ) -> Result<Vec<Sample>, Error> {
        let mut out: Vec<Sample> = Vec::with_capacity(8);
        if let Some(s) = synth {
            if let Some(r) = self.group("ref")? {
                out.push(Sample::Goniometer {
                    t_ns,
                    delta_r: s.sample(t_s, r[0], dt_s),
                    sequence: seq,
                });
            }
        } else if let Some(g) = self.group("gonio")? {
            out.push(Sample::Goniometer {
                t_ns,
                delta_r: g[0],
                sequence: seq,
            });
        }
        for (seg, a, gy, q) in [
            (Segment::Thigh, "thigh_a", "thigh_g", "thigh_q"),
            (Segment::Shank, "shank_a", "shank_g", "shank_q"),
        ] {
            if let Some(v) = self.group(a)? {
                out.push(Sample::Accel {
                    segment: seg,
                    t_ns,
                    v: [v[0], v[1], v[2]],
                    sequence: seq,
                });
            }
            if let Some(v) = self.group(gy)? {
                out.push(Sample::Gyro {
                    segment: seg,
                    t_ns,
                    v: [v[0], v[1], v[2]],
                    sequence: seq,
                });
            }
            if let Some(v) = self.group(q)? {
                let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + v[3] * v[3]).sqrt();
                if !(n.is_finite() && (n - 1.0).abs() < 1e-3) {
                    return Err(err(
                        self.path,
                        self.lineno,
                        format!("{q}: quaternion norm {n} is not 1"),
                    ));
                }
                out.push(Sample::Orientation {
                    segment: seg,
                    t_ns,
                    q: [v[0], v[1], v[2], v[3]],
                });
            }
        }
        if let Some(r) = self.group("ref")? {
            out.push(Sample::ReferenceAngle {
                t_ns,
                degrees: r[0],
            });
        }
        out.extend(self.event(t_ns)?);
        Ok(out)
    }
}

/// Reads CSV v1 text from `input` (named `path` in errors) into `w`; metadata records are
/// written after the samples (the nominal rate is measured when the file does not give it).
pub fn import<R: BufRead, W: Write + Seek>(
    input: R,
    path: &str,
    w: &mut SessionWriter<W>,
    mut opts: CsvOptions,
) -> Result<CsvReport, Error> {
    let mut lines = TextLines::new(input);
    let pre = read_preamble(&mut lines, path)?;
    let hline = pre.header_line;
    let cols = columns(&pre.header, hline, path)?;
    let mut synth = opts.synth.take();
    check_required(&cols, synth.is_some(), hline, path)?;
    let calibration = match (&synth, opts.gonio_cal, pre.file_cal) {
        (Some(s), _, _) => s.calibration(),
        (None, Some(c), _) | (None, None, Some(c)) => c,
        (None, None, None) => {
            return Err(err(
                path,
                0,
                "no `# gonio_cal: 0:<dR>,90:<dR>` line and no --gonio-cal",
            ));
        }
    };
    let mut report = CsvReport {
        calibration,
        ..CsvReport::default()
    };
    let mut prev_t: Option<(f64, u64)> = None;
    let mut seq = 0u64;
    while let Some((lineno, line)) = lines.next_line().map_err(|(l, m)| err(path, l, m))? {
        if line.trim().is_empty() {
            continue;
        }
        let row = RowCells {
            cells: line.split(',').map(str::trim).collect(),
            cols: &cols,
            path,
            lineno,
        };
        if row.cells.len() != cols.names.len() {
            return Err(err(
                path,
                lineno,
                format!(
                    "{} fields, the header has {}",
                    row.cells.len(),
                    cols.names.len()
                ),
            ));
        }
        let (t_s, t_ns) = row.time(pre.t0_ns, prev_t)?;
        let dt_s = prev_t.map_or(0.0, |(pt, _)| t_s - pt);
        prev_t = Some((t_s, t_ns));
        let out = row.samples((t_s, t_ns, dt_s), seq, synth.as_mut())?;
        for s in &out {
            s.write_to(w)?;
        }
        report.samples += out.len() as u64;
        report.rows += 1;
        seq += 1;
        report.time_range_ns = Some(match report.time_range_ns {
            None => (t_ns, t_ns),
            Some((a, _)) => (a, t_ns),
        });
    }
    if report.rows == 0 {
        return Err(err(path, 0, "no data rows"));
    }
    // Measured when the file does not give it.
    let measured_hz = match report.time_range_ns {
        Some((a, b)) if b > a => {
            let hz = (report.rows - 1) as f64 / ((b - a) as f64 * 1e-9);
            Some((hz * 100.0).round() / 100.0)
        }
        _ => None,
    };
    let session = crate::session::write_session_records(
        w,
        pre.session,
        "csv",
        measured_hz,
        synth.as_ref(),
        Some(calibration),
    )?;
    report.session = session;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use kneelog_mcap::{Filter, SessionReader};
    use std::io::Cursor;

    fn run(text: &str, opts: CsvOptions) -> Result<(CsvReport, Vec<Sample>), Error> {
        let mut w = SessionWriter::new(Cursor::new(Vec::new()), Default::default())?;
        let rep = import(text.as_bytes(), "t.csv", &mut w, opts)?;
        let (c, _) = w.finish_into_inner()?;
        let f = tempfile::NamedTempFile::new()?;
        std::fs::write(f.path(), c.into_inner())?;
        let r = SessionReader::open(f.path())?;
        let s = r
            .samples(&Filter::default())?
            .collect::<Result<Vec<_>, _>>()?;
        Ok((rep, s))
    }

    const HEAD: &str = "t_s,thigh_ax,thigh_ay,thigh_az,shank_ax,shank_ay,shank_az,ref_knee_deg\n";

    #[test]
    fn synthetic_goniometer_from_the_reference_column() {
        let mut t = HEAD.to_string();
        for k in 0..200 {
            t.push_str(&format!(
                "{},9.81,0,0,9.81,0,0,{}\n",
                k as f64 * 0.01,
                k as f64 * 0.3
            ));
        }
        // Without a goniometer column, synthesis is the only way in.
        assert!(run(&t, CsvOptions::default()).is_err());
        let opts = CsvOptions {
            synth: Some(GonioSynth::new(3, Some(11)).unwrap()),
            ..CsvOptions::default()
        };
        let (rep, s) = run(&t, opts).unwrap();
        assert_eq!(rep.session["synthetic_goniometer"], "true");
        assert_eq!(rep.session["synthetic_goniometer_subject"], "3");
        let (t1, r1, t2, r2) = rep.calibration;
        let c1 = (t1 - t2) / (r1 - r2);
        let c2 = (r1 * t2 - r2 * t1) / (r1 - r2);
        let g: Vec<f64> = s
            .iter()
            .filter_map(|x| match x {
                Sample::Goniometer { delta_r, .. } => Some(c1 * delta_r + c2),
                _ => None,
            })
            .collect();
        assert_eq!(g.len(), 200);
        assert!((g[199] - 59.7).abs() < 15.0, "{}", g[199]);
    }

    #[test]
    fn the_t0_ns_line_of_an_export_is_the_time_origin() {
        let h = "# gonio_cal: 0:1,90:2\n# t0_ns: 1700000000000000000\nt_s,gonio_delta_r,thigh_ax,thigh_ay,thigh_az,shank_ax,shank_ay,shank_az\n";
        let (rep, s) = run(
            &format!("{h}0,1,1,1,1,1,1,1\n0.5,1,1,1,1,1,1,1\n"),
            CsvOptions::default(),
        )
        .unwrap();
        let t0 = 1_700_000_000_000_000_000;
        assert_eq!(rep.time_range_ns, Some((t0, t0 + 500_000_000)));
        assert!(s.iter().all(|x| x.t_ns() >= t0), "{s:?}");
        // A time base, not a session key.
        assert!(!rep.session.contains_key("t0_ns"));
        for bad in ["-1", "x", "1.5", "18446744073709551615"] {
            let text = format!(
                "{}# t0_ns: {bad}\n{}",
                &h[..22],
                &h[h.find("t_s").unwrap()..]
            );
            let e = run(&format!("{text}1,1,1,1,1,1,1,1\n"), CsvOptions::default()).unwrap_err();
            assert!(e.to_string().contains("t0_ns"), "{bad}: {e}");
        }
    }

    #[test]
    fn non_finite_values_and_times_out_of_range_are_rejected_with_line_and_column() {
        let h = "# gonio_cal: 0:1,90:2\nt_s,gonio_delta_r,thigh_ax,thigh_ay,thigh_az,shank_ax,shank_ay,shank_az\n0,1,1,1,1,1,1,1\n";
        let long = "9".repeat(400);
        for (row, needle) in [
            ("0.01,1,NaN,1,1,1,1,1", "line 4: column 3 (thigh_ax): `NaN`"),
            ("0.01,1,1,inf,1,1,1,1", "column 4 (thigh_ay): `inf`"),
            ("0.01,1,1,1,1e400,1,1,1", "column 5 (thigh_az): `1e400`"),
            ("0.01,1,1,1,1,1,1,-inf", "column 8 (shank_az)"),
            (&format!("0.01,{long}e400,1,1,1,1,1,1"), "... (404 bytes)"),
            (
                "1e12,1,1,1,1,1,1,1",
                "t_s = 1000000000000 must be a number of seconds",
            ),
        ] {
            let e = run(&format!("{h}{row}\n"), CsvOptions::default()).expect_err(row);
            let msg = e.to_string();
            assert!(msg.contains(needle), "{row}: {msg}");
            assert!(msg.len() < 300, "the message quotes a bounded part: {msg}");
        }
    }

    fn run_bytes(bytes: &[u8]) -> Result<CsvReport, Error> {
        let mut w = SessionWriter::new(Cursor::new(Vec::new()), Default::default())?;
        import(bytes, "t.csv", &mut w, CsvOptions::default())
    }

    const GOOD: &str = "# gonio_cal: 0:1,90:2\nt_s,gonio_delta_r,thigh_ax,thigh_ay,thigh_az,shank_ax,shank_ay,shank_az\n0,1,1,1,1,1,1,1\n0.01,1,1,1,1,1,1,1\n";

    #[test]
    fn a_byte_order_mark_is_stripped() {
        let with_bom = format!("\u{feff}{GOOD}");
        assert_eq!(run_bytes(with_bom.as_bytes()).unwrap().rows, 2);
        // Before a header row without `#` lines too.
        let no_cal = GOOD.split_once('\n').unwrap().1;
        let mut w = SessionWriter::new(Cursor::new(Vec::new()), Default::default()).unwrap();
        let opts = CsvOptions {
            gonio_cal: Some((0.0, 1.0, 90.0, 2.0)),
            ..CsvOptions::default()
        };
        let with_bom = format!("\u{feff}{no_cal}");
        assert_eq!(
            import(with_bom.as_bytes(), "t.csv", &mut w, opts)
                .unwrap()
                .rows,
            2
        );
        // Only at the start of the file.
        let inner = GOOD.replace("0.01,", "\u{feff}0.01,");
        let msg = run_bytes(inner.as_bytes()).unwrap_err().to_string();
        assert!(msg.contains("t.csv: line 4: column 1 (t_s)"), "{msg}");
    }

    #[test]
    fn text_that_is_not_utf8_is_named_by_file_line_and_column() {
        // Latin-1 "é" (0xE9) in a data row.
        let mut b = GOOD.as_bytes().to_vec();
        b.extend_from_slice(b"0.02,1,1,1,1,1,1,1 caf\xE9\n");
        let msg = run_bytes(&b).unwrap_err().to_string();
        assert!(
            msg.starts_with("t.csv: line 5: column 23: byte 0xE9 is not UTF-8 text"),
            "{msg}"
        );
        // Binary input: the first line already.
        let msg = run_bytes(b"\x89PNG\r\n\x1a\n\0\0").unwrap_err().to_string();
        assert!(
            msg.starts_with("t.csv: line 1: column 1: byte 0x89"),
            "{msg}"
        );
    }

    #[test]
    fn whole_file_errors_name_the_file_without_a_line_zero() {
        for text in ["", "\n\n", "# subject: s1\n"] {
            let msg = run_bytes(text.as_bytes()).unwrap_err().to_string();
            assert_eq!(
                msg,
                "t.csv: the file has no header row (it is empty or holds only `#` lines)"
            );
        }
        let header_only = GOOD.lines().take(2).collect::<Vec<_>>().join("\n");
        let msg = run_bytes(header_only.as_bytes()).unwrap_err().to_string();
        assert_eq!(msg, "t.csv: no data rows");
    }

    #[test]
    fn messages_quote_at_most_about_100_bytes_of_a_huge_line() {
        // One 600 kB line (a header of junk): the unknown columns are quoted, cut.
        let junk = "x".repeat(600_000);
        let msg = run_bytes(junk.as_bytes()).unwrap_err().to_string();
        assert!(msg.contains("unknown columns: xxx"), "{msg}");
        assert!(msg.len() < 300, "{} bytes", msg.len());
        // Past MAX_LINE the line is not even held whole.
        let junk = "y,".repeat(MAX_LINE);
        let msg = run_bytes(junk.as_bytes()).unwrap_err().to_string();
        assert!(
            msg.starts_with("t.csv: line 1: longer than 1048576 bytes"),
            "{msg}"
        );
        assert!(msg.len() < 300, "{} bytes", msg.len());
        // Cells echoed elsewhere are cut too: events, gonio_cal.
        let h = GOOD
            .replace("shank_az\n", "shank_az,event\n")
            .replace(",1\n", ",1,\n");
        let long_event = format!("{h}0.02,1,1,1,1,1,1,1,{}\n", "e".repeat(5000));
        let msg = run_bytes(long_event.as_bytes()).unwrap_err().to_string();
        assert!(msg.contains("line 5") && msg.len() < 300, "{msg}");
        let long_cal = GOOD.replace("0:1,90:2", &"9".repeat(5000));
        let msg = run_bytes(long_cal.as_bytes()).unwrap_err().to_string();
        assert!(
            msg.contains("line 1: gonio_cal") && msg.len() < 300,
            "{msg}"
        );
    }

    #[test]
    fn partial_groups_bad_events_and_nan_times_are_errors() {
        let cal = "# gonio_cal: 0:1,90:2\n";
        let h = "t_s,gonio_delta_r,thigh_ax,thigh_ay,thigh_az,shank_ax,shank_ay,shank_az,event\n";
        let line = |e: &Error| match e {
            Error::Csv { line, .. } => *line,
            _ => usize::MAX,
        };
        let e = run(&format!("{cal}{h}0,1,1,,1,1,1,1,\n"), CsvOptions::default()).unwrap_err();
        assert_eq!(line(&e), 3);
        let e = run(
            &format!("{cal}{h}0,1,1,1,1,1,1,1,begin:nap\n"),
            CsvOptions::default(),
        );
        assert!(e.unwrap_err().to_string().contains("nap"));
        let e = run(
            &format!("{cal}{h}NaN,1,1,1,1,1,1,1,\n"),
            CsvOptions::default(),
        );
        assert!(e.unwrap_err().to_string().contains("t_s"));
        let e = run(&format!("{cal}{h}"), CsvOptions::default()).unwrap_err();
        assert!(e.to_string().contains("no data rows"));
        let (_, s) = run(
            &format!("{cal}{h}0,1,1,1,1,1,1,1,begin:trial:walk\n"),
            CsvOptions::default(),
        )
        .unwrap();
        assert!(
            s.iter()
                .any(|x| matches!(x, Sample::Event { label, .. } if label == "trial:walk"))
        );
    }
}
