//! `kneelog fuse --jobs N DIR --out DIR`: batch re-fusion of an archive.
//!
//! The batch must give byte for byte what single-file runs give, skip files already fused the
//! same way, re-fuse when the parameters change, and let a corrupt file fail alone.

use std::path::{Path, PathBuf};

use kneelog_tests::{kneelog, kneelog_ok};

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// Three short sessions (different seeds) in `dir/in`.
fn archive(dir: &Path) -> Vec<PathBuf> {
    let input = dir.join("in");
    std::fs::create_dir_all(&input).expect("mkdir");
    (1..=3)
        .map(|i| {
            let p = input.join(format!("s{i}.mcap"));
            kneelog_ok(&[
                "record",
                "sim",
                "--duration",
                "40s",
                "--seed",
                &i.to_string(),
                "-o",
                s(&p),
            ]);
            p
        })
        .collect()
}

fn stderr_of(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn no_partials(dir: &Path) {
    for e in std::fs::read_dir(dir).expect("list") {
        let name = e.expect("entry").file_name().to_string_lossy().into_owned();
        assert!(!name.ends_with(".partial"), "left behind: {name}");
    }
}

#[test]
fn batch_matches_single_runs_skips_refuses_and_isolates_failures() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let inputs = archive(tmp.path());
    let single = tmp.path().join("single");
    std::fs::create_dir_all(&single).expect("mkdir");
    for p in &inputs {
        let stem = p.file_stem().expect("stem").to_string_lossy().into_owned();
        kneelog_ok(&["fuse", s(p), "-o", s(&single.join(format!("{stem}.mcap")))]);
    }

    // First batch: everything fused, on two threads, identical to the single runs.
    let out_dir = tmp.path().join("out");
    let in_dir = tmp.path().join("in");
    let args = ["fuse", "--jobs", "2", s(&in_dir), "--out", s(&out_dir)];
    let out = kneelog(&args);
    let err = stderr_of(&out);
    assert!(out.status.success(), "batch failed:\n{err}");
    assert!(err.contains("3 files: 3 fused, 0 skipped"), "{err}");
    for i in 1..=3 {
        let batch = std::fs::read(out_dir.join(format!("s{i}.fused.mcap"))).expect("batch output");
        let one = std::fs::read(single.join(format!("s{i}.mcap"))).expect("single output");
        assert!(
            batch == one,
            "s{i}: batch output differs from the single-file run"
        );
    }
    // Lines are in input order whatever thread finished first.
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("fused ")).collect();
    assert_eq!(lines.len(), 3, "{err}");
    for (i, l) in lines.iter().enumerate() {
        assert!(l.contains(&format!("s{}.mcap", i + 1)), "order: {err}");
    }
    no_partials(&out_dir);
    let mtimes: Vec<_> = (1..=3)
        .map(|i| {
            std::fs::metadata(out_dir.join(format!("s{i}.fused.mcap")))
                .and_then(|m| m.modified())
                .expect("mtime")
        })
        .collect();

    // Second batch, same parameters: nothing to do, and it says so.
    let out = kneelog(&args);
    let err = stderr_of(&out);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("3 files: 0 fused, 3 skipped (up to date)"),
        "{err}"
    );
    assert_eq!(err.matches("skipped  ").count(), 3, "{err}");
    for (i, t) in mtimes.iter().enumerate() {
        let now = std::fs::metadata(out_dir.join(format!("s{}.fused.mcap", i + 1)))
            .and_then(|m| m.modified())
            .expect("mtime");
        assert_eq!(now, *t, "a skipped output was rewritten");
    }

    // Other parameters: everything is fused again, and matches a single run with them.
    let params = tmp.path().join("params.toml");
    std::fs::write(&params, "gravity_mps2 = 9.79\n").expect("params");
    let mut with_params = args.to_vec();
    with_params.extend(["--params", s(&params)]);
    let out = kneelog(&with_params);
    let err = stderr_of(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("3 files: 3 fused, 0 skipped"), "{err}");
    let single_p = single.join("s2-params.mcap");
    kneelog_ok(&[
        "fuse",
        s(&inputs[1]),
        "-o",
        s(&single_p),
        "--params",
        s(&params),
    ]);
    assert!(
        std::fs::read(out_dir.join("s2.fused.mcap")).expect("read")
            == std::fs::read(&single_p).expect("read"),
        "re-fused output differs from the single run with the same parameters"
    );
    // A different method is a different fusion too.
    let mut other_method = with_params.clone();
    other_method.extend(["--method", "tognetti2015"]);
    let err = stderr_of(&kneelog(&other_method));
    assert!(err.contains("3 fused, 0 skipped"), "{err}");
    let err = stderr_of(&kneelog(&other_method));
    assert!(err.contains("0 fused, 3 skipped"), "{err}");
}

#[test]
fn a_corrupt_file_fails_alone() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let inputs = archive(tmp.path());
    // s2 loses its tail and most of its body: not a session any more.
    let bytes = std::fs::read(&inputs[1]).expect("read");
    let mut broken = bytes[..64].to_vec();
    broken.extend(std::iter::repeat_n(0xA5u8, 4096));
    std::fs::write(&inputs[1], &broken).expect("write");

    let out_dir = tmp.path().join("out");
    let in_dir = tmp.path().join("in");
    let out = kneelog(&["fuse", "--jobs", "2", s(&in_dir), "--out", s(&out_dir)]);
    let err = stderr_of(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("3 files: 2 fused, 0 skipped (up to date), 1 failed"),
        "{err}"
    );
    let failed_line = err
        .lines()
        .find(|l| l.starts_with("FAILED"))
        .unwrap_or_else(|| panic!("no FAILED line:\n{err}"));
    assert!(failed_line.contains("s2.mcap"), "{failed_line}");
    assert!(
        err.split("failed:\n")
            .nth(1)
            .is_some_and(|t| t.contains("s2.mcap")),
        "failures are listed again at the end:\n{err}"
    );
    assert!(out_dir.join("s1.fused.mcap").is_file());
    assert!(out_dir.join("s3.fused.mcap").is_file());
    assert!(!out_dir.join("s2.fused.mcap").exists());
    no_partials(&out_dir);
    // The good outputs are complete sessions.
    for i in [1, 3] {
        let info = kneelog_ok(&[
            "info",
            "--json",
            s(&out_dir.join(format!("s{i}.fused.mcap"))),
        ]);
        assert!(info.contains("/fusion/theta_hy"), "s{i}: {info}");
    }
}

#[test]
fn single_output_mode_still_needs_one_file() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let inputs = archive(tmp.path());
    let out = kneelog(&[
        "fuse",
        s(&inputs[0]),
        s(&inputs[1]),
        "-o",
        s(&tmp.path().join("x.mcap")),
    ]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr_of(&out));
    assert!(stderr_of(&out).contains("--out DIR"));
    let out = kneelog(&["fuse", s(&inputs[0])]);
    assert_eq!(out.status.code(), Some(2), "neither -o nor --out");
}
