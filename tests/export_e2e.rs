//! `kneelog export` end to end (docs/format.md, "All columns and Parquet"): every column of a
//! fused session, one row per frame, quaternions in one hemisphere, reproducible Parquet.

use std::path::{Path, PathBuf};

use kneelog_mcap::{Filter, SessionReader, topics};
use kneelog_pipeline::hemisphere::sign_jumps;
use kneelog_schema::prost::Message as _;
use kneelog_schema::{FusedFrames, FusedRow};
use kneelog_tests::{kneelog, kneelog_ok, repo_root};
use serde_json::Value;

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// The fused golden sample (45 s, simulated: truth, reference IMUs, trials).
pub fn sample() -> PathBuf {
    repo_root().join("samples/S1-45s.fused.mcap")
}

/// The `/fusion/frames` rows of a fused file, in order.
pub fn frame_rows(path: &Path) -> Vec<FusedRow> {
    let r = SessionReader::open(path).expect("open");
    let f = Filter {
        topics: Some(vec![topics::FUSION_FRAMES.to_string()]),
        ..Filter::default()
    };
    let mut rows = Vec::new();
    for m in r.messages(&f).expect("messages") {
        let b = FusedFrames::decode(m.expect("message").data.as_slice()).expect("decode");
        rows.extend(b.rows().expect("rows"));
    }
    rows
}

/// A CSV export as its header and rows (no quoted cells in these sessions).
fn csv(text: &str) -> (Vec<String>, Vec<Vec<String>>) {
    let mut lines = text.lines().filter(|l| !l.starts_with('#'));
    let header = lines
        .next()
        .expect("header")
        .split(',')
        .map(String::from)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    (header, rows)
}

fn column<'a>(header: &[String], rows: &'a [Vec<String>], name: &str) -> Vec<&'a str> {
    let i = header
        .iter()
        .position(|c| c == name)
        .unwrap_or_else(|| panic!("no column {name} in {header:?}"));
    rows.iter().map(|r| r[i].as_str()).collect()
}

fn quats(header: &[String], rows: &[Vec<String>], prefix: &str) -> Vec<[f64; 4]> {
    let cols: Vec<Vec<&str>> = ["w", "x", "y", "z"]
        .iter()
        .map(|c| column(header, rows, &format!("{prefix}{c}")))
        .collect();
    (0..rows.len())
        .filter_map(|i| {
            let v: Option<Vec<f64>> = cols.iter().map(|c| c[i].parse().ok()).collect();
            v.map(|v| [v[0], v[1], v[2], v[3]])
        })
        .collect()
}

#[test]
fn columns_all_gives_one_row_per_fused_frame_with_every_frames_column() {
    let frames = frame_rows(&sample());
    let text = kneelog_ok(&["export", s(&sample()), "--columns", "all", "-o", "-"]);
    let (header, rows) = csv(&text);
    assert_eq!(rows.len(), frames.len(), "one row per frame");
    for r in &rows {
        assert_eq!(r.len(), header.len());
    }
    let t: Vec<u64> = column(&header, &rows, "t_ns")
        .iter()
        .map(|v| v.parse().expect("t_ns"))
        .collect();
    assert_eq!(t, frames.iter().map(|f| f.t_ns).collect::<Vec<_>>());
    // Every column of /fusion/frames (its thigh quaternion renamed), the truth and the trial.
    for c in [
        "theta_gyro_deg",
        "c1",
        "c2",
        "p11",
        "p12",
        "p22",
        "zeta_x",
        "zeta_y",
        "zeta_z",
        "s_xx",
        "s_xy",
        "s_yy",
        "nis",
        "r_used",
        "norm_difference",
        "gated",
        "acc_weight",
        "thigh_segment_qw",
        "truth_knee_deg",
        "trial",
    ] {
        assert!(header.iter().any(|h| h == c), "{c} missing from {header:?}");
    }
    // Values are the frames' own (NaN as an empty cell).
    for (cell, f) in column(&header, &rows, "nis").iter().zip(&frames) {
        let want = if f.nis.is_finite() {
            format!("{:?}", f.nis)
        } else {
            String::new()
        };
        assert_eq!(*cell, want);
    }
    let gated = column(&header, &rows, "gated");
    assert_eq!(
        gated.iter().filter(|g| **g == "true").count(),
        frames.iter().filter(|f| f.gated).count()
    );
    // Truth on every row of the simulated session; trial labels between begin and end.
    assert!(
        column(&header, &rows, "truth_knee_deg")
            .iter()
            .all(|v| v.parse::<f64>().is_ok())
    );
    let trial = column(&header, &rows, "trial");
    let event = column(&header, &rows, "event");
    let begins: Vec<usize> = (0..rows.len())
        .filter(|&i| event[i].starts_with("begin:"))
        .collect();
    assert!(!begins.is_empty());
    for i in begins {
        assert_eq!(trial[i], &event[i]["begin:".len()..], "row {i}");
    }
    assert!(trial.iter().any(|t| t.starts_with("trial:")));
    assert!(
        trial.iter().any(|t| t.is_empty()),
        "rows outside every trial"
    );
}

