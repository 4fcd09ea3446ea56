//! The output policy of every writing command (docs/cli.md, "Outputs"): an output that is
//! the input (directly, through a symlink or a hard link) is refused with exit 2 and the
//! input's bytes stay; a failed or killed command leaves nothing under the final name; stale
//! temporaries are removed by the next run; `record udp` never starts over a recording.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use kneelog_tests::{kneelog, kneelog_bin, kneelog_ok, repo_root};

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

fn sample(dir: &Path, name: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::copy(repo_root().join("samples/S1-45s.fused.mcap"), &p).expect("copy sample");
    p
}

const CSV: &str = "# gonio_cal: 0:1,90:2\n\
    t_s,gonio_delta_r,thigh_ax,thigh_ay,thigh_az,shank_ax,shank_ay,shank_az\n\
    0,1,0,0,9.81,0,0,9.81\n0.01,1,0,0,9.81,0,0,9.81\n";

/// Leftovers of the policy in `dir`: temporaries (`.NAME.PID.partial`).
fn partials(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .expect("read dir")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".partial"))
        .collect()
}

#[test]
fn an_output_that_is_the_input_is_refused_by_every_writing_command() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let x = sample(d, "x.mcap");
    let csv = d.join("g.csv");
    std::fs::write(&csv, CSV).expect("write csv");
    let xsens = d.join("thigh.txt");
    std::fs::copy(
        repo_root().join("tests/data/xsens/MT_012005D6_009-001_00B4227C.txt"),
        &xsens,
    )
    .expect("copy xsens");
    let shank = repo_root().join("tests/data/xsens/MT_012005D6_009-001_00B4227D.txt");
    let session_bytes = std::fs::read(&x).expect("read");
    let csv_bytes = std::fs::read(&csv).expect("read");
    let xsens_bytes = std::fs::read(&xsens).expect("read");

    // Each input reached three ways: its own name, a symlink, a hard link.
    let ways = |input: &Path, tag: &str| -> Vec<PathBuf> {
        let sym = d.join(format!("sym-{tag}"));
        let hard = d.join(format!("hard-{tag}"));
        let _ = std::fs::remove_file(&sym);
        let _ = std::fs::remove_file(&hard);
        std::os::unix::fs::symlink(input, &sym).expect("symlink");
        std::fs::hard_link(input, &hard).expect("hard link");
        vec![input.to_path_buf(), sym, hard]
    };
    let mut checked = 0;
    for o in ways(&x, "x.mcap") {
        let o = s(&o);
        let xs = s(&x);
        for args in [
            vec!["fuse", xs, "-o", o],
            vec!["trim", xs, "-o", o],
            vec![
                "merge",
                xs,
                s(&repo_root().join("samples/S1-45s.raw.mcap")),
                "-o",
                o,
            ],
            vec!["export", xs, "-o", o],
            vec!["report", xs, "-o", o],
            vec!["recover", xs, "-o", o],
            vec!["view", xs, "--save", o],
        ] {
            let out = kneelog(&args);
            assert_eq!(
                out.status.code(),
                Some(2),
                "{args:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            assert!(
                String::from_utf8_lossy(&out.stderr).contains("is the input"),
                "{args:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            checked += 1;
        }
    }
    for o in ways(&csv, "g.csv") {
        let out = kneelog(&["record", "import", "csv", s(&csv), "-o", s(&o)]);
        assert_eq!(out.status.code(), Some(2), "csv -o {}", o.display());
        checked += 1;
    }
    for o in ways(&xsens, "thigh.txt") {
        let out = kneelog(&[
            "record",
            "import",
            "xsens",
            "--thigh",
            s(&xsens),
            "--shank",
            s(&shank),
            "-o",
            s(&o),
        ]);
        assert_eq!(out.status.code(), Some(2), "xsens -o {}", o.display());
        checked += 1;
    }
    assert_eq!(checked, 7 * 3 + 3 + 3);
    assert_eq!(std::fs::read(&x).expect("read"), session_bytes);
    assert_eq!(std::fs::read(&csv).expect("read"), csv_bytes);
    assert_eq!(std::fs::read(&xsens).expect("read"), xsens_bytes);
    assert!(partials(d).is_empty(), "{:?}", partials(d));
}

