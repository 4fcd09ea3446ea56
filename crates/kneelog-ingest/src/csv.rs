//! CSV v1 import (docs/format.md, "CSV v1"), streamed row by row into a session writer.

use std::collections::BTreeMap;
use std::io::{BufRead, Seek, Write};

use kneelog_mcap::{EventKind, Sample, Segment, SessionWriter, meta};

use crate::Error;
use crate::gonio_synth::GonioSynth;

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

/// At most ~100 bytes of an input cell, for error messages (a cell can be megabytes).
fn quote(cell: &str) -> String {
    if cell.len() <= 100 {
        return cell.to_string();
    }
    let mut end = 100;
    while !cell.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}... ({} bytes)", &cell[..end], cell.len())
}

fn err(path: &str, line: usize, message: impl Into<String>) -> Error {
    Error::Csv {
        path: path.to_string(),
        line,
        message: message.into(),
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
    let mut lines = input.lines().enumerate();
    let mut session = BTreeMap::new();
    let mut file_cal = None;
    // Metadata comments, then the header row.
    let header = loop {
        let Some((i, line)) = lines.next() else {
            return Err(err(path, 0, "no header row"));
        };
        let line = line?;
        let line = line.trim_end_matches('\r');
        if line.trim().is_empty() {
            continue;
        }
        if let Some(c) = line.strip_prefix('#') {
            if let Some((k, v)) = c.split_once(':') {
                let (k, v) = (k.trim(), v.trim());
                if k == "gonio_cal" {
                    file_cal = Some(
                        crate::parse_gonio_cal(v)
                            .map_err(|m| err(path, i + 1, format!("gonio_cal: {m}")))?,
                    );
                } else if !k.is_empty() {
                    session.insert(k.to_string(), v.to_string());
                }
            }
            continue;
        }
        break (i + 1, line.to_string());
    };
    let (hline, header) = header;
    let cols: Vec<String> = header.split(',').map(|c| c.trim().to_string()).collect();
    let mut index: BTreeMap<&str, usize> = BTreeMap::new();
    let mut unknown = Vec::new();
    for (i, c) in cols.iter().enumerate() {
        let known = GROUPS.iter().any(|(_, g)| g.contains(&c.as_str()))
            || IGNORED_COLUMNS.contains(&c.as_str());
        if !known {
            unknown.push(c.clone());
        } else if index.insert(c.as_str(), i).is_some() {
            return Err(err(path, hline, format!("column `{c}` appears twice")));
        }
    }
    if !unknown.is_empty() {
        return Err(err(
            path,
            hline,
            format!("unknown columns: {}", unknown.join(", ")),
        ));
    }
    // Which groups are present; partial groups are an error.
    let mut present: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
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
    let synth = opts.synth.take();
    for r in REQUIRED {
        if *r == "gonio" && synth.is_some() {
            continue;
        }
        if !present.contains_key(r) {
            let g = GROUPS.iter().find(|(n, _)| n == r).map_or(&[][..], |g| g.1);
            return Err(err(
                path,
                hline,
                format!("missing required columns: {}", g.join(", ")),
            ));
        }
    }
    if synth.is_some() && !present.contains_key("ref") {
        return Err(err(
            path,
            hline,
            "--synth-goniometer needs a ref_knee_deg column",
        ));
    }
    let calibration = match (&synth, opts.gonio_cal, file_cal) {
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
    let mut synth = synth;
    let mut report = CsvReport {
        calibration,
        ..CsvReport::default()
    };
    let mut prev_t: Option<(f64, u64)> = None;
    let mut seq = 0u64;
    for (i, line) in lines {
        let lineno = i + 1;
        let line = line?;
        let line = line.trim_end_matches('\r');
        if line.trim().is_empty() {
            continue;
        }
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        if cells.len() != cols.len() {
            return Err(err(
                path,
                lineno,
                format!("{} fields, the header has {}", cells.len(), cols.len()),
            ));
        }
        // Non-finite values (NaN, inf, or a literal past f64's range such as 1e400) are
        // rejected like text: a sample of the session never holds one.
        let num = |c: usize, name: &str| -> Result<f64, Error> {
            match cells[c].parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(err(
                    path,
                    lineno,
                    format!(
                        "column {} ({name}): `{}` is not a finite number",
                        c + 1,
                        quote(cells[c])
                    ),
                )),
            }
        };
        // A group is either all empty (no sample in this row) or all numbers.
        let group = |g: &str| -> Result<Option<Vec<f64>>, Error> {
            let Some(idx) = present.get(g) else {
                return Ok(None);
            };
            let empty = idx.iter().filter(|&&c| cells[c].is_empty()).count();
            if empty == idx.len() {
                return Ok(None);
            }
            if empty != 0 {
                return Err(err(
                    path,
                    lineno,
                    format!("some but not all `{g}` columns are empty"),
                ));
            }
            idx.iter()
                .map(|&c| num(c, &cols[c]))
                .collect::<Result<Vec<_>, _>>()
                .map(Some)
        };
        let t_col = present["t"][0];
        let t_s = num(t_col, "t_s")?;
        // Session time is u64 nanoseconds: about 584 years at most.
        if !(t_s.is_finite() && t_s >= 0.0 && t_s * 1e9 < u64::MAX as f64) {
            return Err(err(
                path,
                lineno,
                format!("t_s = {t_s} must be a number of seconds from 0 to 1.8e10"),
            ));
        }
        let t_ns = (t_s * 1e9).round() as u64;
        if let Some((pt, pns)) = prev_t
            && (t_s <= pt || t_ns <= pns)
        {
            return Err(err(
                path,
                lineno,
                format!("t_s = {t_s} does not increase (previous {pt})"),
            ));
        }
        let dt_s = prev_t.map_or(0.0, |(pt, _)| t_s - pt);
        prev_t = Some((t_s, t_ns));
        let mut out: Vec<Sample> = Vec::with_capacity(8);
        if let Some(s) = synth.as_mut() {
            if let Some(r) = group("ref")? {
                out.push(Sample::Goniometer {
                    t_ns,
                    delta_r: s.sample(t_s, r[0], dt_s),
                    sequence: seq,
                });
            }
        } else if let Some(g) = group("gonio")? {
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
            if let Some(v) = group(a)? {
                out.push(Sample::Accel {
                    segment: seg,
                    t_ns,
                    v: [v[0], v[1], v[2]],
                    sequence: seq,
                });
            }
            if let Some(v) = group(gy)? {
                out.push(Sample::Gyro {
                    segment: seg,
                    t_ns,
                    v: [v[0], v[1], v[2]],
                    sequence: seq,
                });
            }
            if let Some(v) = group(q)? {
                let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + v[3] * v[3]).sqrt();
                if !(n.is_finite() && (n - 1.0).abs() < 1e-3) {
                    return Err(err(
                        path,
                        lineno,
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
        if let Some(r) = group("ref")? {
            out.push(Sample::ReferenceAngle {
                t_ns,
                degrees: r[0],
            });
        }
        if let Some(idx) = present.get("event") {
            let e = cells[idx[0]];
            if !e.is_empty() {
                let (kind, label) = if let Some(l) = e.strip_prefix("begin:") {
                    (EventKind::Begin, l)
                } else if let Some(l) = e.strip_prefix("end:") {
                    (EventKind::End, l)
                } else {
                    return Err(err(
                        path,
                        lineno,
                        format!("event `{e}` is not begin:<label> or end:<label>"),
                    ));
                };
                let ok = matches!(label, "static_stand" | "calibration_flexions")
                    || label.strip_prefix("trial:").is_some_and(|n| !n.is_empty());
                if !ok {
                    return Err(err(
                        path,
                        lineno,
                        format!(
                            "event label `{label}` is not static_stand, calibration_flexions or trial:<name>"
                        ),
                    ));
                }
                out.push(Sample::Event {
                    t_ns,
                    kind,
                    label: label.to_string(),
                    detail: String::new(),
                });
            }
        }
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
    session.insert(meta::session::SOURCE.into(), "csv".into());
    session
        .entry(meta::session::SOFTWARE_VERSION.into())
        .or_insert_with(|| kneelog_mcap::LIBRARY.into());
    if !session.contains_key(meta::session::NOMINAL_RATE_HZ)
        && let Some((a, b)) = report.time_range_ns
        && b > a
    {
        let hz = (report.rows - 1) as f64 / ((b - a) as f64 * 1e-9);
        session.insert(
            meta::session::NOMINAL_RATE_HZ.into(),
            format!("{:?}", (hz * 100.0).round() / 100.0),
        );
    }
    session.insert(
        meta::session::SYNTHETIC_GONIOMETER.into(),
        if synth.is_some() { "true" } else { "false" }.into(),
    );
    if let Some(s) = &synth {
        for (k, v) in s.metadata() {
            session.insert(k, v);
        }
    }
    w.write_metadata(meta::SESSION, &session)?;
    let (t1, r1, t2, r2) = calibration;
    w.write_metadata(
        meta::GONIOMETER_CALIBRATION,
        &crate::calibration_fields(t1, r1, t2, r2),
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
