//! Shared helpers of the end-to-end tests in `tests/*.rs`: locating the `kneelog` binary
//! that `cargo test --workspace` built, and running it.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Path of the `kneelog` binary built by the same `cargo test` invocation.
///
/// Test executables live in `target/<profile>/deps/`; the binary sits one level up. Cargo
/// builds every binary of the workspace before it runs any test, so it is there when the
/// tests run under `cargo test --workspace`; `KNEELOG_BIN` overrides the lookup.
pub fn kneelog_bin() -> PathBuf {
    if let Some(p) = std::env::var_os("KNEELOG_BIN") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile> directory");
    let bin = dir.join(format!("kneelog{}", std::env::consts::EXE_SUFFIX));
    assert!(
        bin.exists(),
        "{} not found: run the tests with `cargo test --workspace` (which builds the binary) or set KNEELOG_BIN",
        bin.display()
    );
    bin
}

/// Runs `kneelog` with `args`, returning its output (whatever the exit status).
pub fn kneelog(args: &[&str]) -> Output {
    Command::new(kneelog_bin())
        .args(args)
        .env("NO_COLOR", "1")
        .output()
        .expect("spawn kneelog")
}

/// Runs `kneelog` and panics with its stderr unless it succeeds; returns stdout.
pub fn kneelog_ok(args: &[&str]) -> String {
    let out = kneelog(args);
    assert!(
        out.status.success(),
        "kneelog {:?} failed ({}):\n{}",
        args,
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf-8 stdout")
}

/// The repository root (where `samples/` and `tests/data/` live).
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("repo root")
        .to_path_buf()
}