#[test]
fn a_missing_input_is_named_as_missing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let missing = dir.path().join("missing.mcap");
    let o = dir.path().join("o.mcap");
    let out = kneelog(&["fuse", s(&missing), "-o", s(&o)]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(!err.contains("is the input"), "{err}");
    assert!(err.contains("missing.mcap"), "{err}");
    assert!(!o.exists());
}

#[test]
fn a_failed_command_leaves_nothing_and_stale_temporaries_go() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    // The import fails at its last line, after the output was created and written to.
    let bad = d.join("bad.csv");
    let mut text = CSV.to_string();
    for k in 2..2000 {
        text.push_str(&format!("{},1,0,0,9.81,0,0,9.81\n", k as f64 * 0.01));
    }
    text.push_str("99,1,0,x,9.81,0,0,9.81\n");
    std::fs::write(&bad, text).expect("write");
    let o = d.join("o.mcap");
    let out = kneelog(&["record", "import", "csv", s(&bad), "-o", s(&o)]);
    assert!(!out.status.success());
    assert!(
        !o.exists(),
        "a failed import leaves no file under the final name"
    );
    assert!(partials(d).is_empty(), "{:?}", partials(d));

    // An older file of that name survives a failed run.
    std::fs::write(&o, b"older").expect("write");
    let out = kneelog(&["record", "import", "csv", s(&bad), "-o", s(&o)]);
    assert!(!out.status.success());
    assert_eq!(std::fs::read(&o).expect("read"), b"older");

    // Temporaries of dead processes are removed by the next run writing the same target.
    let x = sample(d, "x.mcap");
    let t = d.join("t.mcap");
    let stale = d.join(".t.mcap.4294967294.partial");
    std::fs::write(&stale, b"left by a killed run").expect("write");
    kneelog_ok(&["trim", s(&x), "-o", s(&t), "--to", "5"]);
    assert!(!stale.exists(), "stale temporary removed");
    assert!(t.exists());
    assert!(partials(d).is_empty(), "{:?}", partials(d));
}

/// Starts `kneelog args` and kills it (SIGKILL) once a file in `d` holds more than 100 kB
/// (its temporary, as the output grows), or after 60 s.
fn kill_once_writing(args: &[&str], d: &Path) {
    let mut child = Command::new(kneelog_bin())
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn");
    let before: Vec<_> = std::fs::read_dir(d)
        .expect("dir")
        .flatten()
        .map(|e| e.path())
        .collect();
    let start = std::time::Instant::now();
    while start.elapsed() < Duration::from_secs(60) {
        let written = std::fs::read_dir(d).expect("dir").flatten().any(|e| {
            !before.contains(&e.path()) && e.metadata().map(|m| m.len() > 100_000).unwrap_or(false)
        });
        if written {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().expect("kill");
    let _ = child.wait();
}

#[test]
fn a_killed_command_leaves_no_file_under_the_final_name() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let o = d.join("long.mcap");
    kill_once_writing(&["record", "sim", "--duration", "2h", "-o", s(&o)], d);
    assert!(!o.exists(), "no plausible file under the final name");
    assert_eq!(partials(d).len(), 1, "the killed run's temporary");
    kneelog_ok(&["record", "sim", "--duration", "2s", "-o", s(&o)]);
    assert!(o.exists());
    assert!(
        partials(d).is_empty(),
        "the next run removed it: {:?}",
        partials(d)
    );
}

#[test]
fn a_killed_fuse_leaves_no_file_under_the_final_name() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let raw = d.join("raw.mcap");
    kneelog_ok(&["record", "sim", "--duration", "20m", "-o", s(&raw)]);
    let o = d.join("fused.mcap");
    kill_once_writing(&["fuse", s(&raw), "-o", s(&o)], d);
    assert!(!o.exists(), "no fused-looking file under the final name");
    assert_eq!(partials(d).len(), 1, "the killed run's temporary");
    // `eval` has nothing to accept, and the next fuse removes the temporary.
    assert!(!kneelog(&["eval", s(&o)]).status.success());
    kneelog_ok(&["fuse", s(&raw), "-o", s(&o)]);
    assert!(o.exists());
    assert!(
        partials(d).is_empty(),
        "the next run removed it: {:?}",
        partials(d)
    );
}

