//! The CLI's surface: help, usage errors and exit codes (docs/cli.md).
//!
//! Being an integration test of this package also makes cargo build the real `kneelog`
//! binary before any test runs, which the end-to-end tests in `tests/` execute.

use std::process::Command;

fn kneelog(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_kneelog"))
        .args(args)
        .output()
        .expect("spawn kneelog")
}

#[test]
fn help_lists_the_commands() {
    let out = kneelog(&["--help"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for cmd in ["info", "record", "fuse", "eval", "demo"] {
        assert!(text.contains(cmd), "--help does not list {cmd}:\n{text}");
    }
}

#[test]
fn bad_usage_exits_2_and_missing_files_exit_1() {
    assert_eq!(kneelog(&["fuse"]).status.code(), Some(2));
    assert_eq!(kneelog(&["no-such-command"]).status.code(), Some(2));
    let out = kneelog(&["info", "/nonexistent/file.mcap"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/file.mcap"));
}