#[test]
fn exported_quaternions_stay_in_one_hemisphere() {
    let text = kneelog_ok(&["export", s(&sample()), "--columns", "all", "-o", "-"]);
    let (header, rows) = csv(&text);
    for prefix in ["thigh_q", "shank_q", "thigh_segment_q"] {
        let q = quats(&header, &rows, prefix);
        assert!(q.len() > 4000, "{prefix}: {} quaternions", q.len());
        assert_eq!(sign_jumps(q.iter().copied()), 0, "{prefix}");
        assert!(q[0][0] >= 0.0, "{prefix}: the first has w >= 0");
    }
}

/// Sign jumps of the quaternions of `topic` as stored (`cat --format csv`).
fn stored_jumps(path: &Path, topic: &str) -> usize {
    let text = kneelog_ok(&["cat", "--format", "csv", "--topics", topic, s(path)]);
    let (header, rows) = csv(&text);
    let q: Vec<Vec<&str>> = ["w", "x", "y", "z"]
        .iter()
        .map(|c| column(&header, &rows, &format!("rotation.{c}")))
        .collect();
    let series = (0..rows.len()).map(|i| {
        let v: Vec<f64> = q.iter().map(|c| c[i].parse().unwrap_or(f64::NAN)).collect();
        [v[0], v[1], v[2], v[3]]
    });
    sign_jumps(series)
}

#[test]
fn export_turns_stored_sign_jumps_into_one_hemisphere() {
    // A session whose stored thigh quaternions alternate sign (same rotations): the raw
    // sample's CSV with every other row's thigh_q negated, imported back.
    let d = tempfile::tempdir().expect("tmp");
    let raw = repo_root().join("samples/S1-45s.raw.mcap");
    let text = kneelog_ok(&["export", s(&raw), "-o", "-"]);
    let header = text
        .lines()
        .find(|l| !l.starts_with('#'))
        .expect("header")
        .split(',')
        .map(String::from)
        .collect::<Vec<_>>();
    let q: Vec<usize> = ["thigh_qw", "thigh_qx", "thigh_qy", "thigh_qz"]
        .iter()
        .map(|c| header.iter().position(|h| h == c).expect("thigh_q"))
        .collect();
    let mut flipped = String::new();
    let mut data_row = 0;
    for line in text.lines() {
        if line.starts_with('#') || line.starts_with("t_s") {
            flipped.push_str(line);
        } else {
            let mut cells: Vec<String> = line.split(',').map(String::from).collect();
            if data_row % 2 == 1 {
                for &i in &q {
                    if let Ok(v) = cells[i].parse::<f64>() {
                        cells[i] = format!("{:?}", -v);
                    }
                }
            }
            data_row += 1;
            flipped.push_str(&cells.join(","));
        }
        flipped.push('\n');
    }
    let (csv_in, session) = (d.path().join("f.csv"), d.path().join("f.mcap"));
    std::fs::write(&csv_in, flipped).expect("write");
    kneelog_ok(&["record", "import", "csv", s(&csv_in), "-o", s(&session)]);
    assert!(stored_jumps(&session, "/thigh/orientation") > 1000);
    let text = kneelog_ok(&["export", s(&session), "-o", "-"]);
    let (header, rows) = csv(&text);
    assert_eq!(sign_jumps(quats(&header, &rows, "thigh_q")), 0);
}

#[test]
fn fuse_writes_the_thigh_quaternion_in_one_hemisphere() {
    let d = tempfile::tempdir().expect("tmp");
    let out = d.path().join("s.fused.mcap");
    let raw = repo_root().join("samples/S1-45s.raw.mcap");
    kneelog_ok(&["fuse", s(&raw), "-o", s(&out), "--method", "kneelog"]);
    for path in [out, sample()] {
        let q: Vec<[f64; 4]> = frame_rows(&path).iter().map(|r| r.thigh_q).collect();
        assert!(q.iter().filter(|q| q[0].is_finite()).count() > 4000);
        assert_eq!(sign_jumps(q), 0, "{}", path.display());
    }
}

#[test]
fn parquet_export_repeats_byte_for_byte_and_reports_its_columns() {
    let d = tempfile::tempdir().expect("tmp");
    let (a, b) = (d.path().join("a.parquet"), d.path().join("b.parquet"));
    let j = kneelog_ok(&[
        "export",
        s(&sample()),
        "--format",
        "parquet",
        "--columns",
        "all",
        "-o",
        s(&a),
        "--json",
    ]);
    kneelog_ok(&[
        "export",
        s(&sample()),
        "--format",
        "parquet",
        "--columns",
        "all",
        "-o",
        s(&b),
    ]);
    let (a, b) = (std::fs::read(a).expect("a"), std::fs::read(b).expect("b"));
    assert!(a.starts_with(b"PAR1") && a.ends_with(b"PAR1"));
    assert!(a == b, "two exports differ");
    let j: Value = serde_json::from_str(&j).expect("json");
    assert_eq!(j["format"], "parquet");
    assert_eq!(j["rows"].as_u64(), Some(frame_rows(&sample()).len() as u64));
    let cols = j["columns"].as_array().expect("columns");
    assert!(cols.iter().any(|c| c == "nis") && cols.iter().any(|c| c == "trial"));
    // Binary to a terminal is refused; to a pipe it is the file itself.
    let piped = kneelog(&[
        "export",
        s(&sample()),
        "--format",
        "parquet",
        "--columns",
        "all",
        "-o",
        "-",
    ]);
    assert!(piped.status.success());
    assert!(piped.stdout == a, "`-o -` prints the same Parquet bytes");
}