#[test]
fn record_udp_never_starts_over_an_existing_recording() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = dir.path().join("live.mcap");
    std::fs::write(&o, b"a recording a crash left").expect("write");
    let out = kneelog(&[
        "record",
        "udp",
        "--bind",
        "127.0.0.1:0",
        "--duration",
        "1s",
        "--quiet",
        "-o",
        s(&o),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("recover") && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(&o).expect("read"),
        b"a recording a crash left"
    );
    let out = kneelog(&[
        "record",
        "udp",
        "--bind",
        "127.0.0.1:0",
        "--duration",
        "1s",
        "--quiet",
        "--overwrite",
        "-o",
        s(&o),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_ne!(
        std::fs::read(&o).expect("read"),
        b"a recording a crash left"
    );
}

#[test]
fn fuse_without_a_goniometer_names_it_and_exits_4() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let imu_only = d.join("imu.mcap");
    kneelog_ok(&[
        "trim",
        s(&repo_root().join("samples/S1-45s.raw.mcap")),
        "-o",
        s(&imu_only),
        "--topics",
        "/thigh/accel,/shank/accel,/events",
    ]);
    let o = d.join("o.mcap");
    let out = kneelog(&["fuse", s(&imu_only), "-o", s(&o)]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(4), "{err}");
    assert!(err.contains("no /goniometer channel"), "{err}");
    assert!(!o.exists());
    assert!(partials(d).is_empty(), "{:?}", partials(d));
}

#[test]
fn export_writes_the_imu_only_angles_of_a_session_without_a_goniometer() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let raw = d.join("imu.raw.mcap");
    kneelog_ok(&[
        "trim",
        s(&repo_root().join("samples/S1-45s.raw.mcap")),
        "-o",
        s(&raw),
        "--topics",
        "/thigh/accel,/shank/accel,/thigh/gyro,/shank/gyro,/events",
    ]);
    let fused = d.join("imu.fused.mcap");
    kneelog_ok(&["fuse", s(&raw), "-o", s(&fused)]);
    let csv = d.join("imu.csv");
    kneelog_ok(&["export", s(&fused), "-o", s(&csv)]);
    let text = std::fs::read_to_string(&csv).expect("csv");
    let mut lines = text.lines().filter(|l| !l.starts_with('#'));
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|c| *c == name)
            .unwrap_or_else(|| panic!("no {name} in {header:?}"))
    };
    let (gonio, hy, g) = (
        col("gonio_delta_r"),
        col("theta_hy_deg"),
        col("theta_g_deg"),
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    // One row per thigh sample, each with its IMU-only angle (the fused frames' own clock).
    assert_eq!(rows.len(), 4500);
    let angles: Vec<f64> = rows
        .iter()
        .filter_map(|r| r[hy].parse::<f64>().ok())
        .collect();
    assert!(angles.len() > 4400, "{} angles", angles.len());
    assert!(rows.iter().all(|r| r[gonio].is_empty() && r[g].is_empty()));
    // S1's protocol flexes the knee: the angle spans tens of degrees.
    let (lo, hi) = angles
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
    assert!(hi - lo > 30.0, "range {lo:.1}..{hi:.1}");
}
